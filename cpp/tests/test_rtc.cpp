// The Rtc engine in-process on real shm segments (one unique loop per test):
// POL + integrator against an emulated plant, predictor/CM wiring against a
// naive reference, command clipping, bad WFS frames and bad filters, a filter
// torture test (no mixed filter is ever used), the status stream; and the
// strict .npy reader.
#include <gtest/gtest.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <functional>
#include <limits>
#include <map>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "aopredict/filter_channel.hpp"
#include "aopredict/npy.hpp"
#include "aopredict/rtc.hpp"
#include "rtc_test_util.hpp"
#include "test_util.hpp"
#include "aopredict/shm_stream.hpp"

using namespace aopredict;
using namespace std::chrono_literals;
using testutil::error_of;
using rtctest::Loop;
using rtctest::base_config;
using rtctest::identity_filter;

#if defined(__SANITIZE_ADDRESS__)
#define AOPREDICT_TEST_ASAN 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer)
#define AOPREDICT_TEST_ASAN 1
#endif
#endif

namespace {

// Write one WFS frame and handle it.
void feed(ShmWriter& wfs, Rtc& rtc, const std::vector<float>& s, std::uint64_t tag = 0) {
  ASSERT_EQ(wfs.write(s.data(), s.size(), tag), ShmStatus::ok);
  ASSERT_TRUE(rtc.step(1s));
}

// Run the helper thread in short bursts until cond() holds (rejects() and
// friends are read only while the helper is stopped).
bool helper_until(Rtc& rtc, const std::function<bool()>& cond) {
  const auto deadline = std::chrono::steady_clock::now() + 5s;
  while (std::chrono::steady_clock::now() < deadline) {
    rtc.start_helper();
    std::this_thread::sleep_for(5ms);
    rtc.stop_helper();
    if (cond()) return true;
  }
  return false;
}

// With the helper running: feed frames until the generation in use is `gen`.
bool step_until_generation(ShmWriter& wfs, Rtc& rtc, const std::vector<float>& s, std::uint64_t gen) {
  const auto deadline = std::chrono::steady_clock::now() + 5s;
  while (std::chrono::steady_clock::now() < deadline) {
    if (wfs.write(s.data(), s.size()) != ShmStatus::ok || !rtc.step(1s)) return false;
    if (rtc.generation() == gen) return true;
    std::this_thread::sleep_for(50us);
  }
  return false;
}

}  // namespace

// Identity IM/CM/filter, pol_delay 2, plant r(t) = phi(t) - u(t-2): the POL
// recovers phi(t), the integrator commands it, and the metadata is right.
TEST(Rtc, IntegratorPolRecoversTheOpenLoopPhase) {
  Loop loop("integ");
  constexpr int n = 6, order = 3, kFrames = 60;
  auto wfs = ShmWriter::create(loop.name, "wfs", n, 64);
  RtcConfig cfg = base_config(loop.name, n, order);
  cfg.pol_delay = 2.0;
  cfg.clip = 1e6f;
  Rtc rtc(cfg);
  auto dm = ShmReader::open(loop.name, "dm", n);
  auto tel = ShmReader::open(loop.name, "telemetry", 2 * n);

  std::map<std::uint64_t, std::vector<float>> u;  // command answering WFS frame t
  const auto phi = [](int t, int i) { return float(50.0 * std::sin(0.37 * t + 1.3 * i) + 3.0 * i); };
  std::vector<float> s(n), cmd(n), rec(2 * n);
  for (int t = 1; t <= kFrames; ++t) {
    for (int i = 0; i < n; ++i) s[i] = phi(t, i) - (t > 2 ? u[t - 2][i] : 0.f);
    const std::uint64_t before = monotonic_ns();
    feed(wfs, rtc, s, 1000 + t);  // the plant's own tag differs from the stream's frame number
    FrameMeta dm_meta, tel_meta;
    ASSERT_EQ(dm.read_latest(cmd.data(), n, &dm_meta), ShmStatus::ok);
    ASSERT_EQ(tel.read_latest(rec.data(), 2 * n, &tel_meta), ShmStatus::ok);
    u[t] = cmd;

    EXPECT_EQ(dm_meta.frame, std::uint64_t(t));
    EXPECT_EQ(dm_meta.tag, std::uint64_t(t)) << "tag = WFS frame number answered";
    EXPECT_EQ(dm_meta.aux, 0u) << "aux = generation";
    EXPECT_LE(before, dm_meta.source_ns);
    EXPECT_LE(dm_meta.source_ns, dm_meta.time_ns);
    EXPECT_EQ(tel_meta.frame, std::uint64_t(t));
    EXPECT_EQ(tel_meta.tag, std::uint64_t(t));
    EXPECT_EQ(tel_meta.aux, 0u);
    EXPECT_EQ(tel_meta.source_ns, dm_meta.source_ns);
    EXPECT_LE(tel_meta.source_ns, tel_meta.time_ns);
    EXPECT_LE(dm_meta.time_ns, tel_meta.time_ns);
    for (int i = 0; i < n; ++i) {
      const float p = phi(t, i);
      EXPECT_NEAR(rec[i], p, 1e-5f * (std::fabs(p) + 1.f)) << "POL t=" << t << " i=" << i;
      // Identity filter (before and after `order` frames): prediction = POL; CM = I.
      EXPECT_EQ(cmd[i], rec[i]) << "command = prediction, t=" << t << " i=" << i;
      EXPECT_EQ(rec[n + i], cmd[i]) << "telemetry [POL | command], t=" << t;
    }
  }
  EXPECT_EQ(rtc.frames(), std::uint64_t(kFrames));
  EXPECT_EQ(rtc.missed(), 0u);
  EXPECT_EQ(rtc.bad(), 0u);
  EXPECT_EQ(rtc.clipped(), 0u);
  EXPECT_FALSE(rtc.step(1ms)) << "no new WFS frame";
}

