#pragma once
// Test helpers: random data and a naive double-precision reference predictor.
#include <cmath>
#include <cstddef>
#include <deque>
#include <random>
#include <vector>

namespace ref {

inline std::vector<float> randn(std::size_t n, std::mt19937& rng, float scale = 1.0f) {
  std::normal_distribution<float> d(0.0f, scale);
  std::vector<float> v(n);
  for (auto& x : v) x = d(rng);
  return v;
}

// Relative norm-wise error |a-b| / |b|.
inline double rel_err(const float* a, const double* b, std::size_t n) {
  double num = 0, den = 0;
  for (std::size_t i = 0; i < n; ++i) {
    num += (a[i] - b[i]) * (a[i] - b[i]);
    den += b[i] * b[i];
  }
  return std::sqrt(num) / std::max(std::sqrt(den), 1e-300);
}

inline double rel_err(const float* a, const float* b, std::size_t n) {
  std::vector<double> bd(b, b + n);
  return rel_err(a, bd.data(), n);
}

// Naive reference: F row-major (m_out, order*m_in), history as a deque.
struct Reference {
  std::vector<float> F;
  int m_out, m_in, order;
  std::deque<std::vector<float>> hist;  // newest first

  Reference(std::vector<float> f, int mo, int mi, int ord) : F(std::move(f)), m_out(mo), m_in(mi), order(ord) {}

  // Enter a frame; returns F.h in double, or the newest frame until full.
  std::vector<double> push(const std::vector<float>& w) {
    hist.push_front(w);
    if (int(hist.size()) > order) hist.pop_back();
    std::vector<double> out(m_out, 0.0);
    if (int(hist.size()) < order) {
      for (int r = 0; r < m_out; ++r) out[r] = w[r];
      return out;
    }
    const int cols = order * m_in;
    for (int r = 0; r < m_out; ++r)
      for (int j = 0; j < order; ++j)
        for (int i = 0; i < m_in; ++i) out[r] += double(F[r * cols + j * m_in + i]) * hist[j][i];
    return out;
  }
};

}  // namespace ref
