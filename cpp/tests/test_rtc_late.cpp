// Lateness on either side of the daemon.
// - The DM acknowledgement (dm_ack): commands that reach the DM too late and
//   are never applied, a wrong integer delay, and acknowledgements that name
//   no known command. POL must stay the open-loop phase exactly wherever the
//   acknowledgement is known, and be flagged where it is not.
// - Catch-up (catch_up_frames): a daemon that wakes with frames waiting
//   answers the ones whose answers can still be applied, in order.
#include <gtest/gtest.h>

#include <chrono>
#include <cstdint>
#include <random>
#include <stdexcept>
#include <vector>

#include "aopredict/command_history.hpp"
#include "aopredict/rtc.hpp"
#include "rtc_test_util.hpp"

using namespace aopredict;
using namespace std::chrono_literals;
using rtctest::Bench;
using rtctest::DmModel;
using rtctest::Loop;

namespace {

// 300 steps, a fifth of the answers late (never applied) and a few frames
// lost; returns the largest POL error after the first frame.
float run_with_late_commands(Bench& b, std::uint32_t seed) {
  std::mt19937 rng(seed);
  std::bernoulli_distribution late(0.2), lost(0.02);
  float worst = 0.f;
  b.step();
  for (int k = 0; k < 300; ++k) {
    const bool drop = lost(rng);
    b.step(drop, late(rng));
    if (!drop) worst = std::max(worst, b.pol_error(b.t - 1));
  }
  return worst;
}

}  // namespace

class RtcDmAck : public ::testing::TestWithParam<double> {};

// Late commands with the acknowledgement: POL is exact on every frame, for an
// integer and a fractional delay, and no frame is flagged unacked.
TEST_P(RtcDmAck, PolStaysExactWhenCommandsComeLate) {
  Loop loop("ack");
  const double delay = GetParam();
  Bench b(loop.name, 4, RtcConfig::Clock::stream, {}, DmModel{delay, delay, true});
  EXPECT_LT(run_with_late_commands(b, 7), 2e-3f);
  EXPECT_EQ(b.rtc->unacked(), 0u);
  for (const auto& w : b.tel->written) EXPECT_EQ(w.flags & frame_unacked, 0u);
  EXPECT_GT(b.rtc->missed(), 0u);  // the lost frames were there too
}

// The same bench without it: the delay model assumes every command was
// applied, and POL is off by the late commands (what dm_ack fixes).
TEST_P(RtcDmAck, WithoutItLateCommandsCorruptPol) {
  Loop loop("noack");
  const double delay = GetParam();
  Bench b(loop.name, 4, RtcConfig::Clock::stream, {}, DmModel{delay, delay, false});
  EXPECT_GT(run_with_late_commands(b, 7), 1.f);
  EXPECT_EQ(b.rtc->unacked(), 0u);  // nothing is read from aux without dm_ack
}

INSTANTIATE_TEST_SUITE_P(Delays, RtcDmAck, ::testing::Values(2.0, 1.5, 2.25),
                         [](const auto& info) { return "delay" + std::to_string(int(info.param * 100)); });

// A DM one frame slower than the configured pol_delay: the acknowledgement
// names what was applied, so POL is exact all the same (integer part only:
// the weights of a fractional delay come from pol_delay).
TEST(RtcDmAckDelay, WrongIntegerDelayIsHarmless) {
  Loop loop("ackdelay"), loop_plain("ackdelayp");
  Bench b(loop.name, 4, RtcConfig::Clock::stream, {}, DmModel{3.0, 2.0, true});
  for (int k = 0; k < 40; ++k) b.step(), b.expect_pol_is_phi(b.t - 1, "true delay 3, pol_delay 2");
  EXPECT_EQ(b.rtc->unacked(), 0u);
  Bench plain(loop_plain.name, 4, RtcConfig::Clock::stream, {}, DmModel{3.0, 2.0, false});
  float worst = 0.f;
  for (int k = 0; k < 40; ++k) plain.step(), worst = std::max(worst, plain.pol_error(plain.t - 1));
  EXPECT_GT(worst, 1.f);  // the delay model is wrong by a frame
}

