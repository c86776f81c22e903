// Shared-memory frame stream: round trip, header validation, seqlock under a
// concurrent writer, permissions, futex wait.
#include <gtest/gtest.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <cstddef>
#include <cstring>
#include <functional>
#include <chrono>
#include <string>
#include <thread>
#include <vector>

#include "aopredict/shm_stream.hpp"
#include "test_util.hpp"

using namespace aopredict;
using namespace std::chrono_literals;

namespace {

// A loop name unique to this process and test; unlinked before and after.
struct Segment {
  std::string loop, stream = "wfs";
  explicit Segment(const char* tag) : loop(std::string("gt") + std::to_string(getpid()) + "_" + tag) {
    shm_unlink(loop, stream);
  }
  ~Segment() { shm_unlink(loop, stream); }
  std::string path() const { return "/dev/shm/" + shm_name(loop, stream); }
};

std::string open_error(const Segment& s) {
  try {
    ShmReader::open(s.loop, s.stream);
  } catch (const ShmError& e) {
    return e.what();
  }
  return "";
}

}  // namespace

TEST(ShmStream, RoundTrip) {
  Segment seg("rt");
  auto w = ShmWriter::create(seg.loop, seg.stream, 5, 4);
  auto r = ShmReader::open(seg.loop, seg.stream);
  EXPECT_EQ(r.n(), 5u);
  EXPECT_EQ(r.slots(), 4u);
  EXPECT_EQ(r.writer_pid(), getpid());
  EXPECT_EQ(r.name(), "aopredict." + seg.loop + ".wfs");

  std::vector<float> out(5, -1.f);
  std::uint64_t frame = 99;
  EXPECT_EQ(r.read_latest(out.data(), 5, &frame), ShmStatus::no_frame);

  for (int k = 1; k <= 10; ++k) {
    const std::vector<float> f{float(k), 1.f, 2.f, 3.f, float(-k)};
    ASSERT_EQ(w.write(f.data(), 5), ShmStatus::ok);
    ASSERT_EQ(r.read_latest(out.data(), 5, &frame), ShmStatus::ok);
    EXPECT_EQ(frame, std::uint64_t(k));
    EXPECT_EQ(out, f);
  }
  EXPECT_EQ(r.frame_counter(), 10u);
  EXPECT_EQ(w.write(out.data(), 4), ShmStatus::size_mismatch);
  EXPECT_EQ(r.read_latest(out.data(), 6, &frame), ShmStatus::size_mismatch);
  EXPECT_EQ(r.frame_counter(), 10u);
}

TEST(ShmStream, CreateIsExclusiveAndUnlinkRemoves) {
  Segment seg("excl");
  {
    auto w = ShmWriter::create(seg.loop, seg.stream, 3, 2);
    EXPECT_THROW(ShmWriter::create(seg.loop, seg.stream, 3, 2), ShmError);
  }
  EXPECT_TRUE(shm_unlink(seg.loop, seg.stream));
  EXPECT_FALSE(shm_unlink(seg.loop, seg.stream));
  EXPECT_NE(open_error(seg).find("cannot open"), std::string::npos);
}

TEST(ShmStream, BadNamesAndSizesRefused) {
  EXPECT_THROW(shm_name("a/b", "wfs"), ShmError);
  EXPECT_THROW(shm_name("loop", ""), ShmError);
  EXPECT_THROW(shm_name("lo.op", "wfs"), ShmError);
  EXPECT_THROW(ShmWriter::create("gtbad", "wfs", 0, 2), ShmError);
  EXPECT_THROW(ShmWriter::create("gtbad", "wfs", 3, 0), ShmError);
}

TEST(ShmStream, PermissionsAre0600) {
  Segment seg("perm");
  const mode_t old = umask(0);  // the mode must not depend on the umask
  auto w = ShmWriter::create(seg.loop, seg.stream, 3, 2);
  umask(old);
  struct stat st {};
  ASSERT_EQ(stat(seg.path().c_str(), &st), 0);
  EXPECT_EQ(st.st_mode & 07777, 0600u);
  EXPECT_EQ(st.st_uid, getuid());
}

