// PolReconstructor: closed-loop identity (POL == open-loop phase), sizes,
// bad commands, reset, constructor refusals.
#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <stdexcept>
#include <tuple>

#include "aopredict/pol.hpp"
#include "reference.hpp"

using aopredict::PolReconstructor;
using aopredict::Status;

namespace {

// (delay, IM: 0 identity, 1 a random non-square IM, 2 minus the identity as in cacao's modal loop)
class ClosedLoop : public ::testing::TestWithParam<std::tuple<double, int>> {};

TEST_P(ClosedLoop, PolEqualsOpenLoopPhase) {
  const auto [delay, kind] = GetParam();
  const bool with_im = kind == 1;
  const float scale = kind == 2 ? -1.0f : 1.0f;
  const int m = 24, n_act = with_im ? 15 : m, T = 400;
  std::mt19937 rng(int(delay * 100) + kind);
  std::vector<float> IM = with_im ? ref::randn(std::size_t(m) * n_act, rng, 0.5f) : std::vector<float>{};
  std::vector<float> CM = ref::randn(std::size_t(n_act) * m, rng, 0.3f);  // controller, (n_act, m)
  PolReconstructor pol(m, delay, with_im ? IM.data() : nullptr, with_im ? n_act : 0, scale);
  EXPECT_EQ(pol.identity_scale(), scale);
  EXPECT_EQ(pol.m(), m);
  EXPECT_EQ(pol.n_act(), n_act);
  EXPECT_EQ(pol.delay(), delay);

  const int i = int(std::floor(delay));
  const double f = delay - i;
  std::vector<std::vector<float>> u;  // u[t]: command computed at frame t
  auto cmd = [&](int k) { return k >= 0 ? u[k] : std::vector<float>(n_act, 0.0f); };
  std::vector<float> w(m);
  double worst = 0;
  for (int t = 0; t < T; ++t) {
    const auto phi = ref::randn(m, rng);
    // The DM applies the commands computed i and i+1 frames earlier.
    const auto a = cmd(t - i), b = cmd(t - i - 1);
    std::vector<double> applied(n_act);
    for (int k = 0; k < n_act; ++k) applied[k] = (1 - f) * a[k] + f * b[k];
    std::vector<float> s(m);
    for (int r = 0; r < m; ++r) {
      double im_u = with_im ? 0.0 : scale * applied[r];
      if (with_im)
        for (int k = 0; k < n_act; ++k) im_u += double(IM[r * n_act + k]) * applied[k];
      s[r] = float(phi[r] - im_u);
    }
    const auto prev = cmd(t - 1);
    ASSERT_EQ(pol.push(s.data(), s.size(), prev.data(), prev.size(), w.data(), w.size()), Status::ok);
    worst = std::max(worst, ref::rel_err(w.data(), phi.data(), m));
    // Any controller: u = 0.7 CM w + noise.
    auto noise = ref::randn(n_act, rng, 0.1f);
    std::vector<float> next(n_act);
    for (int k = 0; k < n_act; ++k) {
      double acc = 0;
      for (int r = 0; r < m; ++r) acc += double(CM[k * m + r]) * w[r];
      next[k] = float(0.7 * acc + noise[k]);
    }
    u.push_back(next);
  }
  EXPECT_LT(worst, 1e-5);
}

INSTANTIATE_TEST_SUITE_P(Delays, ClosedLoop,
                         ::testing::Combine(::testing::Values(1.0, 2.0, 1.5, 2.3, 3.0), ::testing::Values(0, 1, 2)),
                         [](const auto& i) {
                           std::string d = std::to_string(std::lround(std::get<0>(i.param) * 10));
                           const int k = std::get<1>(i.param);
                           return "delay" + d + (k == 0 ? "_identity" : k == 1 ? "_im" : "_minus_identity");
                         });

TEST(Pol, WrongSizesRefusedWithoutStateChange) {
  const int m = 5, n_act = 3;
  std::mt19937 rng(3);
  auto IM = ref::randn(m * n_act, rng);
  PolReconstructor p(m, 2.3, IM.data(), n_act), twin(m, 2.3, IM.data(), n_act);
  std::vector<float> out(m), out_twin(m), sentinel(m + 1, -3.0f);
  for (int t = 0; t < 20; ++t) {
    auto s = ref::randn(m + 1, rng), u = ref::randn(n_act + 1, rng);
    EXPECT_EQ(p.push(s.data(), m + 1, u.data(), n_act, sentinel.data(), m), Status::size_mismatch);
    EXPECT_EQ(p.push(s.data(), m, u.data(), n_act + 1, sentinel.data(), m), Status::size_mismatch);
    EXPECT_EQ(p.push(s.data(), m, u.data(), n_act, sentinel.data(), m + 1), Status::size_mismatch);
    EXPECT_EQ(p.push(s.data(), m, u.data(), m, sentinel.data(), m), Status::size_mismatch);
    EXPECT_EQ(p.push(nullptr, m, u.data(), n_act, sentinel.data(), m), Status::size_mismatch);
    EXPECT_EQ(p.push(s.data(), m, nullptr, n_act, sentinel.data(), m), Status::size_mismatch);
    EXPECT_EQ(p.push(s.data(), m, u.data(), n_act, nullptr, m), Status::size_mismatch);
    for (float x : sentinel) ASSERT_EQ(x, -3.0f);
    ASSERT_EQ(p.push(s.data(), m, u.data(), n_act, out.data(), m), Status::ok);
    twin.push(s.data(), m, u.data(), n_act, out_twin.data(), m);
    for (int r = 0; r < m; ++r) ASSERT_EQ(out[r], out_twin[r]);
  }
}

TEST(Pol, BadCommandHeldAtLastValue) {
  const int m = 6;
  std::mt19937 rng(4);
  for (double delay : {1.0, 1.5, 2.0, 2.7}) {
    PolReconstructor p(m, delay), twin(m, delay);
    std::vector<float> out(m), out_twin(m), last(m, 0.0f);
    for (int t = 0; t < 40; ++t) {
      auto s = ref::randn(m, rng), u = ref::randn(m, rng);
      const bool bad = t == 0 || t % 7 == 3 || t == 20 || t == 21;
      if (bad) u[t % m] = (t % 2) ? std::numeric_limits<float>::quiet_NaN() : std::numeric_limits<float>::infinity();
      ASSERT_EQ(p.push(s.data(), m, u.data(), m, out.data(), m), bad ? Status::bad_frame : Status::ok);
      twin.push(s.data(), m, (bad ? last : u).data(), m, out_twin.data(), m);
      for (int r = 0; r < m; ++r) {
        ASSERT_TRUE(std::isfinite(out[r]));
        ASSERT_EQ(out[r], out_twin[r]) << "delay " << delay << " t " << t;
      }
      if (!bad) last = u;
    }
  }
}

TEST(Pol, BadResidualFlagged) {
  PolReconstructor p(3, 1.0);
  std::vector<float> s{1, std::numeric_limits<float>::quiet_NaN(), 3}, u{0, 0, 0}, out(3);
  EXPECT_EQ(p.push(s.data(), 3, u.data(), 3, out.data(), 3), Status::bad_frame);
  EXPECT_EQ(out[0], 1.0f);
  EXPECT_TRUE(std::isnan(out[1]));
}

TEST(Pol, DelayOneUsesPreviousCommand) {
  // Identity IM, delay 1: w(t) = s(t) + u(t-1) exactly; 1.5 averages.
  PolReconstructor p1(2, 1.0), p15(2, 1.5);
  std::vector<float> s{1, 2}, u1{10, 20}, u2{30, 40}, out(2);
  p1.push(s.data(), 2, u1.data(), 2, out.data(), 2);
  EXPECT_EQ(out, (std::vector<float>{11, 22}));
  p1.push(s.data(), 2, u2.data(), 2, out.data(), 2);
  EXPECT_EQ(out, (std::vector<float>{31, 42}));
  p15.push(s.data(), 2, u1.data(), 2, out.data(), 2);
  EXPECT_EQ(out, (std::vector<float>{6, 12}));  // 0.5*u1 + 0.5*0
  p15.push(s.data(), 2, u2.data(), 2, out.data(), 2);
  EXPECT_EQ(out, (std::vector<float>{21, 32}));  // 0.5*u2 + 0.5*u1
}

// An acknowledged u_applied replaces the delay model for that frame (IM
// applied to it), and the command history still advances: the next frame
// without one uses the delay model as if nothing had happened.
TEST(Pol, AcknowledgedCommandReplacesTheDelayModel) {
  std::vector<float> IM{2, 0, 0, 3};  // (2, 2)
  PolReconstructor p(2, 1.0, IM.data(), 2), model(2, 1.0, IM.data(), 2);
  std::vector<float> s{1, 2}, u1{10, 20}, u2{30, 40}, acked{5, 7}, out(2), out_model(2);
  p.push(s.data(), 2, u1.data(), 2, out.data(), 2, acked.data());
  EXPECT_EQ(out, (std::vector<float>{1 + 2 * 5, 2 + 3 * 7}));
  model.push(s.data(), 2, u1.data(), 2, out_model.data(), 2);
  p.push(s.data(), 2, u2.data(), 2, out.data(), 2);
  model.push(s.data(), 2, u2.data(), 2, out_model.data(), 2);
  EXPECT_EQ(out, out_model);
  EXPECT_EQ(out, (std::vector<float>{1 + 2 * 30, 2 + 3 * 40}));
}

TEST(Pol, ResetZerosCommands) {
  const int m = 4;
  std::mt19937 rng(5);
  PolReconstructor p(m, 2.5);
  std::vector<float> out(m), out_fresh(m);
  for (int t = 0; t < 9; ++t) {
    auto s = ref::randn(m, rng), u = ref::randn(m, rng);
    p.push(s.data(), m, u.data(), m, out.data(), m);
  }
  p.reset();
  PolReconstructor fresh(m, 2.5);
  for (int t = 0; t < 9; ++t) {
    auto s = ref::randn(m, rng), u = ref::randn(m, rng);
    p.push(s.data(), m, u.data(), m, out.data(), m);
    fresh.push(s.data(), m, u.data(), m, out_fresh.data(), m);
    ASSERT_EQ(out, out_fresh);
  }
}

TEST(Pol, ConstructorRefusals) {
  std::vector<float> IM(6, 0.5f);
  EXPECT_THROW(PolReconstructor(4, 0.5), std::invalid_argument);
  EXPECT_THROW(PolReconstructor(4, 0.999), std::invalid_argument);
  EXPECT_THROW(PolReconstructor(4, 0.0), std::invalid_argument);
  EXPECT_THROW(PolReconstructor(4, -2.0), std::invalid_argument);
  EXPECT_THROW(PolReconstructor(4, std::numeric_limits<double>::quiet_NaN()), std::invalid_argument);
  EXPECT_THROW(PolReconstructor(4, std::numeric_limits<double>::infinity()), std::invalid_argument);
  EXPECT_THROW(PolReconstructor(0, 2.0), std::invalid_argument);
  EXPECT_THROW(PolReconstructor(2, 2.0, IM.data(), 0), std::invalid_argument);
  EXPECT_NO_THROW(PolReconstructor(2, 2.0, IM.data(), 3));
  EXPECT_NO_THROW(PolReconstructor(4, 1.0));
  EXPECT_THROW(PolReconstructor(4, 1.0, nullptr, 0, 0.0f), std::invalid_argument);
  EXPECT_THROW(PolReconstructor(4, 1.0, nullptr, 0, std::numeric_limits<float>::quiet_NaN()), std::invalid_argument);
  EXPECT_THROW(PolReconstructor(4, 1.0, nullptr, 0, std::numeric_limits<float>::infinity()), std::invalid_argument);
  EXPECT_THROW(PolReconstructor(2, 2.0, IM.data(), 3, -1.0f), std::invalid_argument);  // a scale needs no IM
  EXPECT_NO_THROW(PolReconstructor(4, 1.0, nullptr, 0, -1.0f));
  IM[4] = std::numeric_limits<float>::quiet_NaN();
  EXPECT_THROW(PolReconstructor(2, 2.0, IM.data(), 3), std::invalid_argument);
}

}  // namespace
