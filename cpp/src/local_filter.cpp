#include "aopredict/local_filter.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>
#include <utility>

#include "aopredict/finite.hpp"

namespace aopredict {

namespace {
[[noreturn]] void refuse(const std::string& why) { throw std::invalid_argument("local filter: " + why); }
}  // namespace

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
  indptr_.assign(indptr, indptr + m_out + 1);
  indices_.resize(std::size_t(nnz));
  for (int k = 0; k < m_out; ++k)
    for (std::int64_t p = indptr[k]; p < indptr[k + 1]; ++p) {
      if (indices[p] < 0 || indices[p] >= m_in) refuse("an input index is outside [0, m_in)");
      if (p > indptr[k] && indices[p] <= indices[p - 1]) refuse("each output's inputs must be increasing");
      indices_[std::size_t(p)] = std::int32_t(indices[p]);
    }
  if (!all_finite(values, std::size_t(nnz) * std::size_t(order))) refuse("values hold NaN or Inf");
  newest_.resize(Eigen::Index(nnz));
  const int stride = older_stride();
  older_ = Eigen::VectorXf::Zero(Eigen::Index(nnz) * stride);
  for (std::int64_t p = 0; p < nnz; ++p) {
    newest_[Eigen::Index(p)] = values[p * order];
    for (int d = 1; d < order; ++d) older_[Eigen::Index(p) * stride + d - 1] = values[p * order + d];
  }
}

void LocalFilterMatrix::copy_values_to(float* values) const noexcept {
  for (Eigen::Index p = 0; p < newest_.size(); ++p) {
    values[p * order_] = newest_[p];
    for (int d = 1; d < order_; ++d) values[p * order_ + d] = older_[p * older_stride() + d - 1];
  }
}

void LocalFilterMatrix::swap(LocalFilterMatrix& o) noexcept {
  indptr_.swap(o.indptr_);
  indices_.swap(o.indices_);
  newest_.swap(o.newest_);
  older_.swap(o.older_);
  std::swap(m_out_, o.m_out_);
  std::swap(m_in_, o.m_in_);
  std::swap(order_, o.order_);
}

LocalPredictor::LocalPredictor(LocalFilterMatrix filter)
    : f_(std::move(filter)),
      frame_(Eigen::VectorXf::Zero(f_.m_in())),
      hist_(Eigen::VectorXf::Zero(Eigen::Index(f_.m_in()) * 2 * f_.order() + 4)),
      partial_(Eigen::VectorXf::Zero(f_.m_out())),
      last_(Eigen::VectorXf::Zero(f_.m_out())) {}

void LocalPredictor::enter_pending() noexcept {
  if (!pending_) return;
  const int order = f_.order(), m = f_.m_in();
  head_ = (head_ - 1 + order) % order;
  float* h = hist_.data();
  const float* w = frame_.data();
  for (int j = 0; j < m; ++j) {
    float* line = h + std::ptrdiff_t(j) * 2 * order;
    line[head_] = line[head_ + order] = w[j];
  }
  pending_ = false;
}

namespace {
typedef float v4 __attribute__((vector_size(16)));

// sum_{p in [p0, p1)} sum_{q < 4*NC} c[p*stride + q] * line_p[q], line_p = h + idx[p]*step:
// NC independent 4-wide accumulators (registers, no reassociation needed).
template <int NC>
float rows_dot(const float* c, int stride, const float* h, std::ptrdiff_t step, const std::int32_t* idx,
               std::int32_t p0, std::int32_t p1) noexcept {
  v4 acc[NC] = {};
  for (std::int32_t p = p0; p < p1; ++p) {
    const float* line = h + std::ptrdiff_t(idx[p]) * step;
    const float* cp = c + std::ptrdiff_t(p) * stride;
    for (int q = 0; q < NC; ++q) {
      v4 a, b;
      __builtin_memcpy(&a, cp + 4 * q, sizeof a);
      __builtin_memcpy(&b, line + 4 * q, sizeof b);
      acc[q] += a * b;
    }
  }
  for (int q = 1; q < NC; ++q) acc[0] += acc[q];
  return (acc[0][0] + acc[0][1]) + (acc[0][2] + acc[0][3]);
}

float rows_dot_any(int chunks, const float* c, int stride, const float* h, std::ptrdiff_t step,
                   const std::int32_t* idx, std::int32_t p0, std::int32_t p1) noexcept {
  switch (chunks) {
    case 0: return 0.f;
    case 1: return rows_dot<1>(c, stride, h, step, idx, p0, p1);
    case 2: return rows_dot<2>(c, stride, h, step, idx, p0, p1);
    case 3: return rows_dot<3>(c, stride, h, step, idx, p0, p1);
    case 4: return rows_dot<4>(c, stride, h, step, idx, p0, p1);
    case 5: return rows_dot<5>(c, stride, h, step, idx, p0, p1);
    case 6: return rows_dot<6>(c, stride, h, step, idx, p0, p1);
    case 7: return rows_dot<7>(c, stride, h, step, idx, p0, p1);
    default: return rows_dot<8>(c, stride, h, step, idx, p0, p1) +
                    rows_dot_any(chunks - 8, c + 32, stride, h + 32, step, idx, p0, p1);
  }
}
}  // namespace

