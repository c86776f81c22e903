// The Rtc under faults: missed WFS frames (POL and history follow the frame
// clock), the validity word, WFS stalls and the safe state, filters that do
// not match the loop, stale and re-created filter channels, a silent trainer,
// FTZ/DAZ, hostile rewrites of the WFS header while the loop runs, and a
// second daemon on the same loop.
#include <gtest/gtest.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <memory>
#include <random>
#include <string>
#include <thread>
#include <vector>

#if defined(__x86_64__) || defined(__i386__)
#include <xmmintrin.h>
#endif

#include "aopredict/filter_channel.hpp"
#include "aopredict/rtc.hpp"
#include "rtc_test_util.hpp"
#include "test_util.hpp"

using namespace aopredict;
using namespace std::chrono_literals;
using rtctest::base_config;
using rtctest::identity_filter;
using rtctest::Loop;
using rtctest::MemorySink;
using rtctest::MemorySource;

using rtctest::Bench;
using rtctest::DmModel;

class RtcGaps : public ::testing::TestWithParam<RtcConfig::Clock> {};

// Missed frames: the command history advances with what the DM held, so POL
// stays exactly the open-loop phase on every frame; each gap is flagged.
TEST_P(RtcGaps, PolStaysExactAcrossMissedFrames) {
  Loop loop("gaps");
  Bench b(loop.name, 4, GetParam());
  for (int k = 0; k < 10; ++k) b.step(), b.expect_pol_is_phi(b.t - 1, "no gap");
  for (int gap : {1, 2, 3, 4, 5, 9}) {  // up to order: filled; beyond: reset
    for (int k = 0; k < gap; ++k) b.step(true);
    b.step();
    b.expect_pol_is_phi(b.t - 1, "first frame after a gap");
    const std::uint64_t flags = b.last_telemetry().flags;
    EXPECT_TRUE(flags & frame_gap) << "gap " << gap;
    EXPECT_EQ(bool(flags & frame_reset), gap > 4) << "gap " << gap;
    EXPECT_EQ(b.dm->written.back().flags, flags);
    for (int k = 0; k < 6; ++k) {
      b.step();
      b.expect_pol_is_phi(b.t - 1, "after a gap");
      EXPECT_EQ(b.last_telemetry().flags & kFrameInvalid, 0u);
    }
  }
  EXPECT_EQ(b.rtc->missed(), 1u + 2 + 3 + 4 + 5 + 9);
  EXPECT_EQ(b.rtc->gaps(), 6u);
  EXPECT_EQ(b.rtc->resets(), 2u);
}

INSTANTIATE_TEST_SUITE_P(Clocks, RtcGaps, ::testing::Values(RtcConfig::Clock::stream, RtcConfig::Clock::tag),
                         [](const auto& info) { return info.param == RtcConfig::Clock::tag ? "tag" : "stream"; });

// A filter predicting w(t-1): after one missed frame the command is the
// interpolated POL of the missed frame, (w(t-2) + w(t)) / 2.
TEST(RtcGapFill, MissedFrameIsTheInterpolatedPol) {
  Loop loop("fill");
  constexpr int n = Bench::n, order = 2;
  std::vector<float> f(std::size_t(n) * n * order, 0.f);  // F = [0, I]
  for (int i = 0; i < n; ++i) f[std::size_t(i) * n * order + n + i] = 1.f;
  Bench b(loop.name, order, RtcConfig::Clock::stream, f);
  for (int k = 0; k < 5; ++k) b.step();
  const int before = b.t - 1;
  b.step(true);
  b.step();
  const auto p0 = Bench::phi(before), p2 = Bench::phi(b.t - 1);
  for (int i = 0; i < n; ++i)
    EXPECT_NEAR(b.dm->written.back().values[std::size_t(i)], 0.5f * (p0[std::size_t(i)] + p2[std::size_t(i)]), 2e-3f);
  b.step();  // and then w(t-1) again, a real frame
  for (int i = 0; i < n; ++i) EXPECT_NEAR(b.dm->written.back().values[std::size_t(i)], p2[std::size_t(i)], 2e-3f);
}

// A frame number that goes back (the sensor restarted): reset, flagged stale.
TEST(RtcGapFill, ClockGoingBackResets) {
  Loop loop("back");
  Bench b(loop.name, 3, RtcConfig::Clock::tag);
  for (int k = 0; k < 5; ++k) b.step();
  b.wfs->deliver(std::vector<float>(Bench::n, 1.f), b.frame_no + 1, 1);  // tag 1 again
  ASSERT_TRUE(b.rtc->step(0ns));
  EXPECT_EQ(b.last_telemetry().flags & (frame_stale | frame_reset), frame_stale | frame_reset);
  EXPECT_EQ(b.rtc->resets(), 1u);
}

// A bad frame with a non-zero IM: flagged replaced (its POL is made up), and
// the POL is exact again from the next frame on.
TEST(RtcValidity, ReplacedFrameIsFlagged) {
  Loop loop("bad");
  Bench b(loop.name, 3, RtcConfig::Clock::stream);
  for (int k = 0; k < 6; ++k) b.step();
  const auto p = Bench::phi(b.t);
  std::vector<float> s(Bench::n, NAN);
  b.wfs->deliver(s, std::uint64_t(b.t) + 1, std::uint64_t(b.t) + 1);
  ASSERT_TRUE(b.rtc->step(0ns));
  b.record(b.dm->written.back().values, b.dm->written.back().tag);
  ++b.t;
  EXPECT_TRUE(b.last_telemetry().flags & frame_replaced);
  for (float v : b.dm->written.back().values) EXPECT_TRUE(std::isfinite(v));
  // Its POL is the last one (the loop holds its course), not a stale residual
  // integrated once more.
  const auto& before = b.tel->written[b.tel->written.size() - 2].values;
  for (int i = 0; i < Bench::n; ++i) EXPECT_EQ(b.last_telemetry().values[std::size_t(i)], before[std::size_t(i)]);
  for (int k = 0; k < 4; ++k) {
    b.step();
    b.expect_pol_is_phi(b.t - 1, "after a replaced frame");
    EXPECT_EQ(b.last_telemetry().flags & kFrameInvalid, 0u);
  }
  EXPECT_EQ(b.rtc->bad(), 1u);
}

class RtcStall : public ::testing::TestWithParam<RtcConfig::StallAction> {};

