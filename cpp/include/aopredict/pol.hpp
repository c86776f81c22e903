#pragma once
// Pseudo-open-loop reconstruction: w(t) = s(t) + IM . u_applied(t),
// u_applied(t) = (1-f) u(t-i) + f u(t-i-1), i = floor(delay), f = delay - i,
// u(t-k) being the command computed at frame t-k (zero before the start).
// Delay in frames, >= 1. No allocation, locks or exceptions per frame.
#include <cstddef>

#include <Eigen/Core>

#include "aopredict/status.hpp"

namespace aopredict {

class PolReconstructor {
 public:
  // m WFS values. im_rowmajor: (m, n_act) in C order; null means
  // identity_scale times the identity (n_act = m; -1 for a loop whose residual
  // grows with the command, as cacao's modal one). Throws std::invalid_argument
  // on bad dims, delay < 1, non-finite delay / IM or a zero or non-finite scale.
  PolReconstructor(int m, double delay, const float* im_rowmajor = nullptr, int n_act = 0,
                   float identity_scale = 1.0f);

  // residual: s(t), n == m. previous_command: u(t-1), n_cmd == n_act.
  // Writes pol (n_pol == m). Wrong size / null: size_mismatch, no state change.
  // A non-finite command is replaced by the last stored one (the DM holds
  // it); a non-finite command or residual returns bad_frame (pol written).
  // applied (n_act values, optional): the u_applied(t) the DM acknowledged,
  // used instead of the delay model; the command history advances all the same.
  Status push(const float* residual, std::size_t n, const float* previous_command, std::size_t n_cmd,
              float* pol, std::size_t n_pol, const float* applied = nullptr) noexcept;

  // A frame passed without a WFS measurement while the DM held `command`
  // (n_cmd == n_act): the command history advances one step with it.
  Status hold(const float* command, std::size_t n_cmd) noexcept;

  // Zero the command history.
  void reset() noexcept;
  // Every past command := `held` (n_cmd == n_act), what the DM holds now.
  Status reset(const float* held, std::size_t n_cmd) noexcept;

  int m() const noexcept { return m_; }
  int n_act() const noexcept { return n_act_; }
  double delay() const noexcept { return delay_; }
  bool identity() const noexcept { return identity_; }
  float identity_scale() const noexcept { return scale_; }

 private:
  float* command(int k) noexcept;  // u(t-k), k >= 1

  int m_, n_act_;
  double delay_;
  int i_;               // floor(delay)
  float f_;             // delay - i
  int depth_;           // ring depth, i + 1
  int head_ = 0;        // slot of u(t-1)
  bool identity_;
  float scale_;         // IM = scale_ * I when identity_
  // (m, n_act), row-major: one dot product per WFS value streams the IM (2x faster than
  // column-major for a 400 x 400 gemv, BENCHMARKS.md); empty when identity.
  Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor> im_;
  Eigen::VectorXf ring_;     // depth_ commands of n_act
  Eigen::VectorXf applied_;  // u_applied(t)
};

}  // namespace aopredict