// n_act != n_wfs, random IM, CM and filter: POL still recovers phi and the
// command is CM . (F . h(t)), h(t) the POL history (the integrator before order frames).
namespace {

// The daemon against a naive reference: POL through a random IM, a random filter
// predicting k values (k < n: a filter of targets), a random CM (a, k).
void reference_loop(const char* name, int k) {
  Loop loop(name);
  constexpr int n = 5, a = 4, order = 3, kFrames = 40;
  std::mt19937 rng(7);
  std::normal_distribution<float> nd(0.f, 1.f);
  const auto rnd = [&](std::size_t k, float scale) {
    std::vector<float> v(k);
    for (auto& x : v) x = scale * nd(rng);
    return v;
  };
  auto wfs = ShmWriter::create(loop.name, "wfs", n, 64);
  RtcConfig cfg = base_config(loop.name, n, order);
  cfg.n_act = a;
  cfg.n_target = k;
  cfg.pol_delay = 2.0;
  cfg.clip = 1e6f;
  cfg.im = rnd(n * a, 1.f);
  cfg.cm = rnd(std::size_t(a) * k, 0.5f);
  cfg.filter = rnd(std::size_t(k) * n * order, 0.3f);
  const RtcConfig keep = cfg;
  Rtc rtc(cfg);
  auto dm = ShmReader::open(loop.name, "dm", a);
  auto tel = ShmReader::open(loop.name, "telemetry", n + a);

  std::map<int, std::vector<float>> u, w;
  std::vector<float> s(n), cmd(a), rec(n + a);
  for (int t = 1; t <= kFrames; ++t) {
    std::vector<float> phi = rnd(n, 10.f);
    for (int i = 0; i < n; ++i) {
      double applied = 0;
      if (t > 2)
        for (int j = 0; j < a; ++j) applied += double(keep.im[i * a + j]) * u[t - 2][j];
      s[i] = float(phi[i] - applied);
    }
    feed(wfs, rtc, s, t);
    FrameMeta meta;
    ASSERT_EQ(dm.read_latest(cmd.data(), a, &meta), ShmStatus::ok);
    ASSERT_EQ(tel.read_latest(rec.data(), n + a, &meta), ShmStatus::ok);
    u[t] = cmd;
    w[t].assign(rec.begin(), rec.begin() + n);
    for (int i = 0; i < n; ++i) EXPECT_NEAR(rec[i], phi[i], 1e-4f * (std::fabs(phi[i]) + 1.f)) << "POL t=" << t;

    std::vector<double> pred(k, 0.0);
    for (int i = 0; i < k; ++i) {
      if (t < order) {
        pred[i] = w[t][i];
      } else {
        for (int k = 0; k < order; ++k)
          for (int j = 0; j < n; ++j)
            pred[i] += double(keep.filter[std::size_t(i) * n * order + k * n + j]) * w[t - k][j];
      }
    }
    for (int i = 0; i < a; ++i) {
      double e = 0;
      for (int j = 0; j < k; ++j) e += double(keep.cm[i * k + j]) * pred[j];
      EXPECT_NEAR(cmd[i], e, 1e-4 * (std::fabs(e) + 1.0)) << "command t=" << t << " i=" << i;
      EXPECT_EQ(rec[n + i], cmd[i]);
    }
  }
}

}  // namespace