// Corrupt one header field in the /dev/shm file, behind the writer's back.
class ShmCorrupt : public ::testing::Test {
 protected:
  Segment seg{"bad"};
  ShmWriter w = ShmWriter::create(seg.loop, seg.stream, 8, 4);
  ShmHeader* hdr() { return reinterpret_cast<ShmHeader*>(raw_); }
  // Reads the header bytes from the /dev/shm file; put() writes them back.
  void SetUp() override {
    ASSERT_EQ(open_error(seg), "");  // valid before corruption
    FILE* f = std::fopen(seg.path().c_str(), "r+b");
    ASSERT_NE(f, nullptr);
    ASSERT_EQ(std::fread(raw_, 1, sizeof(raw_), f), sizeof(raw_));
    std::fclose(f);
  }
  void put() {
    FILE* f = std::fopen(seg.path().c_str(), "r+b");
    ASSERT_NE(f, nullptr);
    std::fwrite(raw_, 1, sizeof(raw_), f);
    std::fclose(f);
  }
  alignas(64) unsigned char raw_[sizeof(ShmHeader)] = {};
};

TEST_F(ShmCorrupt, Magic) {
  hdr()->magic ^= 1;
  put();
  EXPECT_NE(open_error(seg).find("bad magic"), std::string::npos) << open_error(seg);
}

TEST_F(ShmCorrupt, Version) {
  hdr()->version = 7;
  put();
  EXPECT_NE(open_error(seg).find("version 7"), std::string::npos) << open_error(seg);
}

TEST_F(ShmCorrupt, HeaderSize) {
  hdr()->header_size = 64;
  put();
  EXPECT_NE(open_error(seg).find("header size"), std::string::npos) << open_error(seg);
}

TEST_F(ShmCorrupt, ElementType) {
  hdr()->elem_type = 3;
  put();
  EXPECT_NE(open_error(seg).find("element type"), std::string::npos) << open_error(seg);
}

TEST_F(ShmCorrupt, Shape) {
  hdr()->n = 100;
  put();
  EXPECT_NE(open_error(seg).find("stride"), std::string::npos) << open_error(seg);
  hdr()->n = 0;
  put();
  EXPECT_NE(open_error(seg).find("bad shape"), std::string::npos) << open_error(seg);
  hdr()->n = 0xffffffffu;
  put();
  EXPECT_NE(open_error(seg).find("bad shape"), std::string::npos) << open_error(seg);
}

TEST_F(ShmCorrupt, ShapeNotTheExpectedOne) {
  // n = 9 fits the same slot stride as 8: self-consistent, so only a reader
  // that knows the shape it wants can refuse it.
  hdr()->n = 9;
  put();
  EXPECT_EQ(open_error(seg), "");
  try {
    ShmReader::open(seg.loop, seg.stream, 8);
    FAIL() << "opened a stream of the wrong shape";
  } catch (const ShmError& e) {
    EXPECT_NE(std::string(e.what()).find("expected n = 8"), std::string::npos) << e.what();
  }
}

TEST_F(ShmCorrupt, SlotsAndSizes) {
  hdr()->slots = 5;
  put();
  EXPECT_NE(open_error(seg).find("total size"), std::string::npos) << open_error(seg);
  hdr()->slots = 4;
  hdr()->total_size += 64;
  put();
  EXPECT_NE(open_error(seg).find("total size"), std::string::npos) << open_error(seg);
  hdr()->total_size -= 64;
  hdr()->payload_offset = 129;
  put();
  EXPECT_NE(open_error(seg).find("payload offset"), std::string::npos) << open_error(seg);
}

TEST_F(ShmCorrupt, TruncatedSegment) {
  ASSERT_EQ(truncate(seg.path().c_str(), 100), 0);
  EXPECT_NE(open_error(seg).find("too small"), std::string::npos) << open_error(seg);
}

