#pragma once
// Helpers of the Rtc suites: a unique loop whose segments are removed, the
// base configuration, filters, and in-memory streams with explicit frame
// numbers and tags (what a stream adapter delivers, gaps included).
#include <unistd.h>

#include <chrono>
#include <cstdint>
#include <string>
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

// The newest delivered frame, with the frame number and tag given.
struct MemorySource final : FrameSource {
  std::uint32_t n_;
  std::vector<float> values;
  FrameMeta meta;
  explicit MemorySource(std::uint32_t n) : n_(n), values(n, 0.f) {}
  void deliver(const std::vector<float>& v, std::uint64_t frame, std::uint64_t tag) {
    values = v;
    meta.frame = frame, meta.tag = tag;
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

}  // namespace rtctest
