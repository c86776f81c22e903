#include "aopredict/predictor.hpp"

#include <cmath>
#include <utility>

#include "aopredict/finite.hpp"

namespace aopredict {

namespace {
// Hint the cache to hold [p, p+bytes); no-op where the builtin is missing.
void prefetch(const void* p, std::size_t bytes) noexcept {
#if defined(__GNUC__)
  const char* c = static_cast<const char*>(p);
  for (std::size_t b = 0; b < bytes; b += 64) __builtin_prefetch(c + b, 0, 3);
#else
  (void)p, (void)bytes;
#endif
}
}  // namespace

Predictor::Predictor(const float* matrix_rowmajor, int m_out, int m_in, int order)
    : Predictor(FilterMatrix(matrix_rowmajor, m_out, m_in, order)) {}

Predictor::Predictor(FilterMatrix filter)
    : f_(std::move(filter)),
      ring_(Eigen::VectorXf::Zero(2 * Eigen::Index(f_.order()) * f_.m_in())),
      partial_(Eigen::VectorXf::Zero(f_.m_out())),
      last_(Eigen::VectorXf::Zero(f_.m_out())) {}

void Predictor::compute_partial() noexcept {
  const int m = f_.m_in(), order = f_.order();
  if (order > 1) {
    const Eigen::Index k = Eigen::Index(order - 1) * m;
    partial_.noalias() = f_.older() * ring_.segment(Eigen::Index(head_) * m, k);
  }
  // The sweep above evicts F_0; bring it back for the next predict() (halves its latency).
  prefetch(f_.newest().data(), sizeof(float) * std::size_t(f_.m_out()) * std::size_t(m));
  prepared_ = true;
}

void Predictor::prepare() noexcept { compute_partial(); }

Status Predictor::predict(const float* frame, std::size_t n, float* out, std::size_t n_out) noexcept {
  const int m = f_.m_in(), mo = f_.m_out(), order = f_.order();
  if (!frame || !out || n != std::size_t(m) || n_out != std::size_t(mo)) return Status::size_mismatch;
  const bool bad = !all_finite(frame, n);
  if (!prepared_) compute_partial();  // prepare() was skipped

  const int prev = head_;
  head_ = (head_ - 1 + order) % order;
  auto slot = ring_.segment(Eigen::Index(head_) * m, m);
  if (!bad)
    slot = Eigen::Map<const Eigen::VectorXf>(frame, m);
  else if (frames_ > 0)
    slot = ring_.segment(Eigen::Index(prev) * m, m);
  else
    slot.setZero();
  ring_.segment(Eigen::Index(head_ + order) * m, m) = slot;
  ++frames_;
  prepared_ = false;

  Eigen::Map<Eigen::VectorXf> o(out, mo);
  if (bad) {
    ++bad_frames_;
    o = last_;
    return Status::bad_frame;
  }
  if (!ready()) {
    o = slot.head(mo);
  } else {
    o = partial_;
    o.noalias() += f_.newest() * slot;
  }
  last_ = o;
  return Status::ok;
}

Status Predictor::push(const float* frame, std::size_t n, float* out, std::size_t n_out) noexcept {
  const Status s = predict(frame, n, out, n_out);
  if (s != Status::size_mismatch) compute_partial();
  return s;
}

Status Predictor::fill(const float* frame, std::size_t n) noexcept {
  const int m = f_.m_in(), order = f_.order();
  if (!frame || n != std::size_t(m)) return Status::size_mismatch;
  if (!all_finite(frame, n)) return Status::bad_frame;
  head_ = (head_ - 1 + order) % order;
  auto slot = ring_.segment(Eigen::Index(head_) * m, m);
  slot = Eigen::Map<const Eigen::VectorXf>(frame, m);
  ring_.segment(Eigen::Index(head_ + order) * m, m) = slot;
  ++frames_;
  prepared_ = false;
  return Status::ok;
}

Status Predictor::swap_filter(FilterMatrix& other) noexcept {
  if (!f_.same_shape(other)) return Status::size_mismatch;
  f_.swap(other);
  prepared_ = false;
  return Status::ok;
}

void Predictor::reset() noexcept {
  ring_.setZero();
  partial_.setZero();
  last_.setZero();
  head_ = 0;
  prepared_ = false;
  frames_ = 0;
  bad_frames_ = 0;
}

}  // namespace aopredict
