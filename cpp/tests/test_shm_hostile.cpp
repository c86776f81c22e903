// Shared memory against a hostile other process (issue "Hardening"): every
// layout field rewritten after open, the segment truncated under live
// mappings, foreign owners and modes, sparse segments, a second writer, a
// killed futex reader, wrapping dims, and random bytes while mapped. Every
// adversary is another process (a forked child using testutil::RawMap, which
// bypasses every check), as it would be in production.
#include <fcntl.h>
#include <grp.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/mman.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <chrono>
#include <climits>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <functional>
#include <optional>
#include <ostream>
#include <string>
#include <thread>
#include <vector>

#include "aopredict/filter_channel.hpp"
#include "aopredict/shm_segment.hpp"
#include "aopredict/shm_stream.hpp"
#include "test_util.hpp"

#if defined(__SANITIZE_THREAD__)
#define HOSTILE_TSAN 1
#elif defined(__has_feature)
#if __has_feature(thread_sanitizer)
#define HOSTILE_TSAN 1
#endif
#endif
#if defined(__SANITIZE_ADDRESS__)
#define HOSTILE_ASAN 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer)
#define HOSTILE_ASAN 1
#endif
#endif

using namespace aopredict;
using namespace std::chrono_literals;
using testutil::error_of;

namespace {

// ---------------------------------------------------------------- helpers

// A stream "gh<pid>_<tag>.wfs", unlinked before and after.
struct Segment {
  std::string loop, stream = "wfs";
  explicit Segment(const std::string& tag) : loop("gh" + std::to_string(getpid()) + "_" + tag) {
    shm_unlink(loop, stream);
  }
  ~Segment() { shm_unlink(loop, stream); }
  std::string name() const { return shm_name(loop, stream); }
  std::string path() const { return "/dev/shm/" + name(); }
};

// A filter channel "gh<pid>_<tag>.filter", unlinked before and after.
struct Channel {
  std::string loop;
  explicit Channel(const std::string& tag) : loop("gh" + std::to_string(getpid()) + "_" + tag) {
    filter_channel_unlink(loop);
  }
  ~Channel() { filter_channel_unlink(loop); }
  std::string name() const { return shm_name(loop, "filter"); }
  std::string path() const { return "/dev/shm/" + name(); }
};

// Runs f in a forked child; its return value is the child's exit code (99 if
// it threw). Returns the wait status. The child never returns into gtest.
int in_child(const std::function<int()>& f) {
  const pid_t pid = fork();
  if (pid < 0) return -1;
  if (pid == 0) {
    int rc = 98;
    try {
      rc = f();
    } catch (...) {
      rc = 99;
    }
    _exit(rc);
  }
  int st = 0;
  while (waitpid(pid, &st, 0) < 0 && errno == EINTR) {
  }
  return st;
}

bool exited_ok(int st) { return st >= 0 && WIFEXITED(st) && WEXITSTATUS(st) == 0; }

std::string describe(int st) {
  if (st < 0) return "fork failed";
  if (WIFEXITED(st)) return "exited with " + std::to_string(WEXITSTATUS(st));
  if (WIFSIGNALED(st)) return std::string("killed by signal ") + std::to_string(WTERMSIG(st)) + " (" +
                              strsignal(WTERMSIG(st)) + ")";
  return "status " + std::to_string(st);
}

// Little-endian field of `width` bytes at `offset` of /dev/shm/<name>.
std::uint64_t peek(const std::string& name, std::size_t offset, std::size_t width) {
  const int fd = open(("/dev/shm/" + name).c_str(), O_RDONLY | O_CLOEXEC);
  std::uint64_t v = 0;
  if (fd >= 0) {
    if (pread(fd, &v, width, off_t(offset)) != ssize_t(width)) v = 0;
    close(fd);
  }
  return v;
}

// Rewrites the field from another process.
void poke(const std::string& name, std::size_t offset, std::uint64_t value, std::size_t width) {
  const int st = in_child([&] {
    testutil::RawMap raw(name);
    if (offset + width > raw.size()) return 2;
    std::memcpy(raw.base() + offset, &value, width);  // little-endian: the low bytes
    return 0;
  });
  ASSERT_TRUE(exited_ok(st)) << "poke child " << describe(st);
}

// Truncates the segment from another process.
void truncate_from_child(const std::string& name, off_t size) {
  const int st = in_child([&] {
    const int fd = shm_open(("/" + name).c_str(), O_RDWR, 0);
    if (fd < 0) return 2;
    return ftruncate(fd, size) == 0 ? 0 : 3;
  });
  ASSERT_TRUE(exited_ok(st)) << "truncating child " << describe(st);
}

std::vector<unsigned char> file_bytes(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::vector<unsigned char>((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}

// /proc/self/maps: the permissions of every mapping of /dev/shm/<name>, and of
// the one starting at base.
struct MapsLine {
  std::uintptr_t start = 0;
  std::string perms, path;
};
std::vector<MapsLine> maps_of(const std::string& name) {
  std::vector<MapsLine> out;
  std::ifstream f("/proc/self/maps");
  const std::string want = "/dev/shm/" + name;
  for (std::string line; std::getline(f, line);) {
    unsigned long start = 0, end = 0;
    char perms[8] = {};
    int at = 0;
    if (std::sscanf(line.c_str(), "%lx-%lx %7s %*s %*s %*s %n", &start, &end, perms, &at) < 3 || at <= 0) continue;
    std::string path = line.substr(std::size_t(at));
    if (path == want || path == want + " (deleted)") out.push_back({std::uintptr_t(start), perms, path});
  }
  return out;
}
std::string perms_at(const std::string& name, const void* base) {
  for (const auto& m : maps_of(name))
    if (m.start == reinterpret_cast<std::uintptr_t>(base)) return m.perms;
  return "(no mapping of /dev/shm/" + name + " at this address)";
}

// Restores the group policy at scope exit.
struct GroupPolicy {
  long saved = shm_group();
  ~GroupPolicy() { set_shm_group(saved); }
};

struct Rng {
  std::uint64_t x;
  explicit Rng(std::uint64_t seed) : x(seed ? seed : 0x9e3779b97f4a7c15ull) {}
  std::uint64_t operator()() {
    x ^= x << 13;
    x ^= x >> 7;
    x ^= x << 17;
    return x;
  }
};

std::uint64_t now_ns() { return monotonic_ns(); }

void spin_for(std::chrono::nanoseconds d) {
  const std::uint64_t end = now_ns() + std::uint64_t(d.count());
  while (now_ns() < end) {
  }
}

// Frame k of a stream of n values: value i is k*100 + i.
std::vector<float> frame_values(std::uint64_t k, std::uint32_t n) {
  std::vector<float> v(n);
  for (std::uint32_t i = 0; i < n; ++i) v[i] = float(k * 100 + i);
  return v;
}

// Generation g of a filter of n values.
std::vector<float> filter_values(std::uint64_t g, int n) {
  std::vector<float> v(static_cast<std::size_t>(n));
  for (int i = 0; i < n; ++i) v[std::size_t(i)] = 0.001f * float(g * 64 + std::uint64_t(i));
  return v;
}

FilterMatrix zeros(int m_out, int m_in, int order) {
  std::vector<float> z(std::size_t(m_out) * m_in * order, 0.f);
  return FilterMatrix(z.data(), m_out, m_in, order);
}

// Every hostile value of a field of this width and original value (those
// equal to the original are skipped by the caller).
std::vector<std::uint64_t> hostile_values(std::uint64_t orig, std::size_t width) {
  std::vector<std::uint64_t> v{0, 1, 65536, 0xffffffffull};
  if (width == 8) v.insert(v.end(), {~0ull, 1ull << 40});
  v.push_back(width == 8 ? orig + 1 : std::uint64_t(std::uint32_t(orig + 1)));
  return v;
}

struct Field {
  const char* name;
  std::size_t offset, width;
};

const Field kStreamFields[] = {
    {"magic", offsetof(ShmHeader, magic), 8},
    {"version", offsetof(ShmHeader, version), 4},
    {"header_size", offsetof(ShmHeader, header_size), 4},
    {"elem_type", offsetof(ShmHeader, elem_type), 4},
    {"n", offsetof(ShmHeader, n), 4},
    {"slots", offsetof(ShmHeader, slots), 4},
    {"slot_stride", offsetof(ShmHeader, slot_stride), 8},
    {"payload_offset", offsetof(ShmHeader, payload_offset), 8},
    {"total_size", offsetof(ShmHeader, total_size), 8},
};

const Field kFilterFields[] = {
    {"magic", offsetof(FilterHeader, magic), 8},
    {"version", offsetof(FilterHeader, version), 4},
    {"header_size", offsetof(FilterHeader, header_size), 4},
    {"elem_type", offsetof(FilterHeader, elem_type), 4},
    {"m_out", offsetof(FilterHeader, m_out), 4},
    {"m_in", offsetof(FilterHeader, m_in), 4},
    {"order", offsetof(FilterHeader, order), 4},
    {"capacity", offsetof(FilterHeader, capacity), 4},
    {"slot_stride", offsetof(FilterHeader, slot_stride), 8},
    {"payload_offset", offsetof(FilterHeader, payload_offset), 8},
    {"total_size", offsetof(FilterHeader, total_size), 8},
};

std::string field_name(const ::testing::TestParamInfo<Field>& info) { return info.param.name; }
void PrintTo(const Field& f, std::ostream* os) { *os << f.name; }

bool valid_stream_status(ShmStatus s) {
  return s == ShmStatus::ok || s == ShmStatus::no_frame || s == ShmStatus::busy || s == ShmStatus::overwritten ||
         s == ShmStatus::corrupt || s == ShmStatus::timeout;
}

bool valid_filter_status(FilterStatus s) {
  return s == FilterStatus::ok || s == FilterStatus::no_update || s == FilterStatus::busy ||
         s == FilterStatus::rejected || s == FilterStatus::corrupt;
}

}  // namespace

// ---------------------------------------------------------------- 1. layout fields rewritten after open

class StreamFieldRewritten : public ::testing::TestWithParam<Field> {};

// The field is rewritten by another process while a writer and a reader are
// open: the reader latches corrupt (restoring the field does not help it),
// the writer reports corrupt but keeps writing with its private layout, and a
// reader opened after the restore sees every frame the writer wrote.
TEST_P(StreamFieldRewritten, ReaderLatchesCorruptWriterReportsIt) {
  const Field f = GetParam();
  constexpr std::uint32_t n = 8, slots = 4;
  int tested = 0;
  // The original value, from a segment of the same shape; then one segment per hostile value.
  std::uint64_t orig = 0;
  {
    Segment seg(std::string("o") + f.name);
    auto w = ShmWriter::create(seg.loop, seg.stream, n, slots);
    orig = peek(seg.name(), f.offset, f.width);
  }
  ASSERT_NE(orig, 0u) << "every stream layout field is non-zero in a valid header";
  for (std::uint64_t value : hostile_values(orig, f.width)) {
    if (value == orig) continue;
    SCOPED_TRACE(std::string(f.name) + " = " + std::to_string(value) + " (was " + std::to_string(orig) + ")");
    ++tested;
    Segment seg(std::string("f") + f.name);
    auto w = ShmWriter::create(seg.loop, seg.stream, n, slots);
    auto r = ShmReader::open(seg.loop, seg.stream, n);
    std::vector<float> out(n);
    FrameMeta m;
    std::uint64_t c = 0;
    for (std::uint64_t k = 1; k <= 3; ++k) ASSERT_EQ(w.write(frame_values(k, n).data(), n), ShmStatus::ok);
    ASSERT_EQ(r.read_latest(out.data(), n, &m), ShmStatus::ok);
    ASSERT_TRUE(r.intact());

    poke(seg.name(), f.offset, value, f.width);
    EXPECT_EQ(r.read_latest(out.data(), n, &m), ShmStatus::corrupt);
    for (std::uint64_t k = 1; k <= 3; ++k) EXPECT_EQ(r.read_frame(k, out.data(), n, &m), ShmStatus::corrupt) << k;
    EXPECT_EQ(r.wait_next(0, 1ms, &c, WaitMode::spin), ShmStatus::corrupt);  // frames exist: not ok
    EXPECT_EQ(r.wait_next(3, 1ms, &c, WaitMode::spin), ShmStatus::corrupt);  // none new: not timeout
    EXPECT_EQ(r.wait_next(0, 1ms, &c, WaitMode::futex), ShmStatus::corrupt);
    EXPECT_EQ(r.wait_next(3, 1ms, &c, WaitMode::futex), ShmStatus::corrupt);
    EXPECT_FALSE(r.intact());
    // Written with the private layout all the same (checked below).
    EXPECT_EQ(w.write(frame_values(4, n).data(), n, 4), ShmStatus::corrupt);

    poke(seg.name(), f.offset, orig, f.width);  // restored: the old reader stays latched
    EXPECT_FALSE(r.intact());
    EXPECT_EQ(r.read_latest(out.data(), n, &m), ShmStatus::corrupt);
    EXPECT_EQ(r.read_frame(4, out.data(), n, &m), ShmStatus::corrupt);
    EXPECT_EQ(r.wait_next(3, 1ms, &c, WaitMode::futex), ShmStatus::corrupt);
    EXPECT_EQ(r.wait_next(3, 1ms, &c, WaitMode::spin), ShmStatus::corrupt);

    EXPECT_EQ(w.write(frame_values(5, n).data(), n, 5), ShmStatus::ok);  // the header matches again
    auto fresh = ShmReader::open(seg.loop, seg.stream, n);
    EXPECT_TRUE(fresh.intact());
    ASSERT_EQ(fresh.read_latest(out.data(), n, &m), ShmStatus::ok);
    EXPECT_EQ(m.frame, w.frame_counter());
    EXPECT_EQ(m.frame, 5u);
    EXPECT_EQ(m.tag, 5u);
    EXPECT_EQ(out, frame_values(5, n));
    ASSERT_EQ(fresh.read_frame(4, out.data(), n, &m), ShmStatus::ok);  // the frame written while corrupt
    EXPECT_EQ(m.tag, 4u);
    EXPECT_EQ(out, frame_values(4, n));
    EXPECT_EQ(fresh.wait_next(4, 1ms, &c, WaitMode::futex), ShmStatus::ok);
    EXPECT_EQ(c, 5u);
  }
  EXPECT_GE(tested, 4);
}

INSTANTIATE_TEST_SUITE_P(Hostile, StreamFieldRewritten, ::testing::ValuesIn(kStreamFields), field_name);

class FilterFieldRewritten : public ::testing::TestWithParam<Field> {};

TEST_P(FilterFieldRewritten, ConsumerLatchesCorrupt) {
  const Field f = GetParam();
  constexpr int out = 2, in = 3, order = 2, nv = out * in * order;
  std::uint64_t orig = 0;
  {
    Channel ch(std::string("o") + f.name);
    auto p = FilterPublisher::create(ch.loop, out, in, order);
    orig = peek(ch.name(), f.offset, f.width);
  }
  ASSERT_NE(orig, 0u) << "every filter layout field is non-zero in a valid header";
  int tested = 0;
  for (std::uint64_t value : hostile_values(orig, f.width)) {
    if (value == orig) continue;
    SCOPED_TRACE(std::string(f.name) + " = " + std::to_string(value) + " (was " + std::to_string(orig) + ")");
    ++tested;
    Channel ch(std::string("f") + f.name);
    auto pub = FilterPublisher::create(ch.loop, out, in, order);
    auto con = FilterConsumer::open(ch.loop, out, in, order);
    FilterMatrix staging = zeros(out, in, order);
    std::uint64_t gen = 0;
    ASSERT_EQ(pub.publish(filter_values(1, nv).data(), nv, 2.0, 2.0), 1u);
    ASSERT_EQ(con.poll(staging, &gen), FilterStatus::ok);
    ASSERT_TRUE(con.intact());

    ASSERT_EQ(pub.publish(filter_values(2, nv).data(), nv, 2.0, 2.0), 2u);  // pending when corrupted
    poke(ch.name(), f.offset, value, f.width);
    EXPECT_EQ(con.poll(staging, &gen), FilterStatus::corrupt);
    EXPECT_EQ(con.poll(staging, &gen), FilterStatus::corrupt);
    EXPECT_FALSE(con.intact());
    EXPECT_TRUE(staging == FilterMatrix(filter_values(1, nv).data(), out, in, order));  // untouched
    EXPECT_EQ(pub.publish(filter_values(3, nv).data(), nv, 2.0, 2.0), 3u);  // does not crash

    poke(ch.name(), f.offset, orig, f.width);  // restored: still latched
    EXPECT_FALSE(con.intact());
    EXPECT_EQ(con.poll(staging, &gen), FilterStatus::corrupt);

    auto fresh = FilterConsumer::open(ch.loop, out, in, order);
    ASSERT_EQ(fresh.poll(staging, &gen), FilterStatus::ok);
    EXPECT_EQ(gen, 3u);
    EXPECT_TRUE(staging == FilterMatrix(filter_values(3, nv).data(), out, in, order));
  }
  EXPECT_GE(tested, 4);
}

INSTANTIATE_TEST_SUITE_P(Hostile, FilterFieldRewritten, ::testing::ValuesIn(kFilterFields), field_name);

// ---------------------------------------------------------------- 2. readers map read-only

TEST(ShmHostile, StreamReaderMapsReadOnlyWriterReadWrite) {
  Segment seg("maps");
  {
    auto w = ShmWriter::create(seg.loop, seg.stream, 16, 4);
    auto maps = maps_of(seg.name());
    ASSERT_EQ(maps.size(), 1u);
    EXPECT_EQ(maps[0].perms, "rw-s");
    auto r = ShmReader::open(seg.loop, seg.stream);
    EXPECT_EQ(perms_at(seg.name(), r.mapping().base()), "r--s");
    EXPECT_FALSE(r.mapping().writable());
    maps = maps_of(seg.name());
    ASSERT_EQ(maps.size(), 2u);
    EXPECT_EQ((maps[0].perms == "rw-s") + (maps[1].perms == "rw-s"), 1);
  }
  EXPECT_TRUE(maps_of(seg.name()).empty());  // unmapped on destruction
  auto w = ShmWriter::attach(seg.loop, seg.stream, 16, 4);
  auto maps = maps_of(seg.name());
  ASSERT_EQ(maps.size(), 1u);
  EXPECT_EQ(maps[0].perms, "rw-s");
}

TEST(ShmHostile, FilterConsumerMapsReadOnlyPublisherReadWrite) {
  Channel ch("maps");
  {
    auto p = FilterPublisher::create(ch.loop, 2, 3, 2);
    auto maps = maps_of(ch.name());
    ASSERT_EQ(maps.size(), 1u);
    EXPECT_EQ(maps[0].perms, "rw-s");
    auto c = FilterConsumer::open(ch.loop, 2, 3, 2);
    EXPECT_EQ(perms_at(ch.name(), c.mapping().base()), "r--s");
    EXPECT_FALSE(c.mapping().writable());
  }
  auto p = FilterPublisher::open(ch.loop, 2, 3, 2);
  auto maps = maps_of(ch.name());
  ASSERT_EQ(maps.size(), 1u);
  EXPECT_EQ(maps[0].perms, "rw-s");
}

// ---------------------------------------------------------------- 3. truncation by another process

namespace {

// n = 1024 float32 values, 8 slots: 128 + 8 * 4160 = 33408 bytes (9 pages).
// Frames 1..6 fill slots 0..5; the latest (slot 5, at 20928) and the next
// one (slot 6) both lie wholly past the first half, rounded up to a page.
constexpr std::uint32_t kTruncN = 1024, kTruncSlots = 8;

void check_stream_after_truncation(off_t new_size) {
  Segment seg("trunc" + std::to_string(new_size));
  auto w = ShmWriter::create(seg.loop, seg.stream, kTruncN, kTruncSlots);
  auto r = ShmReader::open(seg.loop, seg.stream, kTruncN);
  const std::uint64_t stride = r.layout().slot_stride, payload = r.layout().payload_offset;
  const std::uint64_t page = std::uint64_t(sysconf(_SC_PAGESIZE));
  const std::uint64_t valid_end = (std::uint64_t(new_size) + page - 1) / page * page;
  ASSERT_GE(payload + 5 * stride, valid_end) << "the test's geometry: slot 5 must lie past the new end";
  std::vector<float> out(kTruncN);
  FrameMeta m;
  std::uint64_t c = 0;
  for (std::uint64_t k = 1; k <= 6; ++k) ASSERT_EQ(w.write(frame_values(k, kTruncN).data(), kTruncN), ShmStatus::ok);
  ASSERT_EQ(r.read_latest(out.data(), kTruncN, &m), ShmStatus::ok);
  EXPECT_FALSE(r.mapping().faulted());

  truncate_from_child(seg.name(), new_size);
  // Touches the latest slot (past the end): SIGBUS, caught by the guard.
  EXPECT_EQ(r.read_latest(out.data(), kTruncN, &m), ShmStatus::corrupt);
  EXPECT_TRUE(r.mapping().faulted());
  EXPECT_FALSE(r.intact());
  EXPECT_EQ(r.read_frame(6, out.data(), kTruncN, &m), ShmStatus::corrupt);
  EXPECT_EQ(r.read_frame(1, out.data(), kTruncN, &m), ShmStatus::corrupt);
  EXPECT_EQ(r.wait_next(6, 1ms, &c, WaitMode::spin), ShmStatus::corrupt);
  EXPECT_EQ(r.wait_next(6, 1ms, &c, WaitMode::futex), ShmStatus::corrupt);
  EXPECT_EQ(r.read_latest(out.data(), kTruncN, &m), ShmStatus::corrupt);
  // Frame 7 goes to slot 6, also past the end.
  EXPECT_EQ(w.write(frame_values(7, kTruncN).data(), kTruncN), ShmStatus::corrupt);
  EXPECT_EQ(w.write(frame_values(8, kTruncN).data(), kTruncN), ShmStatus::corrupt);
  // A reader opened now is refused (the segment no longer matches its header).
  EXPECT_NE(error_of([&] { ShmReader::open(seg.loop, seg.stream); }), "");
}

// 16 x 32 x 4 = 2048 floats: 192 + 2 * 8256 = 16704 bytes. Generation 1
// goes to slot 1 (8448..16704), whose payload runs past page 2, the last one
// left by a truncation to half the size.
constexpr int kTOut = 16, kTIn = 32, kTOrder = 4, kTN = kTOut * kTIn * kTOrder;

void check_filter_after_truncation(bool to_zero) {
  Channel ch(to_zero ? "trunc0" : "trunchalf");
  auto pub = FilterPublisher::create(ch.loop, kTOut, kTIn, kTOrder);
  auto con = FilterConsumer::open(ch.loop, kTOut, kTIn, kTOrder);
  const off_t new_size = to_zero ? 0 : off_t(filter_total_size(kTN) / 2);
  FilterMatrix staging = zeros(kTOut, kTIn, kTOrder);
  std::uint64_t gen = 0;
  ASSERT_EQ(pub.publish(filter_values(1, kTN).data(), kTN, 2.0, 2.0), 1u);
  truncate_from_child(ch.name(), new_size);
  // The poll that faults says so itself, as ShmReader::read_latest does (not
  // no_update: its retry must not read the zeroed published word as "nothing yet").
  EXPECT_EQ(con.poll(staging, &gen), FilterStatus::corrupt);
  EXPECT_TRUE(con.mapping().faulted());
  EXPECT_FALSE(con.intact());
  EXPECT_EQ(con.poll(staging, &gen), FilterStatus::corrupt);
  EXPECT_TRUE(staging == zeros(kTOut, kTIn, kTOrder));  // nothing taken
  // The publisher's next write (slot 0, header) survives too.
  EXPECT_NO_THROW(pub.publish(filter_values(2, kTN).data(), kTN, 2.0, 2.0));
  EXPECT_NO_THROW(pub.publish(filter_values(3, kTN).data(), kTN, 2.0, 2.0));
  EXPECT_EQ(con.poll(staging, &gen), FilterStatus::corrupt);
}

}  // namespace

TEST(ShmHostile, StreamTruncatedToZeroByAnotherProcess) { check_stream_after_truncation(0); }

TEST(ShmHostile, StreamTruncatedToHalfByAnotherProcess) {
  check_stream_after_truncation(off_t(shm_total_size(kTruncN, kTruncSlots) / 2));
}

TEST(ShmHostile, FilterTruncatedToZeroByAnotherProcess) { check_filter_after_truncation(true); }

TEST(ShmHostile, FilterTruncatedToHalfByAnotherProcess) { check_filter_after_truncation(false); }

// The guard handles faults inside guarded mappings only: a SIGBUS elsewhere
// (here a truncated mapping of a plain temp file) still ends the process.
TEST(ShmHostile, UnguardedSigbusStillKills) {
  Segment seg("sigbus");
  const int st = in_child([&] {
    const struct rlimit no_core {0, 0};
    setrlimit(RLIMIT_CORE, &no_core);
    auto w = ShmWriter::create(seg.loop, seg.stream, 4, 2);  // the guard is installed and holds a mapping
    auto r = ShmReader::open(seg.loop, seg.stream);
    const long page = sysconf(_SC_PAGESIZE);
    char path[] = "/tmp/aopredict_sigbus_XXXXXX";
    const int fd = mkstemp(path);
    if (fd < 0) return 2;
    unlink(path);
    if (ftruncate(fd, 2 * page) != 0) return 3;
    auto* p = static_cast<volatile char*>(mmap(nullptr, std::size_t(2 * page), PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0));
    if (p == MAP_FAILED) return 4;
    p[page] = 1;
    if (ftruncate(fd, 0) != 0) return 5;
    const char c = p[page];  // SIGBUS here
    return 10 + (c & 1);     // survived: the guard swallowed it
  });
  const bool sigbus = WIFSIGNALED(st) && WTERMSIG(st) == SIGBUS;
#if defined(HOSTILE_ASAN) || defined(HOSTILE_TSAN)
  // A sanitizer's own SIGBUS handler (handle_sigbus=1, its default) is the
  // one the guard passes the fault on to: it reports "<Sanitizer>: BUS" and
  // aborts (abort_on_error=1) or exits (ASan 1, TSan 66). With
  // handle_sigbus=0 (as make ctest-sanitize and ctest-tsan set) there is no
  // previous handler and the default action must end the child.
#ifdef HOSTILE_ASAN
  const char* opts = std::getenv("ASAN_OPTIONS");
  const int report_exit = 1;
#else
  const char* opts = std::getenv("TSAN_OPTIONS");
  const int report_exit = 66;
#endif
  if (!(opts && std::strstr(opts, "handle_sigbus=0"))) {
    EXPECT_TRUE(sigbus || (WIFSIGNALED(st) && WTERMSIG(st) == SIGABRT) ||
                (WIFEXITED(st) && WEXITSTATUS(st) == report_exit))
        << "child " << describe(st);
    return;
  }
#endif
  EXPECT_TRUE(sigbus) << "child " << describe(st);
}

// A SIGBUS sent with kill(2) is not a truncation: the guard does not swallow
// it (the process dies of it, as it would without the guard).
TEST(ShmHostile, SentSigbusIsNotSwallowed) {
  Segment seg("sentbus");
  const int st = in_child([&] {
    const struct rlimit no_core {0, 0};
    setrlimit(RLIMIT_CORE, &no_core);
    auto w = ShmWriter::create(seg.loop, seg.stream, 4, 2);  // installs the guard
    kill(getpid(), SIGBUS);
    return 10;  // survived: swallowed
  });
#if defined(HOSTILE_ASAN) || defined(HOSTILE_TSAN)
  const char* opts = std::getenv(
#ifdef HOSTILE_ASAN
      "ASAN_OPTIONS"
#else
      "TSAN_OPTIONS"
#endif
  );
  if (!(opts && std::strstr(opts, "handle_sigbus=0"))) {
    EXPECT_FALSE(WIFEXITED(st) && WEXITSTATUS(st) == 10) << "child " << describe(st);
    return;
  }
#endif
  EXPECT_TRUE(WIFSIGNALED(st) && WTERMSIG(st) == SIGBUS) << "child " << describe(st);
}

// A FIFO planted under a segment's name (/dev/shm is world-writable) is
// refused at once: a read-only open must not block waiting for a writer.
TEST(ShmHostile, PlantedFifoIsRefusedWithoutBlocking) {
  Segment seg("fifo");
  const std::string path = "/dev/shm/" + shm_name(seg.loop, seg.stream);
  ASSERT_EQ(mkfifo(path.c_str(), 0600), 0);
  const int st = in_child([&] {
    alarm(5);  // a blocked open ends the child with SIGALRM
    try {
      ShmReader::open(seg.loop, seg.stream);
    } catch (const ShmError& e) {
      return std::strstr(e.what(), "not a regular file") ? 0 : 3;
    }
    return 4;
  });
  EXPECT_TRUE(WIFEXITED(st) && WEXITSTATUS(st) == 0) << "child " << describe(st);
}

// A file much larger than its header says is refused before it is mapped.
TEST(ShmHostile, OversizedSegmentRefusedBeforeMapping) {
  Segment seg("big");
  { auto w = ShmWriter::create(seg.loop, seg.stream, 4, 2); }
  const std::string path = "/dev/shm/" + shm_name(seg.loop, seg.stream);
  ASSERT_EQ(truncate(path.c_str(), off_t(1) << 40), 0);  // sparse: 1 TiB declared
  const std::string why = error_of([&] { ShmReader::open(seg.loop, seg.stream); });
  EXPECT_NE(why.find("does not match the header"), std::string::npos) << why;
}

// A published word rewritten to a huge generation is judged once and does
// not hide the publisher's next filters.
TEST(ShmHostile, RewrittenGenerationDoesNotBlockLaterFilters) {
  Channel ch("bump");
  auto pub = FilterPublisher::create(ch.loop, 2, 2, 1);
  auto con = FilterConsumer::open(ch.loop, 2, 2, 1);
  FilterMatrix staging(std::vector<float>(4, 0.f).data(), 2, 2, 1);
  const std::vector<float> f = {1.f, 0.f, 0.f, 1.f};
  std::uint64_t gen = 0;
  ASSERT_EQ(pub.publish(f.data(), 4, 2.0, 2.0), 1u);
  ASSERT_EQ(con.poll(staging, &gen), FilterStatus::ok);
  {
    testutil::RawMap raw(shm_name(ch.loop, "filter"));
    raw.at<FilterHeader>(0)->published.store((std::uint64_t(1) << 62) << 1);
  }
  EXPECT_EQ(con.poll(staging, &gen), FilterStatus::rejected);
  EXPECT_EQ(con.poll(staging, &gen), FilterStatus::no_update);  // judged once
  ASSERT_EQ(pub.publish(f.data(), 4, 2.0, 2.0), 2u);            // the publisher's own count goes on
  EXPECT_EQ(con.poll(staging, &gen), FilterStatus::ok);
  EXPECT_EQ(gen, 2u);
}

// ---------------------------------------------------------------- 4. foreign segments

TEST(ShmHostile, WorldWritableSegmentsRefused) {
  Segment seg("mode");
  Channel ch("mode");
  { auto w = ShmWriter::create(seg.loop, seg.stream, 4, 2); }
  { auto p = FilterPublisher::create(ch.loop, 2, 3, 2); }
  for (mode_t mode : {0666, 0644, 0606, 0640, 0660, 0700}) {
    SCOPED_TRACE("mode " + std::to_string(mode));
    for (const std::string& name : {seg.name(), ch.name()}) {
      const int fd = shm_open(("/" + name).c_str(), O_RDWR, 0);
      ASSERT_GE(fd, 0);
      ASSERT_EQ(fchmod(fd, mode), 0);
      close(fd);
    }
    EXPECT_NE(error_of([&] { ShmReader::open(seg.loop, seg.stream); }).find("mode"), std::string::npos)
        << error_of([&] { ShmReader::open(seg.loop, seg.stream); });
    EXPECT_NE(error_of([&] { ShmWriter::attach(seg.loop, seg.stream, 4, 2); }).find("mode"), std::string::npos)
        << error_of([&] { ShmWriter::attach(seg.loop, seg.stream, 4, 2); });
    EXPECT_NE(error_of([&] { FilterConsumer::open(ch.loop, 2, 3, 2); }).find("mode"), std::string::npos)
        << error_of([&] { FilterConsumer::open(ch.loop, 2, 3, 2); });
    EXPECT_NE(error_of([&] { FilterPublisher::open(ch.loop, 2, 3, 2); }).find("mode"), std::string::npos)
        << error_of([&] { FilterPublisher::open(ch.loop, 2, 3, 2); });
  }
  struct stat st {};
  ASSERT_EQ(stat(seg.path().c_str(), &st), 0);
  EXPECT_EQ(st.st_size, off_t(shm_total_size(4, 2)));  // refused without being touched
}

// Another user pre-creates a valid-looking segment in the world-writable
// /dev/shm: refused, though root could read it.
TEST(ShmHostile, SegmentOwnedByAnotherUserRefused) {
  if (geteuid() != 0) GTEST_SKIP() << "needs root to create a segment as another user (uid 65534)";
  Segment seg("foreign");
  Channel ch("foreign");
  const int st = in_child([&] {
    if (setgroups(0, nullptr) != 0 || setgid(65534) != 0 || setuid(65534) != 0) return 2;
    if (geteuid() != 65534) return 3;
    auto w = ShmWriter::create(seg.loop, seg.stream, 4, 2);
    const float v[4] = {1, 2, 3, 4};
    if (w.write(v, 4) != ShmStatus::ok) return 4;
    auto p = FilterPublisher::create(ch.loop, 2, 3, 2);
    return 0;
  });
  ASSERT_TRUE(exited_ok(st)) << "child " << describe(st);
  struct stat sb {};
  ASSERT_EQ(stat(seg.path().c_str(), &sb), 0);
  ASSERT_EQ(sb.st_uid, 65534u);
  ASSERT_EQ(sb.st_mode & 07777, 0600u);  // a mode we would accept from ourselves
  for (const std::string& why :
       {error_of([&] { ShmReader::open(seg.loop, seg.stream); }),
        error_of([&] { ShmWriter::attach(seg.loop, seg.stream, 4, 2); }),
        error_of([&] { FilterConsumer::open(ch.loop, 2, 3, 2); }),
        error_of([&] { FilterPublisher::open(ch.loop, 2, 3, 2); })})
    EXPECT_NE(why.find("owned by uid 65534"), std::string::npos) << why;
}

TEST(ShmHostile, GroupPolicy) {
  GroupPolicy restore;
  const gid_t g = geteuid() == 0 ? 65534 : getgid();
  Segment seg("group");
  Channel ch("group");
  set_shm_group(long(g));
  EXPECT_EQ(shm_group(), long(g));
  EXPECT_EQ(shm_mode(), 0660u);
  const mode_t old_umask = umask(0077);  // the mode must not depend on the umask
  std::optional<ShmWriter> w;
  std::optional<FilterPublisher> p;
  w.emplace(ShmWriter::create(seg.loop, seg.stream, 4, 2));
  p.emplace(FilterPublisher::create(ch.loop, 2, 3, 2));
  umask(old_umask);
  for (const std::string& path : {seg.path(), ch.path()}) {
    struct stat st {};
    ASSERT_EQ(stat(path.c_str(), &st), 0);
    EXPECT_EQ(st.st_mode & 07777, 0660u) << path;
    EXPECT_EQ(st.st_gid, g) << path;
    EXPECT_EQ(st.st_uid, geteuid()) << path;
  }
  EXPECT_NO_THROW(ShmReader::open(seg.loop, seg.stream));
  EXPECT_NO_THROW(FilterConsumer::open(ch.loop, 2, 3, 2));

  // Another configured group: the segment's group is not it.
  set_shm_group(long(g) + 1);
  EXPECT_NE(error_of([&] { ShmReader::open(seg.loop, seg.stream); }).find("group"), std::string::npos);
  EXPECT_NE(error_of([&] { FilterConsumer::open(ch.loop, 2, 3, 2); }).find("group"), std::string::npos);

  // No group configured: 0660 is wider than 0600.
  set_shm_group(-1);
  EXPECT_EQ(shm_group(), -1);
  EXPECT_EQ(shm_mode(), 0600u);
  w.reset();
  p.reset();
  for (const std::string& why :
       {error_of([&] { ShmReader::open(seg.loop, seg.stream); }),
        error_of([&] { ShmWriter::attach(seg.loop, seg.stream, 4, 2); }),
        error_of([&] { FilterConsumer::open(ch.loop, 2, 3, 2); }),
        error_of([&] { FilterPublisher::open(ch.loop, 2, 3, 2); })})
    EXPECT_NE(why.find("mode"), std::string::npos) << why;

  // And back to owner-only creation.
  Segment seg2("group2");
  auto w2 = ShmWriter::create(seg2.loop, seg2.stream, 4, 2);
  struct stat st {};
  ASSERT_EQ(stat(seg2.path().c_str(), &st), 0);
  EXPECT_EQ(st.st_mode & 07777, 0600u);
}

// ---------------------------------------------------------------- 5. creation allocates

TEST(ShmHostile, CreationAllocatesEveryPage) {
  Segment seg("alloc");
  Channel ch("alloc");
  auto w = ShmWriter::create(seg.loop, seg.stream, 4096, 16);
  auto p = FilterPublisher::create(ch.loop, 16, 32, 8);
  for (const std::string& path : {seg.path(), ch.path()}) {
    const int fd = open(path.c_str(), O_RDONLY | O_CLOEXEC);
    ASSERT_GE(fd, 0) << path;
    struct stat st {};
    ASSERT_EQ(fstat(fd, &st), 0);
    close(fd);
    EXPECT_GT(st.st_size, 0);
    EXPECT_GE(std::uint64_t(st.st_blocks) * 512u, std::uint64_t(st.st_size)) << path << ": sparse";
  }
}

// ---------------------------------------------------------------- 6. one writer

namespace {

using HeldByChild = testutil::HoldingChild;

// The ShmBusyError message of f, or why it was not one.
std::string busy_message(const std::function<void()>& f) {
  try {
    f();
  } catch (const ShmBusyError& e) {
    return e.what();
  } catch (const std::exception& e) {
    return std::string("NOT ShmBusyError: ") + e.what();
  }
  return "NOT THROWN";
}

}  // namespace

TEST(ShmHostile, SecondStreamWriterRefusedWhileHolderLives) {
  Segment seg("busy");
  { auto created = ShmWriter::create(seg.loop, seg.stream, 2, 4); }
  HeldByChild holder([&](const std::function<void()>& ready) {
    auto w = ShmWriter::attach(seg.loop, seg.stream, 2, 4);
    ready();
  });
  const std::string pid = "pid " + std::to_string(holder.pid());
  std::string why = busy_message([&] { ShmWriter::attach(seg.loop, seg.stream, 2, 4); });
  EXPECT_NE(why.find(pid), std::string::npos) << why;
  // The lock is the authority, not the pid in the header: with the pid
  // erased the attach is still refused.
  {
    testutil::RawMap raw(seg.name());
    raw.at<ShmHeader>(0)->writer_pid = 0;
  }
  why = busy_message([&] { ShmWriter::attach(seg.loop, seg.stream, 2, 4); });
  EXPECT_EQ(why.find("NOT"), std::string::npos) << why;
  holder.kill();
  // The kernel released the lock; a live process's pid left in the header
  // (pid 1) does not keep the segment busy.
  {
    testutil::RawMap raw(seg.name());
    raw.at<ShmHeader>(0)->writer_pid = 1;
  }
  auto w = ShmWriter::attach(seg.loop, seg.stream, 2, 4);
  const float v[2] = {1, 2};
  EXPECT_EQ(w.write(v, 2), ShmStatus::ok);
  EXPECT_EQ(ShmReader::open(seg.loop, seg.stream).writer_pid(), getpid());
}

TEST(ShmHostile, SecondFilterPublisherRefusedWhileHolderLives) {
  Channel ch("busy");
  { auto created = FilterPublisher::create(ch.loop, 2, 3, 2); }
  HeldByChild holder([&](const std::function<void()>& ready) {
    auto p = FilterPublisher::open(ch.loop, 2, 3, 2);
    ready();
  });
  const std::string why = busy_message([&] { FilterPublisher::open(ch.loop, 2, 3, 2); });
  EXPECT_NE(why.find("pid " + std::to_string(holder.pid())), std::string::npos) << why;
  holder.kill();
  auto p = FilterPublisher::open(ch.loop, 2, 3, 2);
  EXPECT_EQ(p.publish(filter_values(1, 12).data(), 12, 2.0, 2.0), 1u);
}

// flock is per open file description: a second writer in the same process is
// refused too, and its failed attempt (closing its own descriptor) does not
// drop the first writer's lock (as a POSIX fcntl lock would).
TEST(ShmHostile, SecondWriterInTheSameProcessRefused) {
  Segment seg("busy1");
  auto w = ShmWriter::create(seg.loop, seg.stream, 2, 4);
  const std::string pid = "pid " + std::to_string(getpid());
  for (int k = 0; k < 2; ++k) {
    const std::string why = busy_message([&] { ShmWriter::attach(seg.loop, seg.stream, 2, 4); });
    EXPECT_NE(why.find(pid), std::string::npos) << why;
  }
  const float v[2] = {1, 2};
  EXPECT_EQ(w.write(v, 2), ShmStatus::ok);

  Channel ch("busy1");
  auto p = FilterPublisher::create(ch.loop, 2, 3, 2);
  for (int k = 0; k < 2; ++k) {
    const std::string why = busy_message([&] { FilterPublisher::open(ch.loop, 2, 3, 2); });
    EXPECT_NE(why.find(pid), std::string::npos) << why;
  }
  // A live other process is refused by the same lock.
  const int st = in_child([&] {
    try {
      FilterPublisher::open(ch.loop, 2, 3, 2);
    } catch (const ShmBusyError&) {
      try {
        ShmWriter::attach(seg.loop, seg.stream, 2, 4);
      } catch (const ShmBusyError&) {
        return 0;
      }
      return 3;
    }
    return 2;
  });
  EXPECT_TRUE(exited_ok(st)) << "child " << describe(st);
}

// ---------------------------------------------------------------- 7. a killed futex reader leaves no trace

TEST(ShmHostile, KilledFutexReaderLeavesNoTrace) {
  Segment seg("futexkill");
  constexpr std::uint32_t slots = 128;
  auto w = ShmWriter::create(seg.loop, seg.stream, 1, slots);
  const float one = 1.f;
  ASSERT_EQ(w.write(&one, 1), ShmStatus::ok);
  const std::vector<unsigned char> before = file_bytes(seg.path());
  ASSERT_EQ(before.size(), shm_total_size(1, slots));

  int fd[2];
  ASSERT_EQ(pipe(fd), 0);
  const pid_t child = fork();
  ASSERT_GE(child, 0);
  if (child == 0) {
    try {
      auto r = ShmReader::open(seg.loop, seg.stream);
      const char c = 1;
      (void)!write(fd[1], &c, 1);
      std::uint64_t counter = 0;
      for (;;) r.wait_next(r.frame_counter(), 60s, &counter, WaitMode::futex);
    } catch (...) {
    }
    _exit(1);
  }
  char c = 0;
  ASSERT_EQ(read(fd[0], &c, 1), 1);
  close(fd[0]);
  close(fd[1]);
  // Let it fall asleep in FUTEX_WAIT (state S), then kill it there.
  for (int i = 0; i < 200; ++i) {
    std::ifstream stat("/proc/" + std::to_string(child) + "/stat");
    std::string all((std::istreambuf_iterator<char>(stat)), std::istreambuf_iterator<char>());
    const auto paren = all.rfind(')');
    if (paren != std::string::npos && paren + 2 < all.size() && all[paren + 2] == 'S') break;
    std::this_thread::sleep_for(1ms);
  }
  std::this_thread::sleep_for(20ms);
  ASSERT_EQ(kill(child, SIGKILL), 0);
  int st = 0;
  ASSERT_EQ(waitpid(child, &st, 0), child);
  EXPECT_TRUE(WIFSIGNALED(st) && WTERMSIG(st) == SIGKILL) << describe(st);

  const std::vector<unsigned char> after = file_bytes(seg.path());
  ASSERT_EQ(after.size(), before.size());
  std::size_t differ = 0;
  for (std::size_t i = 0; i < after.size(); ++i) {
    const bool counters = i >= offsetof(ShmHeader, frame_counter) && i < offsetof(ShmHeader, reserved);
    differ += !counters && after[i] != before[i];
  }
  EXPECT_EQ(differ, 0u) << "the reader wrote to the segment";

  // A fresh futex reader still gets every frame of a fast writer.
  auto r = ShmReader::open(seg.loop, seg.stream);
  constexpr std::uint64_t frames = 5000;
  const std::uint64_t base = w.frame_counter();
  std::atomic<std::uint64_t> seen{base};
  std::atomic<std::uint64_t> bad{0};
  std::thread reader([&] {
    std::uint64_t after_frame = base, counter = 0;
    float v = 0;
    FrameMeta m;
    while (after_frame < base + frames) {
      if (r.wait_next(after_frame, 2s, &counter, WaitMode::futex) != ShmStatus::ok) {
        bad.fetch_add(1000000);  // a lost wakeup
        return;
      }
      for (std::uint64_t k = after_frame + 1; k <= counter; ++k)
        if (r.read_frame(k, &v, 1, &m) != ShmStatus::ok || m.tag != k || v != float(k)) bad.fetch_add(1);
      after_frame = counter;
      seen.store(counter, std::memory_order_release);
    }
  });
  for (std::uint64_t k = base + 1; k <= base + frames; ++k) {
    const float v = float(k);
    ASSERT_EQ(w.write(&v, 1, k), ShmStatus::ok);
    if (k % 32 == 0)  // the reader catches up (and sleeps) now and then; never lapped
      while (seen.load(std::memory_order_acquire) + 64 < k && bad.load() == 0) std::this_thread::yield();
  }
  reader.join();
  EXPECT_EQ(bad.load(), 0u);
  EXPECT_EQ(seen.load(), base + frames);
}

// ---------------------------------------------------------------- 8. checked arithmetic

namespace {

// A header, consistent in every field but the product m_out*m_in*order.
void filter_header(FilterHeader& h, std::uint32_t m_out, std::uint32_t m_in, std::uint32_t order,
                   std::uint32_t capacity) {
  std::memset(static_cast<void*>(&h), 0, sizeof h);
  h.magic = kFilterMagic;
  h.version = kFilterVersion;
  h.header_size = sizeof(FilterHeader);
  h.elem_type = std::uint32_t(ElemType::float32);
  h.m_out = m_out;
  h.m_in = m_in;
  h.order = order;
  h.capacity = capacity;
  h.slot_stride = sizeof(FilterSlot) + (std::uint64_t(capacity) * 4 + 63) / 64 * 64;
  h.payload_offset = (sizeof(FilterHeader) + 63) / 64 * 64;
  h.total_size = filter_total_size(capacity);
}

}  // namespace

TEST(ShmHostile, FilterHeaderWhoseDimsWrapIsRefused) {
  FilterHeader h;
  filter_header(h, 2, 3, 4, 24);
  ASSERT_EQ(validate_filter_header(h, h.total_size), "");
  // 2^22 * 2^22 * 2^20 = 2^64: 0 in 64 bits, consistent with capacity 0.
  filter_header(h, 1u << 22, 1u << 22, 1u << 20, 0);
  EXPECT_EQ(h.total_size, filter_total_size(0));
  EXPECT_NE(validate_filter_header(h, h.total_size), "");
  // 2^16 * 2^16 = 2^32: 0 in 32 bits (the capacity field's width).
  filter_header(h, 1u << 16, 1u << 16, 1, 0);
  EXPECT_NE(validate_filter_header(h, h.total_size), "");
  // 2^16 * 2^16 * 2 = 2^33: 0 in 32 bits.
  filter_header(h, 1u << 16, 1u << 16, 2, 0);
  EXPECT_NE(validate_filter_header(h, h.total_size), "");
  // The largest u32 dims: the product wraps 64 bits.
  filter_header(h, 0xffffffffu, 0xffffffffu, 0xffffffffu, 1);
  EXPECT_NE(validate_filter_header(h, h.total_size), "");
}

TEST(ShmHostile, FilterDimsWhoseProductWrapsAreRefused) {
  Channel ch("wrap");
  struct Dims {
    int m_out, m_in, order;
  };
  for (const Dims d : {Dims{1 << 21, 1 << 21, 1 << 22}, Dims{1 << 16, 1 << 16, 1}, Dims{1 << 16, 1 << 16, 2},
                       Dims{INT_MAX, INT_MAX, INT_MAX}, Dims{1 << 13, 1 << 13, 1 << 13}}) {
    SCOPED_TRACE(std::to_string(d.m_out) + " x " + std::to_string(d.m_in) + " x " + std::to_string(d.order));
    for (const std::string& why :
         {error_of([&] { FilterPublisher::create(ch.loop, d.m_out, d.m_in, d.order); }),
          error_of([&] { FilterPublisher::open(ch.loop, d.m_out, d.m_in, d.order); }),
          error_of([&] { FilterConsumer::open(ch.loop, d.m_out, d.m_in, d.order); })})
      EXPECT_NE(why.find("exceeds the limit"), std::string::npos) << why;
    struct stat st {};
    EXPECT_NE(stat(ch.path().c_str(), &st), 0) << "a segment was created";
  }
  // ShmError, not another exception type.
  EXPECT_THROW(FilterPublisher::create(ch.loop, 1 << 21, 1 << 21, 1 << 22), ShmError);
  EXPECT_THROW(FilterConsumer::open(ch.loop, 1 << 21, 1 << 21, 1 << 22), ShmError);
}

// ---------------------------------------------------------------- 9. random bytes while mapped

namespace {

constexpr auto kFuzzTime = 1000ms;

// The adversary: bursts of random bytes into the header and slot headers,
// each followed by a repair of the fixed header fields and a quiet spell (so
// that fresh readers and writers can open again), and now and then a
// truncation to a random size, restored 2 ms later. Returns its exit code.
int fuzz_child(int go_fd, const std::string& name, std::size_t header_bytes, std::size_t fixed_bytes,
               std::uint64_t first_slot, std::uint64_t stride, std::uint32_t slots, std::uint64_t seed,
               const std::function<void(testutil::RawMap&, Rng&)>& extra) {
  char c = 0;
  if (read(go_fd, &c, 1) != 1) return 2;
  testutil::RawMap raw(name);
  const std::vector<unsigned char> good(raw.base(), raw.base() + fixed_bytes);
  const int fd = shm_open(("/" + name).c_str(), O_RDWR | O_CLOEXEC, 0);
  if (fd < 0) return 3;
  Rng rng(seed);
  const std::uint64_t t0 = now_ns(), end = t0 + std::uint64_t(std::chrono::nanoseconds(kFuzzTime).count());
  int cycle = 0, truncations = 0;
  static const std::uint64_t words[] = {0, 1, 65536, 0xffffffffull, ~0ull, 1ull << 40, 0x8000000000000000ull};
  while (now_ns() < end) {
    ++cycle;
    if (cycle % 25 == 0) {
      if (ftruncate(fd, off_t(rng() % raw.size())) != 0) return 4;
      ++truncations;
      spin_for(2ms);
      if (ftruncate(fd, off_t(raw.size())) != 0) return 5;
    } else {
      for (int k = 0; k < 32; ++k) {
        const std::uint64_t x = rng();
        switch (x % 8) {
          case 0: case 1: case 2:
            raw.base()[rng() % header_bytes] = char(rng());
            break;
          case 3: {
            const std::uint64_t w = words[rng() % (sizeof words / sizeof words[0])];
            std::memcpy(raw.base() + (rng() % (header_bytes / 8)) * 8, &w, 8);
            break;
          }
          case 4: case 5:
            raw.base()[first_slot + (rng() % slots) * stride + rng() % 64] = char(rng());
            break;
          default:
            extra(raw, rng);
        }
        spin_for(20us);
      }
    }
    std::memcpy(raw.base(), good.data(), good.size());  // repaired: quiet for 3 ms
    spin_for(3ms);
  }
  close(fd);
  return truncations > 0 ? 0 : 6;
}

// Forks the adversary; go() starts it once the segment exists.
class Adversary {
 public:
  explicit Adversary(const std::function<int(int go_fd)>& body) {
    if (pipe(fd_) != 0) throw std::runtime_error("pipe failed");
    pid_ = fork();
    if (pid_ == 0) {
      int rc = 98;
      try {
        rc = body(fd_[0]);
      } catch (...) {
        rc = 99;
      }
      _exit(rc);
    }
  }
  ~Adversary() {
    if (pid_ > 0 && !done_) {
      kill(pid_, SIGKILL);
      waitpid(pid_, nullptr, 0);
    }
    close(fd_[0]);
    close(fd_[1]);
  }
  void go() {
    const char c = 1;
    (void)!write(fd_[1], &c, 1);
  }
  // True once it exited; *status gets its wait status.
  bool finished(int* status) {
    if (done_) return true;
    if (waitpid(pid_, status, WNOHANG) == pid_) done_ = true;
    return done_;
  }

 private:
  int fd_[2] = {-1, -1};
  pid_t pid_ = 0;
  bool done_ = false;
};

}  // namespace

TEST(ShmHostile, StreamFuzzedWhileMapped) {
  Segment seg("fuzz");
  constexpr std::uint32_t n = 1024, slots = 8;  // 9 pages: a truncation leaves some, removes others
  const std::string name = seg.name();
  const std::uint64_t stride = shm_slot_stride(n), first_slot = sizeof(ShmHeader);
  Adversary adversary([&](int go_fd) {
    return fuzz_child(go_fd, name, sizeof(ShmHeader), offsetof(ShmHeader, frame_counter), first_slot, stride, slots,
                      0x5eed0001, [&](testutil::RawMap& raw, Rng& rng) {  // a whole slot header word
                        const std::uint64_t w = rng() % 16 == 0 ? ~0ull : rng() % 64;
                        std::memcpy(raw.base() + first_slot + (rng() % slots) * stride + (rng() % 8) * 8, &w, 8);
                      });
  });
  std::optional<ShmWriter> w(ShmWriter::create(seg.loop, seg.stream, n, slots));
  adversary.go();

  Rng rng(0x5eed0002);
  std::optional<ShmReader> r;
  bool latched = false;
  std::uint64_t counts[7] = {}, bad = 0, not_latched = 0, iterations = 0, reopened = 0, faulted = 0;
  int corrupt_writes = 0, status = 0;
  std::vector<float> out(n);
  const std::uint64_t deadline = now_ns() + 10'000'000'000ull;
  while (!adversary.finished(&status) && now_ns() < deadline) {
    ++iterations;
    if (!r && iterations % 16 == 0) {
      try {
        r.emplace(ShmReader::open(seg.loop, seg.stream, n));
        latched = false;
        ++reopened;
      } catch (const ShmError&) {
      }
    }
    if (!w && iterations % 16 == 0) {
      try {
        w.emplace(ShmWriter::attach(seg.loop, seg.stream, n, slots));
      } catch (const ShmError&) {
      }
    }
    const std::uint64_t op = rng() % 6;
    if (op == 0) {
      if (!w) continue;
      const ShmStatus s = w->write(frame_values(w->frame_counter() + 1, n).data(), n);
      bad += !(s == ShmStatus::ok || s == ShmStatus::corrupt);
      corrupt_writes = s == ShmStatus::corrupt ? corrupt_writes + 1 : 0;
      if (corrupt_writes > 256) {  // perhaps faulted for good: re-attach
        w.reset();
        corrupt_writes = 0;
      }
      continue;
    }
    if (!r) continue;
    FrameMeta m;
    std::uint64_t c = 0;
    ShmStatus s = ShmStatus::ok;
    switch (op) {
      case 1: s = r->read_latest(out.data(), n, &m); break;
      case 2: s = r->read_frame(r->frame_counter() - rng() % 10, out.data(), n, &m); break;
      case 3: s = r->read_frame(rng(), out.data(), n, &m); break;
      case 4: s = r->wait_next(r->frame_counter() - rng() % 2, 20us, &c, WaitMode::spin); break;
      default: s = r->wait_next(r->frame_counter(), 100us, &c, WaitMode::futex); break;
    }
    if (!valid_stream_status(s)) ++bad;
    if (int(s) >= 0 && int(s) < 7) ++counts[int(s)];
    if (latched && s != ShmStatus::corrupt) ++not_latched;
    if (s == ShmStatus::corrupt) {
      if (!latched) faulted += r->mapping().faulted();
      latched = true;
      if (r->intact()) ++not_latched;
      if (rng() % 4 == 0) r.reset();  // keep some latched readers around for a while
    }
  }
  ASSERT_TRUE(adversary.finished(&status)) << "the adversary did not finish";
  EXPECT_TRUE(exited_ok(status)) << "adversary " << describe(status);
  EXPECT_EQ(bad, 0u);
  EXPECT_EQ(not_latched, 0u) << "a reader that returned corrupt worked again";
  EXPECT_GT(counts[int(ShmStatus::corrupt)], 0u);
  EXPECT_GT(counts[int(ShmStatus::ok)], 0u);
  EXPECT_GT(reopened, 1u);
  std::printf("stream fuzz: %llu iterations, %llu readers opened, %llu faulted; ok %llu no_frame %llu busy %llu "
              "timeout %llu overwritten %llu corrupt %llu\n",
              (unsigned long long)iterations, (unsigned long long)reopened, (unsigned long long)faulted,
              (unsigned long long)counts[0], (unsigned long long)counts[1], (unsigned long long)counts[3],
              (unsigned long long)counts[4], (unsigned long long)counts[5], (unsigned long long)counts[6]);
}

TEST(ShmHostile, FilterChannelFuzzedWhileMapped) {
  Channel ch("fuzz");
  constexpr int out = 16, in = 32, order = 2, nv = out * in * order;  // 3 pages
  const std::string name = ch.name();
  const std::uint64_t stride = sizeof(FilterSlot) + (nv * 4 + 63) / 64 * 64, first_slot = sizeof(FilterHeader);
  Adversary adversary([&](int go_fd) {
    // Header bytes up to and including the published word; the extra move
    // rewrites a slot consistently (payload, CRC, count, generation).
    return fuzz_child(go_fd, name, offsetof(FilterHeader, published) + 8, offsetof(FilterHeader, published),
                      first_slot, stride, 2, 0x5eed0003, [&](testutil::RawMap& raw, Rng& rng) {
                        std::vector<float> v(nv);
                        for (auto& x : v) x = rng() % 64 == 0 ? NAN : float(std::int64_t(rng() % 2001) - 1000) / 1e4f;
                        const std::uint64_t slot = rng() % 2;
                        char* s = raw.base() + first_slot + slot * stride;
                        std::memcpy(s + sizeof(FilterSlot), v.data(), v.size() * 4);
                        const std::uint32_t crc = crc32_ieee(v.data(), v.size() * 4), count = nv;
                        std::uint64_t published = 0;
                        std::memcpy(&published, raw.base() + offsetof(FilterHeader, published), 8);
                        const std::uint64_t gen = (published >> 1) + rng() % 2;
                        std::memcpy(s + offsetof(FilterSlot, generation), &gen, 8);
                        std::memcpy(s + offsetof(FilterSlot, count), &count, 4);
                        std::memcpy(s + offsetof(FilterSlot, crc), &crc, 4);
                        if (rng() % 2) {
                          const std::uint64_t word = (gen << 1) | slot;
                          std::memcpy(raw.base() + offsetof(FilterHeader, published), &word, 8);
                        }
                      });
  });
  std::optional<FilterPublisher> pub(FilterPublisher::create(ch.loop, out, in, order));
  adversary.go();

  Rng rng(0x5eed0004);
  std::optional<FilterConsumer> con;
  bool latched = false;
  std::uint64_t counts[6] = {}, bad = 0, not_latched = 0, iterations = 0, reopened = 0, non_finite = 0, faulted = 0;
  int status = 0;
  FilterMatrix staging = zeros(out, in, order);
  std::vector<float> full(nv);
  const std::uint64_t deadline = now_ns() + 10'000'000'000ull;
  while (!adversary.finished(&status) && now_ns() < deadline) {
    ++iterations;
    if (!con && iterations % 16 == 0) {
      try {
        con.emplace(FilterConsumer::open(ch.loop, out, in, order));
        latched = false;
        ++reopened;
      } catch (const ShmError&) {
      }
    }
    if (!pub && iterations % 16 == 0) {
      try {
        pub.emplace(FilterPublisher::open(ch.loop, out, in, order));
      } catch (const ShmError&) {
      }
    }
    if (rng() % 3 == 0) {
      if (pub) {
        pub->publish(filter_values(pub->generation() + 1, nv).data(), nv, 2.0, 2.0);
        if (rng() % 1024 == 0) pub.reset();  // re-attach now and then (a truncated mapping stays zero)
      }
      continue;
    }
    if (!con) continue;
    std::uint64_t gen = 0;
    const FilterStatus s = con->poll(staging, &gen);
    if (!valid_filter_status(s)) ++bad;
    if (int(s) >= 0 && int(s) < 6) ++counts[int(s)];
    if (latched && s != FilterStatus::corrupt) ++not_latched;
    if (s == FilterStatus::ok) {
      staging.copy_to(full.data());
      for (float x : full) non_finite += !std::isfinite(x);
    }
    if (s == FilterStatus::corrupt) {
      if (!latched) faulted += con->mapping().faulted();
      latched = true;
      if (con->intact()) ++not_latched;
      if (rng() % 4 == 0) con.reset();
    }
  }
  ASSERT_TRUE(adversary.finished(&status)) << "the adversary did not finish";
  EXPECT_TRUE(exited_ok(status)) << "adversary " << describe(status);
  EXPECT_EQ(bad, 0u);
  EXPECT_EQ(not_latched, 0u) << "a consumer that returned corrupt worked again";
  EXPECT_EQ(non_finite, 0u) << "a non-finite filter reached staging";
  EXPECT_GT(counts[int(FilterStatus::corrupt)], 0u);
  EXPECT_GT(counts[int(FilterStatus::ok)], 0u);
  EXPECT_GT(reopened, 1u);
  std::printf("filter fuzz: %llu iterations, %llu consumers opened, %llu faulted; ok %llu no_update %llu busy %llu "
              "rejected %llu corrupt %llu\n",
              (unsigned long long)iterations, (unsigned long long)reopened, (unsigned long long)faulted,
              (unsigned long long)counts[0],
              (unsigned long long)counts[1], (unsigned long long)counts[2], (unsigned long long)counts[3],
              (unsigned long long)counts[5]);
}