// WFS silent past stall_timeout_ms: the safe state (hold: nothing written;
// zero: one zero command); on resume the history and POL are reset to what
// the DM holds, so the POL is exact again at once.
TEST_P(RtcStall, SafeStateThenResetOnResume) {
  Loop loop("stall");
  const auto action = GetParam();
  std::unique_ptr<Bench> bp;
  {
    // Build with the stall settings (Bench copies cfg before the Rtc is made).
    bp = std::make_unique<Bench>(loop.name, 3, RtcConfig::Clock::stream);
    RtcConfig cfg = bp->cfg;
    cfg.stall_timeout_ms = 20;
    cfg.stall_action = action;
    auto src = std::make_unique<MemorySource>(Bench::n);
    auto d = std::make_unique<MemorySink>(Bench::n);
    auto te = std::make_unique<MemorySink>(2 * Bench::n);
    bp->wfs = src.get(), bp->dm = d.get(), bp->tel = te.get();
    bp->rtc.reset();
    bp->rtc = std::make_unique<Rtc>(cfg, std::move(src), std::move(d), std::move(te));
    bp->cfg = cfg;
  }
  Bench& b = *bp;
  for (int k = 0; k < 8; ++k) b.step();
  const std::size_t dm_before = b.dm->written.size();
  const auto t0 = std::chrono::steady_clock::now();
  while (!b.rtc->stalled() && std::chrono::steady_clock::now() - t0 < 2s) {
    EXPECT_FALSE(b.rtc->step(1ms));
    std::this_thread::sleep_for(1ms);
  }
  ASSERT_TRUE(b.rtc->stalled());
  EXPECT_GE(std::chrono::steady_clock::now() - t0, 19ms);
  EXPECT_EQ(b.rtc->stalls(), 1u);
  for (int k = 0; k < 5; ++k) EXPECT_FALSE(b.rtc->step(1ms));
  EXPECT_EQ(b.rtc->stalls(), 1u);  // one stall, counted once
  std::vector<float> held = b.command(b.t - 1);
  if (action == RtcConfig::StallAction::zero) {
    ASSERT_EQ(b.dm->written.size(), dm_before + 1);
    for (float v : b.dm->written.back().values) EXPECT_EQ(v, 0.f);
    EXPECT_TRUE(b.dm->written.back().flags & frame_reset);
    held.assign(Bench::n, 0.f);
  } else {
    EXPECT_EQ(b.dm->written.size(), dm_before);
  }
  // The bench ran on without WFS frames while the DM held its command.
  for (int k = 0; k < 3; ++k) b.record(held, b.tag(b.t - 1)), ++b.t;
  b.step();
  EXPECT_FALSE(b.rtc->stalled());
  EXPECT_TRUE(b.last_telemetry().flags & frame_reset);
  b.expect_pol_is_phi(b.t - 1, "first frame after the stall");
  for (int k = 0; k < 5; ++k) b.step(), b.expect_pol_is_phi(b.t - 1, "after the stall");
}

// A sensor that sends only NaN frames is a stall too: after stall_timeout_ms
// of bad frames the safe state, no command; the first good frame resets.
TEST(RtcStallBad, OnlyBadFramesReachTheSafeState) {
  Loop loop("nanstall");
  Bench b(loop.name, 3, RtcConfig::Clock::stream);
  RtcConfig cfg = b.cfg;
  cfg.stall_timeout_ms = 20;
  cfg.stall_action = RtcConfig::StallAction::zero;
  auto src = std::make_unique<MemorySource>(Bench::n);
  auto d = std::make_unique<MemorySink>(Bench::n);
  auto te = std::make_unique<MemorySink>(2 * Bench::n);
  b.wfs = src.get(), b.dm = d.get(), b.tel = te.get();
  b.rtc.reset();
  b.rtc = std::make_unique<Rtc>(cfg, std::move(src), std::move(d), std::move(te));
  b.cfg = cfg;
  for (int k = 0; k < 6; ++k) b.step(), b.expect_pol_is_phi(b.t - 1, "before");
  const auto t0 = std::chrono::steady_clock::now();
  std::size_t commands_after_stall = 0;
  while (std::chrono::steady_clock::now() - t0 < 60ms) {
    b.wfs->deliver(std::vector<float>(Bench::n, NAN), std::uint64_t(b.t) + 1, std::uint64_t(b.t) + 1);
    const std::size_t before = b.dm->written.size();
    EXPECT_TRUE(b.rtc->step(0ns));
    if (b.rtc->stalled()) commands_after_stall += b.dm->written.size() - before;
    b.record(b.dm->written.back().values, b.dm->written.back().tag);  // what the DM holds (zero once stalled)
    ++b.t;
    std::this_thread::sleep_for(1ms);
  }
  ASSERT_TRUE(b.rtc->stalled());
  EXPECT_EQ(b.rtc->stalls(), 1u);
  EXPECT_EQ(commands_after_stall, 1u) << "one zero command, then none while the frames are bad";
  for (float v : b.dm->written.back().values) EXPECT_EQ(v, 0.f);
  for (int k = 0; k < 3; ++k) b.record(std::vector<float>(Bench::n, 0.f), b.tag(b.t - 1)), ++b.t;
  b.step();
  EXPECT_FALSE(b.rtc->stalled());
  EXPECT_TRUE(b.last_telemetry().flags & frame_reset);
  b.expect_pol_is_phi(b.t - 1, "first good frame after the bad ones");
}

// The first frame the daemon handles is flagged reset: its POL state does not
// know what the DM held before it started.
TEST(RtcValidity, FirstFrameIsFlaggedReset) {
  Loop loop("first");
  Bench b(loop.name, 3, RtcConfig::Clock::stream);
  b.step();
  EXPECT_TRUE(b.last_telemetry().flags & frame_reset);
  b.step();
  EXPECT_EQ(b.last_telemetry().flags & kFrameInvalid, 0u);
}

INSTANTIATE_TEST_SUITE_P(Actions, RtcStall,
                         ::testing::Values(RtcConfig::StallAction::hold, RtcConfig::StallAction::zero),
                         [](const auto& info) { return info.param == RtcConfig::StallAction::zero ? "zero" : "hold"; });

namespace {

// An Rtc on in-memory streams with the shm filter channel of `loop`.
std::unique_ptr<Rtc> channel_rtc(RtcConfig cfg, MemorySource** src_out = nullptr) {
  auto src = std::make_unique<MemorySource>(std::uint32_t(cfg.n_wfs));
  if (src_out) *src_out = src.get();
  return std::make_unique<Rtc>(cfg, std::move(src), std::make_unique<MemorySink>(cfg.n_wfs),
                               std::make_unique<MemorySink>(2 * cfg.n_wfs));
}

// Helper ticks until cond() holds or 3 s pass.
template <class F>
bool tick_until(Rtc& rtc, F cond) {
  const auto deadline = std::chrono::steady_clock::now() + 3s;
  while (std::chrono::steady_clock::now() < deadline) {
    rtc.helper_tick();
    if (cond()) return true;
    std::this_thread::sleep_for(1ms);
  }
  return false;
}

}  // namespace