void LocalPredictor::compute_partial() noexcept {
  enter_pending();
  // Rows of older() are padded to 4-float chunks with zeros; the history line read past
  // order-1 values (at most 3 floats, into the next line or the final pad) is finite.
  const int order = f_.order(), mo = f_.m_out(), stride = f_.older_stride();
  const std::int32_t* ptr = f_.indptr();
  const std::int32_t* idx = f_.indices();
  const float* c = f_.older();
  const float* h = hist_.data() + head_;
  for (int k = 0; k < mo; ++k)
    partial_[k] = rows_dot_any(stride / 4, c, stride, h, std::ptrdiff_t(2) * order, idx, ptr[k], ptr[k + 1]);
  prepared_ = true;
}

void LocalPredictor::prepare() noexcept { compute_partial(); }

Status LocalPredictor::predict(const float* frame, std::size_t n, float* out, std::size_t n_out) noexcept {
  const int m = f_.m_in(), mo = f_.m_out();
  if (!frame || !out || n != std::size_t(m) || n_out != std::size_t(mo)) return Status::size_mismatch;
  const bool bad = !all_finite(frame, n);
  if (!prepared_) compute_partial();
  pending_ = true;  // frame_ enters the history at prepare(): this one, or the previous again
  ++frames_;
  prepared_ = false;
  Eigen::Map<Eigen::VectorXf> o(out, mo);
  if (bad) {
    ++bad_frames_;
    o = last_;
    return Status::bad_frame;
  }
  if (!ready()) {
    o = Eigen::Map<const Eigen::VectorXf>(frame, mo);
  } else {
    const std::int32_t* ptr = f_.indptr();
    const std::int32_t* idx = f_.indices();
    const float* c = f_.newest();
    for (int k = 0; k < mo; ++k) {  // four independent chains: the gathers overlap
      float a0 = 0.f, a1 = 0.f, a2 = 0.f, a3 = 0.f;
      std::int32_t p = ptr[k];
      const std::int32_t end = ptr[k + 1];
      for (; p + 4 <= end; p += 4) {
        a0 += c[p] * frame[idx[p]];
        a1 += c[p + 1] * frame[idx[p + 1]];
        a2 += c[p + 2] * frame[idx[p + 2]];
        a3 += c[p + 3] * frame[idx[p + 3]];
      }
      for (; p < end; ++p) a0 += c[p] * frame[idx[p]];
      out[k] = partial_[k] + ((a0 + a1) + (a2 + a3));
    }
  }
  frame_ = Eigen::Map<const Eigen::VectorXf>(frame, m);  // after the output: off the critical path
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
  prepared_ = false;
  return Status::ok;
}

Status LocalPredictor::swap_filter(LocalFilterMatrix& other) noexcept {
  if (!f_.same_structure(other)) return Status::size_mismatch;
  f_.swap(other);
  prepared_ = false;
  return Status::ok;
}

void LocalPredictor::reset() noexcept {
  frame_.setZero();
  hist_.setZero();
  partial_.setZero();
  last_.setZero();
  head_ = 0;
  pending_ = false;
  prepared_ = false;
  frames_ = 0;
  bad_frames_ = 0;
}

}  // namespace aopredict
