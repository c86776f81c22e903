#pragma once
// Linear auto-regressive predictor: w_hat(t+lag) = F . h(t),
// h(t) = [w(t); w(t-1); ...; w(t-order+1)], newest first.
// A frame w(t) holds m_in = m_out + p values: the m_out predicted values
// first, then p extra sensor inputs.
//
// Latency split: predict() does one m_out x m_in product (F_0 . w(t)) plus the
// partial sum that prepare() computed after the previous frame. push() is
// predict() then prepare(). The per-frame calls allocate nothing, lock
// nothing and never throw.
#include <cstddef>
#include <cstdint>

#include <Eigen/Core>

#include "aopredict/filter_matrix.hpp"
#include "aopredict/status.hpp"

namespace aopredict {

class Predictor {
 public:
  // matrix_rowmajor: (m_out, order*m_in) in C order. Throws std::invalid_argument.
  Predictor(const float* matrix_rowmajor, int m_out, int m_in, int order);
  explicit Predictor(FilterMatrix filter);

  // Enter frame (n == m_in values) and write the prediction (n_out == m_out).
  // Before order frames since reset, out is the newest frame's first m_out
  // values (the integrator). A frame with NaN/Inf enters the history as the
  // previous frame (zeros if none) and out is the last prediction: returns
  // bad_frame. Wrong size or null pointer: size_mismatch, nothing touched.
  Status predict(const float* frame, std::size_t n, float* out, std::size_t n_out) noexcept;
  // Partial sum for the next frame, off the critical path. If skipped, the
  // next predict() computes it first (same result, slower).
  void prepare() noexcept;
  // predict() then prepare().
  Status push(const float* frame, std::size_t n, float* out, std::size_t n_out) noexcept;
  // Enter a frame into the history without predicting (a missed frame's
  // estimate, e.g. interpolated); the next predict() recomputes the partial
  // sum. bad_frame (nothing entered) if it holds NaN/Inf; size_mismatch.
  Status fill(const float* frame, std::size_t n) noexcept;

  // Exchange the filter with one of identical shape in O(1), no allocation;
  // `other` receives the old filter. Call it between predict() and prepare()
  // (at a frame boundary) so prepare() uses the new filter; elsewhere it is
  // still correct, as the next predict() recomputes the partial sum.
  Status swap_filter(FilterMatrix& other) noexcept;

  // Clear history, partial sum, counters and last prediction.
  void reset() noexcept;

  int m_in() const noexcept { return f_.m_in(); }
  int m_out() const noexcept { return f_.m_out(); }
  int order() const noexcept { return f_.order(); }
  std::uint64_t frames() const noexcept { return frames_; }
  std::uint64_t bad_frames() const noexcept { return bad_frames_; }
  bool ready() const noexcept { return frames_ >= std::uint64_t(f_.order()); }
  const float* last_prediction() const noexcept { return last_.data(); }
  const FilterMatrix& filter() const noexcept { return f_; }
  // History h(t), order*m_in values, newest first.
  const float* history() const noexcept { return ring_.data() + Eigen::Index(head_) * f_.m_in(); }

 private:
  void compute_partial() noexcept;

  FilterMatrix f_;
  Eigen::VectorXf ring_;     // 2*order slots of m_in; slot k and k+order are equal
  Eigen::VectorXf partial_;  // sum_{j>=1} F_j w(t+1-j), for the next frame
  Eigen::VectorXf last_;     // last prediction
  int head_ = 0;             // h(t) = slots [head_, head_+order)
  bool prepared_ = false;
  std::uint64_t frames_ = 0;
  std::uint64_t bad_frames_ = 0;
};

}  // namespace aopredict