// A filter trained for another lag or POL delay, or beyond the gain limits, is refused.
// The DC gain is the spectral norm of sum_j F_j: known singular values.
TEST(RtcFilterChecks, DcGainIsTheSpectralNormOfTheBlockSum) {
  // sum_j F_j = R diag(3, 0.5) with R a rotation by 0.3 rad: singular values 3 and 0.5.
  const float c = std::cos(0.3f), s = std::sin(0.3f);
  const std::vector<float> f = {1.f * c, -0.2f * s, 2.f * c, -0.3f * s,  // row 0: [F_0 | F_1]
                                1.f * s, 0.2f * c,  2.f * s, 0.3f * c};
  EXPECT_NEAR(filter_dc_gain(f.data(), 2, 2, 2), 3.0, 1e-5);
  const auto id = identity_filter(5, 3);
  EXPECT_NEAR(filter_dc_gain(id.data(), 5, 5, 3), 1.0, 1e-12);
  // Rows c (e_0 - e_7): orthogonal to a start vector with v_0 = v_7, as a
  // fixed start would be; the true gain is c sqrt(2 m).
  constexpr int m = 16, order = 4;
  std::vector<float> crafted(std::size_t(m) * m * order, 0.f);
  for (int r = 0; r < m; ++r)
    for (int j = 0; j < order; ++j) {
      crafted[std::size_t(r) * m * order + std::size_t(j) * m + 0] = 10.f / order;
      crafted[std::size_t(r) * m * order + std::size_t(j) * m + 7] = -10.f / order;
    }
  for (int trial = 0; trial < 20; ++trial)
    EXPECT_NEAR(filter_dc_gain(crafted.data(), m, m, order), 10.0 * std::sqrt(2.0 * m), 1e-3);
  EXPECT_NEAR(filter_noise_gain(f.data(), 2, 2, 2), double(c * c) * (1 + 4) + double(s * s) * (0.04 + 0.09), 1e-5);
}

TEST(RtcFilterChecks, MeaningAndGainsAreChecked) {
  Loop loop("meaning");
  constexpr int n = 4, order = 2;
  RtcConfig cfg = base_config(loop.name, n, order);
  cfg.lag = 2.0, cfg.pol_delay = 2.5;
  cfg.noise_gain_max = 10, cfg.dc_gain_max = 2;
  auto rtc = channel_rtc(cfg);
  auto pub = FilterPublisher::open(loop.name, n, n, order);
  const auto ok = identity_filter(n, order);
  std::uint64_t rejects = 0;
  const auto refused = [&](const std::vector<float>& f, double lag, double delay) {
    pub.publish(f.data(), f.size(), lag, delay);
    ++rejects;
    return tick_until(*rtc, [&] { return rtc->rejects() == rejects; });
  };
  EXPECT_TRUE(refused(ok, 3.0, 2.5));  // another lag
  EXPECT_TRUE(refused(ok, 2.0, 2.0));  // another POL delay
  auto loud = identity_filter(n, order);
  for (int c = 0; c < n * order; ++c) loud[std::size_t(c)] = c < n ? 1.2f : -1.2f;  // row 0: sum F^2 = 11.5
  ASSERT_LT(filter_dc_gain(loud.data(), n, n, order), 2.0);                      // but F_0 + F_1 = I
  EXPECT_TRUE(refused(loud, 2.0, 2.5));
  auto dc = identity_filter(n, order, 1.2f);
  for (int i = 0; i < n; ++i) dc[std::size_t(i) * n * order + n + i] = 1.2f;  // F_0 + F_1 = 2.4 I
  EXPECT_TRUE(refused(dc, 2.0, 2.5));
  EXPECT_EQ(rtc->accepted(), 0u);
  // And one that matches is taken.
  pub.publish(ok.data(), ok.size(), 2.0, 2.5);
  EXPECT_TRUE(tick_until(*rtc, [&] { return rtc->accepted() == 1; }));
  EXPECT_EQ(rtc->rejects(), 4u);
}

// A channel left over from an earlier run: its filter is not used unless
// adopt_filter is set; filters published after the start are.
TEST(RtcFilterChannel, StaleGenerationIgnoredUnlessAdopted) {
  for (bool adopt : {false, true}) {
    Loop loop(adopt ? "adopt" : "stale");
    constexpr int n = 3, order = 2;
    {
      auto old = FilterPublisher::create(loop.name, n, n, order);
      const auto f = identity_filter(n, order, 0.5f);
      old.publish(f.data(), f.size(), 2.0, 2.0);
    }
    RtcConfig cfg = base_config(loop.name, n, order);
    cfg.adopt_filter = adopt;
    MemorySource* src = nullptr;
    auto rtc = channel_rtc(cfg, &src);
    std::uint64_t frame = 0;
    const auto step = [&] {  // the real-time side takes a verified filter at a frame
      ++frame;
      src->deliver({1.f, 2.f, 3.f}, frame, frame);
      return rtc->step(0ns);
    };
    for (int k = 0; k < 20; ++k) rtc->helper_tick(), step();
    EXPECT_EQ(rtc->accepted(), adopt ? 1u : 0u);
    EXPECT_EQ(rtc->generation(), adopt ? 1u : 0u);
    auto pub = FilterPublisher::open(loop.name, n, n, order);
    const auto f = identity_filter(n, order, 0.25f);
    pub.publish(f.data(), f.size(), 2.0, 2.0);
    EXPECT_TRUE(tick_until(*rtc, [&] { return step() && rtc->generation() == 2; }));
  }
}

// `aopredict shm rm` of the channel, then a trainer re-creates it: picked up.
TEST(RtcFilterChannel, RecreatedChannelIsReopened) {
  Loop loop("recreate");
  constexpr int n = 3, order = 2;
  RtcConfig cfg = base_config(loop.name, n, order);
  auto rtc = channel_rtc(cfg);
  rtc->helper_tick();
  ASSERT_TRUE(filter_channel_unlink(loop.name));
  auto pub = FilterPublisher::create(loop.name, n, n, order);
  const auto f = identity_filter(n, order, 0.5f);
  pub.publish(f.data(), f.size(), 2.0, 2.0);
  EXPECT_TRUE(tick_until(*rtc, [&] { return rtc->accepted() == 1; }));
  EXPECT_GE(rtc->channel_reopens(), 1u);
}

// A channel of another shape is refused (logged, counted) and the loop runs
// on with its own filter; a usable one replacing it is picked up.
TEST(RtcFilterChannel, UnusableChannelIsRefusedNotFatal) {
  Loop loop("shape");
  constexpr int n = 3, order = 2;
  { auto other = FilterPublisher::create(loop.name, n, n, order + 1); }
  RtcConfig cfg = base_config(loop.name, n, order);
  MemorySource* src = nullptr;
  auto rtc = channel_rtc(cfg, &src);
  EXPECT_GE(rtc->channel_errors(), 1u);
  src->deliver({1.f, 2.f, 3.f}, 1, 1);
  EXPECT_TRUE(rtc->step(0ns));
  ASSERT_TRUE(filter_channel_unlink(loop.name));
  auto pub = FilterPublisher::create(loop.name, n, n, order);
  const auto f = identity_filter(n, order, 0.5f);
  pub.publish(f.data(), f.size(), 2.0, 2.0);
  EXPECT_TRUE(tick_until(*rtc, [&] { return rtc->accepted() == 1; }));
}

// The trainer falls silent: after trainer_max_age_s the identity is back.
TEST(RtcFilterChannel, SilentTrainerRevertsToIdentity) {
  Loop loop("silent");
  constexpr int n = 3, order = 2;
  RtcConfig cfg = base_config(loop.name, n, order);
  cfg.trainer_max_age_s = 0.05;
  MemorySource* src = nullptr;
  auto rtc = channel_rtc(cfg, &src);
  auto pub = FilterPublisher::open(loop.name, n, n, order);
  const auto f = identity_filter(n, order, 0.5f);
  pub.publish(f.data(), f.size(), 2.0, 2.0);
  std::uint64_t frame = 0;
  const auto step = [&] {
    ++frame;
    src->deliver({1.f, 2.f, 3.f}, frame, frame);
    return rtc->step(0ns);
  };
  ASSERT_TRUE(tick_until(*rtc, [&] { return step() && rtc->generation() == 1; }));
  const auto t0 = std::chrono::steady_clock::now();
  ASSERT_TRUE(tick_until(*rtc, [&] { return step() && rtc->generation() == 0; }));
  EXPECT_GE(std::chrono::steady_clock::now() - t0, 40ms);
  EXPECT_EQ(rtc->reverts(), 1u);
}

