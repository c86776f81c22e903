// aopredict-rtc: the predictive AO real-time controller of one loop.
// Usually started by `aopredict rtc --config loop.toml`, which reads the TOML
// file and the FITS matrices and passes them here as flags and .npy files.
#include <sched.h>
#include <signal.h>
#include <sys/mman.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <initializer_list>
#include <map>
#include <memory>
#include <new>
#include <stdexcept>
#include <string>
#include <thread>

#include "aopredict/npy.hpp"
#include "aopredict/rtc.hpp"

namespace {

std::atomic<bool> g_stop{false};

void on_signal(int) { g_stop.store(true, std::memory_order_release); }

const char* kUsage =
    "usage: aopredict-rtc --loop NAME --n-wfs N --clip C [--n-act A] [--n-target K] [--order K] [--lag L]\n"
    "                     [--pol-delay D] [--wait futex|spin] [--cpu N] [--priority P]\n"
    "                     [--filter F.npy] [--im IM.npy | --im-scale X] [--cm CM.npy | --cm-scale X]\n"
    "                     [--wfs-stream NAME]\n"
    "                     [--telemetry-slots N] [--filter-poll-us N] [--duration-s S]\n"
    "                     [--group GID] [--frame-clock stream|tag] [--stall-timeout-ms N]\n"
    "                     [--stall-action hold|zero] [--trainer-max-age-s S] [--noise-gain-max X]\n"
    "                     [--dc-gain-max X] [--adopt-filter 0|1] [--dm-ack 0|1]\n"
    "                     [--catch-up-frames N] [--dm-stroke S] [--watchdog-factor X]\n"
    "                     [--probe-rms P] [--probe-seed N]\n"
    "                     [--watchdog-frames N]\n"
    "                     [--wfs-isio NAME] [--dm-isio NAME]\n"
    "                     [--wfs-index IDX.npy --wfs-frame-size N --wfs-shape D0,D1,...]\n"
    "                     [--isio-owners UID,...] [--isio-groups GID,...] [--isio-world-writable 0|1]\n"
    "                     [--extra-stream NAME --n-extra P [--extra-ratio R] [--extra-stale-frames S]\n"
    "                      [--fallback-filter F.npy]]\n"
    "  Matrices are float32 .npy in C order: filter (n_target, order*(n_wfs + n_extra)),\n"
    "  fallback-filter (n_target, order*n_wfs),\n"
    "  im (n_wfs, n_act), cm (n_act, n_target); without them X times the identity\n"
    "  (default 1; -1 and -1 for cacao's modal loop). n_target defaults to n_wfs\n"
    "  (fewer for a filter of targets, docs/rtc.md). Without --filter: the identity\n"
    "  (unity-gain integrator). SIGTERM/SIGINT stop it cleanly.\n";

[[noreturn]] void usage_error(const std::string& why) {
  std::fprintf(stderr, "aopredict-rtc: %s\n%s", why.c_str(), kUsage);
  std::exit(2);
}

double number(const std::map<std::string, std::string>& a, const std::string& k, double dflt) {
  const auto it = a.find(k);
  if (it == a.end()) return dflt;
  char* end = nullptr;
  errno = 0;
  const double v = std::strtod(it->second.c_str(), &end);
  if (errno || end == it->second.c_str() || *end) usage_error("--" + k + ": not a number: '" + it->second + "'");
  return v;
}

// An integer option in [lo, hi]; anything else is a usage error (no silent wrap).
long integer(const std::map<std::string, std::string>& a, const std::string& k, long dflt, long lo, long hi) {
  if (!a.count(k)) return dflt;
  const double v = number(a, k, double(dflt));
  if (!(v >= double(lo) && v <= double(hi)) || v != double(long(v)))
    usage_error("--" + k + ": must be an integer in [" + std::to_string(lo) + ", " + std::to_string(hi) + "], got '" +
                a.at(k) + "'");
  return long(v);
}

std::string choice(const std::map<std::string, std::string>& a, const std::string& k, const std::string& dflt,
                   std::initializer_list<const char*> allowed) {
  const std::string v = a.count(k) ? a.at(k) : dflt;
  for (const char* c : allowed)
    if (v == c) return v;
  usage_error("--" + k + ": bad value '" + v + "'");
}

std::vector<float> matrix(const std::map<std::string, std::string>& a, const std::string& k, long rows, long cols) {
  const auto it = a.find(k);
  if (it == a.end()) return {};
  const auto m = aopredict::read_npy_matrix(it->second);
  if (m.rows != rows || m.cols != cols)
    usage_error("--" + k + " " + it->second + ": shape (" + std::to_string(m.rows) + ", " + std::to_string(m.cols) +
                "), expected (" + std::to_string(rows) + ", " + std::to_string(cols) + ")");
  return m.data;
}

// "1000,1001" -> {1000, 1001}; absent: none.
template <class Id>
std::vector<Id> ids(const std::map<std::string, std::string>& a, const std::string& k) {
  std::vector<Id> out;
  const auto it = a.find(k);
  if (it == a.end() || it->second.empty()) return out;
  std::size_t start = 0;
  while (start <= it->second.size()) {
    const std::size_t comma = std::min(it->second.find(',', start), it->second.size());
    const std::string item = it->second.substr(start, comma - start);
    char* end = nullptr;
    errno = 0;
    const long v = std::strtol(item.c_str(), &end, 10);
    if (errno || item.empty() || *end || v < 0 || v > 0x7fffffffL)
      usage_error("--" + k + ": not a list of numeric ids: '" + it->second + "'");
    out.push_back(Id(v));
    start = comma + 1;
  }
  return out;
}

// RT throttling (sched_rt_runtime_us < period) stops a SCHED_FIFO task for the
// rest of each period: harmless when it sleeps (futex), a stall when it spins.
void warn_spin_fifo(bool spin, int priority, const std::string& loop) {
  if (!spin || priority <= 0) return;
  long runtime = 0;
  if (FILE* f = std::fopen("/proc/sys/kernel/sched_rt_runtime_us", "r")) {
    if (std::fscanf(f, "%ld", &runtime) != 1) runtime = 0;
    std::fclose(f);
  }
  if (runtime >= 0)
    std::fprintf(stderr,
                 "aopredict-rtc[%s]: warning: spin wait under SCHED_FIFO with RT throttling on "
                 "(sched_rt_runtime_us = %ld): the loop is stopped for part of every second; use "
                 "--wait futex, priority 0, or set sched_rt_runtime_us to -1\n",
                 loop.c_str(), runtime);
}

void realtime_setup(int cpu, int priority, const std::string& loop) {
  if (mlockall(MCL_CURRENT | MCL_FUTURE) != 0)
    std::fprintf(stderr, "aopredict-rtc[%s]: warning: mlockall: %s (pages may fault)\n", loop.c_str(),
                 std::strerror(errno));
  if (cpu >= 0) {
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(cpu, &set);
    if (sched_setaffinity(0, sizeof set, &set) != 0)
      std::fprintf(stderr, "aopredict-rtc[%s]: warning: cannot pin to CPU %d: %s\n", loop.c_str(), cpu,
                   std::strerror(errno));
  }
  if (priority > 0) {
    sched_param p{};
    p.sched_priority = priority;
    if (sched_setscheduler(0, SCHED_FIFO, &p) != 0)
      std::fprintf(stderr, "aopredict-rtc[%s]: warning: SCHED_FIFO priority %d not permitted: %s\n", loop.c_str(),
                   priority, std::strerror(errno));
  }
}

}  // namespace

