#pragma once
// The real-time controller of one loop (the aopredict-rtc daemon's engine).
//
// Per WFS frame, on the real-time thread (no allocation, lock or syscall
// other than the stream's wait, futex wakes and clock reads):
//   wait for a WFS frame (the newest, or an older unhandled one within
//   catch_up_frames of it) -> account for missed frames (the command history
//   advances with what the DM held; the POL history is filled by linear
//   interpolation for gaps of up to `order` frames, reset beyond) -> POL
//   reconstruction (u_applied from the DM's acknowledgement when dm_ack is
//   on) -> predict (F_0 . w(t) plus the prepared partial sum: n_target values) ->
//   command = CM . prediction, clipped -> DM stream (and the command history
//   a DM acknowledgement is read against) -> telemetry [POL,
//   command] with the frame's validity flags -> swap in a verified filter, if
//   one is ready -> prepare the partial sum for the next frame.
// WFS silent for stall_timeout_ms: the safe state (hold the last command, or
// zero it); on resume the history and POL state are reset.
// A helper thread verifies filters from the filter channel into a staging
// buffer (CRC, shape, finite values, meaning, noise and DC gain), re-opens a
// channel that was removed and re-created, reverts to the identity filter if
// the trainer falls silent (optional), logs every event once and publishes
// the status stream. Streams, flags and safe states: docs/rtc.md.
#include <atomic>
#include <chrono>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <Eigen/Core>

#include "aopredict/command_history.hpp"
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
  // Values the filter predicts (0: n_wfs). Fewer for a filter of targets (fit's targets,
  // docs/rtc.md): predicted value i pairs with POL value i, the identity is [I_k, 0] and
  // the CM is (n_act, n_target).
  int n_target = 0;
  int order = 12;          // frames of history in the filter
  double lag = 2.0;        // prediction lag of the filters, frames (recorded in status)
  double pol_delay = 2.0;  // frames between a command and its effect on the WFS (>= 1)
  float clip = 0.f;        // |command| limit per actuator, > 0
  // |command| the DM can apply per actuator (its stroke; 0: clip). Commands are
  // limited to min(clip, dm_stroke), so POL uses what the DM applies and
  // nothing winds up; a command limited at the stroke flags its frame saturated.
  float dm_stroke = 0.f;
  // Watchdog (0: off, else > 1): when the WFS residual RMS over about
  // watchdog_frames frames exceeds watchdog_factor times its level over the
  // last ~20 times as many while a filter from the channel is in use, the loop
  // returns to the identity filter (docs/rtc.md, "Watchdog").
  double watchdog_factor = 0;
  int watchdog_frames = 50;
  WaitMode wait = WaitMode::futex;
  std::vector<float> im;      // (n_wfs, n_act) row-major; empty: im_scale * identity
  std::vector<float> cm;      // (n_act, n_target) row-major; empty: cm_scale * identity
  float im_scale = 1, cm_scale = 1;  // -1, -1 for cacao's modal loop (docs/rtc.md)
  std::vector<float> filter;  // (n_target, order*n_wfs) row-major; empty: identity (unity-gain integrator)
  std::string wfs_stream = "wfs";
  // ImageStreamIO streams instead of aopredict's own (docs/design.md,
  // "ImageStreamIO streams"): the WFS read from, and the DM written to,
  // <name>.im.shm; "" for aopredict's.
  std::string wfs_isio, dm_isio;
  // Which values of the WFS stream's frame are the loop's n_wfs (a 2-D slope
  // map or image through its valid mask), with the frame's size; empty: all.
  std::vector<std::uint32_t> wfs_index;
  std::uint64_t wfs_frame_size = 0;
  std::vector<std::uint64_t> wfs_shape;  // the frame's numpy shape the mask was made for (empty: any)
  FileOwnerPolicy isio_policy;  // who may own the ImageStreamIO files
  std::uint32_t telemetry_slots = 8192;
  int filter_poll_us = 1000;  // helper thread's polling period; 0: yield between polls
  int status_period_ms = 100;
  // Frame clock: the WFS stream's frame numbers (frames the daemon missed),
  // or the WFS writer's tag (the sensor's own frame counter: also frames the
  // sensor lost).
  enum class Clock { stream, tag } frame_clock = Clock::stream;
  int stall_timeout_ms = 200;  // WFS silent this long: safe state
  enum class StallAction { hold, zero } stall_action = StallAction::hold;
  double trainer_max_age_s = 0;  // > 0: no new filter for this long reverts to the identity
  double noise_gain_max = 50;    // filter checks (FilterChecks)
  double dc_gain_max = 4;
  bool adopt_filter = false;  // use a filter published on the channel before the daemon started
  // DM acknowledgement: each WFS frame's aux names the commands the DM held
  // during its exposure (kAck*), and POL uses them instead of the delay model
  // (docs/rtc.md, "DM acknowledgement").
  bool dm_ack = false;
  // Woken with frames older than the newest unhandled (the daemon was late):
  // handle the last this many of them in order before the newest, instead of
  // skipping them, and never more than this many in a row (0: always the
  // newest). Capped at floor(pol_delay) - 1: older answers cannot reach the
  // DM in time (docs/rtc.md, "Frames handled late").
  int catch_up_frames = 1;
  // Identification probe (0: off): a white pseudo-random +-probe_rms added to
  // every actuator's command (command units), a function of (probe_seed, WFS
  // frame number, actuator) alone (probe_value), recorded in telemetry after
  // the command. aopredict.identify correlates it with the residual to find the
  // true delay and optical gain (docs/rtc.md, "Identification probe").
  float probe_rms = 0.f;
  std::uint64_t probe_seed = 1;
  // Another sensor (docs/rtc.md, "Other sensors"): aopredict.<loop>.<extra_stream>, n_extra
  // float32 values per reading, read without waiting at each WFS frame. The mean of its
  // newest readings since the previous frame (at most extra_ratio of them; a slower sensor's
  // last reading is held) follows the POL in the filter's input frame: the filter is
  // (n_target, order*(n_wfs + n_extra)). No reading for extra_stale_frames frames makes it
  // stale: the command then comes from fallback_filter ((n_target, order*n_wfs); empty: the
  // identity), until the sensor has been fresh for `order` frames again.
  std::string extra_stream;  // "": none
  int n_extra = 0;
  int extra_ratio = 1;
  int extra_stale_frames = 3;
  std::vector<float> fallback_filter;
};