// A filter of targets (n_target < n_wfs) from the channel is applied, and a silent trainer
// returns the loop to [I_k, 0]: the integrator in target space.
TEST(RtcFilterChannel, FilterOfTargetsAppliedAndRevertedToItsIntegrator) {
  Loop loop("tgchan");
  constexpr int n = 3, k = 2, order = 2;
  RtcConfig cfg = base_config(loop.name, n, order);
  cfg.n_target = cfg.n_act = k;
  cfg.im = {1.f, 0.f, 0.f, 1.f, 0.f, 0.f};  // (3, 2)
  cfg.trainer_max_age_s = 0.05;
  auto src = std::make_unique<MemorySource>(std::uint32_t(n));
  auto dm = std::make_unique<MemorySink>(std::uint32_t(k));
  MemorySource* in = src.get();
  MemorySink* out = dm.get();
  Rtc rtc(cfg, std::move(src), std::move(dm), std::make_unique<MemorySink>(std::uint32_t(n + k)));
  EXPECT_NE(testutil::error_of([&] { FilterPublisher::open(loop.name, n, n, order); }), "");  // not (n, n)
  auto pub = FilterPublisher::open(loop.name, k, n, order);
  std::vector<float> f(std::size_t(k) * n * order, 0.f);
  f[0] = 0.5f;                  // target 0 from POL value 0
  f[std::size_t(n) * order + 2] = 0.25f;  // target 1 from POL value 2
  pub.publish(f.data(), f.size(), 2.0, 2.0);
  std::uint64_t frame = 0;
  const auto step = [&] {
    ++frame;
    in->deliver({4.f, 8.f, 12.f}, frame, frame);
    return rtc.step(0ns);
  };
  ASSERT_TRUE(tick_until(rtc, [&] { return step() && rtc.generation() == 1; }));
  for (int i = 0; i < 3; ++i) ASSERT_TRUE(step());
  ASSERT_GE(out->written.size(), 4u);
  // POL = s + IM u: with s constant the commands grow; check the filter's map on POL.
  const auto& u = out->written.back().values;
  const auto& u_prev = out->written[out->written.size() - 3].values;  // pol_delay 2
  EXPECT_NEAR(u[0], 0.5f * (4.f + u_prev[0]), 1e-3f * (1.f + std::fabs(u[0])));
  EXPECT_NEAR(u[1], 0.25f * 12.f, 1e-5f);
  ASSERT_TRUE(tick_until(rtc, [&] { return step() && rtc.generation() == 0; }));
  EXPECT_EQ(rtc.reverts(), 1u);
  ASSERT_TRUE(step());
  const auto& v = out->written.back().values;
  const auto& v_prev = out->written[out->written.size() - 3].values;
  EXPECT_NEAR(v[0], 4.f + v_prev[0], 1e-3f * (1.f + std::fabs(v[0])));  // [I_k, 0] on POL
  EXPECT_NEAR(v[1], 8.f + v_prev[1], 1e-3f * (1.f + std::fabs(v[1])));
}

// Another sensor (docs/rtc.md, "Other sensors"): 4 readings per WFS frame, averaged, follow
// the POL in the filter's input; stale after 3 frames without a reading, when the command
// comes from the fallback (the identity) until the sensor has been fresh for `order` frames.
TEST(RtcExtra, ReadingsJoinTheFrameAndAStaleSensorFallsBack) {
  Loop loop("extra");
  constexpr int n = 2, p = 1, order = 2, ratio = 4;
  RtcConfig cfg = base_config(loop.name, n, order);
  cfg.im.assign(n * n, 0.f);  // POL = the WFS frame
  cfg.extra_stream = "acc";
  cfg.n_extra = p;
  cfg.extra_ratio = ratio;
  cfg.extra_stale_frames = 3;
  cfg.filter.assign(std::size_t(n) * (n + p) * order, 0.f);  // F_0 = [[1, 0, 2], [0, 1, -1]]
  const int m_in = n + p;
  cfg.filter[0] = 1.f, cfg.filter[2] = 2.f;
  cfg.filter[std::size_t(m_in) * order + 1] = 1.f, cfg.filter[std::size_t(m_in) * order + 2] = -1.f;
  auto src = std::make_unique<MemorySource>(std::uint32_t(n));
  auto acc = std::make_unique<MemorySource>(std::uint32_t(p));
  auto dm = std::make_unique<MemorySink>(std::uint32_t(n));
  auto tel = std::make_unique<MemorySink>(telemetry_n(cfg));
  MemorySource *in = src.get(), *extra = acc.get();
  MemorySink *out = dm.get(), *record = tel.get();
  Rtc rtc(cfg, std::move(src), std::move(dm), std::move(tel), std::move(acc));
  EXPECT_EQ(telemetry_n(cfg), std::uint32_t(n + n + p + 1));
  std::uint64_t frame = 0, reading = 0;
  const std::vector<float> s{3.f, 5.f};
  // Readings 4k-3 .. 4k have the values 10k + 1 .. 10k + 4 (mean 10k + 2.5).
  const auto step = [&](bool with_extra, float nan_at = -1.f) {
    ++frame;
    if (with_extra)
      for (int i = 1; i <= ratio; ++i) {
        const float v = (float(i) == nan_at) ? NAN : float(10 * frame + i);
        ++reading;
        extra->deliver({v}, reading, reading);
      }
    in->deliver(s, frame, frame);
    ASSERT_TRUE(rtc.step(0ns));
  };
  const auto main_command = [&](float e) { return std::vector<float>{3.f + 2.f * e, 5.f - e}; };
  step(true);  // fresh for 1 frame < order: the identity
  EXPECT_EQ(out->written.back().values, s);
  EXPECT_TRUE(out->written.back().flags & frame_fallback);
  step(true);  // fresh for 2 frames: the filter with the extra input
  EXPECT_EQ(out->written.back().values, main_command(22.5f));
  EXPECT_FALSE(out->written.back().flags & frame_fallback);
  EXPECT_EQ(record->written.back().values[2 * n], 22.5f);  // the extra used
  EXPECT_EQ(record->written.back().values[2 * n + 1], 0.f);  // its age
  step(true, 2.f);  // a NaN reading is left out of the mean: (31 + 33 + 34) / 3
  EXPECT_NEAR(out->written.back().values[0], 3.f + 2.f * (98.f / 3.f), 1e-4f);
  step(false);  // no reading: held, age 1, still fresh
  EXPECT_NEAR(out->written.back().values[0], 3.f + 2.f * (98.f / 3.f), 1e-4f);
  EXPECT_EQ(record->written.back().values[2 * n + 1], 1.f);
  step(false);
  EXPECT_FALSE(out->written.back().flags & frame_fallback);
  step(false);  // third frame without: stale
  EXPECT_EQ(out->written.back().values, s);
  EXPECT_TRUE(out->written.back().flags & frame_fallback);
  const std::uint64_t fell_back = rtc.extra_fallback();
  EXPECT_EQ(fell_back, 2u);
  step(true);  // fresh again, 1 frame: still the fallback
  EXPECT_EQ(out->written.back().values, s);
  step(true);
  EXPECT_EQ(out->written.back().values, main_command(10.f * float(frame) + 2.5f));
  EXPECT_EQ(rtc.extra_fallback(), fell_back + 1);
}