TEST(Rtc, PredictorAndControlMatrixMatchANaiveReference) { reference_loop("ref", 5); }

// A filter of targets (fit's targets, docs/rtc.md): 3 predicted values from 5 POL values,
// the CM (a, 3); before the history is full, POL values 0..2 (the integrator in target space).
TEST(Rtc, FilterOfFewerTargetsMatchesTheReference) { reference_loop("reftg", 3); }

TEST(Rtc, TargetSpaceShapesAreChecked) {
  Loop loop("tgbad");
  auto wfs = ShmWriter::create(loop.name, "wfs", 5, 64);
  RtcConfig cfg = base_config(loop.name, 5, 2);
  cfg.n_target = 6;
  EXPECT_NE(error_of([&] { Rtc r(cfg); }).find("n_target must be 1..n_wfs"), std::string::npos);
  cfg.n_target = 3;  // without a CM the DM must have n_target actuators
  EXPECT_NE(error_of([&] { Rtc r(cfg); }).find("n_act must equal n_target"), std::string::npos);
  cfg.n_act = 3;
  cfg.im.assign(5 * 3, 0.f);
  cfg.filter.assign(5 * 5 * 2, 0.f);  // (n_wfs, ...): not (n_target, ...)
  EXPECT_NE(error_of([&] { Rtc r(cfg); }).find("filter must be (n_target, order*(n_wfs + n_extra))"), std::string::npos);
  cfg.filter.clear();
  cfg.cm.assign(3 * 5, 0.f);
  EXPECT_NE(error_of([&] { Rtc r(cfg); }).find("control matrix must be (n_act, n_target)"), std::string::npos);
}

// A filter with huge gains: every command is within the clip, some reach it.
TEST(Rtc, ClipBoundsEveryCommand) {
  Loop loop("clip");
  constexpr int n = 4, order = 2;
  constexpr float kClip = 3.f;
  auto wfs = ShmWriter::create(loop.name, "wfs", n, 64);
  RtcConfig cfg = base_config(loop.name, n, order);
  cfg.clip = kClip;
  Rtc rtc(cfg);
  auto dm = ShmReader::open(loop.name, "dm", n);
  auto pub = FilterPublisher::open(loop.name, n, n, order);
  auto status = ShmReader::open(loop.name, "status", kStatusFields);

  std::mt19937 rng(3);
  std::normal_distribution<float> nd(0.f, 1.f);
  std::vector<float> s(n), cmd(n);
  const auto next = [&] {
    for (auto& x : s) x = 0.5f * nd(rng);
  };
  for (int t = 0; t < 5; ++t) next(), feed(wfs, rtc, s);
  EXPECT_EQ(rtc.clipped(), 0u);

  std::vector<float> f(std::size_t(n) * n * order);
  for (std::size_t k = 0; k < f.size(); ++k) f[k] = (k % 3 == 0) ? -1e6f : 1e6f;
  ASSERT_EQ(pub.publish(f.data(), f.size(), 2.0, 2.0), 1u);
  rtc.start_helper();
  ASSERT_TRUE(step_until_generation(wfs, rtc, s, 1));
  int at_clip = 0;
  for (int t = 0; t < 100; ++t) {
    next();
    feed(wfs, rtc, s);
    FrameMeta meta;
    ASSERT_EQ(dm.read_latest(cmd.data(), n, &meta), ShmStatus::ok);
    EXPECT_EQ(meta.aux, 1u);
    for (float v : cmd) {
      ASSERT_TRUE(std::isfinite(v));
      EXPECT_LE(std::fabs(v), kClip);
      if (std::fabs(v) == kClip) ++at_clip;
    }
  }
  rtc.stop_helper();  // publishes the status
  EXPECT_GT(at_clip, 0);
  EXPECT_GE(rtc.clipped(), 100u);
  double st[kStatusFields];
  FrameMeta meta;
  ASSERT_EQ(status.read_latest(st, kStatusFields, &meta), ShmStatus::ok);
  EXPECT_GT(st[st_clipped], 0.0);
  EXPECT_EQ(st[st_clipped], double(rtc.clipped()));
}