TEST(ShmValidate, FieldByField) {
  ShmHeader h{};
  EXPECT_NE(validate_header(h, 10), "");
  EXPECT_NE(validate_header(h, shm_total_size(1, 1)).find("magic"), std::string::npos);
}

// Every value of frame k is k: a torn or mixed slot shows as unequal values.
TEST(ShmStream, NoTornSlotUnderConcurrentWriter) {
  Segment seg("torn");
  constexpr std::uint32_t n = 1024, slots = 2;  // few slots: the writer laps often
  constexpr std::uint64_t frames = 200000;
  auto w = ShmWriter::create(seg.loop, seg.stream, n, slots);
  auto r = ShmReader::open(seg.loop, seg.stream);
  std::atomic<bool> done{false};
  std::thread writer([&] {
    std::vector<float> f(n);
    for (std::uint64_t k = 1; k <= frames; ++k) {
      std::fill(f.begin(), f.end(), float(k));
      w.write(f.data(), n);
    }
    done.store(true, std::memory_order_release);
  });
  std::vector<float> out(n);
  std::uint64_t reads = 0, busy = 0, last = 0, torn = 0, backwards = 0;
  while (!done.load(std::memory_order_acquire)) {
    std::uint64_t frame = 0;
    const ShmStatus s = r.read_latest(out.data(), n, &frame);
    if (s == ShmStatus::busy) {
      ++busy;
      continue;
    }
    if (s != ShmStatus::ok) continue;
    ++reads;
    for (float v : out) torn += (v != float(frame));
    backwards += (frame < last);
    last = frame;
  }
  writer.join();
  std::uint64_t frame = 0;
  ASSERT_EQ(r.read_latest(out.data(), n, &frame), ShmStatus::ok);
  EXPECT_EQ(frame, frames);
  EXPECT_EQ(out[0], float(frames));
  EXPECT_EQ(torn, 0u);
  EXPECT_EQ(backwards, 0u);
  EXPECT_GT(reads, 0u);
  RecordProperty("reads", int(reads));
  RecordProperty("busy", int(busy));
}

TEST(ShmStream, WaitNextSpinAndFutex) {
  Segment seg("wait");
  auto w = ShmWriter::create(seg.loop, seg.stream, 2, 4);
  auto r = ShmReader::open(seg.loop, seg.stream);
  std::uint64_t c = 0;
  EXPECT_EQ(r.wait_next(0, 2ms, &c, WaitMode::spin), ShmStatus::timeout);
  EXPECT_EQ(r.wait_next(0, 2ms, &c, WaitMode::futex), ShmStatus::timeout);
  for (WaitMode mode : {WaitMode::spin, WaitMode::futex}) {
    const std::uint64_t before = r.frame_counter();
    std::thread t([&] {
      std::this_thread::sleep_for(5ms);
      const float f[2] = {1.f, 2.f};
      w.write(f, 2);
    });
    EXPECT_EQ(r.wait_next(before, 5s, &c, mode), ShmStatus::ok);
    EXPECT_EQ(c, before + 1);
    t.join();
  }
  // Already past: returns at once.
  EXPECT_EQ(r.wait_next(0, 0ns, &c, WaitMode::futex), ShmStatus::ok);
}

// Many futex waits against a fast writer: none may sleep through a frame.
TEST(ShmStream, FutexNoLostWakeup) {
  Segment seg("futex");
  auto w = ShmWriter::create(seg.loop, seg.stream, 1, 4);
  auto r = ShmReader::open(seg.loop, seg.stream);
  constexpr std::uint64_t frames = 20000;
  std::atomic<std::uint64_t> seen{0};
  std::thread reader([&] {
    std::uint64_t after = 0, c = 0;
    while (after < frames) {
      if (r.wait_next(after, 2s, &c, WaitMode::futex) != ShmStatus::ok) return;  // a lost wakeup
      after = c;
      seen.store(c, std::memory_order_release);
    }
  });
  const float f = 1.f;
  for (std::uint64_t k = 1; k <= frames; ++k) {
    w.write(&f, 1);
    // Let the reader catch up now and then so it really sleeps.
    if (k % 64 == 0)
      while (seen.load(std::memory_order_acquire) < k) std::this_thread::yield();
  }
  reader.join();
  EXPECT_EQ(seen.load(), frames);
}

