#include "aopredict/timing.hpp"

#include <algorithm>
#include <chrono>
#include <random>

namespace aopredict {

namespace {
using clk = std::chrono::steady_clock;
double us(clk::time_point a, clk::time_point b) {
  return std::chrono::duration<double, std::micro>(b - a).count();
}
}  // namespace

PredictorTimes time_predictor(Predictor& p, int n_frames, unsigned seed) {
  const int m = p.m_in(), mo = p.m_out();
  std::mt19937 rng(seed);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  constexpr int kFrames = 64;
  std::vector<float> frames(std::size_t(kFrames) * m), out(mo);
  for (auto& x : frames) x = normal(rng);
  auto frame = [&](int t) { return frames.data() + std::size_t(t % kFrames) * m; };

  p.reset();
  for (int t = 0; t < 2 * p.order() + 100; ++t) p.push(frame(t), m, out.data(), mo);  // warm up

  PredictorTimes r;
  r.predict_us.resize(n_frames);
  r.prepare_us.resize(n_frames);
  r.frame_us.resize(n_frames);
  for (int t = 0; t < n_frames; ++t) {
    const auto a = clk::now();
    p.predict(frame(t), m, out.data(), mo);
    const auto b = clk::now();
    p.prepare();
    r.predict_us[t] = us(a, b);
    r.prepare_us[t] = us(b, clk::now());
  }
  for (int t = 0; t < n_frames; ++t) {
    const auto a = clk::now();
    p.push(frame(t), m, out.data(), mo);
    r.frame_us[t] = us(a, clk::now());
  }
  const auto& f = p.filter().matrix();
  const int passes = std::max(200, n_frames / 10);
  volatile float sink = 0.0f;
  for (int k = 0; k < passes; ++k) {
    const auto a = clk::now();
    sink = sink + f.sum();
    r.memory_floor_us.push_back(us(a, clk::now()));
  }
  Eigen::VectorXf x = Eigen::Map<const Eigen::VectorXf>(frame(0), m), y(mo);
  for (int k = 0; k < passes; ++k) {
    const auto a = clk::now();
    y.noalias() = f.leftCols(m) * x;
    r.hot_f0_us.push_back(us(a, clk::now()));
    x[k % m] += y[0] * 1e-6f;  // keep the product live
  }
  p.reset();
  return r;
}

}  // namespace aopredict