namespace {
// An Rtc on in-memory WFS, DM, telemetry and extra streams (POL = the WFS frame).
struct ExtraRig {
  MemorySource *in, *extra;
  MemorySink *out, *record;
  std::unique_ptr<Rtc> rtc;
  std::uint64_t frame = 0, reading = 0;
  explicit ExtraRig(const RtcConfig& cfg) {
    auto src = std::make_unique<MemorySource>(std::uint32_t(cfg.n_wfs));
    auto acc = std::make_unique<MemorySource>(std::uint32_t(cfg.n_extra));
    auto dm = std::make_unique<MemorySink>(std::uint32_t(cfg.n_act ? cfg.n_act : cfg.n_wfs));
    auto tel = std::make_unique<MemorySink>(telemetry_n(cfg));
    in = src.get(), extra = acc.get(), out = dm.get(), record = tel.get();
    rtc = std::make_unique<Rtc>(cfg, std::move(src), std::move(dm), std::move(tel), std::move(acc));
  }
  void read(const std::vector<float>& e) {
    ++reading;
    extra->deliver(e, reading, reading);
  }
  void wfs(const std::vector<float>& s) {
    ++frame;
    in->deliver(s, frame, frame);
  }
  const std::vector<float>& command() const { return out->written.back().values; }
  float used(int n, int i = 0) const { return record->written.back().values[std::size_t(2 * n + i)]; }
};

RtcConfig extra_config(const std::string& loop, int n, int p, int order) {
  RtcConfig cfg = base_config(loop, n, order);
  cfg.im.assign(std::size_t(n) * n, 0.f);  // POL = the WFS frame
  cfg.extra_stream = "acc";
  cfg.n_extra = p;
  cfg.filter.assign(std::size_t(n) * (n + p) * order, 0.f);  // F_0 = [I | 1]: w + e
  for (int i = 0; i < n; ++i) {
    cfg.filter[std::size_t(i) * (n + p) * order + i] = 1.f;
    cfg.filter[std::size_t(i) * (n + p) * order + n] = 1.f;
  }
  return cfg;
}
}  // namespace

// More readings than extra_ratio since the last frame: the newest are averaged. Finite
// readings whose mean is not finite are refused and the last value held.
TEST(RtcExtra, NewestReadingsAveragedAndAnOverflowingMeanRefused) {
  Loop loop("exnew");
  RtcConfig cfg = extra_config(loop.name, 1, 1, 1);
  cfg.extra_ratio = 2;
  ExtraRig r(cfg);
  for (float v : {100.f, 200.f, 3.f, 5.f}) r.read({v});  // the newest two: mean 4
  r.wfs({1.f});
  ASSERT_TRUE(r.rtc->step(0ns));
  EXPECT_EQ(r.used(1), 4.f);
  EXPECT_EQ(r.command()[0], 5.f);  // 1 + 4
  r.read({3e38f});
  r.read({3e38f});
  r.wfs({2.f});
  ASSERT_TRUE(r.rtc->step(0ns));
  EXPECT_EQ(r.used(1), 4.f);       // held
  EXPECT_EQ(r.command()[0], 6.f);  // the command follows the POL: 2 + 4
  EXPECT_EQ(r.rtc->extra_refused(), 1u);
  EXPECT_TRUE(std::isfinite(r.record->written.back().values[2]));
}

// A frame handled late takes no readings (they belong to the newer frame); a sensor that
// never missed a reading never falls back.
TEST(RtcExtra, CatchUpFramesKeepTheReadingsForTheNewestFrame) {
  Loop loop("excu");
  RtcConfig cfg = extra_config(loop.name, 1, 1, 2);
  cfg.extra_stale_frames = 1, cfg.catch_up_frames = 1, cfg.pol_delay = 2.0;
  ExtraRig r(cfg);
  for (int t = 0; t < 5; ++t) {
    r.read({float(100 + r.frame + 1)});
    r.wfs({0.f});
    ASSERT_TRUE(r.rtc->step(0ns));
  }
  const auto fell_back = r.rtc->extra_fallback();
  r.read({106.f});
  r.wfs({0.f});
  r.read({107.f});
  r.wfs({0.f});  // two frames before the daemon got to the first
  ASSERT_TRUE(r.rtc->step(0ns));
  ASSERT_TRUE(r.rtc->step(0ns));
  EXPECT_EQ(r.rtc->caught_up(), 1u);
  const auto& older = r.record->written[r.record->written.size() - 2].values;
  EXPECT_EQ(older[2], 105.f);  // held: its own reading came with the newer frame's
  EXPECT_EQ(r.used(1), 107.f);
  EXPECT_EQ(r.record->written.back().values[3], 0.f);  // age 0
  EXPECT_EQ(r.rtc->extra_fallback(), fell_back);
}

// The writer restarted (its counter went back) or another process wrote a huge counter:
// read at most extra_ratio frames, then count anew; never a hang.
TEST(RtcExtra, ACounterThatJumpsOrGoesBackIsFollowed) {
  Loop loop("exctr");
  RtcConfig cfg = extra_config(loop.name, 1, 1, 1);
  cfg.extra_stale_frames = 2;
  ExtraRig r(cfg);
  r.read({1.f});
  r.wfs({0.f});
  ASSERT_TRUE(r.rtc->step(0ns));
  EXPECT_EQ(r.command()[0], 1.f);
  r.extra->meta.frame = ~0ull;  // a hostile header: frame_counter 2^64 - 1
  r.wfs({0.f});
  ASSERT_TRUE(r.rtc->step(0ns));  // returns: no frame 2^64 - 1 to read
  EXPECT_EQ(r.used(1), 1.f);
  r.reading = 0;  // the writer restarts from frame 1
  r.extra->history.clear();
  r.read({9.f});
  r.wfs({0.f});
  ASSERT_TRUE(r.rtc->step(0ns));  // the counter went back: counted anew from here
  r.read({8.f});
  r.wfs({0.f});
  ASSERT_TRUE(r.rtc->step(0ns));
  EXPECT_EQ(r.used(1), 8.f);
  EXPECT_FALSE(r.out->written.back().flags & frame_fallback);
}