// NaN/Inf WFS frames are counted and replaced by the last good frame; a NaN
// filter and a filter with a wrong CRC are refused; a WFS stream of another
// shape is refused by the constructor.
TEST(Rtc, BadFramesAndBadFiltersAreRefused) {
  Loop loop("bad");
  constexpr int n = 4, order = 2;
  auto wfs = ShmWriter::create(loop.name, "wfs", n, 64);
  RtcConfig cfg = base_config(loop.name, n, order);
  cfg.im.assign(n * n, 0.f);  // POL = s: the command is the (last good) frame itself
  Rtc rtc(cfg);
  auto dm = ShmReader::open(loop.name, "dm", n);
  auto tel = ShmReader::open(loop.name, "telemetry", 2 * n);
  std::vector<float> cmd(n), rec(2 * n);
  const auto dm_now = [&] {
    FrameMeta meta;
    EXPECT_EQ(dm.read_latest(cmd.data(), n, &meta), ShmStatus::ok);
    return cmd;
  };

  const std::vector<float> g1 = {1.5f, -2.f, 3.25f, 0.f}, g2 = {-4.f, 5.f, 0.5f, 7.f};
  feed(wfs, rtc, g1);
  feed(wfs, rtc, g1);
  EXPECT_EQ(dm_now(), g1);
  const float nan = std::numeric_limits<float>::quiet_NaN(), inf = std::numeric_limits<float>::infinity();
  const std::vector<std::vector<float>> bad_frames = {
      {nan, nan, nan, nan}, {1.f, inf, 1.f, 1.f}, {-inf, 0.f, 0.f, 0.f}, {0.f, 0.f, 0.f, nan}};
  for (const auto& b : bad_frames) {
    feed(wfs, rtc, b);
    EXPECT_EQ(dm_now(), g1) << "bad frame: the output of the last good frame";
    FrameMeta meta;
    ASSERT_EQ(tel.read_latest(rec.data(), 2 * n, &meta), ShmStatus::ok);
    for (int i = 0; i < 2 * n; ++i) EXPECT_TRUE(std::isfinite(rec[i]));
    for (int i = 0; i < n; ++i) EXPECT_EQ(rec[i], g1[i]) << "POL of the last good frame";
  }
  EXPECT_EQ(rtc.bad(), bad_frames.size());
  feed(wfs, rtc, g2);
  EXPECT_EQ(dm_now(), g2);
  EXPECT_EQ(rtc.bad(), bad_frames.size());

  // A NaN filter (generation 1).
  auto pub = FilterPublisher::open(loop.name, n, n, order);
  auto f = identity_filter(n, order, 2.f);
  f[5] = nan;
  ASSERT_EQ(pub.publish(f.data(), f.size(), 2.0, 2.0), 1u);
  ASSERT_TRUE(helper_until(rtc, [&] { return rtc.rejects() >= 1; }));
  EXPECT_EQ(rtc.rejects(), 1u);
  for (int t = 0; t < 3; ++t) feed(wfs, rtc, g2);
  EXPECT_EQ(rtc.generation(), 0u);
  EXPECT_EQ(rtc.swaps(), 0u);
  EXPECT_EQ(dm_now(), g2);

  // A finite filter whose payload no longer matches its CRC (generation 2):
  // corrupt the published slot through a second mapping before the helper looks.
  f = identity_filter(n, order, 2.f);
  ASSERT_EQ(pub.publish(f.data(), f.size(), 2.0, 2.0), 2u);
  {
    testutil::RawMap map(shm_name(loop.name, "filter"));
    auto* h = map.at<FilterHeader>(0);
    const std::uint64_t word = h->published.load();
    ASSERT_EQ(word >> 1, 2u);
    auto* slot = reinterpret_cast<FilterSlot*>(static_cast<char*>(map.base()) + h->payload_offset +
                                               (word & 1u) * h->slot_stride);
    ASSERT_EQ(slot->generation, 2u);
    float* payload = reinterpret_cast<float*>(reinterpret_cast<char*>(slot) + sizeof(FilterSlot));
    payload[1] = 7.f;  // finite: only the CRC can catch it
  }
  ASSERT_TRUE(helper_until(rtc, [&] { return rtc.rejects() >= 2; }));
  EXPECT_EQ(rtc.rejects(), 2u);
  for (int t = 0; t < 3; ++t) feed(wfs, rtc, g2);
  EXPECT_EQ(rtc.generation(), 0u);
  EXPECT_EQ(rtc.swaps(), 0u);
  EXPECT_EQ(dm_now(), g2);

  // The next good filter is taken: the refusals were not just an idle helper.
  ASSERT_EQ(pub.publish(f.data(), f.size(), 2.0, 2.0), 3u);
  rtc.start_helper();
  EXPECT_TRUE(step_until_generation(wfs, rtc, g2, 3));
  rtc.stop_helper();
  feed(wfs, rtc, g2);
  std::vector<float> twice(g2);
  for (auto& x : twice) x *= 2.f;
  EXPECT_EQ(dm_now(), twice);
  EXPECT_EQ(rtc.rejects(), 2u);
  EXPECT_EQ(rtc.swaps(), 1u);

  // A WFS stream of another shape, or none.
  Loop other("shape");
  auto small = ShmWriter::create(other.name, "wfs", 5, 64);
  const std::string why = error_of([&] { Rtc r(base_config(other.name, 8, order)); });
  EXPECT_NE(why.find("bad shape"), std::string::npos) << why;
  EXPECT_NE(why.find("n = 5"), std::string::npos) << why;
  EXPECT_NE(why.find("expected n = 8"), std::string::npos) << why;
  EXPECT_THROW({ Rtc r(base_config(other.name, 8, order)); }, ShmError);
  Loop none("none");
  EXPECT_THROW({ Rtc r(base_config(none.name, 8, order)); }, ShmError);
}

