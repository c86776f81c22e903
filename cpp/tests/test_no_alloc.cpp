// No heap allocation on the per-frame path. Three independent checks:
// replaced global operator new/delete (every variant) count calls; malloc &
// co. are wrapped by the linker (-Wl,--wrap) and counted, which sees Eigen's
// own allocations; Eigen's EIGEN_RUNTIME_NO_MALLOC check aborts on any.
// Replacements call malloc/free, so they also work under ASan.
#include <gtest/gtest.h>

#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdlib>
#include <limits>
#include <new>
#include <string>
#include <vector>
#include <chrono>
#include <thread>

#include "aopredict/filter_channel.hpp"
#include "aopredict/local_filter.hpp"
#include "aopredict/pol.hpp"
#include "aopredict/predictor.hpp"
#include "aopredict/rtc.hpp"
#include "aopredict/shm_stream.hpp"
#include "reference.hpp"

namespace {
std::atomic<long> g_new{0}, g_malloc{0};
thread_local long t_alloc = 0;  // allocations made by this thread

void* counted(std::size_t n) {
  g_new.fetch_add(1, std::memory_order_relaxed);
  ++t_alloc;
  return std::malloc(n ? n : 1);
}
void* counted_aligned(std::size_t n, std::align_val_t a) {
  g_new.fetch_add(1, std::memory_order_relaxed);
  void* p = nullptr;
  const std::size_t al = std::max(std::size_t(a), sizeof(void*));
  return posix_memalign(&p, al, n ? n : 1) == 0 ? p : nullptr;
}
void* or_throw(void* p) {
  if (!p) throw std::bad_alloc();
  return p;
}
}  // namespace

// operator new / delete, all replaceable forms.
void* operator new(std::size_t n) { return or_throw(counted(n)); }
void* operator new[](std::size_t n) { return or_throw(counted(n)); }
void* operator new(std::size_t n, const std::nothrow_t&) noexcept { return counted(n); }
void* operator new[](std::size_t n, const std::nothrow_t&) noexcept { return counted(n); }
void* operator new(std::size_t n, std::align_val_t a) { return or_throw(counted_aligned(n, a)); }
void* operator new[](std::size_t n, std::align_val_t a) { return or_throw(counted_aligned(n, a)); }
void* operator new(std::size_t n, std::align_val_t a, const std::nothrow_t&) noexcept { return counted_aligned(n, a); }
void* operator new[](std::size_t n, std::align_val_t a, const std::nothrow_t&) noexcept { return counted_aligned(n, a); }
void operator delete(void* p) noexcept { std::free(p); }
void operator delete[](void* p) noexcept { std::free(p); }
void operator delete(void* p, const std::nothrow_t&) noexcept { std::free(p); }
void operator delete[](void* p, const std::nothrow_t&) noexcept { std::free(p); }
void operator delete(void* p, std::size_t) noexcept { std::free(p); }
void operator delete[](void* p, std::size_t) noexcept { std::free(p); }
void operator delete(void* p, std::align_val_t) noexcept { std::free(p); }
void operator delete[](void* p, std::align_val_t) noexcept { std::free(p); }
void operator delete(void* p, std::size_t, std::align_val_t) noexcept { std::free(p); }
void operator delete[](void* p, std::size_t, std::align_val_t) noexcept { std::free(p); }
void operator delete(void* p, std::align_val_t, const std::nothrow_t&) noexcept { std::free(p); }
void operator delete[](void* p, std::align_val_t, const std::nothrow_t&) noexcept { std::free(p); }

