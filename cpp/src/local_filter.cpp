#include "aopredict/local_filter.hpp"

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
  older_.resize(Eigen::Index(nnz) * (order - 1));
  for (std::int64_t p = 0; p < nnz; ++p) {
    newest_[Eigen::Index(p)] = values[p * order];
    for (int d = 1; d < order; ++d) older_[Eigen::Index(p) * (order - 1) + d - 1] = values[p * order + d];
  }
}

void LocalFilterMatrix::copy_values_to(float* values) const noexcept {
  for (Eigen::Index p = 0; p < newest_.size(); ++p) {
    values[p * order_] = newest_[p];
    for (int d = 1; d < order_; ++d) values[p * order_ + d] = older_[p * (order_ - 1) + d - 1];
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
      hist_(Eigen::VectorXf::Zero(Eigen::Index(f_.m_in()) * 2 * f_.order())),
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

void LocalPredictor::compute_partial() noexcept {
  enter_pending();
  const int order = f_.order(), mo = f_.m_out(), older = order - 1;
  const std::int32_t* ptr = f_.indptr();
  const std::int32_t* idx = f_.indices();
  const float* c = f_.older();
  const float* h = hist_.data() + head_;
  for (int k = 0; k < mo; ++k) {
    float acc = 0.f;
    for (std::int32_t p = ptr[k]; p < ptr[k + 1]; ++p) {
      const float* line = h + std::ptrdiff_t(idx[p]) * 2 * order;
      const float* cp = c + std::ptrdiff_t(p) * older;
      for (int d = 0; d < older; ++d) acc += cp[d] * line[d];
    }
    partial_[k] = acc;
  }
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
    for (int k = 0; k < mo; ++k) {
      float acc = partial_[k];
      for (std::int32_t p = ptr[k]; p < ptr[k + 1]; ++p) acc += c[p] * frame[idx[p]];
      out[k] = acc;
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