// The probe added to actuator `actuator` of the command answering WFS frame
// `frame`: +-rms by one bit of a SplitMix64 hash of (seed, frame, actuator).
inline float probe_value(std::uint64_t seed, std::uint64_t frame, std::uint64_t actuator, float rms) noexcept {
  std::uint64_t z = seed * 0x9e3779b97f4a7c15ull + frame * 0xbf58476d1ce4e5b9ull + actuator * 0x94d049bb133111ebull;
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
  z ^= z >> 31;
  return (z >> 63) ? rms : -rms;
}

// A WFS frame's aux with dm_ack: the low 32 bits of the dm-stream tag of the
// command the DM held for u(t-i), and in the high 32 bits that of u(t-i-1)
// (read only for a fractional pol_delay); i = floor(pol_delay). 0: the DM's
// zero, no command yet (accepted only in the first floor(pol_delay) + 2 +
// kAckZeroFrames frames after start).
inline constexpr std::uint64_t ack_word(std::uint64_t newer_tag, std::uint64_t older_tag) noexcept {
  return (newer_tag & 0xffffffffu) | (older_tag << 32);
}
inline constexpr int kAckZeroFrames = 2;

// Indices of the float64 values of the status stream.
enum StatusField : int {
  st_frames, st_missed, st_bad, st_generation, st_rejects, st_swaps, st_p50_us, st_p99_us, st_p999_us,
  st_max_us, st_rate_hz, st_clipped, st_pid, st_uptime_s, st_wait_futex, st_accepted, st_lag, st_order,
  st_pol_delay, st_gaps, st_resets, st_stalls, st_stalled, st_reverts, st_wfs_errors, st_dm_errors,
  st_telemetry_errors, st_channel_errors, st_channel_reopens, st_status_errors, st_trainer_max_age_s,
  st_dm_ack, st_unacked, st_caught_up, st_saturated, st_watchdog_reverts, st_probe_rms, st_n_extra,
  st_extra_fallback, kStatusFields
};
// Their names, in stream order (docs/rtc.md; exported to Python as _core.STATUS_FIELDS).
inline constexpr const char* kStatusFieldNames[kStatusFields] = {
    "frames", "missed_frames", "bad_frames", "generation", "rejects", "swaps", "p50_us", "p99_us", "p999_us",
    "max_us", "rate_hz", "clipped", "pid", "uptime_s", "wait_futex", "accepted", "lag", "order",
    "pol_delay", "gaps", "resets", "stalls", "stalled", "reverts", "wfs_errors", "dm_errors",
    "telemetry_errors", "channel_errors", "channel_reopens", "status_errors", "trainer_max_age_s",
    "dm_ack", "unacked", "caught_up", "saturated", "watchdog_reverts", "probe_rms", "n_extra",
    "extra_fallback"};

