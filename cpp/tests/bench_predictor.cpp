// Micro-benchmark: predict() (newest-frame path), full push(), and the memory
// floor (one read pass over F). Usage: bench_predictor [m] [order] [frames]
#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <random>
#include <vector>

#include "aopredict/timing.hpp"

namespace {
double report(const char* name, std::vector<double> t) {
  std::sort(t.begin(), t.end());
  std::printf("%-28s min %8.2f  median %8.2f  p99 %8.2f  max %8.2f us  (n=%zu)\n", name, t.front(),
              t[t.size() / 2], t[t.size() * 99 / 100], t.back(), t.size());
  return t[t.size() / 2];
}
}  // namespace

int main(int argc, char** argv) {
  const int m = argc > 1 ? std::atoi(argv[1]) : 400;
  const int order = argc > 2 ? std::atoi(argv[2]) : 12;
  const int n = argc > 3 ? std::atoi(argv[3]) : 20000;
  std::mt19937 rng(1);
  std::normal_distribution<float> d(0.0f, 1.0f);
  std::vector<float> F(std::size_t(m) * m * order);
  for (auto& x : F) x = d(rng) * 0.01f;
  aopredict::Predictor p(F.data(), m, m, order);
  std::printf("m_out = m_in = %d, order = %d, F = %d x %d float32 (%.1f MB)\n", m, order, m, m * order,
              F.size() * 4 / 1e6);
  const auto r = aopredict::time_predictor(p, n);
  report("predict (newest frame)", r.predict_us);
  report("F_0 product, hot cache", r.hot_f0_us);
  report("prepare (partial sum)", r.prepare_us);
  const double push = report("push (predict+prepare)", r.frame_us);
  const double floor = report("floor (sum of F)", r.memory_floor_us);
  std::printf("push / floor (medians): %.2f\n", push / floor);
  return 0;
}