// Issue requirement: a writer publishes filters back to back while the daemon
// swaps. Every element of filter g encodes g, so mixing shows. Over >= 10^5
// swaps (10^4 under ASan; AOPREDICT_RTC_TORTURE_SWAPS overrides), no mixed or
// torn filter is used: with IM = 0 and constant frames of 1, the command of a
// frame made with generation g is value(g) * order * n in every element.
TEST(Rtc, FilterTortureNoMixedFilterIsEverUsed) {
  Loop loop("torture");
  constexpr int n = 8, order = 2;
#ifdef AOPREDICT_TEST_ASAN
  std::uint64_t target = 10000;
#else
  std::uint64_t target = 100000;
#endif
  if (const char* e = std::getenv("AOPREDICT_RTC_TORTURE_SWAPS")) target = std::strtoull(e, nullptr, 10);
  // value(g) stays an integer below 2^16, so that every sum is exact in float32.
  const auto value = [](std::uint64_t g) { return float(g % 65536 + 1); };

  auto wfs = ShmWriter::create(loop.name, "wfs", n, 64);
  RtcConfig cfg = base_config(loop.name, n, order);
  cfg.im.assign(n * n, 0.f);  // POL = s
  cfg.filter_poll_us = 0;
  cfg.wait = WaitMode::spin;
  Rtc rtc(cfg);
  auto dm = ShmReader::open(loop.name, "dm", n);
  auto tel = ShmReader::open(loop.name, "telemetry", 2 * n);

  std::atomic<bool> stop{false};
  std::atomic<std::uint64_t> published{0}, publish_errors{0};
  std::thread publisher([&] {
    auto pub = FilterPublisher::open(loop.name, n, n, order);
    std::vector<float> f(std::size_t(n) * n * order);
    for (std::uint64_t g = 1; !stop.load(std::memory_order_acquire); ++g) {
      std::fill(f.begin(), f.end(), value(g));
      if (pub.publish(f.data(), f.size(), 2.0, 2.0) != g) publish_errors.fetch_add(1);
      published.store(g, std::memory_order_relaxed);
    }
  });
  struct Joiner {  // an ASSERT returning early must not leave a joinable thread (std::terminate)
    std::atomic<bool>& stop;
    std::thread& t;
    ~Joiner() {
      stop.store(true, std::memory_order_release);
      if (t.joinable()) t.join();
    }
  } joiner{stop, publisher};

  const std::vector<float> ones(n, 1.f);
  std::vector<float> cmd(n), rec(2 * n);
  std::uint64_t frames = 0, last_gen = 0, changes = 0, mixed = 0, decreasing = 0, meta_errors = 0;
  std::string first_bad;
  const auto t0 = std::chrono::steady_clock::now();
  const auto deadline = t0 + 240s;  // 3-7 s on a quiet 2-core VM; far slower when it is shared
  rtc.start_helper();
  while (rtc.swaps() < target && std::chrono::steady_clock::now() < deadline) {
    ASSERT_EQ(wfs.write(ones.data(), n), ShmStatus::ok);
    ASSERT_TRUE(rtc.step(1s));
    ++frames;
    FrameMeta dm_meta, tel_meta;
    ASSERT_EQ(dm.read_latest(cmd.data(), n, &dm_meta), ShmStatus::ok);
    ASSERT_EQ(tel.read_latest(rec.data(), 2 * n, &tel_meta), ShmStatus::ok);
    if (dm_meta.tag != frames || tel_meta.tag != frames || tel_meta.aux != dm_meta.aux) ++meta_errors;
    const std::uint64_t gen = dm_meta.aux;
    if (gen < last_gen) ++decreasing;
    if (gen != last_gen) ++changes;
    last_gen = gen;
    std::this_thread::yield();  // a camera is not infinitely fast: let the helper run on a shared core
    if (frames < std::uint64_t(order)) continue;  // the integrator until the history is full
    const float want = gen == 0 ? 1.f : value(gen) * float(order * n);
    for (int i = 0; i < n; ++i) {
      if (cmd[i] != want || rec[n + i] != want || rec[i] != 1.f) {
        if (mixed++ == 0)
          first_bad = "frame " + std::to_string(frames) + " generation " + std::to_string(gen) + ": element " +
                      std::to_string(i) + " = " + std::to_string(cmd[i]) + ", want " + std::to_string(want);
        break;
      }
    }
  }
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  stop.store(true, std::memory_order_release);
  publisher.join();
  rtc.stop_helper();

  const std::uint64_t swaps = rtc.swaps();
  EXPECT_GE(swaps, target) << "too slow: " << swaps << " swaps in " << seconds << " s";
  EXPECT_EQ(mixed, 0u) << first_bad;
  EXPECT_EQ(decreasing, 0u);
  EXPECT_EQ(meta_errors, 0u);
  EXPECT_EQ(publish_errors.load(), 0u);
  EXPECT_EQ(rtc.rejects(), 0u);
  EXPECT_EQ(rtc.missed(), 0u);
  // Every swap is a new generation; the last swap may follow the last frame read.
  EXPECT_TRUE(changes == swaps || changes + 1 == swaps) << changes << " changes, " << swaps << " swaps";
  EXPECT_EQ(rtc.frames(), frames);
  std::printf("rtc torture: %llu swaps, %llu frames, %llu filters published in %.2f s: %.0f swaps/s\n",
              (unsigned long long)swaps, (unsigned long long)frames, (unsigned long long)published.load(), seconds,
              double(swaps) / seconds);
}

