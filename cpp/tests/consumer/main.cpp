// Another RTC's frame loop calling the installed predictor (README, "Embedding the predictor").
// The filter predicts one frame ahead an AR(2) process x(t) = 1.9 x(t-1) - 0.95 x(t-2) + e(t)
// per value: the prediction must be 1.9 w(t) - 0.95 w(t-1) exactly (float32).
#include <aopredict/predictor.hpp>

#include <cmath>
#include <cstdio>
#include <vector>

int main() {
  const int m = 4, order = 2;
  std::vector<float> F(std::size_t(m) * order * m, 0.f);  // (m, order*m), row-major
  for (int i = 0; i < m; ++i) {
    F[std::size_t(i) * order * m + i] = 1.9f;        // F_0: the newest frame
    F[std::size_t(i) * order * m + m + i] = -0.95f;  // F_1: the frame before
  }
  aopredict::Predictor predictor(F.data(), m, m, order);  // copies F; throws on bad input
  std::vector<float> w(m, 0.f), previous(m, 0.f), prediction(m);
  double worst = 0;
  for (int t = 0; t < 200; ++t) {
    for (int i = 0; i < m; ++i) w[i] = float(std::sin(0.05 * t + i));  // this frame's POL
    // Per frame: no allocation, no lock, no exception.
    if (predictor.push(w.data(), w.size(), prediction.data(), prediction.size()) != aopredict::Status::ok)
      return 1;
    if (predictor.ready())
      for (int i = 0; i < m; ++i) worst = std::fmax(worst, std::fabs(prediction[i] - (1.9f * w[i] - 0.95f * previous[i])));
    previous = w;
  }
  std::printf("consumer: largest error %.3g\n", worst);
  return worst < 1e-5 ? 0 : 2;
}
