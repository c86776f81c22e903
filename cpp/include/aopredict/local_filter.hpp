#pragma once
// A local filter (paper §5.2) in block form: output k is predicted from its
// neighbourhood N(k), the inputs indices[indptr[k] .. indptr[k+1]), at every
// delay. Coefficient p (a neighbour of one output) has one value per delay;
// they are held split as in FilterMatrix: the delay-0 values (the
// latency-critical part) and, row-major (nnz, older_stride()), delays
// 1..order-1, each row padded with zeros to a multiple of 4 (one SIMD load).
// aopredict.local_form documents the same form in Python and in files.
#include <cstddef>
#include <cstdint>
#include <vector>

#include <Eigen/Core>

#include "aopredict/status.hpp"

namespace aopredict {

class LocalFilterMatrix {
 public:
  // indptr: m_out+1 values from 0, non-decreasing; indices: indptr[m_out]
  // input indices, increasing within each output, below m_in; values:
  // row-major (nnz, order), values[p*order + d] for delay d. Throws
  // std::invalid_argument on any violation or a non-finite value.
  LocalFilterMatrix(const std::int64_t* indptr, const std::int64_t* indices, const float* values, int m_out,
                    int m_in, int order);

  int m_out() const noexcept { return m_out_; }
  int m_in() const noexcept { return m_in_; }
  int order() const noexcept { return order_; }
  std::int64_t nnz() const noexcept { return std::int64_t(indices_.size()); }
  const std::int32_t* indptr() const noexcept { return indptr_.data(); }
  const std::int32_t* indices() const noexcept { return indices_.data(); }
  const float* newest() const noexcept { return newest_.data(); }  // (nnz): delay 0
  const float* older() const noexcept { return older_.data(); }    // (nnz, older_stride()) row-major
  // Floats per row of older(): order-1 rounded up to a multiple of 4 (the rest zeros).
  int older_stride() const noexcept { return (order_ - 1 + 3) / 4 * 4; }
  bool same_structure(const LocalFilterMatrix& o) const noexcept {
    return m_out_ == o.m_out_ && m_in_ == o.m_in_ && order_ == o.order_ && indptr_ == o.indptr_ &&
           indices_ == o.indices_;
  }
  // Write the values back, row-major (nnz, order).
  void copy_values_to(float* values) const noexcept;
  // O(1), no allocation: exchanges the storage (and dims).
  void swap(LocalFilterMatrix& o) noexcept;

 private:
  std::vector<std::int32_t> indptr_, indices_;
  Eigen::VectorXf newest_, older_;
  int m_out_, m_in_, order_;
};

// The predictor for a LocalFilterMatrix, with Predictor's interface and
// latency split: predict() is the newest frame's sparse product (nnz
// multiply-adds, gathered from the frame) plus the partial sum prepare()
// computed; prepare() also enters the frame into the history, which is
// held input-major (each input's last order values contiguous, twice) so
// that each coefficient row is one short contiguous dot product. The
// per-frame calls allocate nothing, lock nothing and never throw.
class LocalPredictor {
 public:
  explicit LocalPredictor(LocalFilterMatrix filter);

  Status predict(const float* frame, std::size_t n, float* out, std::size_t n_out) noexcept;
  void prepare() noexcept;
  Status push(const float* frame, std::size_t n, float* out, std::size_t n_out) noexcept;
  Status fill(const float* frame, std::size_t n) noexcept;
  // Exchange with a filter of the same structure (indptr, indices, dims).
  Status swap_filter(LocalFilterMatrix& other) noexcept;
  void reset() noexcept;

  int m_in() const noexcept { return f_.m_in(); }
  int m_out() const noexcept { return f_.m_out(); }
  int order() const noexcept { return f_.order(); }
  std::uint64_t frames() const noexcept { return frames_; }
  std::uint64_t bad_frames() const noexcept { return bad_frames_; }
  bool ready() const noexcept { return frames_ >= std::uint64_t(f_.order()); }
  const float* last_prediction() const noexcept { return last_.data(); }
  const LocalFilterMatrix& filter() const noexcept { return f_; }

 private:
  void enter_pending() noexcept;
  void compute_partial() noexcept;

  LocalFilterMatrix f_;
  Eigen::VectorXf frame_;    // the newest frame entered (or held, for a bad one)
  Eigen::VectorXf hist_;     // m_in lines of 2*order (+4 floats): line j, slots k and k+order equal
  Eigen::VectorXf partial_;  // sum_{d>=1} F_d w(t+1-d), for the next frame
  Eigen::VectorXf last_;
  int head_ = 0;             // w(t-d) of input j at hist_[j*2*order + head_ + d]
  bool pending_ = false;     // frame_ not yet in hist_
  bool prepared_ = false;
  std::uint64_t frames_ = 0;
  std::uint64_t bad_frames_ = 0;
};

}  // namespace aopredict