// After stop_helper() the status stream holds the final counters.
TEST(Rtc, StatusStreamHoldsTheCountersAfterStopHelper) {
  Loop loop("status");
  constexpr int n = 4, order = 2;
  auto wfs = ShmWriter::create(loop.name, "wfs", n, 64);
  RtcConfig cfg = base_config(loop.name, n, order);
  cfg.lag = 3.5;
  cfg.status_period_ms = 5;
  Rtc rtc(cfg);
  auto status = ShmReader::open(loop.name, "status", kStatusFields);
  auto pub = FilterPublisher::open(loop.name, n, n, order);
  const std::vector<float> s = {0.1f, 0.2f, -0.3f, 0.4f};

  rtc.start_helper();
  for (int t = 0; t < 200; ++t) feed(wfs, rtc, s);
  auto f = identity_filter(n, order, 0.5f);
  ASSERT_EQ(pub.publish(f.data(), f.size(), 3.5, 2.0), 1u);
  ASSERT_TRUE(step_until_generation(wfs, rtc, s, 1));
  rtc.stop_helper();
  f[0] = std::numeric_limits<float>::quiet_NaN();
  ASSERT_EQ(pub.publish(f.data(), f.size(), 3.5, 2.0), 2u);
  ASSERT_TRUE(helper_until(rtc, [&] { return rtc.rejects() >= 1; }));
  f[0] = 0.25f;
  ASSERT_EQ(pub.publish(f.data(), f.size(), 3.5, 2.0), 3u);
  rtc.start_helper();
  ASSERT_TRUE(step_until_generation(wfs, rtc, s, 3));
  // Three frames, one step: two missed.
  for (int k = 0; k < 3; ++k) ASSERT_EQ(wfs.write(s.data(), n), ShmStatus::ok);
  ASSERT_TRUE(rtc.step(1s));
  for (int t = 0; t < 20; ++t) feed(wfs, rtc, s);
  rtc.stop_helper();

  double v[kStatusFields];
  FrameMeta meta;
  ASSERT_EQ(status.read_latest(v, kStatusFields, &meta), ShmStatus::ok);
  EXPECT_EQ(v[st_frames], double(rtc.frames()));
  EXPECT_EQ(v[st_missed], 2.0);
  EXPECT_EQ(v[st_missed], double(rtc.missed()));
  EXPECT_EQ(v[st_bad], 0.0);
  EXPECT_EQ(v[st_generation], 3.0);
  EXPECT_EQ(v[st_rejects], 1.0);
  EXPECT_EQ(v[st_rejects], double(rtc.rejects()));
  EXPECT_EQ(v[st_swaps], 2.0);
  EXPECT_EQ(v[st_swaps], double(rtc.swaps()));
  EXPECT_EQ(v[st_accepted], 2.0);
  EXPECT_EQ(v[st_clipped], 0.0);
  EXPECT_EQ(v[st_lag], 3.5);
  EXPECT_EQ(v[st_order], double(order));
  EXPECT_EQ(v[st_pid], double(getpid()));
  EXPECT_EQ(v[st_wait_futex], 1.0);
  EXPECT_GT(v[st_uptime_s], 0.0);
  EXPECT_GT(v[st_rate_hz], 0.0);
  EXPECT_LE(v[st_rate_hz], double(rtc.frames()));
  EXPECT_GE(v[st_p50_us], 0.0);
  EXPECT_LE(v[st_p50_us], v[st_p99_us]);
  EXPECT_LE(v[st_p99_us], v[st_p999_us]);
  EXPECT_LE(v[st_p999_us], v[st_max_us]);
  EXPECT_GT(v[st_max_us], 0.0);
  for (double x : v) EXPECT_TRUE(std::isfinite(x));
}

