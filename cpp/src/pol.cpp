#include "aopredict/pol.hpp"

#include <cmath>
#include <stdexcept>
#include <string>

#include "aopredict/finite.hpp"

namespace aopredict {

PolReconstructor::PolReconstructor(int m, double delay, const float* im, int n_act, float identity_scale)
    : m_(m), n_act_(im ? n_act : m), delay_(delay), identity_(im == nullptr), scale_(identity_scale) {
  if (m < 1) throw std::invalid_argument("pol: m must be >= 1, got " + std::to_string(m));
  if (!std::isfinite(delay) || delay < 1.0)
    throw std::invalid_argument("pol: delay must be finite and >= 1 frame, got " + std::to_string(delay));
  if (delay > 1e6) throw std::invalid_argument("pol: delay too large: " + std::to_string(delay));
  if (!std::isfinite(scale_) || scale_ == 0.0f)
    throw std::invalid_argument("pol: identity_scale must be finite and non-zero, got " + std::to_string(scale_));
  if (im && scale_ != 1.0f) throw std::invalid_argument("pol: identity_scale needs no interaction matrix");
  if (n_act_ < 1) throw std::invalid_argument("pol: n_act must be >= 1, got " + std::to_string(n_act_));
  i_ = int(std::floor(delay));
  f_ = float(delay - i_);
  depth_ = i_ + 1;
  if (im) {
    using RowMajor = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
    im_ = Eigen::Map<const RowMajor>(im, m, n_act_);
    if (!im_.allFinite()) throw std::invalid_argument("pol: interaction matrix holds NaN or Inf");
  }
  ring_ = Eigen::VectorXf::Zero(Eigen::Index(depth_) * n_act_);
  applied_ = Eigen::VectorXf::Zero(n_act_);
}

float* PolReconstructor::command(int k) noexcept {
  return ring_.data() + Eigen::Index((head_ + k - 1) % depth_) * n_act_;
}

Status PolReconstructor::push(const float* residual, std::size_t n, const float* previous_command,
                              std::size_t n_cmd, float* pol, std::size_t n_pol, const float* applied) noexcept {
  if (!residual || !previous_command || !pol || n != std::size_t(m_) || n_pol != std::size_t(m_) ||
      n_cmd != std::size_t(n_act_))
    return Status::size_mismatch;
  using Vec = Eigen::Map<Eigen::VectorXf>;
  using CVec = Eigen::Map<const Eigen::VectorXf>;

  const bool bad_cmd = !all_finite(previous_command, n_cmd);
  const bool bad_res = !all_finite(residual, n);
  const float* last = command(1);
  head_ = (head_ - 1 + depth_) % depth_;
  Vec(command(1), n_act_) = CVec(bad_cmd ? last : previous_command, n_act_);

  if (applied)
    applied_ = CVec(applied, n_act_);
  else if (f_ == 0.0f)
    applied_ = CVec(command(i_), n_act_);
  else
    applied_ = (1.0f - f_) * CVec(command(i_), n_act_) + f_ * CVec(command(i_ + 1), n_act_);

  Vec p(pol, m_);
  p = CVec(residual, m_);
  if (identity_ && scale_ == 1.0f)
    p += applied_;
  else if (identity_)
    p += scale_ * applied_;
  else
    p.noalias() += im_ * applied_;
  return (bad_cmd || bad_res) ? Status::bad_frame : Status::ok;
}

Status PolReconstructor::hold(const float* command_in, std::size_t n_cmd) noexcept {
  if (!command_in || n_cmd != std::size_t(n_act_)) return Status::size_mismatch;
  using CVec = Eigen::Map<const Eigen::VectorXf>;
  const bool bad = !all_finite(command_in, n_cmd);
  const float* last = command(1);
  head_ = (head_ - 1 + depth_) % depth_;
  if (!bad) Eigen::Map<Eigen::VectorXf>(command(1), n_act_) = CVec(command_in, n_act_);
  else if (last != command(1)) Eigen::Map<Eigen::VectorXf>(command(1), n_act_) = CVec(last, n_act_);
  return bad ? Status::bad_frame : Status::ok;
}

Status PolReconstructor::reset(const float* held, std::size_t n_cmd) noexcept {
  if (!held || n_cmd != std::size_t(n_act_)) return Status::size_mismatch;
  if (!all_finite(held, n_cmd)) return Status::bad_frame;
  for (int k = 0; k < depth_; ++k) ring_.segment(Eigen::Index(k) * n_act_, n_act_) =
      Eigen::Map<const Eigen::VectorXf>(held, n_act_);
  applied_ = Eigen::Map<const Eigen::VectorXf>(held, n_act_);
  head_ = 0;
  return Status::ok;
}

void PolReconstructor::reset() noexcept {
  ring_.setZero();
  applied_.setZero();
  head_ = 0;
}

}  // namespace aopredict