// An acknowledgement that names no command sent (another daemon's, or older
// than the history), or the DM's zero after the first frames (a WFS writer
// that does not acknowledge): flagged unacked, counted, POL from the delay
// model; the next known acknowledgement is exact again.
TEST(RtcDmAckUnknown, IsFlaggedCountedAndFallsBack) {
  Loop loop("ackunknown");
  Bench b(loop.name, 4, RtcConfig::Clock::stream, {}, DmModel{2.0, 2.0, true});
  for (int k = 0; k < 30; ++k) b.step();
  EXPECT_EQ(b.rtc->unacked(), 0u);  // ack 0 at start is the DM's zero
  const std::size_t before = b.tel->written.size();
  for (std::uint64_t aux : {ack_word(987654321u, 0), ack_word(0, 0)}) {
    b.wfs->deliver(std::vector<float>(Bench::n, 1.f), b.frame_no + 1, std::uint64_t(b.t) + 1, aux);
    ++b.frame_no;
    ASSERT_TRUE(b.rtc->step(0ns));
    b.record(b.dm->written.back().values, b.dm->written.back().tag);  // applied, in time
    ++b.t;
    EXPECT_TRUE(b.last_telemetry().flags & frame_unacked) << aux;
    EXPECT_TRUE(frame_unacked & kFrameInvalid);
    for (float v : b.last_telemetry().values) EXPECT_TRUE(std::isfinite(v));
  }
  EXPECT_EQ(b.tel->written.size(), before + 2);
  EXPECT_EQ(b.rtc->unacked(), 2u);
  // The next frame names commands the daemon sent: exact again, whatever came between.
  for (int k = 0; k < 3; ++k) b.step(), b.expect_pol_is_phi(b.t - 1, "after unknown acknowledgements");
  EXPECT_EQ(b.rtc->unacked(), 2u);
}

// An acknowledgement of 0 is the DM's zero only in the first frames; with a
// sensor that never acknowledges, every later frame is flagged.
TEST(RtcDmAckUnknown, SensorThatNeverAcknowledgesIsFlagged) {
  Loop loop("acknone");
  Bench b(loop.name, 4, RtcConfig::Clock::stream, {}, DmModel{2.0, 2.0, true});
  for (int k = 0; k < 60; ++k) {
    b.wfs->deliver(Bench::phi(k), std::uint64_t(k) + 1, std::uint64_t(k) + 1, 0);
    ASSERT_TRUE(b.rtc->step(0ns));
    const bool early = k < 2 + 2 + kAckZeroFrames;
    EXPECT_EQ(bool(b.last_telemetry().flags & frame_unacked), !early) << k;
  }
  EXPECT_EQ(b.rtc->unacked(), std::uint64_t(60 - (4 + kAckZeroFrames)));
}

// The daemon woke a frame late (two frames waiting): with catch_up_frames 1
// it answers both, in order, so nothing is missed and POL stays exact.
TEST(RtcCatchUp, LateWakeAnswersBothFrames) {
  Loop loop("catchup");
  Bench b(loop.name, 4, RtcConfig::Clock::stream, {}, DmModel{2.0, 2.0, true, 1});
  for (int k = 0; k < 10; ++k) b.step();
  for (int r = 0; r < 5; ++r) {
    const std::size_t before = b.dm->written.size();
    b.step_late_wake();
    ASSERT_EQ(b.dm->written.size(), before + 2);
    EXPECT_EQ(b.dm->written[before].tag + 1, b.dm->written[before + 1].tag);
    for (std::size_t w = before; w < before + 2; ++w) EXPECT_EQ(b.tel->written[w].flags & kFrameInvalid, 0u);
    b.expect_pol_is_phi(b.t - 1, "after a late wake");
    for (int k = 0; k < 3; ++k) b.step(), b.expect_pol_is_phi(b.t - 1, "after a late wake");
  }
  EXPECT_EQ(b.rtc->missed(), 0u);
  EXPECT_EQ(b.rtc->caught_up(), 5u);
}

