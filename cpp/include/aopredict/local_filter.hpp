#pragma once
// A local filter (paper §5.2) in block form: output k is predicted from its
// neighbourhood N(k), the inputs indices[indptr[k] .. indptr[k+1]), at every
// delay. aopredict.local_form documents the same form in Python and in files.
//
// Stored for SIMD across outputs (sliced ELLPACK): block b holds up to 8
// consecutive outputs, block_first()[b] .. block_first()[b+1]-1, and K_b
// slots, K_b its largest neighbourhood; slot s of a block holds, for each of
// its 8 lanes (outputs), the input index and the coefficients of that
// output's s-th neighbour (index 0 and coefficient 0 past a lane's own
// neighbours, and for unused lanes). A block is "shifted" when its 8 outputs
// have the same neighbourhood shifted by one input each (a grid row's
// interior, in row order): each slot's inputs are then consecutive, read by
// one load. Blocks are cut so that shifted ones can start where they may.
// The delay-0 values (the latency-critical part) and delays 1..order-1 are
// held apart: newest[(slot, lane)], older[(slot, delay-1, lane)].
#include <cstddef>
#include <cstdint>
#include <vector>

#include <Eigen/Core>

#include "aopredict/status.hpp"

namespace aopredict {

class LocalFilterMatrix {
 public:
  static constexpr int kLanes = 8;  // outputs per block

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
  int blocks() const noexcept { return int(block_ptr_.size()) - 1; }
  // Outputs of block b: [block_first()[b], block_first()[b+1]).
  const std::int32_t* block_first() const noexcept { return block_first_.data(); }
  bool shifted(int b) const noexcept { return shifted_[std::size_t(b)] != 0; }
  // Slots of block b: [block_ptr()[b], block_ptr()[b+1]).
  const std::int32_t* block_ptr() const noexcept { return block_ptr_.data(); }
  const std::int32_t* lane_index() const noexcept { return lane_index_.data(); }  // (slots, kLanes)
  const float* newest() const noexcept { return newest_.data(); }                // (slots, kLanes)
  const float* older() const noexcept { return older_.data(); }  // (slots, order-1, kLanes)
  // Largest K_b: the predictor's scratch size.
  int max_slots_per_block() const noexcept { return max_k_; }
  bool same_structure(const LocalFilterMatrix& o) const noexcept {
    return m_out_ == o.m_out_ && m_in_ == o.m_in_ && order_ == o.order_ && indptr_ == o.indptr_ &&
           indices_ == o.indices_;
  }
  // Write the values back, row-major (nnz, order).
  void copy_values_to(float* values) const noexcept;
  // O(1), no allocation: exchanges the storage (and dims).
  void swap(LocalFilterMatrix& o) noexcept;

 private:
  // f(p, at) for every coefficient p of the block form: at = slot * kLanes + lane.
  template <class F>
  void for_each_coefficient(F f) const;

  std::vector<std::int32_t> indptr_, indices_;  // the block form, as given
  std::vector<std::int32_t> block_ptr_, block_first_, lane_index_;
  std::vector<std::uint8_t> shifted_;
  Eigen::VectorXf newest_, older_;
  int m_out_, m_in_, order_, max_k_ = 0;
};

// The predictor for a LocalFilterMatrix, with Predictor's interface and
// latency split: predict() is the newest frame's sparse product (nnz
// multiply-adds over 8 outputs at a time, the frame gathered) plus the
// partial sum for that frame. prepare() enters the frame forward in time
// rather than reading the history back: delay d of the new frame w(t) is
// added to the partial sum of frame t+d, for d = 1..order-1, so that one
// gather of w(t) serves every delay. The last order-1 frames are kept too:
// after swap_filter(), the partial sums are rebuilt under the new filter,
// one frame's missing delays at a time, so the new filter applies exactly
// from the next prediction. The per-frame calls allocate nothing, lock
// nothing and never throw.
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
  void complete_head() noexcept;

  LocalFilterMatrix f_;
  Eigen::VectorXf frame_;    // the newest frame entered (or held, for a bad one)
  Eigen::VectorXf partials_; // (block, ring row, lane): partial sums of the next frames
  Eigen::VectorXf past_;     // order-1 rows of m_in: the last frames entered, a ring
  Eigen::VectorXf scratch_;  // one block's gathered frame values (max K_b, kLanes)
  Eigen::VectorXf block_out_;
  Eigen::VectorXf last_;
  std::vector<int> offs_;    // ring row (times kLanes) of each delay, for one scatter
  std::vector<const float*> pasts_;  // kept frame of each delay, for one rebuild
  int head_ = 0;             // ring row of the next frame to predict
  int past_head_ = 0;        // past_ row of the frame entered last
  int fresh_ = 0;            // frames entered under this filter, at most order-1
  bool head_complete_ = true;  // the head row holds every delay under this filter
  bool pending_ = false;     // frame_ not yet entered
  std::uint64_t frames_ = 0;
  std::uint64_t bad_frames_ = 0;
};

}  // namespace aopredict