// malloc family, wrapped at link time.
extern "C" {
void* __real_malloc(std::size_t);
void* __real_calloc(std::size_t, std::size_t);
void* __real_realloc(void*, std::size_t);
void* __real_aligned_alloc(std::size_t, std::size_t);
int __real_posix_memalign(void**, std::size_t, std::size_t);
void* __wrap_malloc(std::size_t n) {
  g_malloc.fetch_add(1, std::memory_order_relaxed);
  ++t_alloc;
  return __real_malloc(n);
}
void* __wrap_calloc(std::size_t k, std::size_t n) {
  g_malloc.fetch_add(1, std::memory_order_relaxed);
  return __real_calloc(k, n);
}
void* __wrap_realloc(void* p, std::size_t n) {
  g_malloc.fetch_add(1, std::memory_order_relaxed);
  return __real_realloc(p, n);
}
void* __wrap_aligned_alloc(std::size_t a, std::size_t n) {
  g_malloc.fetch_add(1, std::memory_order_relaxed);
  return __real_aligned_alloc(a, n);
}
int __wrap_posix_memalign(void** p, std::size_t a, std::size_t n) {
  g_malloc.fetch_add(1, std::memory_order_relaxed);
  return __real_posix_memalign(p, a, n);
}
}

namespace {

using aopredict::FilterMatrix;
using aopredict::PolReconstructor;
using aopredict::Predictor;
using aopredict::Status;

void escape(void* p) { asm volatile("" : : "g"(p) : "memory"); }

struct Counts {
  long news, mallocs;
};
Counts now() { return {g_new.load(), g_malloc.load()}; }

// Runs f with Eigen's malloc check armed; returns allocations made inside.
template <class F>
Counts count_in(F&& f) {
  const Counts a = now();
  Eigen::internal::set_is_malloc_allowed(false);
  f();
  Eigen::internal::set_is_malloc_allowed(true);
  const Counts b = now();
  return {b.news - a.news, b.mallocs - a.mallocs};
}

// A predictor loop of T frames allocated nothing, met good, bad and (once a frame)
// wrong-sized frames, and left finite outputs.
void expect_allocation_free(const Counts& c, const long (&statuses)[3], int T, const std::vector<float>& out) {
  EXPECT_EQ(c.news, 0) << "operator new called on the per-frame path";
  EXPECT_EQ(c.mallocs, 0) << "malloc called on the per-frame path";
  EXPECT_GT(statuses[int(Status::ok)], 0);
  EXPECT_GT(statuses[int(Status::bad_frame)], 0);
  EXPECT_EQ(statuses[int(Status::size_mismatch)], T);
  for (float x : out) EXPECT_TRUE(std::isfinite(x));
}

TEST(NoAlloc, CountersAreLive) {
  const Counts c = count_in([] {
    Eigen::internal::set_is_malloc_allowed(true);
    void* p = ::operator new(64);
    escape(p);
    ::operator delete(p);
    Eigen::VectorXf v(1000);
    escape(v.data());
  });
  EXPECT_GE(c.news, 1);
  EXPECT_GE(c.mallocs, 2);  // operator new's malloc + Eigen's
}

TEST(NoAllocDeathTest, EigenCheckIsLive) {
  EXPECT_DEATH(
      {
        Eigen::internal::set_is_malloc_allowed(false);
        Eigen::VectorXf v(1000);
        escape(v.data());
      },
      "");
}

TEST(NoAlloc, PerFramePathAllocatesNothing) {
  const int m_out = 64, m_in = 80, order = 6, n_act = 40, T = 3000;
  std::mt19937 rng(9);
  auto F = ref::randn(std::size_t(m_out) * m_in * order, rng, 0.05f);
  auto G = ref::randn(std::size_t(m_out) * m_in * order, rng, 0.05f);
  auto IM = ref::randn(std::size_t(m_out) * n_act, rng);
  Predictor pred(F.data(), m_out, m_in, order);
  Predictor pred1(F.data(), m_out, m_in, 1);
  FilterMatrix next(G.data(), m_out, m_in, order);
  PolReconstructor pol_id(m_out, 2.3), pol_im(m_out, 1.5, IM.data(), n_act);

  std::vector<std::vector<float>> frames, cmds;
  for (int t = 0; t < 64; ++t) {
    frames.push_back(ref::randn(m_in, rng));
    cmds.push_back(ref::randn(m_out, rng));
  }
  frames[5][3] = std::numeric_limits<float>::quiet_NaN();
  frames[9][0] = std::numeric_limits<float>::infinity();
  cmds[7][1] = std::numeric_limits<float>::quiet_NaN();
  std::vector<float> out(m_out), w(m_out);
  long statuses[3] = {0, 0, 0};

  const Counts c = count_in([&] {
    for (int t = 0; t < T; ++t) {
      const auto& fr = frames[t % frames.size()];
      const auto& u = cmds[t % cmds.size()];
      statuses[int(pol_id.push(fr.data(), m_out, u.data(), m_out, w.data(), m_out))]++;
      statuses[int(pol_im.push(fr.data(), m_out, u.data(), n_act, w.data(), m_out))]++;
      statuses[int(pred.predict(fr.data(), m_in, out.data(), m_out))]++;
      if (t == T / 2) statuses[int(pred.swap_filter(next))]++;  // a frame pending
      pred.prepare();
      if (t == T / 4) statuses[int(pred.swap_filter(next))]++;  // none pending: rebuilt now
      statuses[int(pred.push(fr.data(), m_in, out.data(), m_out))]++;
      statuses[int(pred.predict(fr.data(), m_in, out.data(), m_out))]++;  // prepare skipped
      statuses[int(pred1.push(fr.data(), m_in, out.data(), m_out))]++;
      statuses[int(pred.push(fr.data(), m_in + 1, out.data(), m_out))]++;  // size mismatch
      if (t % 500 == 0) pred.reset();
    }
  });
  expect_allocation_free(c, statuses, T, out);
}

// A local filter's predictor: predict, prepare, push, fill, swap, bad frames, reset.
TEST(NoAlloc, LocalPredictorAllocatesNothing) {
  const int m_out = 50, m_in = 50, order = 14, T = 2000;  // two chunks of delays
  std::mt19937 rng(4);
  std::vector<std::int64_t> indptr{0}, indices;
  for (int k = 0; k < m_out; ++k) {  // a 1-D chain: neighbours k-2 .. k+2
    for (int j = std::max(0, k - 2); j <= std::min(m_in - 1, k + 2); ++j) indices.push_back(j);
    indptr.push_back(std::int64_t(indices.size()));
  }
  auto V = ref::randn(indices.size() * order, rng, 0.1f);
  auto V2 = ref::randn(indices.size() * order, rng, 0.1f);
  aopredict::LocalPredictor pred(aopredict::LocalFilterMatrix(indptr.data(), indices.data(), V.data(), m_out, m_in, order));
  aopredict::LocalFilterMatrix next(indptr.data(), indices.data(), V2.data(), m_out, m_in, order);
  std::vector<std::vector<float>> frames;
  for (int t = 0; t < 32; ++t) frames.push_back(ref::randn(m_in, rng));
  frames[3][7] = std::numeric_limits<float>::quiet_NaN();
  std::vector<float> out(m_out);
  long statuses[3] = {0, 0, 0};
  const Counts c = count_in([&] {
    for (int t = 0; t < T; ++t) {
      const auto& fr = frames[t % frames.size()];
      statuses[int(pred.predict(fr.data(), m_in, out.data(), m_out))]++;
      if (t == T / 2) statuses[int(pred.swap_filter(next))]++;  // a frame pending
      pred.prepare();
      if (t == T / 4) statuses[int(pred.swap_filter(next))]++;  // none pending: rebuilt now
      statuses[int(pred.push(fr.data(), m_in, out.data(), m_out))]++;
      statuses[int(pred.fill(fr.data(), m_in))]++;
      statuses[int(pred.predict(fr.data(), m_in, out.data(), m_out))]++;  // prepare skipped
      statuses[int(pred.push(fr.data(), m_in - 1, out.data(), m_out))]++;  // size mismatch
      if (t % 500 == 0) pred.reset();
    }
  });
  expect_allocation_free(c, statuses, T, out);
}

// The daemon's helper thread polls the filter channel, fills its preallocated
// staging filter in place and hands it to swap_filter: no allocation on the way.
TEST(NoAlloc, FilterChannelPollAndSwapAllocateNothing) {
  const int m_out = 16, m_in = 24, order = 3, n = m_out * m_in * order;
  const std::string loop = "gna" + std::to_string(getpid());
  aopredict::filter_channel_unlink(loop);
  auto pub = aopredict::FilterPublisher::create(loop, m_out, m_in, order);
  auto con = aopredict::FilterConsumer::open(loop, m_out, m_in, order);
  std::vector<float> v(n, 0.5f);
  Predictor pred(v.data(), m_out, m_in, order);
  FilterMatrix staging(v.data(), m_out, m_in, order);
  std::vector<float> frame(m_in, 1.f), out(m_out);
  long ok = 0, rejected = 0;
  const Counts c = count_in([&] {
    for (int g = 1; g <= 200; ++g) {
      std::fill(v.begin(), v.end(), g % 7 == 0 ? std::numeric_limits<float>::quiet_NaN() : float(g) * 1e-3f);
      pub.publish(v.data(), v.size(), 2.0, 2.0);
      std::uint64_t gen = 0;
      const auto s = con.poll(staging, &gen);
      if (s == aopredict::FilterStatus::ok) {
        ++ok;
        pred.swap_filter(staging);
      } else if (s == aopredict::FilterStatus::rejected) {
        ++rejected;
      }
      pred.predict(frame.data(), m_in, out.data(), m_out);
    }
  });
  aopredict::filter_channel_unlink(loop);
  EXPECT_EQ(c.news, 0) << "operator new called in poll/swap";
  EXPECT_EQ(c.mallocs, 0) << "malloc called in poll/swap";
  EXPECT_EQ(ok, 172);
  EXPECT_EQ(rejected, 28);
}

// Every per-frame stream call: write (float32, float64), read_latest,
// read_frame, wait_next (spin, futex, timeout).
TEST(NoAlloc, StreamCallsAllocateNothing) {
  using namespace aopredict;
  const std::string loop = "gnas" + std::to_string(getpid());
  shm_unlink(loop, "f"), shm_unlink(loop, "d");
  auto wf = ShmWriter::create(loop, "f", 100, 8);
  auto wd = ShmWriter::create(loop, "d", 10, 8, ElemType::float64);
  auto rf = ShmReader::open(loop, "f", 100, ElemType::float32);
  auto rd = ShmReader::open(loop, "d", 10);
  std::vector<float> f(100, 1.f), fo(100);
  std::vector<double> d(10, 2.0), dout(10);
  long ok = 0;
  const Counts c = count_in([&] {
    for (int k = 0; k < 2000; ++k) {
      ok += wf.write(f.data(), f.size(), 1, 2, 3, frame_gap) == ShmStatus::ok;
      ok += wd.write(d.data(), d.size()) == ShmStatus::ok;
      FrameMeta m;
      std::uint64_t counter = 0;
      ok += rf.read_latest(fo.data(), fo.size(), &m) == ShmStatus::ok;
      ok += rf.read_frame(m.frame, fo.data(), fo.size(), &m) == ShmStatus::ok;
      ok += rd.read_latest(dout.data(), dout.size(), &m) == ShmStatus::ok;
      ok += rf.wait_next(0, std::chrono::nanoseconds(0), &counter, WaitMode::spin) == ShmStatus::ok;
      ok += rf.wait_next(~0ull, std::chrono::microseconds(1), &counter, WaitMode::futex) == ShmStatus::timeout;
    }
  });
  shm_unlink(loop, "f"), shm_unlink(loop, "d");
  EXPECT_EQ(c.news, 0) << "operator new called in a stream call";
  EXPECT_EQ(c.mallocs, 0) << "malloc called in a stream call";
  EXPECT_EQ(ok, 7 * 2000);
}

// Rtc::step on shm streams through every path: normal frames, a gap filled,
// a gap that resets, bad frames, clipped commands, a stall (safe state zero)
// and its resume, a filter swap; with dm_ack, acknowledgements known and not.
void rtc_step_allocates_nothing(bool dm_ack, bool extra = false) {
  using namespace aopredict;
  const std::string loop = "gnar" + std::to_string(getpid()) + (dm_ack ? "a" : "") + (extra ? "x" : "");
  for (const char* s : {"wfs", "dm", "telemetry", "status", "filter", "acc"}) shm_unlink(loop, s);
  constexpr int n = 20, order = 3, p = 3;
  const int m_in = n + (extra ? p : 0);
  auto wfs = ShmWriter::create(loop, "wfs", n, 64);
  auto acc = ShmWriter::create(loop, "acc", p, 64);
  RtcConfig cfg;
  cfg.loop = loop, cfg.n_wfs = n, cfg.order = order, cfg.clip = 5.f;
  // 20 ms: a loaded machine (sanitizers, a neighbour) must not turn a bad frame into a stall.
  cfg.stall_timeout_ms = 20, cfg.stall_action = RtcConfig::StallAction::zero;
  cfg.dm_ack = dm_ack, cfg.pol_delay = dm_ack ? 2.5 : 2.0;
  cfg.watchdog_factor = dm_ack ? 3.0 : 0.0, cfg.watchdog_frames = 2;  // armed after 120 frames
  cfg.probe_rms = dm_ack ? 0.1f : 0.f;
  cfg.im.assign(std::size_t(n) * n, 0.f);
  for (int i = 0; i < n; ++i) cfg.im[std::size_t(i) * n + i] = 0.5f;
  if (extra) {  // another sensor at 4 readings per frame, with a fallback filter of its own
    cfg.extra_stream = "acc", cfg.n_extra = p, cfg.extra_ratio = 4;
    cfg.fallback_filter.assign(std::size_t(n) * n * order, 0.f);
    for (int i = 0; i < n; ++i) cfg.fallback_filter[std::size_t(i) * n * order + i] = 0.8f;
  }
  Rtc rtc(cfg);
  std::mt19937 rng(4);
  auto pub = FilterPublisher::open(loop, n, m_in, order);
  std::vector<float> filt(std::size_t(n) * m_in * order, 0.f);
  for (int i = 0; i < n; ++i) filt[std::size_t(i) * m_in * order + i] = 0.9f;
  const std::vector<float> reading(p, 0.25f);
  std::vector<std::vector<float>> frames;
  for (int k = 0; k < 16; ++k) frames.push_back(ref::randn(n, rng, 3.f));
  frames[3][2] = std::numeric_limits<float>::quiet_NaN();
  frames[7][0] = 100.f;  // clipped
  long handled = 0;
  for (int round = 0; round < 3; ++round) {
    pub.publish(filt.data(), filt.size(), 2.0, cfg.pol_delay);
    rtc.helper_tick();  // verified and staged: swapped at the next frame
    const Counts c = count_in([&] {
      for (int t = 0; t < 300; ++t) {
        const int burst = t % 50 == 10 ? 2 : t % 50 == 30 ? order + 3 : 1;  // gaps of 1 and order + 2
        if (extra && t % 100 < 90)  // readings, but none for 10 frames in 100: stale, then fresh
          for (int r = 0; r < 4; ++r) acc.write(reading.data(), p);
        for (int b = 0; b < burst; ++b) {
          const std::uint64_t f = wfs.frame_counter();  // frames f-1, f-2: answered unless in a gap
          wfs.write(frames[std::size_t(t) % frames.size()].data(), n, f + 1, ack_word(f - 1, f - 2));
        }
        handled += rtc.step(std::chrono::seconds(1));
      }
      // A stall: timeouts past stall_timeout_ms, then the resume.
      for (int k = 0; k < 5; ++k) {
        rtc.step(std::chrono::milliseconds(5));
        std::this_thread::sleep_for(std::chrono::milliseconds(5));
      }
      wfs.write(frames[0].data(), n);
      handled += rtc.step(std::chrono::seconds(1));
    });
    EXPECT_EQ(c.news, 0) << "operator new called in Rtc::step";
    EXPECT_EQ(c.mallocs, 0) << "malloc called in Rtc::step";
  }
  EXPECT_EQ(handled, 3 * 301);
  EXPECT_EQ(rtc.swaps(), 3u);
  EXPECT_GE(rtc.gaps(), 3u * 12);
  EXPECT_GE(rtc.resets(), 3u * 6);
  EXPECT_EQ(rtc.stalls(), 3u);
  EXPECT_GT(rtc.bad(), 0u);
  EXPECT_GT(rtc.clipped(), 0u);
  if (dm_ack) {  // both paths ran: known acknowledgements (the blend) and unknown ones
    EXPECT_GT(rtc.unacked(), 0u);
    EXPECT_LT(rtc.unacked(), std::uint64_t(handled) / 2);
  }
  if (extra) {  // both paths ran: the filter with the extra input, and the fallback
    EXPECT_GT(rtc.extra_fallback(), 3u * 8);
    EXPECT_LT(rtc.extra_fallback(), std::uint64_t(handled) / 2);
  }
  for (const char* s : {"wfs", "dm", "telemetry", "status", "filter", "acc"}) shm_unlink(loop, s);
}

TEST(NoAlloc, RtcStepAllocatesNothing) { rtc_step_allocates_nothing(false); }
// With dm_ack, the watchdog and the identification probe on.
TEST(NoAlloc, RtcStepWithDmAckAllocatesNothing) { rtc_step_allocates_nothing(true); }
// With another sensor's stream, going stale and fresh, and a fallback filter.
TEST(NoAlloc, RtcStepWithAnExtraSensorAllocatesNothing) { rtc_step_allocates_nothing(false, true); }

// Allocations on the thread running Rtc::run (the real-time thread) over 1.5 s at 1 kHz,
// with the other sensor fresh, and with its stream gone (stale: re-opened by the helper
// thread once a second, never by the real-time thread).
long run_thread_allocations(bool stale) {
  using namespace aopredict;
  const std::string loop = "gnarrun" + std::to_string(getpid()) + (stale ? "s" : "f");
  for (const char* s : {"wfs", "dm", "telemetry", "status", "filter", "acc"}) shm_unlink(loop, s);
  constexpr int n = 4, p = 2;
  auto wfs = ShmWriter::create(loop, "wfs", n, 64);
  auto acc = ShmWriter::create(loop, "acc", p, 64);
  RtcConfig cfg;
  cfg.loop = loop, cfg.n_wfs = n, cfg.order = 2, cfg.clip = 5.f, cfg.stall_timeout_ms = 200;
  cfg.extra_stream = "acc", cfg.n_extra = p;
  Rtc rtc(cfg);
  if (stale) shm_unlink(loop, "acc");  // the sensor's process went away
  std::atomic<bool> stop{false};
  std::thread plant([&] {
    const float s[n] = {1, 2, 3, 4}, e[p] = {0.5f, 0.5f};
    for (int t = 0; t < 1500; ++t) {
      if (!stale) acc.write(e, p);
      wfs.write(s, n, std::uint64_t(t + 1), 0);
      std::this_thread::sleep_for(std::chrono::milliseconds(1));
    }
    stop = true;
  });
  const long before = t_alloc;
  rtc.run(stop);
  const long made = t_alloc - before;
  plant.join();
  EXPECT_GT(rtc.frames(), 500u);
  if (stale) {
    EXPECT_GT(rtc.extra_fallback(), 500u);
  }
  for (const char* s : {"wfs", "dm", "telemetry", "status", "filter", "acc"}) shm_unlink(loop, s);
  return made;
}

TEST(NoAlloc, StaleExtraStreamIsNotReopenedOnTheRealTimeThread) {
  EXPECT_EQ(run_thread_allocations(true), run_thread_allocations(false));
}

}  // namespace
