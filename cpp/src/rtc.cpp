// The real-time controller: per-frame path, filter hand-over, status.
#include "aopredict/rtc.hpp"

#include <pthread.h>
#include <sched.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <stdexcept>

#include "aopredict/finite.hpp"

namespace aopredict {

namespace {

constexpr std::uint32_t kDmSlots = 64;
constexpr std::uint32_t kStatusSlots = 8;

void require(bool ok, const std::string& what) {
  if (!ok) throw std::invalid_argument("rtc config: " + what);
}

bool finite_all(const std::vector<float>& v) { return all_finite(v.data(), v.size()); }

RtcConfig checked(RtcConfig c) {
  require(c.n_wfs >= 1, "n_wfs must be >= 1");
  if (c.n_act == 0) c.n_act = c.n_wfs;
  require(c.n_act >= 1, "n_act must be >= 1");
  require(c.order >= 1, "order must be >= 1");
  require(std::isfinite(c.lag) && c.lag > 0, "lag must be > 0");
  require(std::isfinite(c.pol_delay) && c.pol_delay >= 1, "pol_delay must be >= 1 frame");
  require(std::isfinite(c.clip) && c.clip > 0, "command clip must be finite and > 0");
  const auto n = std::size_t(c.n_wfs), a = std::size_t(c.n_act);
  require(c.im.empty() || c.im.size() == n * a, "interaction matrix must be (n_wfs, n_act)");
  require(c.cm.empty() || c.cm.size() == a * n, "control matrix must be (n_act, n_wfs)");
  require(!c.im.empty() || a == n, "without an interaction matrix n_act must equal n_wfs");
  require(!c.cm.empty() || a == n, "without a control matrix n_act must equal n_wfs");
  require(c.filter.empty() || c.filter.size() == n * n * std::size_t(c.order),
          "filter must be (n_wfs, order*n_wfs)");
  require(finite_all(c.im) && finite_all(c.cm) && finite_all(c.filter), "matrices must be finite");
  require(c.telemetry_slots >= 2, "telemetry needs >= 2 slots");
  require(c.filter_poll_us >= 0 && c.status_period_ms >= 1, "bad helper periods");
  if (c.filter.empty()) {  // identity: the unity-gain integrator on POL
    c.filter.assign(n * n * std::size_t(c.order), 0.f);
    for (std::size_t i = 0; i < n; ++i) c.filter[i * n * std::size_t(c.order) + i] = 1.f;
  }
  return c;
}

FilterConsumer open_filter_channel(const std::string& loop, int m, int order) {
  for (int attempt = 0;; ++attempt) {
    try {
      return FilterConsumer::open(loop, m, m, order);
    } catch (const ShmError&) {
      if (access(("/dev/shm/" + shm_name(loop, "filter")).c_str(), F_OK) == 0 || attempt > 0) throw;
    }
    try {
      FilterPublisher::create(loop, m, m, order);  // the trainer re-attaches to it
    } catch (const ShmError&) {
      // created concurrently by a trainer: open it on the next attempt
    }
  }
}

}  // namespace

Rtc::Streams Rtc::shm_streams(RtcConfig cfg) {
  cfg = checked(std::move(cfg));
  Streams s{cfg, nullptr, nullptr, nullptr};
  s.wfs = std::make_unique<ShmFrameSource>(cfg.loop, cfg.wfs_stream, std::uint32_t(cfg.n_wfs));
  s.dm = std::make_unique<ShmFrameSink>(cfg.loop, "dm", std::uint32_t(cfg.n_act), kDmSlots);
  s.telemetry = std::make_unique<ShmFrameSink>(cfg.loop, "telemetry", std::uint32_t(cfg.n_wfs + cfg.n_act),
                                               cfg.telemetry_slots);
  return s;
}

Rtc::Rtc(RtcConfig cfg) : Rtc(shm_streams(std::move(cfg))) {}

Rtc::Rtc(RtcConfig cfg, std::unique_ptr<FrameSource> wfs, std::unique_ptr<FrameSink> dm,
         std::unique_ptr<FrameSink> telemetry)
    : Rtc(Streams{checked(std::move(cfg)), std::move(wfs), std::move(dm), std::move(telemetry)}) {}

Rtc::Rtc(Streams st)
    : cfg_(std::move(st.cfg)),
      wfs_(std::move(st.wfs)),
      dm_(std::move(st.dm)),
      telemetry_(std::move(st.telemetry)),
      status_(ShmWriter::attach(cfg_.loop, "status", kStatusFields, kStatusSlots, ElemType::float64)),
      consumer_(open_filter_channel(cfg_.loop, cfg_.n_wfs, cfg_.order)),
      pol_(cfg_.n_wfs, cfg_.pol_delay, cfg_.im.empty() ? nullptr : cfg_.im.data(), cfg_.n_act),
      predictor_(cfg_.filter.data(), cfg_.n_wfs, cfg_.n_wfs, cfg_.order),
      s_(std::size_t(cfg_.n_wfs), 0.f),
      s_good_(std::size_t(cfg_.n_wfs), 0.f),
      record_(std::size_t(cfg_.n_wfs + cfg_.n_act), 0.f),
      prediction_(Eigen::VectorXf::Zero(cfg_.n_wfs)),
      command_(Eigen::VectorXf::Zero(cfg_.n_act)),
      previous_(Eigen::VectorXf::Zero(cfg_.n_act)),
      staging_(cfg_.filter.data(), cfg_.n_wfs, cfg_.n_wfs, cfg_.order),
      sample_t_(kSamples),
      sample_ns_(kSamples) {
  require(wfs_ && wfs_->n() == std::uint32_t(cfg_.n_wfs), "the WFS source must give n_wfs values per frame");
  require(dm_ && dm_->n() == std::uint32_t(cfg_.n_act), "the DM sink must take n_act values per frame");
  require(telemetry_ && telemetry_->n() == std::uint32_t(cfg_.n_wfs + cfg_.n_act),
          "the telemetry sink must take n_wfs + n_act values per frame");
  if (!cfg_.cm.empty()) cm_ = Eigen::Map<const decltype(cm_)>(cfg_.cm.data(), cfg_.n_act, cfg_.n_wfs);
  last_wfs_ = wfs_->frame_counter();  // start with the next frame, not the backlog
  start_ns_ = monotonic_ns();
}

Rtc::~Rtc() { stop_helper(); }

bool Rtc::step(std::chrono::nanoseconds timeout) noexcept {
  const auto n = std::size_t(cfg_.n_wfs), a = std::size_t(cfg_.n_act);
  std::uint64_t counter = 0;
  if (wfs_->wait_next(last_wfs_, timeout, &counter, cfg_.wait) != ShmStatus::ok) return false;
  const std::uint64_t t_in = monotonic_ns();
  FrameMeta meta;
  if (wfs_->read_latest(s_.data(), n, &meta) != ShmStatus::ok) {  // writer lapping us: skip
    missed_.store(missed_.load(std::memory_order_relaxed) + 1, std::memory_order_relaxed);
    last_wfs_ = counter;
    return true;
  }
  if (meta.frame > last_wfs_ + 1 && frames_.load(std::memory_order_relaxed) > 0)
    missed_.store(missed_.load(std::memory_order_relaxed) + (meta.frame - last_wfs_ - 1), std::memory_order_relaxed);
  last_wfs_ = meta.frame;

  // 1. A bad WFS frame is replaced by the last good one (zeros before any).
  const float* s = s_.data();
  if (all_finite(s_.data(), n)) {
    std::memcpy(s_good_.data(), s_.data(), n * sizeof(float));
  } else {
    bad_.store(bad_.load(std::memory_order_relaxed) + 1, std::memory_order_relaxed);
    s = s_good_.data();
  }
  // 2. POL w(t) = s(t) + IM . u_applied(t), into the telemetry record.
  float* w = record_.data();
  pol_.push(s, n, previous_.data(), a, w, n);
  // 3. Prediction: F_0 . w(t) plus the prepared partial sum.
  predictor_.predict(w, n, prediction_.data(), n);
  // 4. Command, clipped; a non-finite value holds the previous command.
  if (cm_.size() == 0) command_ = prediction_;
  else command_.noalias() = cm_ * prediction_;
  bool clipped = false;
  for (std::size_t i = 0; i < a; ++i) {
    float v = command_[Eigen::Index(i)];
    if (!std::isfinite(v)) v = previous_[Eigen::Index(i)], clipped = true;
    if (v > cfg_.clip) v = cfg_.clip, clipped = true;
    if (v < -cfg_.clip) v = -cfg_.clip, clipped = true;
    command_[Eigen::Index(i)] = v;
  }
  if (clipped) clipped_.store(clipped_.load(std::memory_order_relaxed) + 1, std::memory_order_relaxed);
  // 5. DM stream.
  const std::uint64_t gen = generation_.load(std::memory_order_relaxed);
  dm_->write(command_.data(), a, meta.frame, gen, t_in);
  const std::uint64_t t_out = monotonic_ns();
  // 6. Telemetry [POL | command].
  std::memcpy(record_.data() + n, command_.data(), a * sizeof(float));
  telemetry_->write(record_.data(), n + a, meta.frame, gen, t_in);
  const std::uint64_t f = frames_.load(std::memory_order_relaxed);
  sample_t_[f % kSamples].store(t_out, std::memory_order_relaxed);
  sample_ns_[f % kSamples].store(std::uint32_t(std::min<std::uint64_t>(t_out - t_in, 0xffffffffu)),
                                 std::memory_order_relaxed);
  frames_.store(f + 1, std::memory_order_release);
  // Frame boundary: swap in a verified filter.
  if (ready_.load(std::memory_order_acquire)) {
    predictor_.swap_filter(staging_);
    generation_.store(staging_generation_, std::memory_order_relaxed);
    swaps_.store(swaps_.load(std::memory_order_relaxed) + 1, std::memory_order_relaxed);
    ready_.store(false, std::memory_order_release);
  }
  // 7. Partial sum for the next frame.
  predictor_.prepare();
  previous_.swap(command_);
  return true;
}

void Rtc::run(const std::atomic<bool>& stop) {
  start_helper();
  int idle = 0;
  while (!stop.load(std::memory_order_acquire)) {
    if (step(std::chrono::milliseconds(100))) {
      idle = 0;
    } else if (++idle >= 10) {  // a second without frames: the plant may have recreated its stream
      wfs_->reconnect();
      if (wfs_->frame_counter() < last_wfs_) last_wfs_ = wfs_->frame_counter();
      idle = 0;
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
  std::vector<std::uint32_t> scratch;
  publish_status(scratch);
}

void Rtc::helper_loop() {
  std::vector<std::uint32_t> scratch;
  scratch.reserve(kSamples);
  const auto period = std::chrono::milliseconds(cfg_.status_period_ms);
  auto next_status = std::chrono::steady_clock::now();
  auto next_log = next_status, next_reject_log = next_status;
  std::uint64_t logged_rejects = 0, verified = 0;
  while (!helper_stop_.load(std::memory_order_acquire)) {
    if (!ready_.load(std::memory_order_acquire)) {
      std::uint64_t gen = 0;
      const FilterStatus st = consumer_.poll(staging_, &gen);
      if (st == FilterStatus::ok) {
        staging_generation_ = gen;
        ++verified;
        ready_.store(true, std::memory_order_release);
      }
    }
    const auto now = std::chrono::steady_clock::now();
    if (now >= next_status) {
      publish_status(scratch);
      next_status = now + period;
    }
    // A rejected filter is never silent (at most ten lines a second); accepted
    // ones are summed up once a second.
    if (consumer_.rejects() > logged_rejects && now >= next_reject_log) {
      std::fprintf(stderr, "aopredict-rtc[%s]: rejected filter: %s (%llu rejects in all)\n", cfg_.loop.c_str(),
                   consumer_.last_reject(), (unsigned long long)consumer_.rejects());
      logged_rejects = consumer_.rejects();
      next_reject_log = now + std::chrono::milliseconds(100);
    }
    if (now >= next_log) {
      if (verified > 0)
        std::fprintf(stderr, "aopredict-rtc[%s]: filter generation %llu verified (%llu in the last second)\n",
                     cfg_.loop.c_str(), (unsigned long long)staging_generation_, (unsigned long long)verified);
      verified = 0;
      next_log = now + std::chrono::seconds(1);
    }
    if (cfg_.filter_poll_us > 0) std::this_thread::sleep_for(std::chrono::microseconds(cfg_.filter_poll_us));
    else std::this_thread::yield();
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
  v[st_rejects] = double(consumer_.rejects());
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
  v[st_accepted] = double(consumer_.accepted());
  v[st_lag] = cfg_.lag;
  v[st_order] = double(cfg_.order);
  status_.write(v, kStatusFields);
}

}  // namespace aopredict
