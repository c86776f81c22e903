#pragma once
// Helpers of the Rtc suites: a unique loop whose segments are removed, the
// base configuration, filters, and in-memory streams with explicit frame
// numbers and tags (what a stream adapter delivers, gaps included).
#include <unistd.h>

#include <gtest/gtest.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "aopredict/frame_stream.hpp"
#include "aopredict/rtc.hpp"
#include "aopredict/shm_stream.hpp"

namespace rtctest {

using namespace aopredict;

// The five segments of one loop, removed before and after the test.
struct Loop {
  std::string name;
  explicit Loop(const char* tag) : name("grtc" + std::to_string(getpid()) + "_" + tag) { clean(); }
  ~Loop() { clean(); }
  Loop(const Loop&) = delete;
  Loop& operator=(const Loop&) = delete;
  void clean() const {
    for (const char* s : {"wfs", "dm", "telemetry", "status", "filter"}) shm_unlink(name, s);
  }
};

inline RtcConfig base_config(const std::string& loop, int n, int order) {
  RtcConfig c;
  c.loop = loop;
  c.n_wfs = n;
  c.order = order;
  c.clip = 1e30f;
  c.telemetry_slots = 256;
  c.noise_gain_max = c.dc_gain_max = 1e30;  // the gain checks have tests of their own
  return c;
}

inline std::vector<float> identity_filter(int n, int order, float gain = 1.f) {
  std::vector<float> f(std::size_t(n) * n * order, 0.f);
  for (int i = 0; i < n; ++i) f[std::size_t(i) * n * order + i] = gain;
  return f;
}

// The delivered frames, with the frame number and tag given; the newest is
// read_latest's, and the last 64 can be read by number.
struct MemorySource final : FrameSource {
  std::uint32_t n_;
  std::vector<float> values;
  FrameMeta meta;
  std::vector<std::pair<std::vector<float>, FrameMeta>> history;
  explicit MemorySource(std::uint32_t n) : n_(n), values(n, 0.f) {}
  void deliver(const std::vector<float>& v, std::uint64_t frame, std::uint64_t tag, std::uint64_t aux = 0) {
    values = v;
    meta.frame = frame, meta.tag = tag, meta.aux = aux;
    history.emplace_back(v, meta);  // a test source may allocate
    if (history.size() > 64) history.erase(history.begin());
  }
  ShmStatus read_frame(std::uint64_t frame, float* out, std::size_t n, FrameMeta* m) noexcept override {
    for (const auto& h : history)
      if (h.second.frame == frame && n == n_) {
        for (std::size_t i = 0; i < n; ++i) out[i] = h.first[i];
        *m = h.second;
        return ShmStatus::ok;
      }
    return ShmStatus::no_frame;
  }
  std::uint32_t n() const noexcept override { return n_; }
  std::uint64_t frame_counter() const noexcept override { return meta.frame; }
  ShmStatus wait_next(std::uint64_t after, std::chrono::nanoseconds, std::uint64_t* c, WaitMode) noexcept override {
    if (meta.frame <= after) return ShmStatus::timeout;
    *c = meta.frame;
    return ShmStatus::ok;
  }
  ShmStatus read_latest(float* out, std::size_t n, FrameMeta* m) noexcept override {
    if (meta.frame == 0 || n != n_) return ShmStatus::no_frame;
    for (std::size_t i = 0; i < n; ++i) out[i] = values[i];
    *m = meta;
    return ShmStatus::ok;
  }
};

struct Written {
  std::vector<float> values;
  std::uint64_t tag, flags;
};

struct MemorySink final : FrameSink {
  std::uint32_t n_;
  std::vector<Written> written;
  explicit MemorySink(std::uint32_t n) : n_(n) { written.reserve(4096); }
  std::uint32_t n() const noexcept override { return n_; }
  ShmStatus write(const float* d, std::size_t n, std::uint64_t tag, std::uint64_t, std::uint64_t,
                  std::uint64_t flags) noexcept override {
    written.push_back({std::vector<float>(d, d + n), tag, flags});  // a test sink may allocate
    return ShmStatus::ok;
  }
};

// The DM of a Bench: its true delay in frames, and what the daemon is told.
struct DmModel {
  double delay = 2.0;      // u_applied(t) = (1-f) e(t-i) + f e(t-i-1), i = floor(delay)
  double pol_delay = 2.0;  // the daemon's pol_delay
  bool ack = false;        // the daemon's dm_ack; the WFS frames always carry the acknowledgement
  int catch_up_frames = 1;  // the daemon's catch_up_frames
  float stroke = 0.f;       // |command| the DM applies at most (0: no limit)
  float dm_stroke = 0.f;    // the daemon's dm_stroke
  float gain = 1.f;         // the DM's true response relative to the daemon's IM
  double watchdog_factor = 0;  // the daemon's watchdog_factor
  float clip = 0.f;            // the daemon's command_clip (0: base_config's, no limit)
  float probe_rms = 0.f;       // the daemon's probe_rms
};

// A bench around an Rtc on in-memory streams: phase phi(t) (smooth, known),
// WFS s(t) = phi(t) - g u_applied(t) with IM = g I, e(k) the command
// answering step k, or e(k-1) if step k was never answered (a lost frame) or
// its answer came too late (the DM holds), each limited to the DM's stroke
// if it has one. Each WFS frame's aux is the DM
// acknowledgement (ack_word) of what it held. POL must then equal phi exactly.
struct Bench {
  static constexpr int n = 6;
  static constexpr float g = 0.7f;
  RtcConfig cfg;
  DmModel dm_model;
  MemorySource* wfs;
  MemorySink *dm, *tel;
  std::unique_ptr<Rtc> rtc;
  std::vector<std::vector<float>> e;  // e(k), per step
  std::vector<std::uint64_t> e_tag;   // the dm tag of e(k) (0: the DM's zero)
  std::uint64_t frame_no = 0;         // frames delivered (stream frame numbers)
  int t = 0;                          // plant step