// catch_up_frames 0: the newest only; the older frame is missed (flagged gap,
// its POL interpolated) and the DM holds a command for a frame.
TEST(RtcCatchUp, ZeroSkipsToTheNewest) {
  Loop loop("catchup0");
  Bench b(loop.name, 4, RtcConfig::Clock::stream, {}, DmModel{2.0, 2.0, true, 0});
  for (int k = 0; k < 10; ++k) b.step();
  const std::size_t before = b.dm->written.size();
  b.step_late_wake();
  ASSERT_EQ(b.dm->written.size(), before + 1);
  EXPECT_EQ(b.dm->written[before].tag, std::uint64_t(b.t));  // the newest step's frame
  EXPECT_TRUE(b.last_telemetry().flags & frame_gap);
  b.expect_pol_is_phi(b.t - 1, "newest frame");  // the acknowledgement names what the DM held
  EXPECT_EQ(b.rtc->missed(), 1u);
  EXPECT_EQ(b.rtc->caught_up(), 0u);
}

// Three frames waiting, catch_up_frames 1: the oldest is too old to matter
// and is skipped (gap), the other two are answered in order.
TEST(RtcCatchUp, OnlyTheFramesWithinTheLimitAreCaughtUp) {
  Loop loop("catchup3");
  Bench b(loop.name, 4, RtcConfig::Clock::stream, {}, DmModel{3.0, 3.0, true, 1});
  for (int k = 0; k < 10; ++k) b.step();
  const std::size_t before = b.dm->written.size();
  b.step_late_wake(3);
  ASSERT_EQ(b.dm->written.size(), before + 2);
  EXPECT_EQ(b.dm->written[before].tag, std::uint64_t(b.t - 1));
  EXPECT_EQ(b.dm->written[before + 1].tag, std::uint64_t(b.t));
  EXPECT_TRUE(b.tel->written[before].flags & frame_gap);
  EXPECT_EQ(b.rtc->missed(), 1u);
  EXPECT_EQ(b.rtc->caught_up(), 1u);
  for (int k = 0; k < 4; ++k) b.step(), b.expect_pol_is_phi(b.t - 1, "after");
}

// Fed one frame per step while a frame behind (as an overloaded loop would
// stay): at most catch_up_frames older frames in a row, then the newest
// (skipping one), and the loop is in step again.
TEST(RtcCatchUp, NeverMoreThanTheLimitInARow) {
  Loop loop("catchuprun");
  for (int limit : {1, 2}) {
    Bench b(loop.name, 4, RtcConfig::Clock::stream, {}, DmModel{3.0, 3.0, false, limit});  // limit <= floor(3) - 1
    const std::vector<float> s(Bench::n, 1.f);
    std::uint64_t frame = 0;
    const auto put = [&] {
      ++frame;
      b.wfs->deliver(s, frame, frame);
    };
    put();
    put();  // one frame behind from here on
    for (int k = 0; k < 12; ++k) {
      ASSERT_TRUE(b.rtc->step(0ns));
      put();
    }
    ASSERT_TRUE(b.rtc->step(0ns));
    std::vector<std::uint64_t> tags, expected;
    for (const auto& w : b.dm->written) tags.push_back(w.tag);
    for (std::uint64_t f = 1; f <= frame; ++f)
      if (f != std::uint64_t(limit) + 1) expected.push_back(f);
    EXPECT_EQ(tags, expected) << "catch_up_frames " << limit;
    EXPECT_EQ(b.rtc->caught_up(), std::uint64_t(limit));
    EXPECT_EQ(b.rtc->missed(), 1u);
  }
}