// Random header bytes (and random flips of a valid header) give a clean
// verdict, never a crash; a flip of a checked field is always refused.
// (For n, see ShapeNotTheExpectedOne.)
TEST(ShmValidate, RandomHeadersRefusedCleanly) {
  std::uint64_t x = 0x9e3779b97f4a7c15ull;
  auto next = [&x] {
    x ^= x << 13;
    x ^= x >> 7;
    x ^= x << 17;
    return x;
  };
  Segment seg("fuzz");
  auto w = ShmWriter::create(seg.loop, seg.stream, 12, 3);
  ShmHeader good{};
  {
    FILE* f = std::fopen(seg.path().c_str(), "rb");
    ASSERT_NE(f, nullptr);
    ASSERT_EQ(std::fread(&good, 1, sizeof(good), f), sizeof(good));
    std::fclose(f);
  }
  const std::uint64_t size = shm_total_size(12, 3);
  ASSERT_EQ(validate_header(good, size), "");
  constexpr std::size_t checked = offsetof(ShmHeader, total_size) + 8;  // every fixed field
  int accepted = 0;
  for (int i = 0; i < 100000; ++i) {
    alignas(64) unsigned char raw[sizeof(ShmHeader)];
    if (i % 2) {
      for (auto& b : raw) b = static_cast<unsigned char>(next());
    } else {
      std::memcpy(raw, &good, sizeof(good));
      const std::size_t at = next() % checked;
      // writer_pid is informational, and an n of the same slot stride is
      // self-consistent (refused only against an expected n): skip both.
      const auto in = [at](std::size_t off, std::size_t len) { return at >= off && at < off + len; };
      if (in(offsetof(ShmHeader, writer_pid), 4) || in(offsetof(ShmHeader, n), 4)) continue;
      raw[at] ^= static_cast<unsigned char>(1u + next() % 255);
    }
    const std::string why = validate_header(*reinterpret_cast<const ShmHeader*>(raw), i % 3 ? size : next() % size);
    accepted += why.empty();
  }
  EXPECT_EQ(accepted, 0);
}

TEST(ShmStream, MetaAndReadFrame) {
  Segment seg("meta");
  auto w = ShmWriter::create(seg.loop, seg.stream, 3, 4);
  auto r = ShmReader::open(seg.loop, seg.stream, 3);
  std::vector<float> out(3);
  FrameMeta m;
  EXPECT_EQ(r.read_frame(1, out.data(), 3, &m), ShmStatus::no_frame);
  const std::uint64_t t0 = monotonic_ns();
  for (int k = 1; k <= 6; ++k) {
    const float v[3] = {float(k), 0.f, -float(k)};
    ASSERT_EQ(w.write(v, 3, 100 + k, 7, 42), ShmStatus::ok);
  }
  EXPECT_EQ(r.read_frame(2, out.data(), 3, &m), ShmStatus::overwritten);  // 4 slots: frames 3..6 remain
  EXPECT_EQ(r.read_frame(7, out.data(), 3, &m), ShmStatus::no_frame);
  for (std::uint64_t k = 3; k <= 6; ++k) {
    ASSERT_EQ(r.read_frame(k, out.data(), 3, &m), ShmStatus::ok);
    EXPECT_EQ(m.frame, k);
    EXPECT_EQ(m.tag, 100 + k);
    EXPECT_EQ(m.aux, 7u);
    EXPECT_EQ(m.source_ns, 42u);
    EXPECT_GE(m.time_ns, t0);
    EXPECT_LE(m.time_ns, monotonic_ns());
    EXPECT_EQ(out[0], float(k));
  }
  ASSERT_EQ(r.read_latest(out.data(), 3, &m), ShmStatus::ok);
  EXPECT_EQ(m.frame, 6u);
  double d[3];
  EXPECT_EQ(r.read_latest(d, 3, &m), ShmStatus::size_mismatch);  // float32 stream read as float64
}