  Bench(const std::string& loop, int order, RtcConfig::Clock clock, std::vector<float> filter = {},
        DmModel model = {})
      : cfg(base_config(loop, n, order)), dm_model(model) {
    cfg.pol_delay = model.pol_delay;
    cfg.dm_ack = model.ack;
    cfg.catch_up_frames = model.catch_up_frames;
    cfg.dm_stroke = model.dm_stroke;
    cfg.watchdog_factor = model.watchdog_factor;
    if (model.clip > 0) cfg.clip = model.clip;
    cfg.probe_rms = model.probe_rms;
    cfg.frame_clock = clock;
    cfg.im.assign(n * n, 0.f);
    for (int i = 0; i < n; ++i) cfg.im[std::size_t(i) * n + i] = g;
    cfg.filter = std::move(filter);
    auto src = std::make_unique<MemorySource>(n);
    auto d = std::make_unique<MemorySink>(n);
    auto te = std::make_unique<MemorySink>(telemetry_n(cfg));
    wfs = src.get(), dm = d.get(), tel = te.get();
    rtc = std::make_unique<Rtc>(cfg, std::move(src), std::move(d), std::move(te));
  }
  static std::vector<float> phi(int step) {
    std::vector<float> p(n);
    for (int i = 0; i < n; ++i) p[std::size_t(i)] = 100.f * std::sin(0.05f * float(step) + float(i)) + 3.f * float(i);
    return p;
  }
  const std::vector<float>& command(int k) const {
    static const std::vector<float> zero(n, 0.f);
    return k < 0 ? zero : e[std::size_t(k)];
  }
  std::uint64_t tag(int k) const { return k < 0 ? 0 : e_tag[std::size_t(k)]; }
  // e(t) := values, sent with this dm tag (the step's outcome).
  void record(const std::vector<float>& values, std::uint64_t dm_tag) {
    e.push_back(values);
    e_tag.push_back(dm_tag);
  }
  // Advance one step; deliver the WFS frame unless dropped. A late answer is
  // written by the daemon but never applied.
  // s(step), from the commands recorded so far.
  std::vector<float> wfs_frame(int step) const {
    const auto p = phi(step);
    const int i0 = int(std::floor(dm_model.delay));
    const float f = float(dm_model.delay - i0);
    const auto &u0 = command(step - i0), &u1 = command(step - i0 - 1);
    std::vector<float> s(n);
    const float lim = dm_model.stroke > 0 ? dm_model.stroke : INFINITY;
    const auto applied = [lim](float v) { return std::max(-lim, std::min(lim, v)); };
    for (int i = 0; i < n; ++i) {
      const float u = (1.f - f) * applied(u0[std::size_t(i)]) + f * applied(u1[std::size_t(i)]);
      s[std::size_t(i)] = p[std::size_t(i)] - g * dm_model.gain * u;
    }
    return s;
  }
  void step(bool dropped = false, bool late = false) {
    const auto s = wfs_frame(t);
    const int i0 = int(std::floor(dm_model.delay));
    const std::size_t before = dm->written.size();
    if (!dropped) {
      ++frame_no;
      const bool tag_clock = cfg.frame_clock == RtcConfig::Clock::tag;
      // Stream clock: a lost frame is a jump of the stream's frame number; tag
      // clock: the stream numbers frames consecutively, the tag is the step.
      wfs->deliver(s, tag_clock ? frame_no : std::uint64_t(t) + 1, std::uint64_t(t) + 1,
                   ack_word(tag(t - i0), tag(t - i0 - 1)));
      EXPECT_TRUE(rtc->step(std::chrono::nanoseconds(0)));
    }
    if (dm->written.size() > before && !late) record(dm->written.back().values, dm->written.back().tag);
    else record(command(t - 1), tag(t - 1));
    ++t;
  }
  // `frames` plant steps whose frames all arrive before the daemon wakes (it
  // was late), then the daemon handles what it will; an answer to a step is
  // applied if it came (in time while frames <= floor(delay)).
  void step_late_wake(int frames = 2) {
    const int i0 = int(std::floor(dm_model.delay));
    if (frames > i0) ADD_FAILURE() << "the frames of a late wake must not depend on each other's answers";
    std::vector<std::vector<float>> s;
    for (int j = 0; j < frames; ++j) s.push_back(wfs_frame(t + j));
    const std::size_t before = dm->written.size();
    for (int j = 0; j < frames; ++j) {
      ++frame_no;
      wfs->deliver(s[std::size_t(j)], std::uint64_t(t + j) + 1, std::uint64_t(t + j) + 1,
                   ack_word(tag(t + j - i0), tag(t + j - i0 - 1)));
    }
    while (rtc->step(std::chrono::nanoseconds(0))) {}
    for (int j = 0; j < frames; ++j, ++t) {
      const Written* answer = nullptr;
      for (std::size_t w = before; w < dm->written.size(); ++w)
        if (dm->written[w].tag == std::uint64_t(t) + 1) answer = &dm->written[w];
      if (answer) record(answer->values, answer->tag);
      else record(command(t - 1), tag(t - 1));
    }
  }
  const Written& last_telemetry() const { return tel->written.back(); }
  // The largest |POL - phi| of the last telemetry frame.
  float pol_error(int step_index) const {
    const auto p = phi(step_index);
    const auto& w = last_telemetry().values;
    float worst = 0.f;
    for (int i = 0; i < n; ++i) worst = std::max(worst, std::abs(w[std::size_t(i)] - p[std::size_t(i)]));
    return worst;
  }
  void expect_pol_is_phi(int step_index, const char* what) const {
    const auto p = phi(step_index);
    const auto& w = last_telemetry().values;
    for (int i = 0; i < n; ++i) EXPECT_NEAR(w[std::size_t(i)], p[std::size_t(i)], 2e-3f) << what << ", element " << i;
  }
};

}  // namespace rtctest
