#pragma once
// The real-time controller of one loop (the aopredict-rtc daemon's engine).
//
// Per WFS frame, on the real-time thread (no allocation, lock or syscall
// other than the stream's wait and clock reads):
//   wait for a WFS frame -> POL reconstruction -> predict (F_0 . w(t) plus the
//   prepared partial sum) -> command = CM . prediction, clipped -> DM stream ->
//   telemetry [POL, command] -> swap in a verified filter, if one is ready ->
//   prepare the partial sum for the next frame.
// A helper thread verifies filters from the filter channel into a staging
// buffer (CRC, shape, finite values) and publishes the status stream.
// Streams and their metadata: docs/rtc.md.
#include <atomic>
#include <chrono>
#include <cstdint>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include <Eigen/Core>

#include "aopredict/filter_channel.hpp"
#include "aopredict/filter_matrix.hpp"
#include "aopredict/frame_stream.hpp"
#include "aopredict/pol.hpp"
#include "aopredict/predictor.hpp"
#include "aopredict/shm_stream.hpp"

namespace aopredict {

struct RtcConfig {
  std::string loop;
  int n_wfs = 0;           // WFS values per frame (m)
  int n_act = 0;           // DM actuators; 0: n_wfs (zonal, CM = identity)
  int order = 12;          // frames of history in the filter
  double lag = 2.0;        // prediction lag of the filters, frames (recorded in status)
  double pol_delay = 2.0;  // frames between a command and its effect on the WFS (>= 1)
  float clip = 0.f;        // |command| limit per actuator, > 0
  WaitMode wait = WaitMode::futex;
  std::vector<float> im;      // (n_wfs, n_act) row-major; empty: identity
  std::vector<float> cm;      // (n_act, n_wfs) row-major; empty: identity
  std::vector<float> filter;  // (n_wfs, order*n_wfs) row-major; empty: identity (unity-gain integrator)
  std::string wfs_stream = "wfs";
  std::uint32_t telemetry_slots = 8192;
  int filter_poll_us = 1000;  // helper thread's polling period; 0: yield between polls
  int status_period_ms = 100;
};

// Indices of the float64 values of the status stream.
enum StatusField : int {
  st_frames, st_missed, st_bad, st_generation, st_rejects, st_swaps, st_p50_us, st_p99_us, st_p999_us,
  st_max_us, st_rate_hz, st_clipped, st_pid, st_uptime_s, st_wait_futex, st_accepted, st_lag, st_order,
  kStatusFields
};
// Their names, in stream order (docs/rtc.md; exported to Python as _core.STATUS_FIELDS).
inline constexpr const char* kStatusFieldNames[kStatusFields] = {
    "frames", "missed_frames", "bad_frames", "generation", "rejects", "swaps", "p50_us", "p99_us", "p999_us",
    "max_us", "rate_hz", "clipped", "pid", "uptime_s", "wait_futex", "accepted", "lag", "order"};

class Rtc {
 public:
  // Validates the configuration, opens the WFS stream (ShmError if missing or
  // of another shape), attaches or creates dm, telemetry, status and the
  // filter channel. Throws std::invalid_argument / ShmError with the reason.
  explicit Rtc(RtcConfig cfg);
  // The same loop on other WFS/DM/telemetry streams (an adapter to another
  // stream library); status and the filter channel stay aopredict.<loop>.*.
  // n must be n_wfs, n_act and n_wfs + n_act (std::invalid_argument).
  Rtc(RtcConfig cfg, std::unique_ptr<FrameSource> wfs, std::unique_ptr<FrameSink> dm,
      std::unique_ptr<FrameSink> telemetry);
  ~Rtc();
  Rtc(const Rtc&) = delete;
  Rtc& operator=(const Rtc&) = delete;

  // Handle the next WFS frame; false if none came within timeout.
  bool step(std::chrono::nanoseconds timeout) noexcept;
  // Helper thread (filters, status) plus step() until stop is set.
  void run(const std::atomic<bool>& stop);
  // Start / stop the helper thread alone (run() does both).
  void start_helper();
  void stop_helper();

  std::uint64_t frames() const noexcept { return frames_.load(std::memory_order_acquire); }
  std::uint64_t missed() const noexcept { return missed_.load(std::memory_order_relaxed); }
  std::uint64_t bad() const noexcept { return bad_.load(std::memory_order_relaxed); }
  std::uint64_t swaps() const noexcept { return swaps_.load(std::memory_order_relaxed); }
  std::uint64_t clipped() const noexcept { return clipped_.load(std::memory_order_relaxed); }
  std::uint64_t generation() const noexcept { return generation_.load(std::memory_order_relaxed); }
  // Filters refused by the helper (bad CRC, shape or values); read it after stop_helper().
  std::uint64_t rejects() const noexcept { return consumer_.rejects(); }
  const RtcConfig& config() const noexcept { return cfg_; }

 private:
  struct Streams {
    RtcConfig cfg;
    std::unique_ptr<FrameSource> wfs;
    std::unique_ptr<FrameSink> dm, telemetry;
  };
  static Streams shm_streams(RtcConfig cfg);
  explicit Rtc(Streams s);
  void helper_loop();
  void publish_status(std::vector<std::uint32_t>& scratch);

  RtcConfig cfg_;
  std::unique_ptr<FrameSource> wfs_;
  std::unique_ptr<FrameSink> dm_, telemetry_;
  ShmWriter status_;
  FilterConsumer consumer_;
  PolReconstructor pol_;
  Predictor predictor_;
  Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor> cm_;

  // Per-frame buffers, allocated once.
  std::vector<float> s_, s_good_, record_;  // WFS frame, last good one, [POL | command]
  Eigen::VectorXf prediction_, command_, previous_;
  bool have_good_ = false;
  std::uint64_t last_wfs_ = 0;  // newest WFS frame number handled

  // Filter hand-over: the helper fills staging_ while ready_ is false, then
  // sets it (release); the real-time thread swaps and clears it (release).
  FilterMatrix staging_;
  std::uint64_t staging_generation_ = 0;
  std::atomic<bool> ready_{false};

  // Latency samples for the status stream: written by the real-time thread,
  // read by the helper (single producer, relaxed values, release count).
  static constexpr std::size_t kSamples = 1u << 16;
  std::vector<std::atomic<std::uint64_t>> sample_t_;   // command time, ns
  std::vector<std::atomic<std::uint32_t>> sample_ns_;  // WFS arrival -> command written, ns

  // Counters: written by the real-time thread only (relaxed), read by the helper.
  std::atomic<std::uint64_t> frames_{0}, missed_{0}, bad_{0}, swaps_{0}, clipped_{0}, generation_{0};
  std::uint64_t start_ns_ = 0;

  std::atomic<bool> helper_stop_{false};
  std::thread helper_;
};

}  // namespace aopredict