TEST(ShmStream, Float64) {
  Segment seg("f64");
  auto w = ShmWriter::create(seg.loop, seg.stream, 2, 2, ElemType::float64);
  const double v[2] = {1e300, 1.0 + 1e-15};
  const float f[2] = {1.f, 2.f};
  EXPECT_EQ(w.write(f, 2), ShmStatus::size_mismatch);
  ASSERT_EQ(w.write(v, 2), ShmStatus::ok);
  auto r = ShmReader::open(seg.loop, seg.stream);
  EXPECT_EQ(r.type(), ElemType::float64);
  double out[2];
  FrameMeta m;
  ASSERT_EQ(r.read_latest(out, 2, &m), ShmStatus::ok);
  EXPECT_EQ(out[0], v[0]);
  EXPECT_EQ(out[1], v[1]);
}

TEST(ShmStream, AttachAfterWriterDied) {
  Segment seg("att");
  const pid_t child = fork();
  if (child == 0) {  // a writer that dies mid-frame: counter 3, slot of frame 4 left odd
    auto w = ShmWriter::create(seg.loop, seg.stream, 2, 4);
    const float v[2] = {1.f, 2.f};
    for (int k = 0; k < 3; ++k) w.write(v, 2);
    _exit(0);
  }
  int status = 0;
  waitpid(child, &status, 0);
  ASSERT_TRUE(WIFEXITED(status));
  {  // simulate the crash mid-frame: make the next slot's seq odd
    testutil::RawMap raw(shm_name(seg.loop, seg.stream));
    const auto* h = raw.at<ShmHeader>(0);
    raw.at<ShmSlot>(h->payload_offset + 3 * h->slot_stride)->seq.store(5);
  }
  EXPECT_THROW(ShmWriter::attach(seg.loop, seg.stream, 3, 4), ShmError);  // other shape
  auto w = ShmWriter::attach(seg.loop, seg.stream, 2, 4);
  EXPECT_EQ(w.frame_counter(), 3u);
  auto r = ShmReader::open(seg.loop, seg.stream);
  EXPECT_EQ(r.writer_pid(), getpid());
  const float v[2] = {5.f, 6.f};
  ASSERT_EQ(w.write(v, 2), ShmStatus::ok);
  float out[2];
  FrameMeta m;
  ASSERT_EQ(r.read_latest(out, 2, &m), ShmStatus::ok);  // the slot is readable again
  EXPECT_EQ(m.frame, 4u);
  EXPECT_EQ(out[1], 6.f);
}

TEST(ShmStream, AttachRefusedWhileWriterAlive) {
  Segment seg("live");
  testutil::HoldingChild writer([&](const std::function<void()>& ready) {
    auto w = ShmWriter::create(seg.loop, seg.stream, 2, 4);
    ready();
  });
  try {
    ShmWriter::attach(seg.loop, seg.stream, 2, 4);
    ADD_FAILURE() << "attached while the writer is alive";
  } catch (const ShmError& e) {
    EXPECT_NE(std::string(e.what()).find("another writer holds it (pid"), std::string::npos) << e.what();
  }
  writer.kill();
  EXPECT_NO_THROW(ShmWriter::attach(seg.loop, seg.stream, 2, 4));
}

TEST(ShmStream, AttachCreatesWhenMissing) {
  Segment seg("new");
  auto w = ShmWriter::attach(seg.loop, seg.stream, 4, 8);
  EXPECT_EQ(w.frame_counter(), 0u);
  EXPECT_EQ(w.n(), 4u);
}
