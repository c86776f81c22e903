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

// Sum of n floats read as kStreams interleaved sequential streams, 8 floats a
// load: one stream alone leaves this VM's prefetchers idle (measured 2.6x
// slower than 8), so the floor is the fastest plain read pass we could write.
constexpr int kFrames = 64;  // distinct synthetic frames, cycled

float read_pass(const float* p, std::size_t n) noexcept {
  typedef float v8 __attribute__((vector_size(32)));
  constexpr int kStreams = 8;
  const std::size_t seg = n / kStreams / 8 * 8;
  v8 acc[kStreams] = {};
  for (std::size_t i = 0; i < seg; i += 8)
    for (int s = 0; s < kStreams; ++s) {
      v8 x;
      __builtin_memcpy(&x, p + s * seg + i, sizeof x);
      acc[s] += x;
    }
  float r = 0.0f;
  for (int s = 0; s < kStreams; ++s)
    for (int k = 0; k < 8; ++k) r += acc[s][k];
  for (std::size_t i = kStreams * seg; i < n; ++i) r += p[i];
  return r;
}

// swap_filter() to a copy of the filter (the same values) and the next push(),
// the frame after a new filter arrives, timed together; n_swaps of them.
template <class P, class M>
void time_swaps(P& p, M other, int n_swaps, const std::vector<float>& frames, PredictorTimes& r) {
  const int m = p.m_in(), mo = p.m_out();
  std::vector<float> out(mo);
  for (int k = 0; k < n_swaps; ++k) {
    const float* frame = frames.data() + std::size_t(k % kFrames) * m;
    p.push(frame, m, out.data(), mo);  // prepared: nothing pending
    const auto a = clk::now();
    p.swap_filter(other);
    p.push(frame, m, out.data(), mo);
    r.swap_us.push_back(us(a, clk::now()));
  }
}

// predict/prepare, push and swap timings, shared by both kinds of predictor.
template <class P>
PredictorTimes time_frames(P& p, int n_frames, unsigned seed, std::vector<float>& frames) {
  const int m = p.m_in(), mo = p.m_out();
  std::mt19937 rng(seed);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  frames.resize(std::size_t(kFrames) * m);
  std::vector<float> out(mo);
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
  time_swaps(p, p.filter(), std::max(50, n_frames / 100), frames, r);
  return r;
}
}  // namespace

PredictorTimes time_predictor(LocalPredictor& p, int n_frames, unsigned seed) {
  std::vector<float> frames;
  PredictorTimes r = time_frames(p, n_frames, seed, frames);
  const auto& f = p.filter();
  const auto n = std::size_t(f.nnz());
  const int passes = std::max(200, n_frames / 10);
  volatile float sink = 0.0f;
  for (int k = 0; k < passes; ++k) {
    const auto a = clk::now();
    sink = sink + read_pass(f.newest(), n) + read_pass(f.older(), n * std::size_t(f.order() - 1));
    r.memory_floor_us.push_back(us(a, clk::now()));
  }
  p.reset();
  return r;
}

PredictorTimes time_predictor(Predictor& p, int n_frames, unsigned seed) {
  std::vector<float> frames;
  PredictorTimes r = time_frames(p, n_frames, seed, frames);
  const int m = p.m_in(), mo = p.m_out();
  auto frame = [&](int t) { return frames.data() + std::size_t(t % kFrames) * m; };
  const auto& f = p.filter();
  const int passes = std::max(200, n_frames / 10);
  volatile float sink = 0.0f;
  for (int k = 0; k < passes; ++k) {
    const auto a = clk::now();
    sink = sink + read_pass(f.newest().data(), std::size_t(f.newest().size())) +
           read_pass(f.older().data(), std::size_t(f.older().size()));
    r.memory_floor_us.push_back(us(a, clk::now()));
  }
  Eigen::VectorXf x = Eigen::Map<const Eigen::VectorXf>(frame(0), m), y(mo);
  for (int k = 0; k < passes; ++k) {
    const auto a = clk::now();
    y.noalias() = f.newest() * x;
    r.hot_f0_us.push_back(us(a, clk::now()));
    x[k % m] += y[0] * 1e-6f;  // keep the product live
  }
  p.reset();
  return r;
}

}  // namespace aopredict