// Values per telemetry frame: POL, command, the probe when it is on, and with another
// sensor the n_extra values the frame used and their age in frames.
inline std::uint32_t telemetry_n(const RtcConfig& c) noexcept {
  const int a = c.n_act ? c.n_act : c.n_wfs;
  return std::uint32_t(c.n_wfs + a + (c.probe_rms > 0 ? a : 0) + (c.n_extra > 0 ? c.n_extra + 1 : 0));
}

// Flush denormals to zero on this thread (FTZ and DAZ in MXCSR): a decaying
// filter state never drops into the slow denormal path.
void flush_denormals() noexcept;

class Rtc {
 public:
  // Validates the configuration, opens the WFS stream (ShmError if missing or
  // of another shape), attaches or creates dm, telemetry, status and the
  // filter channel. Throws std::invalid_argument / ShmError with the reason.
  explicit Rtc(RtcConfig cfg);
  // The same loop on other WFS/DM/telemetry streams (an adapter to another
  // stream library); status and the filter channel stay aopredict.<loop>.*.
  // n must be n_wfs, n_act and telemetry_n(cfg) (std::invalid_argument).
  Rtc(RtcConfig cfg, std::unique_ptr<FrameSource> wfs, std::unique_ptr<FrameSink> dm,
      std::unique_ptr<FrameSink> telemetry, std::unique_ptr<FrameSource> extra = nullptr);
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
  // Frames whose command was limited at the DM's stroke (dm_stroke).
  std::uint64_t saturated() const noexcept { return saturated_.load(std::memory_order_relaxed); }
  // Returns to the identity filter by the watchdog.
  std::uint64_t watchdog_reverts() const noexcept { return watchdog_reverts_.load(std::memory_order_relaxed); }
  std::uint64_t generation() const noexcept { return generation_.load(std::memory_order_relaxed); }
  std::uint64_t gaps() const noexcept { return gaps_.load(std::memory_order_relaxed); }
  std::uint64_t resets() const noexcept { return resets_.load(std::memory_order_relaxed); }
  std::uint64_t stalls() const noexcept { return stalls_.load(std::memory_order_relaxed); }
  bool stalled() const noexcept { return stalled_.load(std::memory_order_relaxed); }
  std::uint64_t wfs_errors() const noexcept { return wfs_errors_.load(std::memory_order_relaxed); }
  std::uint64_t dm_errors() const noexcept { return dm_errors_.load(std::memory_order_relaxed); }
  std::uint64_t telemetry_errors() const noexcept { return telemetry_errors_.load(std::memory_order_relaxed); }
  // Filters refused by the helper (bad CRC, shape, values, meaning or gain).
  std::uint64_t rejects() const noexcept { return rejects_.load(std::memory_order_relaxed); }
  std::uint64_t accepted() const noexcept { return accepted_.load(std::memory_order_relaxed); }
  std::uint64_t reverts() const noexcept { return reverts_.load(std::memory_order_relaxed); }
  std::uint64_t channel_errors() const noexcept { return channel_errors_.load(std::memory_order_relaxed); }
  std::uint64_t channel_reopens() const noexcept { return channel_reopens_.load(std::memory_order_relaxed); }
  std::uint64_t status_errors() const noexcept { return status_errors_.load(std::memory_order_relaxed); }
  // Frames whose DM acknowledgement named no known command (dm_ack only).
  std::uint64_t unacked() const noexcept { return unacked_.load(std::memory_order_relaxed); }
  // Frames handled after a newer one had arrived (catch_up_frames).
  std::uint64_t caught_up() const noexcept { return caught_up_.load(std::memory_order_relaxed); }
  // Frames whose command came from the fallback filter (the other sensor stale or not yet
  // fresh for `order` frames).
  std::uint64_t extra_fallback() const noexcept { return extra_fallback_.load(std::memory_order_relaxed); }
  // Readings of the other sensor left out: NaN/Inf, torn or overwritten, or a mean not finite.
  std::uint64_t extra_refused() const noexcept { return extra_refused_.load(std::memory_order_relaxed); }
  const RtcConfig& config() const noexcept { return cfg_; }
  // Run the helper's work once on the calling thread (tests: poll the
  // channel, check its segment, publish status). Not while the helper runs.
  void helper_tick();