// ---------------------------------------------------------------------------
// The .npy reader.

namespace {

// A version 1.0 .npy: magic, version, header length, dict padded with spaces
// and '\n' to a multiple of 64 bytes, then the data.
std::string npy_bytes(const std::string& dict, const std::string& data, const std::string& magic = "\x93NUMPY") {
  std::string h = dict;
  while ((10 + h.size() + 1) % 64 != 0) h += ' ';
  h += '\n';
  std::string out = magic;
  out += '\x01';
  out += '\x00';
  out += char(h.size() & 0xff);
  out += char(h.size() >> 8);
  return out + h + data;
}

std::string floats(const std::vector<float>& v) {
  return std::string(reinterpret_cast<const char*>(v.data()), v.size() * sizeof(float));
}

struct NpyFile {
  std::string path;
  NpyFile(const char* tag, const std::string& bytes)
      : path(testing::TempDir() + "/aopredict_npy_" + std::to_string(getpid()) + "_" + tag + ".npy") {
    std::ofstream out(path, std::ios::binary);
    out << bytes;
  }
  ~NpyFile() { std::remove(path.c_str()); }
};

const std::string kDict23 = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }";
const std::vector<float> kData23 = {1.f, -2.f, 3.5f, 4.f, 5.f, -6.25f};

std::string npy_error(const std::string& path) {
  try {
    read_npy_matrix(path);
  } catch (const NpyError& e) {
    return e.what();
  } catch (const std::exception& e) {
    return std::string("not an NpyError: ") + e.what();
  }
  return "no error";
}

}  // namespace

TEST(Npy, ReadsAFloat32Matrix) {
  const std::string bytes = npy_bytes(kDict23, floats(kData23));
  ASSERT_EQ(bytes.size(), 128u + 24u);  // this dict needs two 64-byte header blocks, as numpy writes it
  NpyFile f("ok", bytes);
  const NpyMatrix m = read_npy_matrix(f.path);
  EXPECT_EQ(m.rows, 2);
  EXPECT_EQ(m.cols, 3);
  EXPECT_EQ(m.data, kData23);

  NpyFile v("vec", npy_bytes("{'descr': '<f4', 'fortran_order': False, 'shape': (6,), }", floats(kData23)));
  const NpyMatrix r = read_npy_matrix(v.path);
  EXPECT_EQ(r.rows, 1);
  EXPECT_EQ(r.cols, 6);
  EXPECT_EQ(r.data, kData23);
}

TEST(Npy, RefusesWhatItCannotRead) {
  const auto expect_refused = [](const char* tag, const std::string& bytes, const std::string& why) {
    NpyFile f(tag, bytes);
    const std::string e = npy_error(f.path);
    EXPECT_NE(e.find(why), std::string::npos) << tag << ": " << e;
    EXPECT_NE(e.find(f.path), std::string::npos) << tag << ": names the file: " << e;
  };
  const std::string data = floats(kData23);
  expect_refused("magic", npy_bytes(kDict23, data, "\x93NUMPZ"), "not a .npy file");
  expect_refused("f8", npy_bytes("{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3), }", data + data),
                 "dtype '<f8' is not little-endian float32");
  expect_refused("fortran", npy_bytes("{'descr': '<f4', 'fortran_order': True, 'shape': (2, 3), }", data),
                 "not in C order");
  expect_refused("truncated", npy_bytes(kDict23, data.substr(0, 20)), "data is 20 bytes");
  expect_refused("truncated2", npy_bytes(kDict23, data.substr(0, 20)), "needs 24");
  expect_refused("trailing", npy_bytes(kDict23, data + "junk"), "data is 28 bytes");
  expect_refused("3d", npy_bytes("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3, 1), }", data),
                 "is not 1-D or 2-D");
  expect_refused("header", npy_bytes(kDict23, data).substr(0, 30), "truncated header");
  expect_refused("huge", npy_bytes("{'descr': '<f4', 'fortran_order': False, 'shape': (99999999999999999999, 3), }",
                                   data), "bad shape");
  EXPECT_NE(npy_error("/nonexistent/aopredict.npy").find("cannot open"), std::string::npos);
}