// The fallback filter (not the identity) against a reference fed the same POL, across runs of
// fresh and stale readings and filled gaps; the main filter against its own reference.
TEST(RtcExtra, FallbackAndMainFiltersMatchAReferenceAcrossSwitchesAndGaps) {
  Loop loop("exref");
  constexpr int n = 3, p = 2, order = 3;
  RtcConfig cfg = extra_config(loop.name, n, p, order);
  cfg.extra_stale_frames = 2;
  std::mt19937 rng(7);
  std::normal_distribution<float> g(0.f, 0.3f);
  cfg.fallback_filter.resize(std::size_t(n) * n * order);
  for (auto& v : cfg.fallback_filter) v = g(rng);
  for (auto& v : cfg.filter) v = g(rng);
  ExtraRig r(cfg);
  Predictor ref(cfg.fallback_filter.data(), n, n, order), ref_main(cfg.filter.data(), n, n + p, order);
  std::vector<float> last_w(n, 0.f), held(p, 0.f);
  int on_fallback = 0, on_main = 0, bad = 0;
  for (int t = 0; t < 400; ++t) {
    const bool with_extra = (t / 7) % 3 != 0;  // runs of fresh and stale readings
    const int gap = (t % 37 == 5) ? 2 : 0;     // missed frames, filled by interpolation
    r.frame += std::uint64_t(gap);
    std::vector<float> e(p), s(n);
    for (auto& v : e) v = g(rng);
    for (auto& v : s) v = g(rng);
    if (with_extra) r.read(e);
    r.wfs(s);
    ASSERT_TRUE(r.rtc->step(0ns));
    if (t > 0)
      for (int j = 1; j <= gap; ++j) {
        std::vector<float> wf(n), wm(n + p);
        for (int i = 0; i < n; ++i) wm[i] = wf[i] = last_w[i] + float(j) / float(gap + 1) * (s[i] - last_w[i]);
        for (int i = 0; i < p; ++i) wm[n + i] = held[i];
        ref.fill(wf.data(), n);
        ref_main.fill(wm.data(), n + p);
      }
    if (with_extra) held = e;
    std::vector<float> wm(n + p), o(n), om(n);
    for (int i = 0; i < n; ++i) wm[i] = s[i];
    for (int i = 0; i < p; ++i) wm[n + i] = held[i];
    ref.predict(s.data(), n, o.data(), n);
    ref_main.predict(wm.data(), n + p, om.data(), n);
    ref.prepare();
    ref_main.prepare();
    last_w = s;
    const auto& w = r.out->written.back();
    const bool fb = (w.flags & frame_fallback) != 0;
    ++(fb ? on_fallback : on_main);
    for (int i = 0; i < n; ++i)
      if (std::fabs(w.values[i] - (fb ? o : om)[i]) > 1e-4f) {
        ++bad;
        break;
      }
  }
  EXPECT_EQ(bad, 0);
  EXPECT_GT(on_fallback, 100);
  EXPECT_GT(on_main, 100);
}

// The stream re-created by its writer is re-opened by the helper (helper_tick) and taken over
// by the real-time thread at its next frame.
TEST(RtcExtra, RecreatedStreamIsReopenedOffTheRealTimeThread) {
  Loop loop("exre");
  shm_unlink(loop.name, "acc");
  auto wfs = ShmWriter::create(loop.name, "wfs", 1, 64);
  auto acc = std::make_unique<ShmWriter>(ShmWriter::create(loop.name, "acc", 1, 64));
  RtcConfig cfg = extra_config(loop.name, 1, 1, 1);
  Rtc rtc(cfg);
  auto dm = ShmReader::open(loop.name, "dm", 1);
  float u = 0.f;
  FrameMeta meta;
  const auto frame = [&](float e, ShmWriter* w) {
    if (w) w->write(&e, 1);
    const float s = 0.f;
    wfs.write(&s, 1);
    ASSERT_TRUE(rtc.step(100ms));
    ASSERT_EQ(dm.read_latest(&u, 1, &meta), ShmStatus::ok);
  };
  frame(3.f, acc.get());
  EXPECT_EQ(u, 3.f);
  acc.reset();
  shm_unlink(loop.name, "acc");
  auto again = ShmWriter::create(loop.name, "acc", 1, 64);  // the sensor's process restarted
  for (int i = 0; i < 4; ++i) frame(5.f, &again);  // the old mapping: stale, the fallback
  EXPECT_TRUE(meta.flags & frame_fallback);
  rtc.helper_tick();  // opens the new segment
  frame(6.f, &again);
  frame(7.f, &again);
  EXPECT_EQ(u, 7.f);
  EXPECT_FALSE(meta.flags & frame_fallback);
  shm_unlink(loop.name, "acc");
}

TEST(RtcExtra, ConfigurationIsChecked) {
  Loop loop("extrabad");
  RtcConfig cfg = base_config(loop.name, 2, 2);
  cfg.n_extra = 1;  // no stream named
  EXPECT_NE(testutil::error_of([&] { channel_rtc(cfg); }).find("extra stream needs n_extra"), std::string::npos);
  cfg.extra_stream = "wfs";
  EXPECT_NE(testutil::error_of([&] { channel_rtc(cfg); }).find("a stream of its own"), std::string::npos);
  cfg.extra_stream = "acc";
  cfg.filter.assign(2 * 2 * 2, 0.f);  // (n_target, order*n_wfs): the extra input left out
  EXPECT_NE(testutil::error_of([&] { channel_rtc(cfg); }).find("order*(n_wfs + n_extra)"), std::string::npos);
  cfg.filter.clear();
  cfg.fallback_filter.assign(2 * 3 * 2, 0.f);
  EXPECT_NE(testutil::error_of([&] { channel_rtc(cfg); }).find("fallback_filter must be"), std::string::npos);
  cfg.fallback_filter.clear();
  cfg.extra_stale_frames = 0;
  EXPECT_NE(testutil::error_of([&] { channel_rtc(cfg); }).find("extra_stale_frames"), std::string::npos);
  cfg.extra_stale_frames = 3;
  // A configured extra stream needs its source, of n_extra values per reading.
  const auto with_extra = [&](std::unique_ptr<FrameSource> extra) {
    Rtc r(cfg, std::make_unique<MemorySource>(2u), std::make_unique<MemorySink>(2u),
          std::make_unique<MemorySink>(telemetry_n(cfg)), std::move(extra));
  };
  EXPECT_NE(testutil::error_of([&] { with_extra(nullptr); }).find("n_extra values per reading"),
            std::string::npos);
  EXPECT_NE(testutil::error_of([&] { with_extra(std::make_unique<MemorySource>(2u)); }).find("n_extra values"),
            std::string::npos);
  EXPECT_EQ(testutil::error_of([&] { with_extra(std::make_unique<MemorySource>(1u)); }), "");
}

namespace {
struct MxcsrSource final : FrameSource {
  std::atomic<unsigned> mxcsr{0};
  std::uint32_t n() const noexcept override { return 1; }
  std::uint64_t frame_counter() const noexcept override { return 0; }
  ShmStatus wait_next(std::uint64_t, std::chrono::nanoseconds, std::uint64_t*, WaitMode) noexcept override {
#if defined(__x86_64__) || defined(__i386__)
    mxcsr.store(_mm_getcsr() | 1u);  // bit 0 marks "called"
#endif
    std::this_thread::sleep_for(1ms);
    return ShmStatus::timeout;
  }
  ShmStatus read_latest(float*, std::size_t, FrameMeta*) noexcept override { return ShmStatus::no_frame; }
};
}  // namespace