int main(int argc, char** argv) {
  std::map<std::string, std::string> a;
  for (int i = 1; i < argc; ++i) {
    const std::string k = argv[i];
    if (k == "-h" || k == "--help") {
      std::fputs(kUsage, stdout);
      return 0;
    }
    if (k.rfind("--", 0) != 0 || i + 1 >= argc) usage_error("bad argument '" + k + "'");
    a[k.substr(2)] = argv[++i];
  }
  static const char* known[] = {"loop", "n-wfs", "n-act", "n-target", "order", "lag", "pol-delay", "clip", "wait", "cpu",
                                "priority", "filter", "im", "cm", "wfs-stream", "telemetry-slots",
                                "filter-poll-us", "duration-s", "group", "frame-clock", "stall-timeout-ms",
                                "stall-action", "trainer-max-age-s", "noise-gain-max", "dc-gain-max",
                                "adopt-filter", "dm-ack", "catch-up-frames", "dm-stroke",
                                "watchdog-factor", "watchdog-frames", "probe-rms", "probe-seed", "im-scale", "cm-scale", "wfs-isio",
                                "dm-isio", "wfs-index", "wfs-frame-size", "wfs-shape", "isio-owners", "isio-groups",
                                "isio-world-writable", "extra-stream", "n-extra", "extra-ratio",
                                "extra-stale-frames", "fallback-filter"};
  for (const auto& kv : a) {
    bool ok = false;
    for (const char* k : known) ok = ok || kv.first == k;
    if (!ok) usage_error("unknown option --" + kv.first);
  }
  if (!a.count("loop") || !a.count("n-wfs") || !a.count("clip")) usage_error("--loop, --n-wfs and --clip are required");

  aopredict::RtcConfig cfg;
  cfg.loop = a["loop"];
  const long max_n = long(aopredict::kShmMaxN);
  cfg.n_wfs = int(integer(a, "n-wfs", 0, 1, max_n));
  cfg.n_act = int(integer(a, "n-act", 0, 0, max_n));
  cfg.n_target = int(integer(a, "n-target", 0, 0, cfg.n_wfs));
  if (a.count("extra-stream")) cfg.extra_stream = a["extra-stream"];
  cfg.n_extra = int(integer(a, "n-extra", 0, 0, max_n));
  cfg.extra_ratio = int(integer(a, "extra-ratio", 1, 1, 1024));
  cfg.extra_stale_frames = int(integer(a, "extra-stale-frames", 3, 1, 1000000));
  cfg.order = int(integer(a, "order", 12, 1, 1 << 20));
  cfg.lag = number(a, "lag", 2.0);
  cfg.pol_delay = number(a, "pol-delay", cfg.lag);
  cfg.clip = float(number(a, "clip", 0));
  const double stroke = number(a, "dm-stroke", 0);
  cfg.dm_stroke = float(stroke);
  if (stroke != 0 && !(cfg.dm_stroke > 0 && std::isfinite(cfg.dm_stroke)))
    usage_error("--dm-stroke: must be 0 (none) or a positive float32, got " + a["dm-stroke"]);
  cfg.telemetry_slots = std::uint32_t(integer(a, "telemetry-slots", 8192, 2, long(aopredict::kShmMaxSlots)));
  cfg.filter_poll_us = int(integer(a, "filter-poll-us", 1000, 0, 1000000));
  if (a.count("wfs-stream")) cfg.wfs_stream = a["wfs-stream"];
  const std::string wait = choice(a, "wait", "futex", {"futex", "spin"});
  cfg.wait = wait == "spin" ? aopredict::WaitMode::spin : aopredict::WaitMode::futex;
  cfg.frame_clock = choice(a, "frame-clock", "stream", {"stream", "tag"}) == "tag" ? aopredict::RtcConfig::Clock::tag
                                                                                  : aopredict::RtcConfig::Clock::stream;
  cfg.stall_timeout_ms = int(integer(a, "stall-timeout-ms", 200, 1, 3600000));
  cfg.stall_action = choice(a, "stall-action", "hold", {"hold", "zero"}) == "zero"
                         ? aopredict::RtcConfig::StallAction::zero
                         : aopredict::RtcConfig::StallAction::hold;
  cfg.trainer_max_age_s = number(a, "trainer-max-age-s", 0);
  cfg.noise_gain_max = number(a, "noise-gain-max", 50);
  cfg.dc_gain_max = number(a, "dc-gain-max", 4);
  cfg.adopt_filter = integer(a, "adopt-filter", 0, 0, 1) == 1;
  cfg.dm_ack = integer(a, "dm-ack", 0, 0, 1) == 1;
  cfg.catch_up_frames = int(integer(a, "catch-up-frames", 1, 0, 64));
  cfg.watchdog_factor = number(a, "watchdog-factor", 0);
  cfg.watchdog_frames = int(integer(a, "watchdog-frames", 50, 2, 100000));
  const double probe = number(a, "probe-rms", 0);
  cfg.probe_rms = float(probe);
  if (probe != 0 && !(cfg.probe_rms > 0 && std::isfinite(cfg.probe_rms)))
    usage_error("--probe-rms: must be 0 (off) or a positive float32, got " + a["probe-rms"]);
  cfg.probe_seed = std::uint64_t(integer(a, "probe-seed", 1, 0, 0x7fffffffffffffffL));
  aopredict::set_shm_group(integer(a, "group", -1, -1, 0x7fffffffL));
  for (const char* k : {"im-scale", "cm-scale"}) {
    const double x = number(a, k, 1.0);
    if (!(std::isfinite(x) && x != 0 && std::isfinite(float(x)) && float(x) != 0))
      usage_error(std::string("--") + k + ": must be a finite, non-zero float32, got " + a[k]);
    if (a.count(k) && a.count(std::string(k).substr(0, 2)))
      usage_error(std::string("--") + k + " and --" + std::string(k).substr(0, 2) + " exclude each other");
    (k[0] == 'i' ? cfg.im_scale : cfg.cm_scale) = float(x);
  }
  const int n_act = cfg.n_act ? cfg.n_act : cfg.n_wfs;
  const int n_target = cfg.n_target ? cfg.n_target : cfg.n_wfs;
  try {
    if (double(cfg.n_wfs) * (double(cfg.n_wfs) + cfg.n_extra) * cfg.order > double(aopredict::kFilterMaxElems))
      usage_error("n_wfs * (n_wfs + n_extra) * order exceeds the filter limit of " +
                  std::to_string(aopredict::kFilterMaxElems));
    cfg.filter = matrix(a, "filter", n_target, long(cfg.order) * (cfg.n_wfs + cfg.n_extra));
    cfg.fallback_filter = matrix(a, "fallback-filter", n_target, long(cfg.order) * cfg.n_wfs);
    cfg.im = matrix(a, "im", cfg.n_wfs, n_act);
    cfg.cm = matrix(a, "cm", n_act, n_target);
  } catch (const aopredict::NpyError& e) {
    usage_error(e.what());
  }
  if (a.count("wfs-isio")) cfg.wfs_isio = a["wfs-isio"];
  if (a.count("dm-isio")) cfg.dm_isio = a["dm-isio"];
  cfg.isio_policy.owners = ids<uid_t>(a, "isio-owners");
  cfg.isio_policy.groups = ids<gid_t>(a, "isio-groups");
  cfg.isio_policy.world_writable = integer(a, "isio-world-writable", 1, 0, 1) == 1;
  if (a.count("wfs-index")) {
    cfg.wfs_frame_size = std::uint64_t(integer(a, "wfs-frame-size", 0, 1, max_n));
    std::vector<float> index;
    try {
      index = matrix(a, "wfs-index", 1, cfg.n_wfs);
    } catch (const aopredict::NpyError& e) {
      usage_error(e.what());
    }
    for (std::uint32_t d : ids<std::uint32_t>(a, "wfs-shape")) cfg.wfs_shape.push_back(d);
    for (float v : index) {
      if (!(v >= 0 && v < float(cfg.wfs_frame_size) && v == std::floor(v)))
        usage_error("--wfs-index: entries must be integers in [0, wfs-frame-size)");
      cfg.wfs_index.push_back(std::uint32_t(v));
    }
  }
  const double duration_s = number(a, "duration-s", 0);

  struct sigaction sa {};
  sa.sa_handler = on_signal;
  sigaction(SIGTERM, &sa, nullptr);
  sigaction(SIGINT, &sa, nullptr);

  // Wait for the WFS stream; refuse (and keep retrying) one of another shape.
  std::unique_ptr<aopredict::Rtc> rtc;
  std::string last_error;
  while (!rtc && !g_stop.load(std::memory_order_acquire)) {
    try {
      rtc = std::make_unique<aopredict::Rtc>(cfg);
    } catch (const std::invalid_argument& e) {
      std::fprintf(stderr, "aopredict-rtc[%s]: %s\n", cfg.loop.c_str(), e.what());
      return 2;
    } catch (const aopredict::ShmBusyError& e) {  // a second daemon on this loop
      std::fprintf(stderr, "aopredict-rtc[%s]: refused: %s\n", cfg.loop.c_str(), e.what());
      return 3;
    } catch (const aopredict::ShmFatalError& e) {  // e.g. /dev/shm full: retrying cannot help
      std::fprintf(stderr, "aopredict-rtc[%s]: cannot start: %s\n", cfg.loop.c_str(), e.what());
      return 2;
    } catch (const std::bad_alloc&) {
      std::fprintf(stderr, "aopredict-rtc[%s]: cannot start: out of memory for this configuration\n",
                   cfg.loop.c_str());
      return 2;
    } catch (const std::exception& e) {
      if (e.what() != last_error) std::fprintf(stderr, "aopredict-rtc[%s]: waiting: %s\n", cfg.loop.c_str(), e.what());
      last_error = e.what();
      std::this_thread::sleep_for(std::chrono::milliseconds(100));
    }
  }
  if (!rtc) return 0;

  std::fprintf(stderr,
               "aopredict-rtc[%s]: running (pid %d): n_wfs=%d n_act=%d n_target=%d order=%d lag=%g pol_delay=%g clip=%g "
               "wait=%s filter=%s\n",
               cfg.loop.c_str(), int(getpid()), cfg.n_wfs, n_act, n_target, cfg.order, cfg.lag, cfg.pol_delay, double(cfg.clip),
               wait.c_str(), a.count("filter") ? a["filter"].c_str() : "identity");
  // Threads started before realtime_setup keep normal scheduling on any CPU: a
  // timer pinned beside a spinning SCHED_FIFO loop would never run.
  std::thread timer;
  if (duration_s > 0)
    timer = std::thread([duration_s] {
      const auto end = std::chrono::steady_clock::now() + std::chrono::duration<double>(duration_s);
      while (!g_stop.load() && std::chrono::steady_clock::now() < end)
        std::this_thread::sleep_for(std::chrono::milliseconds(10));
      g_stop.store(true, std::memory_order_release);
    });
  const int priority = int(integer(a, "priority", 0, 0, 99));
  realtime_setup(int(integer(a, "cpu", -1, -1, CPU_SETSIZE - 1)), priority, cfg.loop);
  warn_spin_fifo(cfg.wait == aopredict::WaitMode::spin, priority, cfg.loop);
  rtc->run(g_stop);
  if (timer.joinable()) timer.join();
  std::fprintf(stderr,
               "aopredict-rtc[%s]: stopped after %llu frames (missed %llu in %llu gaps, resets %llu, stalls %llu, "
               "bad %llu, clipped %llu, swaps %llu, rejects %llu, generation %llu)\n",
               cfg.loop.c_str(), (unsigned long long)rtc->frames(), (unsigned long long)rtc->missed(),
               (unsigned long long)rtc->gaps(), (unsigned long long)rtc->resets(), (unsigned long long)rtc->stalls(),
               (unsigned long long)rtc->bad(), (unsigned long long)rtc->clipped(), (unsigned long long)rtc->swaps(),
               (unsigned long long)rtc->rejects(), (unsigned long long)rtc->generation());
  return 0;
}
