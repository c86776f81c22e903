// aopredict-wfs-emulator: a WFS camera stand-in for the latency benchmark.
// Writes WFS frames (at a fixed rate, or closed-loop as fast as the daemon
// answers) and timestamps the moment each frame's DM command is visible.
#include <sched.h>
#include <time.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <algorithm>
#include <map>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "aopredict/isio.hpp"
#include "aopredict/shm_stream.hpp"

using aopredict::monotonic_ns;

namespace {

const char* kUsage =
    "usage: aopredict-wfs-emulator --loop NAME --n N --frames K [--n-act A] [--rate-hz R]\n"
    "                              [--timeout-us T] [--cpu C] [--out FILE]\n"
    "                              [--isio-wfs NAME --isio-dm NAME] [--wait spin|futex]\n"
    "  --wait: how the loop's dm stream is awaited (spin, the default, or futex).\n"
    "  --isio-*: ImageStreamIO streams in $MILK_SHM_DIR (created when missing) instead of the\n"
    "  loop's own; the DM command is awaited on a claimed semaphore, as a cacao loop does.\n"
    "  --rate-hz 0: closed loop, the next frame as soon as the command is seen.\n"
    "  --out: latencies (frame written -> command visible), uint32 ns per frame,\n"
    "  0xffffffff when the command did not come within the timeout.\n"
    "  Prints one JSON line: frames, missed, elapsed_s, rate_hz.\n";

void sleep_until_ns(std::uint64_t t) {
  for (;;) {  // sleep to ~100 us before, then spin
    const std::uint64_t now = monotonic_ns();
    if (now >= t) return;
    if (t - now > 150000) {
      const std::uint64_t d = t - now - 100000;
      timespec ts{time_t(d / 1000000000ull), long(d % 1000000000ull)};
      nanosleep(&ts, nullptr);
    }
  }
}

namespace isio = aopredict::isio;

isio::Stream open_or_create(const std::string& name, std::uint32_t n, isio::Stream::Role role) {
  try {
    return isio::Stream::open(name, role);
  } catch (const aopredict::ShmError&) {
    const std::uint32_t size[1] = {n};
    isio::Stream::create(name, 1, size, isio::float32);
    return isio::Stream::open(name, role);
  }
}

// The run's report: latencies to `path` (if any), one JSON line to stdout.
void report(const std::string& path, const std::vector<std::uint32_t>& lat, long frames, long missed,
            double elapsed) {
  if (!path.empty()) {
    std::ofstream out(path, std::ios::binary);
    out.write(reinterpret_cast<const char*>(lat.data()), std::streamsize(lat.size() * sizeof(std::uint32_t)));
  }
  std::printf("{\"frames\": %ld, \"missed\": %ld, \"elapsed_s\": %.6f, \"rate_hz\": %.3f}\n", frames, missed,
              elapsed, double(frames) / elapsed);
}

// The same measurement through ImageStreamIO streams: a frame written by the
// library's writer convention, the command awaited on a claimed DM semaphore.
int run_isio(const std::string& wfs_name, const std::string& dm_name, std::uint32_t n, std::uint32_t n_act,
             long frames, double rate, std::uint64_t timeout_ns, const std::string& out) {
  auto dm = open_or_create(dm_name, n_act, isio::Stream::Role::reader);
  auto wfs = open_or_create(wfs_name, n, isio::Stream::Role::writer);
  if (dm.claim_semaphore() < 0) throw aopredict::ShmError(dm.path() + ": no free semaphore");
  // The daemon claims a WFS semaphore when it runs: wait for it (up to 20 s).
  for (int i = 0; i < 400; ++i) {
    bool claimed = false;
    std::ifstream f(wfs.path(), std::ios::binary);
    std::vector<std::int32_t> rp(wfs.layout().nsem);
    f.seekg(std::streamoff(wfs.layout().sem_read_pid));
    f.read(reinterpret_cast<char*>(rp.data()), std::streamsize(rp.size() * 4));
    for (std::int32_t p : rp) claimed = claimed || (p > 0 && p != std::int32_t(getpid()));
    if (claimed) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  std::vector<float> frame(n), cmd(n_act);
  std::vector<std::uint32_t> lat(std::size_t(frames), 0xffffffffu);
  long missed = 0;
  const std::uint64_t period = rate > 0 ? std::uint64_t(1e9 / rate) : 0;
  const std::uint64_t t0 = monotonic_ns() + 1000000;
  for (long i = 0; i < frames; ++i) {
    if (period) sleep_until_ns(t0 + std::uint64_t(i) * period);
    for (std::uint32_t j = 0; j < n; ++j) frame[j] = float(std::sin(0.001 * double(i) + j));
    dm.drain();
    const std::uint64_t before = dm.cnt0();
    const std::uint64_t tw = monotonic_ns();
    wfs.write(frame.data(), n);
    bool got = false;
    while (!got) {
      const std::uint64_t now = monotonic_ns();
      if (now - tw > timeout_ns) break;
      if (dm.cnt0() == before && dm.wait(std::chrono::nanoseconds(timeout_ns - (now - tw))) != aopredict::ShmStatus::ok)
        break;
      std::uint64_t c = 0;
      if (dm.cnt0() != before && dm.read(cmd.data(), n_act, &c) == aopredict::ShmStatus::ok) {
        lat[std::size_t(i)] = std::uint32_t(std::min<std::uint64_t>(monotonic_ns() - tw, 0xfffffffeu));
        got = true;
      }
    }
    if (!got) ++missed;
  }
  const double elapsed = double(monotonic_ns() - t0) * 1e-9;
  report(out, lat, frames, missed, elapsed);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  std::map<std::string, std::string> a;
  for (int i = 1; i + 1 < argc; i += 2) a[std::string(argv[i]).substr(2)] = argv[i + 1];
  if (!a.count("loop") || !a.count("n") || !a.count("frames")) {
    std::fputs(kUsage, stderr);
    return 2;
  }
  const std::string loop = a["loop"];
  const auto n = std::uint32_t(std::atol(a["n"].c_str()));
  const auto n_act = std::uint32_t(a.count("n-act") ? std::atol(a["n-act"].c_str()) : n);
  const long frames = std::atol(a["frames"].c_str());
  const double rate = a.count("rate-hz") ? std::atof(a["rate-hz"].c_str()) : 1000.0;
  const std::uint64_t timeout_ns = std::uint64_t(a.count("timeout-us") ? std::atof(a["timeout-us"].c_str()) : 5000) * 1000;
  if (a.count("cpu")) {
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(std::atoi(a["cpu"].c_str()), &set);
    if (sched_setaffinity(0, sizeof set, &set) != 0) std::fprintf(stderr, "warning: cannot pin: %s\n", std::strerror(errno));
  }
  const auto wait_mode = a.count("wait") && a["wait"] == "futex" ? aopredict::WaitMode::futex : aopredict::WaitMode::spin;
  if (a.count("isio-wfs") != a.count("isio-dm")) {
    std::fputs(kUsage, stderr);
    return 2;
  }
  if (a.count("isio-wfs")) {
    try {
      return run_isio(a["isio-wfs"], a["isio-dm"], n, n_act, frames, rate, timeout_ns, a.count("out") ? a["out"] : "");
    } catch (const std::exception& e) {
      std::fprintf(stderr, "aopredict-wfs-emulator: %s\n", e.what());
      return 1;
    }
  }
  try {
    auto wfs = aopredict::ShmWriter::attach(loop, "wfs", n, 64);
    // The daemon creates dm once it has seen the WFS stream.
    std::unique_ptr<aopredict::ShmReader> dm;
    for (int i = 0; !dm; ++i) {
      try {
        dm = std::make_unique<aopredict::ShmReader>(aopredict::ShmReader::open(loop, "dm", n_act));
      } catch (const aopredict::ShmError& e) {
        if (i > 200) throw;
        std::this_thread::sleep_for(std::chrono::milliseconds(50));
      }
    }
    std::vector<float> frame(n), cmd(n_act);
    std::vector<std::uint32_t> lat(std::size_t(frames), 0xffffffffu);
    long missed = 0;
    std::uint64_t seen = dm->frame_counter();
    const std::uint64_t period = rate > 0 ? std::uint64_t(1e9 / rate) : 0;
    const std::uint64_t t0 = monotonic_ns() + 1000000;
    for (long i = 0; i < frames; ++i) {
      if (period) sleep_until_ns(t0 + std::uint64_t(i) * period);
      for (std::uint32_t j = 0; j < n; ++j) frame[j] = float(std::sin(0.001 * double(i) + j));
      const std::uint64_t tw = monotonic_ns();
      wfs.write(frame.data(), n, std::uint64_t(i));
      const std::uint64_t k = wfs.frame_counter();
      bool got = false;
      while (!got) {
        const std::uint64_t now = monotonic_ns();
        if (now - tw > timeout_ns) break;
        std::uint64_t c = 0;
        if (dm->wait_next(seen, std::chrono::nanoseconds(timeout_ns - (now - tw)), &c, wait_mode) !=
            aopredict::ShmStatus::ok)
          break;
        seen = c;
        aopredict::FrameMeta m;
        if (dm->read_latest(cmd.data(), n_act, &m) == aopredict::ShmStatus::ok && m.tag >= k) {
          lat[std::size_t(i)] = std::uint32_t(std::min<std::uint64_t>(monotonic_ns() - tw, 0xfffffffeu));
          got = m.tag == k;
          if (!got) break;  // answered a later frame: this one was skipped
        }
      }
      if (!got) ++missed;
    }
    const double elapsed = double(monotonic_ns() - t0) * 1e-9;
    report(a.count("out") ? a["out"] : "", lat, frames, missed, elapsed);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "aopredict-wfs-emulator: %s\n", e.what());
    return 1;
  }
  return 0;
}