// The real-time thread runs with denormals flushed to zero.
TEST(RtcThread, RunsWithFtzAndDaz) {
#if !(defined(__x86_64__) || defined(__i386__))
  GTEST_SKIP() << "MXCSR is x86";
#else
  Loop loop("ftz");
  RtcConfig cfg = base_config(loop.name, 1, 1);
  auto src = std::make_unique<MxcsrSource>();
  MxcsrSource* s = src.get();
  Rtc rtc(cfg, std::move(src), std::make_unique<MemorySink>(1), std::make_unique<MemorySink>(2));
  std::atomic<bool> stop{false};
  std::thread rt([&] {
    EXPECT_EQ(_mm_getcsr() & 0x8040u, 0u) << "a new thread starts without FTZ/DAZ: the check below could fail";
    rtc.run(stop);
  });
  while (s->mxcsr.load() == 0) std::this_thread::sleep_for(1ms);
  stop.store(true);
  rt.join();
  EXPECT_EQ(s->mxcsr.load() & 0x8040u, 0x8040u);
#endif
}

// Another process rewrites every layout field of the WFS header while the
// loop runs: the daemon survives, counts the errors, and every command it
// wrote is within the clip.
TEST(RtcHostile, WfsHeaderRewrittenWhileRunning) {
  Loop loop("hostile");
  constexpr int n = 8;
  auto wfs = ShmWriter::create(loop.name, "wfs", n, 16);
  RtcConfig cfg = base_config(loop.name, n, 2);
  cfg.clip = 5.f;
  cfg.wait = WaitMode::futex;
  Rtc rtc(cfg);
  auto dm = ShmReader::open(loop.name, "dm", n);
  std::atomic<bool> stop{false};
  std::thread rt([&] { rtc.run(stop); });
  std::vector<float> s(n);
  std::mt19937 rng(1);
  std::normal_distribution<float> nd(0.f, 10.f);
  const auto write_for = [&](std::chrono::milliseconds d) {
    const auto end = std::chrono::steady_clock::now() + d;
    while (std::chrono::steady_clock::now() < end) {
      for (auto& x : s) x = nd(rng);
      wfs.write(s.data(), n);
      std::this_thread::sleep_for(1ms);
    }
  };
  write_for(50ms);
  const std::string name = shm_name(loop.name, "wfs");
  struct Field {
    std::size_t offset, bytes;
  };
  const Field fields[] = {{offsetof(ShmHeader, magic), 8},        {offsetof(ShmHeader, version), 4},
                          {offsetof(ShmHeader, header_size), 4},  {offsetof(ShmHeader, elem_type), 4},
                          {offsetof(ShmHeader, n), 4},            {offsetof(ShmHeader, slots), 4},
                          {offsetof(ShmHeader, slot_stride), 8},  {offsetof(ShmHeader, payload_offset), 8},
                          {offsetof(ShmHeader, total_size), 8}};
  std::uint64_t errors = 0;
  for (const Field& fld : fields) {
    for (std::uint64_t value : {std::uint64_t(0), std::uint64_t(65536), ~std::uint64_t(0)}) {
      testutil::HoldingChild adversary([&](const std::function<void()>& ready) {
        testutil::RawMap raw(name);
        std::memcpy(raw.base() + fld.offset, &value, fld.bytes);
        ready();
      });
      write_for(30ms);
      // The plant notices nothing (it writes with its private layout); put the
      // header back as the plant would by re-creating its stream.
      testutil::RawMap raw(name);
      auto* h = raw.at<ShmHeader>(0);
      h->magic = kShmMagic, h->version = kShmVersion, h->header_size = sizeof(ShmHeader);
      h->elem_type = 1, h->n = n, h->slots = 16, h->slot_stride = shm_slot_stride(n);
      h->payload_offset = 128, h->total_size = shm_total_size(n, 16);
      EXPECT_GT(rtc.wfs_errors(), errors) << "offset " << fld.offset << " value " << value;
      errors = rtc.wfs_errors();
    }
  }
  // The daemon re-opens the repaired stream after a second without frames.
  const std::uint64_t frames_before = rtc.frames();
  write_for(1500ms);
  EXPECT_GT(rtc.frames(), frames_before) << "the loop resumed on the repaired stream";
  stop.store(true);
  rt.join();
  std::vector<float> cmd(n);
  FrameMeta m;
  for (std::uint64_t k = dm.frame_counter() > 63 ? dm.frame_counter() - 63 : 1; k <= dm.frame_counter(); ++k) {
    if (dm.read_frame(k, cmd.data(), n, &m) != ShmStatus::ok) continue;
    for (float v : cmd) EXPECT_LE(std::fabs(v), 5.f);
  }
}

// A second daemon on the same loop is refused, naming the first.
TEST(RtcHostile, SecondDaemonOnTheLoopIsRefused) {
  Loop loop("two");
  auto wfs = ShmWriter::create(loop.name, "wfs", 4, 16);
  RtcConfig cfg = base_config(loop.name, 4, 2);
  testutil::HoldingChild first([&](const std::function<void()>& ready) {
    Rtc rtc(cfg);
    ready();
  });
  try {
    Rtc second(cfg);
    ADD_FAILURE() << "a second Rtc started on the loop";
  } catch (const ShmBusyError& e) {
    EXPECT_NE(std::string(e.what()).find("another writer holds it (pid"), std::string::npos) << e.what();
  }
}

// A WFS stream of another element type is refused at open, with the reason.
TEST(RtcHostile, WfsOfAnotherElementTypeIsRefused) {
  Loop loop("f64");
  auto wfs = ShmWriter::create(loop.name, "wfs", 4, 16, ElemType::float64);
  RtcConfig cfg = base_config(loop.name, 4, 2);
  const std::string why = testutil::error_of([&] { Rtc rtc(cfg); });
  EXPECT_NE(why.find("element type float64, expected float32"), std::string::npos) << why;
}

// Sizes from a configuration are checked, not wrapped.
TEST(RtcConfigChecks, HugeSizesAreRefused) {
  Loop loop("huge");
  for (auto [n, order] : {std::pair<int, int>{1 << 25, 1}, {1 << 16, 1 << 16}, {46341, 1 << 20}}) {
    RtcConfig cfg = base_config(loop.name, n, order);
    const std::string why = testutil::error_of([&] { Rtc rtc(cfg, nullptr, nullptr, nullptr); });
    EXPECT_NE(why.find("rtc config"), std::string::npos) << n << " " << order << ": " << why;
  }
}