// pol_delay below 2: an older frame's answer is fixed before the daemon can
// send it, so no frame is caught up, whatever catch_up_frames says.
TEST(RtcCatchUp, NoneBelowTwoFramesOfDelay) {
  Loop loop("catchup15");
  Bench b(loop.name, 4, RtcConfig::Clock::stream, {}, DmModel{2.0, 1.5, false, 4});
  for (int k = 0; k < 6; ++k) b.step();
  const std::size_t before = b.dm->written.size();
  b.step_late_wake();
  EXPECT_EQ(b.dm->written.size(), before + 1);
  EXPECT_EQ(b.rtc->caught_up(), 0u);
  EXPECT_EQ(b.rtc->missed(), 1u);
}

// A frame that waited is timed from its writing, but a stamp that is not
// plausible (another process rewrote it) is ignored: latencies stay sane,
// and the stall clock follows the daemon's own time.
TEST(RtcCatchUp, ImplausibleFrameStampIsIgnored) {
  Loop loop("stamp");
  Bench b(loop.name, 4, RtcConfig::Clock::stream, {}, DmModel{2.0, 2.0, false, 1});
  for (int k = 0; k < 6; ++k) b.step();
  b.wfs->deliver(b.wfs_frame(b.t), std::uint64_t(b.t) + 1, std::uint64_t(b.t) + 1);
  b.wfs->meta.time_ns = 1;  // the slot's stamp rewritten: 1 ns after boot
  ASSERT_TRUE(b.rtc->step(0ns));
  EXPECT_GT(b.dm->written.back().values.size(), 0u);
  b.rtc->helper_tick();  // status: the latency of that frame is the daemon's own
  auto status = ShmReader::open(loop.name, "status", kStatusFields);
  double v[kStatusFields];
  FrameMeta meta;
  ASSERT_EQ(status.read_latest(v, kStatusFields, &meta), ShmStatus::ok);
  EXPECT_LT(v[st_max_us], 1e5);
  // A NaN frame right after it is a bad frame, not a stall.
  b.wfs->deliver(std::vector<float>(Bench::n, NAN), std::uint64_t(b.t) + 2, std::uint64_t(b.t) + 2);
  ASSERT_TRUE(b.rtc->step(0ns));
  EXPECT_FALSE(b.rtc->stalled());
  EXPECT_EQ(b.rtc->bad(), 1u);
}

// The acknowledgement carries 32 bits of a 64-bit tag: the newest command
// with those bits is found, across the 2^32 wrap, and nothing older than the
// history.
TEST(CommandHistory, FindsByTheLow32BitsAcrossTheWrap) {
  CommandHistory h(2, 4);
  const std::uint64_t base = (std::uint64_t(1) << 32) - 2;
  for (std::uint64_t k = 0; k < 6; ++k) {
    const float v[2] = {float(k), -float(k)};
    h.record(base + k, v);
  }
  for (std::uint64_t k = 2; k < 6; ++k) {
    const float* u = h.find(std::uint32_t(base + k));
    ASSERT_NE(u, nullptr) << k;
    EXPECT_EQ(u[0], float(k));
  }
  EXPECT_EQ(h.find(std::uint32_t(base)), nullptr);  // older than the 4 kept
  EXPECT_NE(h.find(0u), nullptr);                  // tag 2^32: low bits 0
  const float z[2] = {9, 9};
  h.record(base + 5, z);  // the same tag as the newest: replaced, nothing pushed out
  EXPECT_EQ(h.find(std::uint32_t(base + 5))[0], 9.f);
  EXPECT_NE(h.find(std::uint32_t(base + 2)), nullptr);
  EXPECT_THROW(CommandHistory(0, 4), std::invalid_argument);
}

// dm_ack with the sensor's own frame clock (what the demo runs).
TEST(RtcDmAckTagClock, PolStaysExactWhenCommandsComeLate) {
  Loop loop("acktag");
  Bench b(loop.name, 4, RtcConfig::Clock::tag, {}, DmModel{2.0, 2.0, true});
  EXPECT_LT(run_with_late_commands(b, 9), 2e-3f);
  EXPECT_EQ(b.rtc->unacked(), 0u);
  EXPECT_GT(b.rtc->missed(), 0u);
}