namespace {

// An in-memory WFS source and DM sink: what an adapter to another stream
// library (ImageStreamIO/cacao, a camera SDK) plugs in.
struct VectorSource final : FrameSource {
  std::uint32_t n_;
  std::vector<std::vector<float>> frames;  // frame k+1 is frames[k]
  explicit VectorSource(std::uint32_t n) : n_(n) {}
  std::uint32_t n() const noexcept override { return n_; }
  std::uint64_t frame_counter() const noexcept override { return frames.size(); }
  ShmStatus wait_next(std::uint64_t after, std::chrono::nanoseconds, std::uint64_t* c, WaitMode) noexcept override {
    if (frames.size() <= after) return ShmStatus::timeout;
    *c = frames.size();
    return ShmStatus::ok;
  }
  ShmStatus read_latest(float* out, std::size_t n, FrameMeta* meta) noexcept override {
    if (frames.empty() || n != n_) return ShmStatus::no_frame;
    std::copy(frames.back().begin(), frames.back().end(), out);
    meta->frame = frames.size();
    return ShmStatus::ok;
  }
};

struct VectorSink final : FrameSink {
  std::uint32_t n_;
  std::vector<std::vector<float>> written;
  std::vector<std::uint64_t> tags;
  explicit VectorSink(std::uint32_t n) : n_(n) { written.reserve(64), tags.reserve(64); }
  std::uint32_t n() const noexcept override { return n_; }
  std::vector<std::uint64_t> flags;
  ShmStatus write(const float* d, std::size_t n, std::uint64_t tag, std::uint64_t, std::uint64_t,
                  std::uint64_t f) noexcept override {
    flags.push_back(f);
    written.emplace_back(d, d + n);  // a test sink may allocate; the Rtc itself does not
    tags.push_back(tag);
    return ShmStatus::ok;
  }
};

}  // namespace

TEST(Rtc, RunsOnOtherStreamsThroughTheFrameInterface) {
  Loop loop("iface");
  constexpr int n = 4;
  auto cfg = base_config(loop.name, n, 2);
  auto src = std::make_unique<VectorSource>(n);
  auto dm = std::make_unique<VectorSink>(n);
  auto tel = std::make_unique<VectorSink>(2 * n);
  VectorSource* s = src.get();
  VectorSink* d = dm.get();
  VectorSink* t = tel.get();
  EXPECT_THROW(Rtc(cfg, std::make_unique<VectorSource>(n + 1), std::make_unique<VectorSink>(n),
                   std::make_unique<VectorSink>(2 * n)),
               std::invalid_argument);
  Rtc rtc(cfg, std::move(src), std::move(dm), std::move(tel));
  EXPECT_FALSE(rtc.step(1ms));
  // Identity filter, identity IM, POL delay 2: the plant r = phi - u(t-2).
  std::vector<float> phi(n);
  for (int k = 0; k < 10; ++k) {
    for (int i = 0; i < n; ++i) phi[i] = float(k * 10 + i);
    std::vector<float> r = phi;
    if (d->written.size() >= 2)
      for (int i = 0; i < n; ++i) r[i] -= d->written[d->written.size() - 2][i];
    s->frames.push_back(r);
    ASSERT_TRUE(rtc.step(1ms));
    ASSERT_EQ(t->written.size(), std::size_t(k + 1));
    for (int i = 0; i < n; ++i) EXPECT_FLOAT_EQ(t->written.back()[i], phi[i]) << "POL at frame " << k;
    EXPECT_EQ(d->written.back(), std::vector<float>(t->written.back().begin() + n, t->written.back().end()));
    EXPECT_EQ(d->tags.back(), std::uint64_t(k + 1));
  }
  EXPECT_EQ(rtc.frames(), 10u);
}