// The DM saturates at a stroke below the daemon's clip. Told the stroke, the
// daemon limits its commands there: POL is exact on every frame, saturated
// frames are flagged (not to be learned from), nothing exceeds the stroke.
// Not told, POL takes the commands for applied and the integrator winds up.
TEST(RtcSaturation, KnownStrokeNoWindup) {
  Loop loop("stroke"), loop_unknown("strokeunknown");
  constexpr float stroke = 60.f;  // the phase reaches 115
  Bench b(loop.name, 3, RtcConfig::Clock::stream, {}, DmModel{2.0, 2.0, false, 1, stroke, stroke});
  for (int k = 0; k < 200; ++k) {
    b.step();
    b.expect_pol_is_phi(b.t - 1, "stroke known");
    for (float v : b.dm->written.back().values) ASSERT_LE(std::abs(v), stroke);
  }
  EXPECT_GT(b.rtc->saturated(), 20u);
  std::uint64_t flagged = 0;
  for (const auto& w : b.tel->written) flagged += (w.flags & frame_saturated) != 0;
  EXPECT_EQ(flagged, b.rtc->saturated());
  EXPECT_TRUE(frame_saturated & kFrameInvalid);
  EXPECT_EQ(b.rtc->clipped(), 0u);  // the safety clip was never reached

  Bench u(loop_unknown.name, 3, RtcConfig::Clock::stream, {}, DmModel{2.0, 2.0, false, 1, stroke, 0.f});
  float worst = 0.f;
  for (int k = 0; k < 200; ++k) {
    u.step();
    for (float v : u.dm->written.back().values) worst = std::max(worst, std::abs(v));
  }
  EXPECT_GT(worst, 180.f) << "without the stroke, POL overstates the phase and the commands run away";
  EXPECT_EQ(u.rtc->saturated(), 0u);
}

// A stroke equal to the clip (what a user who knew the stroke set before):
// every limited frame is both clipped and saturated, so the trainer skips it.
TEST(RtcSaturation, StrokeEqualToTheClipFlagsBoth) {
  Loop loop("strokeclip");
  constexpr float stroke = 60.f;
  DmModel m{2.0, 2.0, false, 1, stroke, stroke};
  m.clip = stroke;
  Bench b(loop.name, 3, RtcConfig::Clock::stream, {}, m);
  for (int k = 0; k < 200; ++k) b.step(), b.expect_pol_is_phi(b.t - 1, "stroke = clip");
  EXPECT_GT(b.rtc->saturated(), 20u);
  EXPECT_EQ(b.rtc->clipped(), b.rtc->saturated());
  for (const auto& w : b.tel->written)
    EXPECT_EQ(bool(w.flags & frame_clipped), bool(w.flags & frame_saturated));
}

// The watchdog. The DM is half as strong as the IM says: the integrator is
// stable, 3 I diverges (POL feeds back (1 - 0.5) 0.7 x 3 = 1.05 every two
// frames). 3500 frames on the integrator, then 3 I from the filter channel:
// the watchdog returns to the identity within a few hundred frames and the
// residual stays bounded; without it the residual grows without bound.
TEST(RtcWatchdog, DivergingFilterRevertsToTheIdentity) {
  struct Case {
    const char* name;
    double factor;
    float gain;       // of the filter published: 0.8 (stable, not the integrator) or 3 (diverges)
    double delay;     // the DM's true delay (the daemon's pol_delay is 2)
    float dm_gain;    // the DM's true response relative to the IM
  };
  // A gain error (the DM half as strong as the IM), and a delay error (true delay 2.4: the
  // integrator is stable, closed-loop radius 0.92; 3 I has a pole near z = -1.43).
  for (const Case c : {Case{"wdstable", 3.0, 0.8f, 2.0, 0.5f}, Case{"wdon", 3.0, 3.f, 2.0, 0.5f},
                       Case{"wdoff", 0.0, 3.f, 2.0, 0.5f}, Case{"wddelay", 3.0, 3.f, 2.4, 1.f},
                       Case{"wddelayoff", 0.0, 3.f, 2.4, 1.f}}) {
    Loop loop(c.name);
    DmModel weak{c.delay, 2.0, false, 1, 0.f, 0.f, c.dm_gain, c.factor};
    Bench b(loop.name, 2, RtcConfig::Clock::stream, {}, weak);
    auto pub = FilterPublisher::open(loop.name, Bench::n, Bench::n, 2);
    for (int k = 0; k < 3500; ++k) b.step();
    auto f = identity_filter(Bench::n, 2, c.gain);
    pub.publish(f.data(), f.size(), 2.0, 2.0);
    b.rtc->helper_tick();
    float worst = 0.f;
    int reverted_at = -1;
    for (int k = 0; k < 1500; ++k) {
      b.step(k >= 700 && k < 705);  // 5 frames lost: a history reset (order 2), not a divergence
      if (k % 5 == 0) b.rtc->helper_tick();  // the helper thread's polls
      if (reverted_at < 0 && b.rtc->watchdog_reverts() > 0) reverted_at = k;
      for (float v : b.wfs_frame(b.t)) worst = std::max(worst, std::abs(v));
    }
    if (c.gain < 1.f) {  // a filter that does not diverge is left alone, reset and all
      EXPECT_EQ(b.rtc->watchdog_reverts(), 0u) << c.name;
      EXPECT_EQ(b.rtc->generation(), 1u);
    } else if (c.factor > 0) {
      EXPECT_EQ(b.rtc->watchdog_reverts(), 1u) << c.name;
      EXPECT_GT(reverted_at, 0) << c.name;
      EXPECT_LT(reverted_at, 400) << c.name;
      EXPECT_EQ(b.rtc->generation(), 0u);  // the identity
      EXPECT_LT(worst, 3000.f) << "bounded after the revert";
    } else {
      EXPECT_EQ(b.rtc->watchdog_reverts(), 0u);
      EXPECT_GT(worst, 1e6f) << c.name << ": without the watchdog the loop diverges";
    }
  }
}

// The identification probe: +-probe_rms on every actuator, a function of the
// frame number, added before the limits and recorded after the command in
// telemetry. POL uses the command sent, so the probe never reaches it: POL is
// still the phase, exactly, and the integrator's command is POL/g + probe.
TEST(RtcProbe, AddedRecordedAndKeptOutOfPol) {
  Loop loop("probe");
  DmModel m;
  m.probe_rms = 0.5f;
  Bench b(loop.name, 3, RtcConfig::Clock::stream, {}, m);
  ASSERT_EQ(b.tel->n(), 3u * Bench::n);
  double sum = 0;
  int count = 0;
  for (int k = 0; k < 300; ++k) {
    b.step();
    b.expect_pol_is_phi(b.t - 1, "with the probe");
    const auto& rec = b.tel->written.back();
    const auto& cmd = b.dm->written.back().values;
    for (int i = 0; i < Bench::n; ++i) {
      const float p = rec.values[std::size_t(2 * Bench::n + i)];
      EXPECT_EQ(p, probe_value(1, rec.tag, std::uint64_t(i), 0.5f));
      EXPECT_EQ(std::abs(p), 0.5f);
      EXPECT_EQ(cmd[std::size_t(i)], rec.values[std::size_t(Bench::n + i)]);
      // The integrator: command = CM . POL + probe, CM = I (the bench's IM is 0.7 I).
      EXPECT_NEAR(cmd[std::size_t(i)], rec.values[std::size_t(i)] + p, 1e-3f);
      sum += p, ++count;
    }
  }
  EXPECT_LT(std::abs(sum / count), 0.1);  // balanced: 1800 values of +-0.5
  RtcConfig bad = base_config(loop.name, 4, 2);
  bad.clip = 1.f;
  bad.probe_rms = 1.f;
  EXPECT_THROW(Rtc r(bad), std::invalid_argument);
  bad.probe_rms = -0.1f;
  EXPECT_THROW(Rtc r(bad), std::invalid_argument);
  bad.probe_rms = NAN;
  EXPECT_THROW(Rtc r(bad), std::invalid_argument);
}
