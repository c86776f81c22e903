// The real-time controller: per-frame path, filter hand-over, status.
#include "aopredict/rtc.hpp"

#include "aopredict/isio.hpp"

#include <pthread.h>
#include <sched.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <stdexcept>
#include <string>

#include "aopredict/finite.hpp"
#include "shm_util.hpp"

#if defined(__x86_64__) || defined(__i386__)
#include <xmmintrin.h>
#endif

namespace aopredict {

namespace {

constexpr std::uint32_t kDmSlots = 64;
constexpr std::uint32_t kStatusSlots = 8;

void require(bool ok, const std::string& what) {
  if (!ok) throw std::invalid_argument("rtc config: " + what);
}

bool finite_all(const std::vector<float>& v) { return all_finite(v.data(), v.size()); }

// The identity filter [I, 0, ..., 0] (k, order*n) row-major: the unity-gain integrator on
// POL, predicted value i from POL value i (k <= n: the integrator in target space).
std::vector<float> identity_filter(std::size_t k, std::size_t n, std::size_t order) {
  std::vector<float> f(k * n * order, 0.f);
  for (std::size_t i = 0; i < k; ++i) f[i * n * order + i] = 1.f;
  return f;
}

constexpr double kMaxPolDelay = 1000;

// Commands kept for the DM acknowledgement: those the exposure can name
// (floor(pol_delay) + 2) plus a margin for a DM that holds an old one.
int ack_depth(double pol_delay) { return 64 + 2 * (int(std::floor(pol_delay)) + 2); }

RtcConfig checked(RtcConfig c) {
  require(c.n_wfs >= 1 && std::uint32_t(c.n_wfs) <= kShmMaxN, "n_wfs must be 1.." + std::to_string(kShmMaxN));
  if (c.n_act == 0) c.n_act = c.n_wfs;
  if (c.n_target == 0) c.n_target = c.n_wfs;
  require(c.n_target >= 1 && c.n_target <= c.n_wfs, "n_target must be 1..n_wfs");
  require(c.n_extra >= 0 && std::uint32_t(c.n_extra) <= kShmMaxN, "n_extra must be 0.." + std::to_string(kShmMaxN));
  require((c.n_extra > 0) == !c.extra_stream.empty(), "an extra stream needs n_extra > 0, and n_extra a stream");
  require(c.extra_stream.empty() || (c.extra_stream != c.wfs_stream && c.extra_stream != "dm" &&
                                     c.extra_stream != "telemetry" && c.extra_stream != "status" &&
                                     c.extra_stream != "filter"),
          "the extra stream must be a stream of its own");
  require(c.extra_ratio >= 1 && c.extra_ratio <= 1024, "extra_ratio must be 1..1024 readings per frame");
  require(c.extra_stale_frames >= 1 && c.extra_stale_frames <= 1000000, "extra_stale_frames must be >= 1");
  require(c.fallback_filter.empty() || c.n_extra > 0, "fallback_filter is for a loop with an extra stream");
  require(c.n_act >= 1 && std::uint32_t(c.n_act) <= kShmMaxN, "n_act must be 1.." + std::to_string(kShmMaxN));
  require(std::isfinite(c.probe_rms) && c.probe_rms >= 0, "probe_rms must be finite and >= 0 (0: off)");
  require(std::uint64_t(c.n_wfs) + std::uint64_t(c.n_act) * (c.probe_rms > 0 ? 2 : 1) +
                  (c.n_extra > 0 ? std::uint64_t(c.n_extra) + 1 : 0) <= kShmMaxN,
          "the telemetry frame (n_wfs + n_act, + n_act with the probe, + n_extra + 1 with an extra stream) must be <= " +
              std::to_string(kShmMaxN));
  require(c.order >= 1, "order must be >= 1");
  std::uint64_t filter_size = 0;
  require(shm_util::mul_ok(std::uint64_t(c.n_wfs), std::uint64_t(c.n_wfs) + std::uint64_t(c.n_extra),
                           std::uint64_t(c.order), &filter_size) &&
              filter_size <= kFilterMaxElems,
          "n_wfs * (n_wfs + n_extra) * order exceeds the filter limit of " + std::to_string(kFilterMaxElems) + " values");
  require(std::isfinite(c.lag) && c.lag > 0, "lag must be > 0");
  require(std::isfinite(c.pol_delay) && c.pol_delay >= 1 && c.pol_delay <= kMaxPolDelay,
          "pol_delay must be 1.." + std::to_string(int(kMaxPolDelay)) + " frames");
  require(std::isfinite(c.clip) && c.clip > 0, "command clip must be finite and > 0");
  require(std::isfinite(c.dm_stroke) && c.dm_stroke >= 0, "dm_stroke must be finite and >= 0 (0: none)");
  require(c.probe_rms < std::min(c.clip, c.dm_stroke > 0 ? c.dm_stroke : c.clip),
          "probe_rms must be below the command clip and the DM stroke");
  const auto n = std::size_t(c.n_wfs), a = std::size_t(c.n_act), k = std::size_t(c.n_target);
  const auto m_in = n + std::size_t(c.n_extra);
  require(c.im.empty() || c.im.size() == n * a, "interaction matrix must be (n_wfs, n_act)");
  require(c.cm.empty() || c.cm.size() == a * k, "control matrix must be (n_act, n_target)");
  require(!c.im.empty() || a == n, "without an interaction matrix n_act must equal n_wfs");
  require(!c.cm.empty() || a == k, "without a control matrix n_act must equal n_target");
  require(c.filter.empty() || c.filter.size() == k * m_in * std::size_t(c.order),
          "filter must be (n_target, order*(n_wfs + n_extra))");
  require(c.fallback_filter.empty() || c.fallback_filter.size() == k * n * std::size_t(c.order),
          "fallback_filter must be (n_target, order*n_wfs)");
  require(finite_all(c.im) && finite_all(c.cm) && finite_all(c.filter) && finite_all(c.fallback_filter),
          "matrices must be finite");
  require(std::isfinite(c.im_scale) && c.im_scale != 0 && (c.im.empty() || c.im_scale == 1),
          "im_scale must be finite, non-zero, and 1 with an interaction matrix");
  require(std::isfinite(c.cm_scale) && c.cm_scale != 0 && (c.cm.empty() || c.cm_scale == 1),
          "cm_scale must be finite, non-zero, and 1 with a control matrix");
  require(c.telemetry_slots >= 2, "telemetry needs >= 2 slots");
  require(c.wfs_isio.empty() || c.wfs_isio != c.dm_isio, "the WFS and DM streams must differ");
  require(c.wfs_isio.empty() || !c.dm_ack,
          "dm_ack needs aopredict's WFS stream: an ImageStreamIO frame names no DM command");
  require(c.wfs_index.empty() || (c.wfs_index.size() == n && !c.wfs_isio.empty()),
          "wfs_index needs an ImageStreamIO WFS stream and n_wfs entries");
  for (std::size_t i = 0; i < c.wfs_index.size(); ++i)
    require(c.wfs_index[i] < c.wfs_frame_size && (i == 0 || c.wfs_index[i] > c.wfs_index[i - 1]),
            "wfs_index must increase and stay below the frame size");
  require(c.filter_poll_us >= 0 && c.status_period_ms >= 1, "bad helper periods");
  require(c.stall_timeout_ms >= 1, "stall_timeout_ms must be >= 1");
  require(std::isfinite(c.trainer_max_age_s) && c.trainer_max_age_s >= 0, "trainer_max_age_s must be >= 0");
  require(c.noise_gain_max > 0 && c.dc_gain_max > 0, "noise_gain_max and dc_gain_max must be > 0");
  require(c.catch_up_frames >= 0 && c.catch_up_frames <= 64, "catch_up_frames must be 0..64");
  require(std::isfinite(c.watchdog_factor) && (c.watchdog_factor == 0 || c.watchdog_factor > 1),
          "watchdog_factor must be 0 (off) or > 1");
  require(c.watchdog_frames >= 2 && c.watchdog_frames <= 100000, "watchdog_frames must be 2..100000");
  if (c.filter.empty()) c.filter = identity_filter(k, m_in, std::size_t(c.order));
  return c;
}

// The loop's filter channel, created empty if missing (the trainer re-attaches
// to it). Throws ShmError if it exists and is unusable.
std::unique_ptr<FilterConsumer> open_filter_channel(const std::string& loop, int k, int m, int order,
                                                    const FilterChecks& checks, bool adopt) {
  for (int attempt = 0;; ++attempt) {
    try {
      return std::make_unique<FilterConsumer>(FilterConsumer::open(loop, k, m, order, checks, adopt));
    } catch (const ShmError&) {
      if (access(("/dev/shm/" + shm_name(loop, "filter")).c_str(), F_OK) == 0 || attempt > 0) throw;
    }
    try {
      FilterPublisher::create(loop, k, m, order);  // released at once: the trainer re-attaches to it
    } catch (const ShmError&) {
      // created concurrently by a trainer: open it on the next attempt
    }
  }
}

std::uint64_t ms_to_ns(int ms) { return std::uint64_t(ms) * 1000000ull; }

}  // namespace

Rtc::Streams Rtc::shm_streams(RtcConfig cfg) {
  cfg = checked(std::move(cfg));
  Streams s{cfg, nullptr, nullptr, nullptr, nullptr};
  if (cfg.wfs_isio.empty())
    s.wfs = std::make_unique<ShmFrameSource>(cfg.loop, cfg.wfs_stream, std::uint32_t(cfg.n_wfs));
  else
    s.wfs = std::make_unique<isio::IsioFrameSource>(cfg.wfs_isio, std::uint32_t(cfg.n_wfs), cfg.isio_policy,
                                                    cfg.wfs_index, cfg.wfs_frame_size, cfg.wfs_shape);
  if (cfg.dm_isio.empty()) {
    s.dm = std::make_unique<ShmFrameSink>(cfg.loop, "dm", std::uint32_t(cfg.n_act), kDmSlots);
  } else {
    auto dm = std::make_unique<isio::IsioFrameSink>(cfg.dm_isio, std::uint32_t(cfg.n_act), cfg.isio_policy);
    const auto* wfs = dynamic_cast<const isio::IsioFrameSource*>(s.wfs.get());
    if (wfs && wfs->dev() == dm->dev() && wfs->ino() == dm->ino())
      throw ShmError("the WFS and DM streams are the same file: the loop would read its own commands");
    s.dm = std::move(dm);
  }
  s.telemetry = std::make_unique<ShmFrameSink>(cfg.loop, "telemetry", telemetry_n(cfg), cfg.telemetry_slots);
  if (cfg.n_extra > 0)
    s.extra = std::make_unique<ShmHandoverSource>(cfg.loop, cfg.extra_stream, std::uint32_t(cfg.n_extra));
  return s;
}

Rtc::Rtc(RtcConfig cfg) : Rtc(shm_streams(std::move(cfg))) {}

Rtc::Rtc(RtcConfig cfg, std::unique_ptr<FrameSource> wfs, std::unique_ptr<FrameSink> dm,
         std::unique_ptr<FrameSink> telemetry, std::unique_ptr<FrameSource> extra)
    : Rtc(Streams{checked(std::move(cfg)), std::move(wfs), std::move(dm), std::move(telemetry), std::move(extra)}) {}

struct Rtc::HelperState {
  struct Event {
    const char* what;
    const std::atomic<std::uint64_t>* counter;
    std::uint64_t logged = 0;
    std::chrono::steady_clock::time_point next{};
  };
  std::vector<std::uint32_t> scratch;
  std::vector<Event> events;
  std::chrono::steady_clock::time_point next_status{}, next_check{}, next_verified_log{};
  std::chrono::steady_clock::time_point next_reject_log{};
  std::uint64_t verified = 0, logged_rejects = 0;
  std::string channel_error;
  std::pair<dev_t, ino_t> channel_id{0, 0};  // the channel segment last opened or refused
  bool logged_stall = false;
};

void flush_denormals() noexcept {
#if defined(__x86_64__) || defined(__i386__)
  _mm_setcsr(_mm_getcsr() | 0x8040u);  // FTZ (bit 15) and DAZ (bit 6)
#endif
}

FilterChecks Rtc::filter_checks() const noexcept {
  FilterChecks c;
  c.lag = cfg_.lag;
  c.pol_delay = cfg_.pol_delay;
  c.noise_gain_max = cfg_.noise_gain_max;
  c.dc_gain_max = cfg_.dc_gain_max;
  return c;
}

Rtc::Rtc(Streams st)
    : cfg_(std::move(st.cfg)),
      wfs_(std::move(st.wfs)),
      dm_(std::move(st.dm)),
      telemetry_(std::move(st.telemetry)),
      extra_(std::move(st.extra)),
      status_(ShmWriter::attach(cfg_.loop, "status", kStatusFields, kStatusSlots, ElemType::float64)),
      pol_(cfg_.n_wfs, cfg_.pol_delay, cfg_.im.empty() ? nullptr : cfg_.im.data(), cfg_.n_act, cfg_.im_scale),
      predictor_(cfg_.filter.data(), cfg_.n_target, cfg_.n_wfs + cfg_.n_extra, cfg_.order),
      s_(std::size_t(cfg_.n_wfs), 0.f),
      record_(std::size_t(telemetry_n(cfg_)), 0.f),
      probe_(Eigen::VectorXf::Zero(cfg_.probe_rms > 0 ? cfg_.n_act : 0)),
      w_last_(std::size_t(cfg_.n_wfs), 0.f),
      w_fill_(std::size_t(cfg_.n_wfs + cfg_.n_extra), 0.f),
      frame_in_(std::size_t(cfg_.n_extra > 0 ? cfg_.n_wfs + cfg_.n_extra : 0), 0.f),
      extra_value_(std::size_t(cfg_.n_extra), 0.f),
      extra_read_(std::size_t(cfg_.n_extra), 0.f),
      extra_sum_(std::size_t(cfg_.n_extra), 0.f),
      prediction_(Eigen::VectorXf::Zero(cfg_.n_target)),
      command_(Eigen::VectorXf::Zero(cfg_.n_act)),
      previous_(Eigen::VectorXf::Zero(cfg_.n_act)),
      sent_(cfg_.n_act, ack_depth(cfg_.pol_delay)),
      catch_up_limit_(std::min(cfg_.catch_up_frames, int(std::floor(cfg_.pol_delay)) - 1)),
      acked_(Eigen::VectorXf::Zero(cfg_.n_act)),
      zero_(Eigen::VectorXf::Zero(cfg_.n_act)),
      staging_(cfg_.filter.data(), cfg_.n_target, cfg_.n_wfs + cfg_.n_extra, cfg_.order),
      sample_t_(kSamples),
      sample_ns_(kSamples),
      helper_state_(std::make_unique<HelperState>()) {
  require(wfs_ && wfs_->n() == std::uint32_t(cfg_.n_wfs), "the WFS source must give n_wfs values per frame");
  require(dm_ && dm_->n() == std::uint32_t(cfg_.n_act), "the DM sink must take n_act values per frame");
  require(telemetry_ && telemetry_->n() == telemetry_n(cfg_),
          "the telemetry sink must take n_wfs + n_act values per frame (+ n_act with the probe, + n_extra + 1 "
          "with an extra stream)");
  require(cfg_.n_extra == 0 || (extra_ && extra_->n() == std::uint32_t(cfg_.n_extra)),
          "the extra source must give n_extra values per reading");
  require(cfg_.n_extra > 0 || !extra_, "an extra source needs n_extra > 0");
  if (!cfg_.fallback_filter.empty())
    fallback_.emplace(cfg_.fallback_filter.data(), cfg_.n_target, cfg_.n_wfs, cfg_.order);
  if (extra_) last_extra_ = extra_->frame_counter();  // readings from now on
  if (!cfg_.cm.empty()) cm_ = Eigen::Map<const decltype(cm_)>(cfg_.cm.data(), cfg_.n_act, cfg_.n_target);
  if (cfg_.trainer_max_age_s > 0 || cfg_.watchdog_factor > 0)
    identity_ = identity_filter(std::size_t(cfg_.n_target), std::size_t(cfg_.n_wfs + cfg_.n_extra),
                                std::size_t(cfg_.order));
  // A channel that exists but is unusable (not ours, another shape or loop)
  // is refused, logged and re-checked every second; the loop runs without it.
  const std::string channel = shm_name(cfg_.loop, "filter");
  try {
    consumer_ = open_filter_channel(cfg_.loop, cfg_.n_target, cfg_.n_wfs + cfg_.n_extra, cfg_.order,
                                    filter_checks(), cfg_.adopt_filter);
    helper_state_->channel_id = {consumer_->mapping().dev(), consumer_->mapping().ino()};
  } catch (const ShmError& e) {
    helper_state_->channel_id = shm_segment_id(channel);
    helper_state_->channel_error = e.what();
    bump(channel_errors_);
    std::fprintf(stderr, "aopredict-rtc[%s]: filter channel refused: %s\n", cfg_.loop.c_str(), e.what());
  }
  HelperState& h = *helper_state_;
  h.events = {{"missed WFS frames", &missed_}, {"frame gaps", &gaps_}, {"history resets", &resets_},
              {"WFS stalls (safe state)", &stalls_}, {"WFS stream errors", &wfs_errors_},
              {"DM stream errors", &dm_errors_}, {"telemetry stream errors", &telemetry_errors_},
              {"filter channel errors", &channel_errors_}, {"filter channel re-opened", &channel_reopens_},
              {"status stream errors", &status_errors_},
              {"frames whose DM acknowledgement names no known command (POL from the delay model)", &unacked_},
              {"reverted to the identity filter (watchdog: the WFS residual grew)", &watchdog_reverts_},
              {"reverted to the identity filter (trainer silent)", &reverts_},
              {"frames on the fallback filter (the other sensor stale)", &extra_fallback_},
              {"other sensor's readings refused (NaN/Inf, torn or overwritten)", &extra_refused_}};
  last_wfs_ = wfs_->frame_counter();  // start with the next frame, not the backlog
  wd_armed_at_ = 60 * std::uint64_t(cfg_.watchdog_frames);  // three slow time constants
  start_ns_ = monotonic_ns();
}

Rtc::~Rtc() { stop_helper(); }

void Rtc::reset_history() noexcept {
  pol_.reset(previous_.data(), std::size_t(cfg_.n_act));  // the DM holds previous_
  predictor_.reset();
  if (fallback_) fallback_->reset();
  extra_fresh_ = 0;  // the history holds no fresh extra input any more
  have_frame_ = false;
  bump(resets_);
  // The loop re-converges from scratch: not a divergence.
  wd_fast_ = std::min(wd_fast_, wd_slow_);
  wd_armed_at_ = std::max(wd_armed_at_, wd_frames_ + 3 * std::uint64_t(cfg_.watchdog_frames));
}

// Before the POL of frame `index`: advance the command history over the
// frames that never came (the DM held previous_), or reset it. Returns how
// many missed frames the POL history must be filled with (0 after a reset).
std::uint64_t Rtc::account(std::uint64_t index, std::uint64_t* flags) noexcept {
  if (stalled_.load(std::memory_order_relaxed)) {  // resume after the safe state
    stalled_.store(false, std::memory_order_relaxed);
    reset_history();
    *flags |= frame_reset;
    return 0;
  }
  if (!have_frame_) {
    // The first frame: the POL state knows nothing of what the DM held before.
    if (frames_.load(std::memory_order_relaxed) == 0) *flags |= frame_reset;
    return 0;
  }
  if (index <= last_index_) {  // re-delivered, or the sensor's counter went back (restart)
    reset_history();
    *flags |= frame_stale | frame_reset;
    return 0;
  }
  const std::uint64_t k = index - last_index_ - 1;
  if (k == 0) return 0;
  bump(missed_, k);
  bump(gaps_);
  *flags |= frame_gap;
  if (k > std::uint64_t(cfg_.order)) {  // the whole history window is inside the gap
    reset_history();
    *flags |= frame_reset;
    return 0;
  }
  for (std::uint64_t j = 0; j < k; ++j) pol_.hold(previous_.data(), std::size_t(cfg_.n_act));
  return k;
}

// The command a DM acknowledgement names: one sent (by its tag's low 32
// bits), or, for tag 0 in the first frames, the DM's zero. Null if unknown.
const float* Rtc::acked_command(std::uint32_t tag32) const noexcept {
  const auto early = std::uint64_t(std::floor(cfg_.pol_delay)) + 2 + kAckZeroFrames;
  if (tag32 == 0 && frames_.load(std::memory_order_relaxed) < early) return zero_.data();
  return sent_.find(tag32);  // 0 later: a tag whose low 32 bits are 0, or unknown
}

// u_applied(t) from the WFS frame's acknowledgement (ack_word), weighted as
// the delay model weighs u(t-i) and u(t-i-1); null if a command is unknown.
const float* Rtc::acknowledged(std::uint64_t aux) noexcept {
  const double f = cfg_.pol_delay - std::floor(cfg_.pol_delay);
  const float* newer = acked_command(std::uint32_t(aux));
  if (!newer) return nullptr;
  using CVec = Eigen::Map<const Eigen::VectorXf>;
  if (f == 0) return newer;
  const float* older = acked_command(std::uint32_t(aux >> 32));
  if (!older) return nullptr;
  acked_.noalias() = float(1 - f) * CVec(newer, cfg_.n_act) + float(f) * CVec(older, cfg_.n_act);
  return acked_.data();
}

// The watchdog's averages of the WFS residual power: fast over ~watchdog_frames,
// slow over 20 times as many (frozen while a trained filter holds the fast one
// above the limit). Armed once the slow one has settled, and again after a
// history reset; a request names the generation it is about.
void Rtc::watch_residual() noexcept {
  double p = 0;
  for (float v : s_) p += double(v) * double(v);
  p /= double(s_.size());
  const double a_fast = 1.0 / cfg_.watchdog_frames, a_slow = a_fast / 20;
  wd_fast_ += a_fast * (p - wd_fast_);
  ++wd_frames_;
  const std::uint64_t gen = generation_.load(std::memory_order_relaxed);
  const bool armed = wd_frames_ > wd_armed_at_ && wd_slow_ > 0;
  if (armed && gen != 0 && wd_fast_ > cfg_.watchdog_factor * cfg_.watchdog_factor * wd_slow_) {
    if (wd_fire_gen_.load(std::memory_order_relaxed) == 0) wd_fire_gen_.store(gen, std::memory_order_release);
    return;
  }
  wd_slow_ += (wd_frames_ == 1 ? 1.0 : a_slow) * (p - wd_slow_);
}

void Rtc::on_timeout() noexcept {
  if (last_frame_ns_ == 0 || stalled_.load(std::memory_order_relaxed)) return;
  const std::uint64_t now = monotonic_ns();
  if (now - last_frame_ns_ < ms_to_ns(cfg_.stall_timeout_ms)) return;
  stalled_.store(true, std::memory_order_relaxed);
  bump(stalls_);
  if (cfg_.stall_action == RtcConfig::StallAction::zero) {
    previous_.setZero();
    const auto a = std::size_t(cfg_.n_act);
    if (dm_->write(previous_.data(), a, last_wfs_, generation_.load(std::memory_order_relaxed), now,
                   frame_reset) != ShmStatus::ok)
      bump(dm_errors_);
    sent_.record(last_wfs_, previous_.data());
  }
}

// The other sensor's readings since the last frame: the mean of the newest extra_ratio of
// them that read whole and finite, if finite itself, becomes the extra input; none leaves
// the last one held and ages it. A frame handled late (an older one before the newest)
// takes no readings: they belong to the newer frame. A stream re-opened by the helper, or
// a counter that went back (the writer restarted, or a rewritten header restored), starts
// the count anew. At most extra_ratio reads per frame, whatever the header says.
// extra_fresh_ counts the frames in a row it has been fresh (age < extra_stale_frames).
void Rtc::read_extra(bool late) noexcept {
  const std::size_t p = std::size_t(cfg_.n_extra);
  if (extra_->refresh()) last_extra_ = extra_->frame_counter();
  const std::uint64_t counter = extra_->frame_counter();
  std::uint64_t got = 0;
  if (counter < last_extra_) {
    last_extra_ = counter;
  } else if (counter > last_extra_ && !late) {
    const std::uint64_t take = std::min<std::uint64_t>(counter - last_extra_, std::uint64_t(cfg_.extra_ratio));
    std::fill(extra_sum_.begin(), extra_sum_.end(), 0.f);
    for (std::uint64_t i = 0; i < take; ++i) {  // counter - i >= last_extra_ + 1 >= 1
      FrameMeta m;
      if (extra_->read_frame(counter - i, extra_read_.data(), p, &m) != ShmStatus::ok ||
          !all_finite(extra_read_.data(), p)) {
        bump(extra_refused_);
        continue;
      }
      for (std::size_t j = 0; j < p; ++j) extra_sum_[j] += extra_read_[j];
      ++got;
    }
    if (got > 1)
      for (std::size_t j = 0; j < p; ++j) extra_sum_[j] /= float(got);
    if (got && !all_finite(extra_sum_.data(), p)) {  // finite readings whose sum is not
      bump(extra_refused_);
      got = 0;
    }
    if (got) std::copy(extra_sum_.begin(), extra_sum_.end(), extra_value_.begin());
    last_extra_ = counter;
  }
  if (got) {
    extra_age_ = 0;
    extra_ever_ = true;
  } else if (!late) {
    ++extra_age_;
  }
  if (!extra_ever_ || extra_age_ >= std::uint64_t(cfg_.extra_stale_frames)) extra_fresh_ = 0;
  else ++extra_fresh_;
}

bool Rtc::step(std::chrono::nanoseconds timeout) noexcept {
  const auto n = std::size_t(cfg_.n_wfs), a = std::size_t(cfg_.n_act);
  std::uint64_t counter = 0;
  const bool waiting = wfs_->frame_counter() > last_wfs_;  // a frame came while we were busy
  const ShmStatus ws = wfs_->wait_next(last_wfs_, timeout, &counter, cfg_.wait);
  if (ws != ShmStatus::ok) {
    if (ws != ShmStatus::timeout) {  // an unusable stream answers at once: do not spin on it
      bump(wfs_errors_);
      const auto nap = std::min<std::chrono::nanoseconds>(timeout, std::chrono::milliseconds(10));
      const timespec ts{time_t(nap.count() / 1000000000LL), long(nap.count() % 1000000000LL)};
      nanosleep(&ts, nullptr);
    }
    on_timeout();
    return false;
  }
  const std::uint64_t t_wake = monotonic_ns();
  FrameMeta meta;
  // Late (frames unhandled before the newest): those within catch_up_frames of
  // it first, in order, but at most catch_up_frames running, so that an
  // overloaded loop cannot stay behind.
  const std::uint64_t behind = counter > last_wfs_ + 1 ? counter - last_wfs_ - 1 : 0;
  const auto room = std::uint64_t(catch_up_limit_ - catch_up_run_);
  const std::uint64_t next = counter - std::min(behind, room);
  ShmStatus rs = next < counter ? wfs_->read_frame(next, s_.data(), n, &meta) : ShmStatus::no_frame;
  const bool late = rs == ShmStatus::ok;  // an older frame, before the newest
  if (late) {
    ++catch_up_run_;
    bump(caught_up_);
  } else {
    catch_up_run_ = 0;
    rs = wfs_->read_latest(s_.data(), n, &meta);
  }
  // A frame that was there before we waited is timed from its writing, not from our wake
  // (latency and source_ns only, and only a plausible stamp: the slot is not ours).
  std::uint64_t t_in = t_wake;
  if (waiting && meta.time_ns != 0 && meta.time_ns < t_wake &&
      t_wake - meta.time_ns <= ms_to_ns(cfg_.stall_timeout_ms))
    t_in = meta.time_ns;
  if (rs != ShmStatus::ok) {  // lapped or unusable: counted, skipped
    bump(wfs_errors_);
    last_wfs_ = counter;
    on_timeout();  // no usable frame for stall_timeout_ms is a stall, whatever the counter does
    return true;
  }
  last_wfs_ = meta.frame;
  // 1. A bad WFS frame (NaN/Inf): its POL is replaced by the last one (the DM
  // holds its course); bad frames alone for stall_timeout_ms are a stall.
  const bool good = all_finite(s_.data(), n);
  if (!good) {
    bump(bad_);
    on_timeout();
    if (stalled_.load(std::memory_order_relaxed)) return true;  // safe state: no command
  }
  std::uint64_t flags = pending_flags_;
  pending_flags_ = 0;
  const std::uint64_t index = cfg_.frame_clock == RtcConfig::Clock::tag ? meta.tag : meta.frame;
  const std::uint64_t fill = account(index, &flags);

  // Not on the fallback filter: it is not the filter the watchdog guards.
  if (good && cfg_.watchdog_factor > 0 && !on_fallback_) watch_residual();
  // 2. POL w(t) = s(t) + IM . u_applied(t), into the telemetry record.
  float* w = record_.data();
  if (good) {
    const float* applied = nullptr;
    if (cfg_.dm_ack && !(applied = acknowledged(meta.aux))) {
      flags |= frame_unacked;
      bump(unacked_);
    }
    pol_.push(s_.data(), n, previous_.data(), a, w, n, applied);
  } else {
    flags |= frame_replaced;
    pol_.hold(previous_.data(), a);
    std::memcpy(w, w_last_.data(), n * sizeof(float));
  }
  // 3. Missed frames' POL: linear interpolation between the frames either side (the extra
  // input held at its last value).
  const std::size_t p = std::size_t(cfg_.n_extra), m_in = n + p;
  for (std::uint64_t j = 1; j <= fill; ++j) {
    const float t = float(j) / float(fill + 1);
    for (std::size_t i = 0; i < n; ++i) w_fill_[i] = w_last_[i] + t * (w[i] - w_last_[i]);
    if (p) std::memcpy(w_fill_.data() + n, extra_value_.data(), p * sizeof(float));
    predictor_.fill(w_fill_.data(), m_in);
    if (fallback_) fallback_->fill(w_fill_.data(), n);
  }
  std::memcpy(w_last_.data(), w, n * sizeof(float));
  // 4. Prediction: F_0 . w(t) plus the prepared partial sum; with another sensor, from
  // [w(t) | extra], or from the fallback filter while the sensor is stale.
  const std::size_t k = std::size_t(cfg_.n_target);
  if (p == 0) {
    predictor_.predict(w, n, prediction_.data(), k);
  } else {
    read_extra(late);
    std::memcpy(frame_in_.data(), w, n * sizeof(float));
    std::memcpy(frame_in_.data() + n, extra_value_.data(), p * sizeof(float));
    predictor_.predict(frame_in_.data(), m_in, prediction_.data(), k);
    const bool fall_back = extra_fresh_ < std::uint64_t(cfg_.order);  // stale, or fresh too briefly
    if (fall_back) {
      if (fallback_) fallback_->predict(w, n, prediction_.data(), k);
      else std::memcpy(prediction_.data(), w, k * sizeof(float));  // the identity
      flags |= frame_fallback;
      bump(extra_fallback_);
    } else if (fallback_) {
      fallback_->fill(w, n);  // keep its history without predicting
    }
    if (on_fallback_ && !fall_back) wd_fast_ = std::min(wd_fast_, wd_slow_);  // the main filter resumes
    on_fallback_ = fall_back;
  }
  // 5. Command, clipped; a non-finite value holds the previous command.
  if (cm_.size() != 0) command_.noalias() = cm_ * prediction_;
  else if (cfg_.cm_scale == 1.0f) command_ = prediction_;
  else command_ = cfg_.cm_scale * prediction_;
  if (cfg_.probe_rms > 0) {  // before the limits: the DM applies what POL assumes
    for (std::size_t i = 0; i < a; ++i)
      probe_[Eigen::Index(i)] = probe_value(cfg_.probe_seed, meta.frame, i, cfg_.probe_rms);
    command_ += probe_;
  }
  // At the DM's stroke too: POL then uses what the DM applies, and nothing winds up.
  bool clipped = false, saturated = false;
  const float stroke = cfg_.dm_stroke > 0 ? cfg_.dm_stroke : INFINITY;
  const float limit = std::min(cfg_.clip, stroke);
  for (std::size_t i = 0; i < a; ++i) {
    float v = command_[Eigen::Index(i)];
    if (!std::isfinite(v)) v = previous_[Eigen::Index(i)], clipped = true;
    const float m = std::abs(v);  // each limit against the value asked for
    clipped = clipped || m > cfg_.clip;
    saturated = saturated || m > stroke;
    if (m > limit) v = std::copysign(limit, v);
    command_[Eigen::Index(i)] = v;
  }
  if (clipped) {
    bump(clipped_);
    flags |= frame_clipped;
  }
  if (saturated) {
    bump(saturated_);
    flags |= frame_saturated;
  }
  // 6. DM stream.
  const std::uint64_t gen = generation_.load(std::memory_order_relaxed);
  if (dm_->write(command_.data(), a, meta.frame, gen, t_in, flags) != ShmStatus::ok) bump(dm_errors_);
  sent_.record(meta.frame, command_.data());
  const std::uint64_t t_out = monotonic_ns();
  // 7. Telemetry [POL | command | probe | extra used, its age].
  std::memcpy(record_.data() + n, command_.data(), a * sizeof(float));
  if (cfg_.probe_rms > 0) std::memcpy(record_.data() + n + a, probe_.data(), a * sizeof(float));
  if (p) {
    float* e = record_.data() + n + a + (cfg_.probe_rms > 0 ? a : 0);
    std::memcpy(e, extra_value_.data(), p * sizeof(float));
    e[p] = float(std::min<std::uint64_t>(extra_age_, 1u << 24));
  }
  if (telemetry_->write(record_.data(), record_.size(), meta.frame, gen, t_in, flags) != ShmStatus::ok)
    bump(telemetry_errors_);
  const std::uint64_t f = frames_.load(std::memory_order_relaxed);
  sample_t_[f % kSamples].store(t_out, std::memory_order_relaxed);
  sample_ns_[f % kSamples].store(std::uint32_t(std::min<std::uint64_t>(t_out - t_in, 0xffffffffu)),
                                 std::memory_order_relaxed);
  frames_.store(f + 1, std::memory_order_release);
  have_frame_ = true;
  last_index_ = index;
  if (good) last_frame_ns_ = t_wake;
  // Frame boundary: swap in a verified filter.
  if (ready_.load(std::memory_order_acquire)) {
    predictor_.swap_filter(staging_);
    generation_.store(staging_generation_, std::memory_order_relaxed);
    bump(swaps_);
    pending_flags_ |= frame_swap;
    wd_fast_ = std::min(wd_fast_, wd_slow_);  // a new filter starts from the recent level
    ready_.store(false, std::memory_order_release);
  }
  // 8. Partial sum for the next frame.
  predictor_.prepare();
  if (fallback_ && extra_fresh_ < std::uint64_t(cfg_.order)) fallback_->prepare();
  previous_.swap(command_);
  return true;
}

void Rtc::run(const std::atomic<bool>& stop) {
  flush_denormals();
  start_helper();
  const auto wait = std::min<std::chrono::nanoseconds>(std::chrono::milliseconds(100),
                                                       std::chrono::milliseconds(cfg_.stall_timeout_ms) / 2 +
                                                           std::chrono::microseconds(500));
  auto idle_since = std::chrono::steady_clock::now();
  while (!stop.load(std::memory_order_acquire)) {
    if (step(wait)) {
      idle_since = std::chrono::steady_clock::now();
    } else if (std::chrono::steady_clock::now() - idle_since >= std::chrono::seconds(1)) {
      // A second without frames: the plant may have recreated its stream.
      wfs_->reconnect();
      if (wfs_->frame_counter() < last_wfs_) last_wfs_ = wfs_->frame_counter();
      idle_since = std::chrono::steady_clock::now();
    }
  }
  stop_helper();
}

void Rtc::start_helper() {
  if (helper_.joinable()) return;
  helper_stop_.store(false, std::memory_order_release);
  helper_ = std::thread([this] { helper_loop(); });
  // A thread inherits its creator's CPU mask: keep the helper off a pinned
  // real-time CPU (it would share it with a spinning loop) when there are others.
  cpu_set_t rt, rest;
  if (sched_getaffinity(0, sizeof rt, &rt) == 0 && CPU_COUNT(&rt) == 1) {
    CPU_ZERO(&rest);
    const long n = sysconf(_SC_NPROCESSORS_ONLN);
    for (int c = 0; c < n && c < CPU_SETSIZE; ++c)
      if (!CPU_ISSET(c, &rt)) CPU_SET(c, &rest);
    if (CPU_COUNT(&rest) > 0) pthread_setaffinity_np(helper_.native_handle(), sizeof rest, &rest);
  }
  // Nor does it inherit SCHED_FIFO: verification and status are background work.
  sched_param normal{};
  pthread_setschedparam(helper_.native_handle(), SCHED_OTHER, &normal);
}

void Rtc::stop_helper() {
  if (!helper_.joinable()) return;
  helper_stop_.store(true, std::memory_order_release);
  helper_.join();
  log_events(*helper_state_);
  publish_status(helper_state_->scratch);
}

void Rtc::helper_tick() { helper_work(*helper_state_); }

// Helper thread, with ready_ false: hand the identity filter (generation 0)
// to the real-time thread, counted in `counter`.
void Rtc::stage_identity(std::atomic<std::uint64_t>& counter) {
  staging_.assign(identity_.data());
  staging_generation_ = 0;
  accepted_ns_.store(0, std::memory_order_relaxed);
  bump(counter);
  ready_.store(true, std::memory_order_release);
}

void Rtc::helper_loop() {
  helper_state_->scratch.reserve(kSamples);
  while (!helper_stop_.load(std::memory_order_acquire)) {
    helper_work(*helper_state_);
    if (cfg_.filter_poll_us > 0) std::this_thread::sleep_for(std::chrono::microseconds(cfg_.filter_poll_us));
    else std::this_thread::yield();
  }
}

// Re-opens the channel when it is missing, was removed and re-created, or its
// header changed; logs a refusal once per distinct reason. Only a segment
// other than the one last opened or refused (a new inode) has its existing
// generations adopted: a header rewritten and restored does not make a
// stale filter acceptable.
void Rtc::check_channel(HelperState& h) {
  const bool usable = consumer_ && consumer_->intact() && !consumer_->mapping().replaced();
  if (usable) return;
  if (consumer_ && !consumer_->intact() && h.channel_error.empty()) bump(channel_errors_);
  const std::string name = shm_name(cfg_.loop, "filter");
  try {
    auto c = open_filter_channel(cfg_.loop, cfg_.n_target, cfg_.n_wfs + cfg_.n_extra, cfg_.order,
                                 filter_checks(), true);
    const std::pair<dev_t, ino_t> id{c->mapping().dev(), c->mapping().ino()};
    const bool adopt = id != h.channel_id;  // decided on the segment opened, not on its name
    if (!adopt) c->skip_published();
    h.channel_id = id;
    consumer_ = std::move(c);
    bump(channel_reopens_);
    std::fprintf(stderr, "aopredict-rtc[%s]: filter channel (re-)opened%s\n", cfg_.loop.c_str(),
                 adopt ? "" : " (its earlier generations are not adopted)");
    h.channel_error.clear();
  } catch (const std::exception& e) {
    consumer_.reset();
    h.channel_id = shm_segment_id(name);
    if (e.what() != h.channel_error) {
      bump(channel_errors_);
      std::fprintf(stderr, "aopredict-rtc[%s]: filter channel refused: %s\n", cfg_.loop.c_str(), e.what());
      h.channel_error = e.what();
    }
  }
}

void Rtc::helper_work(HelperState& h) {
  const auto now = std::chrono::steady_clock::now();
  if (now >= h.next_check) {
    check_channel(h);
    dm_->maintain();
    if (extra_) extra_->maintain();
    h.next_check = now + std::chrono::seconds(1);
  }
  if (!ready_.load(std::memory_order_acquire) && consumer_) {
    std::uint64_t gen = 0;
    const FilterStatus st = consumer_->poll(staging_, &gen);
    if (st == FilterStatus::ok) {
      staging_generation_ = gen;
      ++h.verified;
      bump(accepted_);
      accepted_ns_.store(monotonic_ns(), std::memory_order_relaxed);
      ready_.store(true, std::memory_order_release);
    } else if (st == FilterStatus::rejected) {
      bump(rejects_);
      // Never silent, but at most ten lines a second (a publisher may flood the channel).
      if (now >= h.next_reject_log) {
        std::fprintf(stderr, "aopredict-rtc[%s]: rejected filter: %s (%llu rejects in all, +%llu)\n",
                     cfg_.loop.c_str(), consumer_->last_reject(), (unsigned long long)rejects(),
                     (unsigned long long)(rejects() - h.logged_rejects));
        h.logged_rejects = rejects();
        h.next_reject_log = now + std::chrono::milliseconds(100);
      }
    } else if (st == FilterStatus::corrupt) {
      h.next_check = now;  // re-open at once
    }
  }
  // The watchdog saw the residual grow: back to the integrator.
  // Only for the generation it names: a request about a filter already replaced is dropped.
  const std::uint64_t fire = wd_fire_gen_.load(std::memory_order_acquire);
  if (fire != 0 && !ready_.load(std::memory_order_acquire)) {
    wd_fire_gen_.store(0, std::memory_order_relaxed);
    if (generation_.load(std::memory_order_relaxed) == fire) stage_identity(watchdog_reverts_);
  }
  // The trainer fell silent: back to the integrator.
  if (cfg_.trainer_max_age_s > 0 && !ready_.load(std::memory_order_acquire) &&
      generation_.load(std::memory_order_relaxed) != 0) {
    const std::uint64_t t = accepted_ns_.load(std::memory_order_relaxed);
    if (t != 0 && double(monotonic_ns() - t) * 1e-9 > cfg_.trainer_max_age_s) stage_identity(reverts_);
  }
  if (now >= h.next_status) {
    log_events(h);
    publish_status(h.scratch);
    h.next_status = now + std::chrono::milliseconds(cfg_.status_period_ms);
  }
  if (now >= h.next_verified_log) {
    if (h.verified > 0)
      std::fprintf(stderr, "aopredict-rtc[%s]: filter generation %llu verified (%llu in the last second)\n",
                   cfg_.loop.c_str(), (unsigned long long)staging_generation_, (unsigned long long)h.verified);
    h.verified = 0;
    h.next_verified_log = now + std::chrono::seconds(1);
  }
}

// Every event is logged when it first happens, then summed up at most once a second.
void Rtc::log_events(HelperState& h) {
  const auto now = std::chrono::steady_clock::now();
  for (auto& e : h.events) {
    const std::uint64_t v = e.counter->load(std::memory_order_relaxed);
    if (v == e.logged || now < e.next) continue;
    std::fprintf(stderr, "aopredict-rtc[%s]: %s: %llu (+%llu)\n", cfg_.loop.c_str(), e.what, (unsigned long long)v,
                 (unsigned long long)(v - e.logged));
    e.logged = v;
    e.next = now + std::chrono::seconds(1);
  }
  const bool stalled = stalled_.load(std::memory_order_relaxed);
  if (stalled != h.logged_stall) {
    std::fprintf(stderr, stalled ? "aopredict-rtc[%s]: WFS silent for %d ms: safe state (%s the command)\n"
                                 : "aopredict-rtc[%s]: WFS resumed after a stall of > %d ms (%s): history reset\n",
                 cfg_.loop.c_str(), cfg_.stall_timeout_ms,
                 cfg_.stall_action == RtcConfig::StallAction::zero ? "zero" : "hold");
    h.logged_stall = stalled;
  }
}

void Rtc::publish_status(std::vector<std::uint32_t>& scratch) {
  const std::uint64_t now = monotonic_ns();
  const std::uint64_t f = frames_.load(std::memory_order_acquire);
  scratch.clear();
  // Newest first, back to one second ago (or the whole sample ring).
  for (std::uint64_t k = f; k > 0 && f - k < kSamples; --k) {
    if (sample_t_[(k - 1) % kSamples].load(std::memory_order_relaxed) + 1000000000ull < now) break;
    scratch.push_back(sample_ns_[(k - 1) % kSamples].load(std::memory_order_relaxed));
  }
  double v[kStatusFields] = {};
  const auto pct = [&scratch](double q) {
    if (scratch.empty()) return 0.0;
    const auto i = std::size_t(q * double(scratch.size() - 1) + 0.5);
    std::nth_element(scratch.begin(), scratch.begin() + std::ptrdiff_t(i), scratch.end());
    return scratch[i] * 1e-3;
  };
  v[st_frames] = double(f);
  v[st_missed] = double(missed());
  v[st_bad] = double(bad());
  v[st_generation] = double(generation());
  v[st_rejects] = double(rejects());
  v[st_swaps] = double(swaps());
  v[st_max_us] = pct(1.0);
  v[st_p999_us] = pct(0.999);
  v[st_p99_us] = pct(0.99);
  v[st_p50_us] = pct(0.5);
  v[st_rate_hz] = double(scratch.size());
  v[st_clipped] = double(clipped());
  v[st_pid] = double(getpid());
  v[st_uptime_s] = double(now - start_ns_) * 1e-9;
  v[st_wait_futex] = cfg_.wait == WaitMode::futex ? 1.0 : 0.0;
  v[st_accepted] = double(accepted());
  v[st_lag] = cfg_.lag;
  v[st_order] = double(cfg_.order);
  v[st_pol_delay] = cfg_.pol_delay;
  v[st_gaps] = double(gaps());
  v[st_resets] = double(resets());
  v[st_stalls] = double(stalls());
  v[st_stalled] = stalled() ? 1.0 : 0.0;
  v[st_reverts] = double(reverts());
  v[st_wfs_errors] = double(wfs_errors());
  v[st_dm_errors] = double(dm_errors());
  v[st_telemetry_errors] = double(telemetry_errors());
  v[st_channel_errors] = double(channel_errors());
  v[st_channel_reopens] = double(channel_reopens());
  v[st_status_errors] = double(status_errors());
  v[st_trainer_max_age_s] = cfg_.trainer_max_age_s;
  v[st_dm_ack] = cfg_.dm_ack ? 1 : 0;
  v[st_unacked] = double(unacked());
  v[st_caught_up] = double(caught_up());
  v[st_saturated] = double(saturated());
  v[st_watchdog_reverts] = double(watchdog_reverts());
  v[st_probe_rms] = double(cfg_.probe_rms);
  v[st_n_extra] = double(cfg_.n_extra);
  v[st_extra_fallback] = double(extra_fallback());
  if (status_.write(v, kStatusFields) != ShmStatus::ok) bump(status_errors_);
}

}  // namespace aopredict
