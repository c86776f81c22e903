#include "aopredict/local_filter.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <functional>
#include <limits>
#include <stdexcept>
#include <string>
#include <utility>

#include "aopredict/finite.hpp"

namespace aopredict {

namespace {
[[noreturn]] void refuse(const std::string& why) { throw std::invalid_argument("local filter: " + why); }

constexpr int L = LocalFilterMatrix::kLanes;
typedef float v8 __attribute__((vector_size(32)));

inline v8 load8(const float* p) noexcept {
  v8 x;
  std::memcpy(&x, p, sizeof x);
  return x;
}
inline void store8(float* p, v8 x) noexcept { std::memcpy(p, &x, sizeof x); }

// base[idx[0..8)]: the 8 lanes' inputs, by scalar loads. AVX2's vgatherdps
// was slower on the development VM (AMD EPYC, m = 5024: predict 53 against
// 35 us, prepare 108 against 86 us), so it is not used.
inline v8 gather8(const float* base, const std::int32_t* idx) noexcept {
  v8 x;
  for (int l = 0; l < L; ++l) x[l] = base[idx[l]];
  return x;
}

// A slot's 8 inputs: one load in a shifted block (consecutive inputs), else a gather.
inline v8 inputs8(bool shifted, const float* base, const std::int32_t* idx) noexcept {
  return shifted ? load8(base + idx[0]) : gather8(base, idx);
}
}  // namespace

template <class F>
void LocalFilterMatrix::for_each_coefficient(F f) const {
  for (int b = 0; b < blocks(); ++b)
    for (int k = block_first_[std::size_t(b)]; k < block_first_[std::size_t(b) + 1]; ++k) {
      const std::int64_t s0 = block_ptr_[std::size_t(b)] - std::int64_t(indptr_[std::size_t(k)]);
      const int lane = k - block_first_[std::size_t(b)];
      for (std::int64_t p = indptr_[std::size_t(k)]; p < indptr_[std::size_t(k) + 1]; ++p) f(p, (s0 + p) * L + lane);
    }
}

LocalFilterMatrix::LocalFilterMatrix(const std::int64_t* indptr, const std::int64_t* indices, const float* values,
                                     int m_out, int m_in, int order)
    : m_out_(m_out), m_in_(m_in), order_(order) {
  if (m_out < 1 || m_in < m_out || order < 1) refuse("need m_out >= 1, m_in >= m_out and order >= 1");
  if (!indptr || !indices || !values) refuse("null pointer");
  if (indptr[0] != 0) refuse("indptr must start at 0");
  for (int k = 0; k < m_out; ++k)
    if (indptr[k + 1] < indptr[k]) refuse("indptr must be non-decreasing");
  const std::int64_t nnz = indptr[m_out];
  if (nnz < 1 || nnz > std::numeric_limits<std::int32_t>::max() / std::max(order, 1))
    refuse("need 1 .. 2^31/order coefficients, got " + std::to_string(nnz));
  indptr_.resize(std::size_t(m_out) + 1);
  for (int k = 0; k <= m_out; ++k) indptr_[std::size_t(k)] = std::int32_t(indptr[k]);
  indices_.resize(std::size_t(nnz));
  for (int k = 0; k < m_out; ++k)
    for (std::int64_t p = indptr[k]; p < indptr[k + 1]; ++p) {
      if (indices[p] < 0 || indices[p] >= m_in) refuse("an input index is outside [0, m_in)");
      if (p > indptr[k] && indices[p] <= indices[p - 1]) refuse("each output's inputs must be increasing");
      indices_[std::size_t(p)] = std::int32_t(indices[p]);
    }
  if (!all_finite(values, std::size_t(nnz) * std::size_t(order))) refuse("values hold NaN or Inf");

  // Blocks of at most kLanes consecutive outputs, each as many slots as its largest
  // neighbourhood. Where kLanes consecutive outputs have the same neighbourhood shifted by
  // one input each (the interior of a row of a grid, in row order), they form a shifted
  // block: each slot's 8 inputs are consecutive, one load instead of a gather.
  std::vector<int> run(std::size_t(m_out), 1);  // run[k]: outputs from k on, each k's shifted
  for (int k = m_out - 2; k >= 0; --k) {
    const std::int32_t a = indptr_[std::size_t(k)], b = indptr_[std::size_t(k) + 1], c = indptr_[std::size_t(k) + 2];
    bool same = c - b == b - a && b > a;
    for (std::int32_t p = 0; same && p < b - a; ++p) same = indices_[std::size_t(b + p)] == indices_[std::size_t(a + p)] + 1;
    if (same) run[std::size_t(k)] = run[std::size_t(k) + 1] + 1;
  }
  block_first_.assign(1, 0);
  block_ptr_.assign(1, 0);
  std::int64_t slots = 0;
  for (int k0 = 0; k0 < m_out;) {
    int end = k0 + 1;
    const bool shifted = run[std::size_t(k0)] >= L;
    if (shifted)
      end = k0 + L;
    else  // up to kLanes outputs, stopping where a shifted block can start
      while (end < std::min(m_out, k0 + L) && run[std::size_t(end)] < L) ++end;
    int k_b = 0;
    for (int k = k0; k < end; ++k) k_b = std::max(k_b, indptr_[std::size_t(k) + 1] - indptr_[std::size_t(k)]);
    max_k_ = std::max(max_k_, k_b);
    slots += k_b;
    if (slots * L * order > std::numeric_limits<std::int32_t>::max())
      refuse("the blocked form needs more than 2^31 values");
    block_first_.push_back(end);
    block_ptr_.push_back(std::int32_t(slots));
    shifted_.push_back(shifted);
    k0 = end;
  }
  const int nd = order - 1;
  lane_index_.assign(std::size_t(slots) * L, 0);
  newest_ = Eigen::VectorXf::Zero(Eigen::Index(slots) * L);
  older_ = Eigen::VectorXf::Zero(Eigen::Index(slots) * L * nd);
  for_each_coefficient([&](std::int64_t p, std::int64_t at) {
    lane_index_[std::size_t(at)] = indices_[std::size_t(p)];
    newest_[Eigen::Index(at)] = values[p * order];
    for (int d = 1; d < order; ++d) older_[Eigen::Index((at / L * nd + d - 1) * L + at % L)] = values[p * order + d];
  });
}

void LocalFilterMatrix::copy_values_to(float* values) const noexcept {
  const int nd = order_ - 1;
  for_each_coefficient([&](std::int64_t p, std::int64_t at) {
    values[p * order_] = newest_[Eigen::Index(at)];
    for (int d = 1; d < order_; ++d) values[p * order_ + d] = older_[Eigen::Index((at / L * nd + d - 1) * L + at % L)];
  });
}

void LocalFilterMatrix::swap(LocalFilterMatrix& o) noexcept {
  indptr_.swap(o.indptr_);
  indices_.swap(o.indices_);
  block_ptr_.swap(o.block_ptr_);
  block_first_.swap(o.block_first_);
  shifted_.swap(o.shifted_);
  lane_index_.swap(o.lane_index_);
  newest_.swap(o.newest_);
  older_.swap(o.older_);
  std::swap(m_out_, o.m_out_);
  std::swap(m_in_, o.m_in_);
  std::swap(order_, o.order_);
  std::swap(max_k_, o.max_k_);
}

LocalPredictor::LocalPredictor(LocalFilterMatrix filter)
    : f_(std::move(filter)),
      frame_(Eigen::VectorXf::Zero(f_.m_in())),
      partials_(Eigen::VectorXf::Zero(Eigen::Index(f_.order()) * f_.blocks() * L)),
      past_(Eigen::VectorXf::Zero(Eigen::Index(f_.order() - 1) * f_.m_in())),
      scratch_(Eigen::VectorXf::Zero(Eigen::Index(std::max(1, f_.max_slots_per_block())) * L)),
      block_out_(Eigen::VectorXf::Zero(L)),
      last_(Eigen::VectorXf::Zero(f_.m_out())),
      offs_(std::size_t(f_.order()), 0),
      pasts_(std::size_t(f_.order()) + 1, nullptr) {
  reset();
}

namespace {
// For delays d0 .. d0+DC-1 (0-based among the order-1 older delays, nd of
// them): the ring row block + offs[d] of one block += sum over its k slots of
// the older coefficient times the gathered value xs[slot]; the last delay's
// row is assigned (it was a consumed frame's).
template <int DC>
void scatter_chunk(const float* c, int nd, int d0, const float* xs, int k, float* block, const int* offs) noexcept {
  v8 acc[DC] = {};
  for (int s = 0; s < k; ++s) {
    const v8 x = load8(xs + s * L);
    const float* cs = c + (std::ptrdiff_t(s) * nd + d0) * L;
    for (int q = 0; q < DC; ++q) acc[q] += load8(cs + q * L) * x;
  }
  for (int q = 0; q < DC; ++q) {
    float* r = block + offs[d0 + q];
    store8(r, d0 + q == nd - 1 ? acc[q] : load8(r) + acc[q]);
  }
}

void scatter_any(int dc, const float* c, int nd, int d0, const float* xs, int k, float* block, const int* offs) noexcept {
  switch (dc) {
    case 1: return scatter_chunk<1>(c, nd, d0, xs, k, block, offs);
    case 2: return scatter_chunk<2>(c, nd, d0, xs, k, block, offs);
    case 3: return scatter_chunk<3>(c, nd, d0, xs, k, block, offs);
    case 4: return scatter_chunk<4>(c, nd, d0, xs, k, block, offs);
    case 5: return scatter_chunk<5>(c, nd, d0, xs, k, block, offs);
    case 6: return scatter_chunk<6>(c, nd, d0, xs, k, block, offs);
    case 7: return scatter_chunk<7>(c, nd, d0, xs, k, block, offs);
    case 8: return scatter_chunk<8>(c, nd, d0, xs, k, block, offs);
    case 9: return scatter_chunk<9>(c, nd, d0, xs, k, block, offs);
    case 10: return scatter_chunk<10>(c, nd, d0, xs, k, block, offs);
    case 11: return scatter_chunk<11>(c, nd, d0, xs, k, block, offs);
    default: return scatter_chunk<12>(c, nd, d0, xs, k, block, offs);
  }
}
constexpr int kChunk = 12;  // delays a pass: accumulators in registers
}  // namespace

void LocalPredictor::enter_pending() noexcept {
  if (!pending_) return;
  const int order = f_.order(), nd = order - 1;
  if (nd > 0) {
    // The head row (this frame's) is consumed: frame t's delay d joins frame t+d's row.
    for (int d = 1; d < order; ++d) offs_[std::size_t(d - 1)] = (head_ + d) % order * L;
    const std::int32_t* bp = f_.block_ptr();
    const std::int32_t* li = f_.lane_index();
    const float* x = frame_.data();
    float* xs = scratch_.data();
    for (int b = 0; b < f_.blocks(); ++b) {
      const int k = bp[b + 1] - bp[b];
      const bool sh = f_.shifted(b);
      for (int s = 0; s < k; ++s) store8(xs + s * L, inputs8(sh, x, li + std::ptrdiff_t(bp[b] + s) * L));
      const float* c = f_.older() + std::ptrdiff_t(bp[b]) * nd * L;
      for (int d0 = 0; d0 < nd; d0 += kChunk) scatter_any(std::min(kChunk, nd - d0), c, nd, d0, xs, k,
                                                       partials_.data() + std::ptrdiff_t(b) * order * L, offs_.data());
    }
    past_head_ = (past_head_ + 1) % nd;
    past_.segment(Eigen::Index(past_head_) * f_.m_in(), f_.m_in()) = frame_;
    fresh_ = std::min(fresh_ + 1, nd);
  }
  head_ = (head_ + 1) % order;
  head_complete_ = fresh_ >= nd;
  pending_ = false;
}

void LocalPredictor::complete_head() noexcept {
  if (head_complete_) return;
  // Delays older than the frames entered under this filter, from the kept frames; block by
  // block, so that each block's coefficients are read from memory once for all delays.
  const int order = f_.order(), nd = order - 1;
  const std::int32_t* bp = f_.block_ptr();
  const std::int32_t* li = f_.lane_index();
  const float* c = f_.older();
  const float** past = pasts_.data();  // past[d]: w(t+1-d), the head frame being t+1
  for (int d = 1; d <= nd; ++d) past[d] = past_.data() + std::ptrdiff_t((past_head_ - (d - 1) + nd) % nd) * f_.m_in();
  for (int b = 0; b < f_.blocks(); ++b) {
    const bool sh = f_.shifted(b);
    v8 a0 = {}, a1 = {}, a2 = {}, a3 = {};  // independent chains
    for (std::int32_t s = bp[b]; s < bp[b + 1]; ++s) {  // the coefficients in memory order
      const std::int32_t* idx = li + std::ptrdiff_t(s) * L;
      const float* cs = c + std::ptrdiff_t(s) * nd * L;
      int d = fresh_ + 1;
      for (; d + 3 <= nd; d += 4) {
        a0 += load8(cs + (d - 1) * L) * inputs8(sh, past[d], idx);
        a1 += load8(cs + d * L) * inputs8(sh, past[d + 1], idx);
        a2 += load8(cs + (d + 1) * L) * inputs8(sh, past[d + 2], idx);
        a3 += load8(cs + (d + 2) * L) * inputs8(sh, past[d + 3], idx);
      }
      for (; d <= nd; ++d) a0 += load8(cs + (d - 1) * L) * inputs8(sh, past[d], idx);
    }
    float* row = partials_.data() + (std::ptrdiff_t(b) * order + head_) * L;
    store8(row, load8(row) + ((a0 + a1) + (a2 + a3)));
  }
  head_complete_ = true;
}

void LocalPredictor::compute_partial() noexcept {
  enter_pending();
  complete_head();
}

void LocalPredictor::prepare() noexcept { compute_partial(); }

Status LocalPredictor::predict(const float* frame, std::size_t n, float* out, std::size_t n_out) noexcept {
  const int m = f_.m_in(), mo = f_.m_out();
  if (!frame || !out || n != std::size_t(m) || n_out != std::size_t(mo)) return Status::size_mismatch;
  const bool bad = !all_finite(frame, n);
  compute_partial();  // a no-op after prepare()
  pending_ = true;    // frame_ enters at prepare(): this one, or the previous again
  ++frames_;
  Eigen::Map<Eigen::VectorXf> o(out, mo);
  if (bad) {
    ++bad_frames_;
    o = last_;
    return Status::bad_frame;
  }
  // The frame is read after outputs are written: where out overlaps it (in place), read a
  // copy; else copy it after the outputs, off the critical path.
  const std::less<const float*> before;  // a total order, for unrelated arrays too
  const bool overlap = before(out, frame + m) && before(frame, out + mo);
  if (overlap) {
    frame_ = Eigen::Map<const Eigen::VectorXf>(frame, m);
    frame = frame_.data();
  }
  if (!ready()) {
    o = Eigen::Map<const Eigen::VectorXf>(frame, mo);
  } else {
    const std::int32_t* bp = f_.block_ptr();
    const std::int32_t* li = f_.lane_index();
    const float* c = f_.newest();
    const float* head = partials_.data() + std::ptrdiff_t(head_) * L;
    const std::ptrdiff_t block_stride = std::ptrdiff_t(f_.order()) * L;
    const std::int32_t* first = f_.block_first();
    for (int b = 0; b < f_.blocks(); ++b) {  // two chains: the loads overlap
      v8 a0 = load8(head + b * block_stride), a1 = {};
      std::int32_t s = bp[b];
      const std::int32_t end = bp[b + 1];
      if (f_.shifted(b)) {
        for (; s + 2 <= end; s += 2) {
          a0 += load8(c + std::ptrdiff_t(s) * L) * load8(frame + li[std::ptrdiff_t(s) * L]);
          a1 += load8(c + std::ptrdiff_t(s + 1) * L) * load8(frame + li[std::ptrdiff_t(s + 1) * L]);
        }
      } else {
        for (; s + 2 <= end; s += 2) {
          a0 += load8(c + std::ptrdiff_t(s) * L) * gather8(frame, li + std::ptrdiff_t(s) * L);
          a1 += load8(c + std::ptrdiff_t(s + 1) * L) * gather8(frame, li + std::ptrdiff_t(s + 1) * L);
        }
      }
      if (s < end) a0 += load8(c + std::ptrdiff_t(s) * L) * inputs8(f_.shifted(b), frame, li + std::ptrdiff_t(s) * L);
      a0 += a1;
      const int n_b = first[b + 1] - first[b];
      if (n_b == L) {
        store8(out + first[b], a0);
      } else {
        store8(block_out_.data(), a0);
        std::memcpy(out + first[b], block_out_.data(), sizeof(float) * std::size_t(n_b));
      }
    }
  }
  if (!overlap) frame_ = Eigen::Map<const Eigen::VectorXf>(frame, m);
  last_ = o;
  return Status::ok;
}

Status LocalPredictor::push(const float* frame, std::size_t n, float* out, std::size_t n_out) noexcept {
  const Status s = predict(frame, n, out, n_out);
  if (s != Status::size_mismatch) compute_partial();
  return s;
}

Status LocalPredictor::fill(const float* frame, std::size_t n) noexcept {
  if (!frame || n != std::size_t(f_.m_in())) return Status::size_mismatch;
  if (!all_finite(frame, n)) return Status::bad_frame;
  enter_pending();
  frame_ = Eigen::Map<const Eigen::VectorXf>(frame, f_.m_in());
  pending_ = true;
  ++frames_;
  return Status::ok;
}

Status LocalPredictor::swap_filter(LocalFilterMatrix& other) noexcept {
  if (!f_.same_structure(other)) return Status::size_mismatch;
  f_.swap(other);
  // The partial sums were the old filter's: rebuild them from the kept frames, the head
  // row now (when its frame is not pending), the others as they come to the head.
  partials_.setZero();
  fresh_ = 0;
  head_complete_ = f_.order() == 1;
  if (!pending_) complete_head();
  return Status::ok;
}

void LocalPredictor::reset() noexcept {
  frame_.setZero();
  partials_.setZero();
  past_.setZero();
  last_.setZero();
  head_ = 0;
  past_head_ = 0;
  fresh_ = f_.order() - 1;  // a zero history: nothing to rebuild
  head_complete_ = true;
  pending_ = false;
  frames_ = 0;
  bad_frames_ = 0;
}

}  // namespace aopredict