 private:
  struct Streams {
    RtcConfig cfg;
    std::unique_ptr<FrameSource> wfs;
    std::unique_ptr<FrameSink> dm, telemetry;
    std::unique_ptr<FrameSource> extra;
  };
  struct HelperState;
  static Streams shm_streams(RtcConfig cfg);
  explicit Rtc(Streams s);
  void helper_loop();
  void helper_work(HelperState& h);
  void check_channel(HelperState& h);
  void stage_identity(std::atomic<std::uint64_t>& counter);
  void log_events(HelperState& h);
  void publish_status(std::vector<std::uint32_t>& scratch);
  FilterChecks filter_checks() const noexcept;
  void on_timeout() noexcept;
  std::uint64_t account(std::uint64_t index, std::uint64_t* flags) noexcept;
  void reset_history() noexcept;
  void watch_residual() noexcept;
  const float* acknowledged(std::uint64_t aux) noexcept;
  const float* acked_command(std::uint32_t tag32) const noexcept;
  void read_extra(bool late) noexcept;
  static void bump(std::atomic<std::uint64_t>& c, std::uint64_t by = 1) noexcept {
    c.store(c.load(std::memory_order_relaxed) + by, std::memory_order_relaxed);
  }

  RtcConfig cfg_;
  std::unique_ptr<FrameSource> wfs_;
  std::unique_ptr<FrameSink> dm_, telemetry_;
  std::unique_ptr<FrameSource> extra_;  // the other sensor (n_extra > 0)
  ShmWriter status_;
  std::unique_ptr<FilterConsumer> consumer_;  // helper thread's; null while the channel is unusable
  PolReconstructor pol_;
  Predictor predictor_;
  std::optional<Predictor> fallback_;  // the fallback filter, unless it is the identity
  Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor> cm_;

  // Per-frame buffers, allocated once.
  std::vector<float> s_, record_;            // WFS frame, [POL | command | probe]
  Eigen::VectorXf probe_;                    // this frame's probe (probe_rms > 0)
  std::vector<float> w_last_, w_fill_;      // last POL; a missed frame's interpolated POL [+ extra]
  std::vector<float> frame_in_;             // [POL | extra], the filter's input (n_extra > 0)
  std::vector<float> extra_value_, extra_read_, extra_sum_;  // in use; one reading; their mean
  std::uint64_t last_extra_ = 0;            // newest extra reading number consumed
  std::uint64_t extra_age_ = 0;             // frames since the last extra reading
  std::uint64_t extra_fresh_ = 0;           // frames in a row with a fresh extra input
  bool extra_ever_ = false;                 // a reading has come since start
  bool on_fallback_ = false;                // the last command came from the fallback
  Eigen::VectorXf prediction_, command_, previous_;
  CommandHistory sent_;           // commands written to dm, by tag (dm_ack)
  int catch_up_limit_;            // catch_up_frames, at most floor(pol_delay) - 1
  Eigen::VectorXf acked_, zero_;  // the acknowledged u_applied(t); the DM's zero
  std::uint64_t last_wfs_ = 0;     // newest WFS stream frame number handled (what wait_next follows)
  std::uint64_t last_index_ = 0;   // its number on the frame clock
  bool have_frame_ = false;        // a frame handled since start or reset
  int catch_up_run_ = 0;           // older frames handled in a row (catch_up_frames)
  std::uint64_t last_frame_ns_ = 0;
  std::uint64_t pending_flags_ = 0;  // flags for the next frame (filter swapped)
  std::vector<float> identity_;      // the integrator, for a revert (empty if reverts are off)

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

  // Counters: written by one thread (relaxed), read by the other.
  std::atomic<std::uint64_t> frames_{0}, missed_{0}, bad_{0}, swaps_{0}, clipped_{0}, generation_{0};
  std::atomic<std::uint64_t> gaps_{0}, resets_{0}, stalls_{0}, wfs_errors_{0}, dm_errors_{0}, telemetry_errors_{0};
  std::atomic<bool> stalled_{false};
  std::atomic<std::uint64_t> rejects_{0}, accepted_{0}, reverts_{0}, channel_errors_{0}, channel_reopens_{0};
  std::atomic<std::uint64_t> status_errors_{0};  // helper thread only
  std::atomic<std::uint64_t> unacked_{0}, caught_up_{0}, saturated_{0}, watchdog_reverts_{0};
  std::atomic<std::uint64_t> extra_fallback_{0}, extra_refused_{0};
  // Watchdog: residual power averages (real-time thread), and its request to the helper.
  double wd_fast_ = 0, wd_slow_ = 0;
  std::uint64_t wd_frames_ = 0, wd_armed_at_ = 0;  // frames watched; armed after this many
  std::atomic<std::uint64_t> wd_fire_gen_{0};      // a request to revert this generation (0: none)
  std::atomic<std::uint64_t> accepted_ns_{0};  // when the filter in use was verified (0: not from the channel)
  std::uint64_t start_ns_ = 0;
  std::unique_ptr<HelperState> helper_state_;

  std::atomic<bool> helper_stop_{false};
  std::thread helper_;
};

}  // namespace aopredict
