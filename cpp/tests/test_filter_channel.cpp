// Two-slot filter channel: round trip, CRC / NaN / dims refused, and a
// publisher thread racing a polling consumer (no torn filter ever accepted).
#include <gtest/gtest.h>
#include <sys/stat.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <optional>
#include <cstdio>
#include <functional>
#include <array>
#include <string>
#include <thread>
#include <vector>

#include "aopredict/filter_channel.hpp"
#include "test_util.hpp"

using testutil::error_of;

using namespace aopredict;

namespace {

constexpr int kOut = 4, kIn = 6, kOrder = 3, kN = kOut * kIn * kOrder;

struct Channel {
  std::string loop;
  explicit Channel(const char* tag) : loop(std::string("gf") + std::to_string(getpid()) + "_" + tag) {
    filter_channel_unlink(loop);
  }
  ~Channel() { filter_channel_unlink(loop); }
  std::string path() const { return "/dev/shm/" + shm_name(loop, "filter"); }
};

FilterMatrix zeros() {
  std::vector<float> z(kN, 0.f);
  return FilterMatrix(z.data(), kOut, kIn, kOrder);
}

std::vector<float> ramp(float scale) {
  std::vector<float> v(kN);
  for (int i = 0; i < kN; ++i) v[i] = scale * float(i + 1);
  return v;
}

}  // namespace

TEST(FilterChannel, Crc32MatchesTheIeeeCheckValue) {
  EXPECT_EQ(crc32_ieee("123456789", 9), 0xCBF43926u);
  EXPECT_EQ(crc32_ieee("", 0), 0u);
}

TEST(FilterChannel, RoundTrip) {
  Channel ch("rt");
  std::optional<FilterPublisher> pub;
  pub.emplace(FilterPublisher::create(ch.loop, kOut, kIn, kOrder));
  auto con = FilterConsumer::open(ch.loop, kOut, kIn, kOrder);
  struct stat st {};
  ASSERT_EQ(stat(ch.path().c_str(), &st), 0);
  EXPECT_EQ(st.st_mode & 0777, 0600u);

  FilterMatrix staging = zeros();
  std::uint64_t gen = 0;
  EXPECT_EQ(con.poll(staging, &gen), FilterStatus::no_update);
  for (int k = 1; k <= 5; ++k) {
    const auto v = ramp(float(k));
    EXPECT_EQ(pub->publish(v.data(), v.size(), 2.0, 2.0), std::uint64_t(k));
    ASSERT_EQ(con.poll(staging, &gen), FilterStatus::ok);
    EXPECT_EQ(gen, std::uint64_t(k));
    EXPECT_TRUE(staging == FilterMatrix(v.data(), kOut, kIn, kOrder));
    EXPECT_EQ(con.poll(staging, &gen), FilterStatus::no_update);  // taken once
  }
  // Two publications between polls: the newest one is taken.
  const auto a = ramp(10.f), b = ramp(20.f);
  pub->publish(a.data(), a.size(), 2.0, 2.0);
  pub->publish(b.data(), b.size(), 2.0, 2.0);
  ASSERT_EQ(con.poll(staging, &gen), FilterStatus::ok);
  EXPECT_EQ(gen, 7u);
  EXPECT_TRUE(staging == FilterMatrix(b.data(), kOut, kIn, kOrder));
  EXPECT_EQ(con.rejects(), 0u);
  EXPECT_EQ(con.accepted(), 6u);

  // The trainer re-attaches and generations continue: once the first is gone.
  EXPECT_NE(error_of([&] { FilterPublisher::open(ch.loop, kOut, kIn, kOrder); }).find("another writer holds it"),
            std::string::npos);
  pub.reset();
  auto pub2 = FilterPublisher::open(ch.loop, kOut, kIn, kOrder);
  EXPECT_EQ(pub2.generation(), 7u);
  EXPECT_EQ(pub2.publish(a.data(), a.size(), 2.0, 2.0), 8u);
  ASSERT_EQ(con.poll(staging, &gen), FilterStatus::ok);
  EXPECT_EQ(gen, 8u);

  EXPECT_THROW(pub->publish(a.data(), a.size() - 1, 2.0, 2.0), std::invalid_argument);
  EXPECT_THROW(pub->publish(a.data(), a.size(), 0.0, 2.0), std::invalid_argument);
  EXPECT_THROW(pub->publish(a.data(), a.size(), 2.0, 0.5), std::invalid_argument);
  EXPECT_THROW(pub->publish(a.data(), a.size(), std::nan(""), 2.0), std::invalid_argument);
  std::vector<float> other(2 * 6 * 3, 0.f);
  FilterMatrix wrong(other.data(), 2, 6, 3);
  EXPECT_EQ(con.poll(wrong, &gen), FilterStatus::shape_mismatch);
}

TEST(FilterChannel, CorruptedPayloadIsRejectedByCrc) {
  Channel ch("crc");
  auto pub = FilterPublisher::create(ch.loop, kOut, kIn, kOrder);
  auto con = FilterConsumer::open(ch.loop, kOut, kIn, kOrder);
  FilterMatrix staging = zeros();
  const FilterMatrix before = staging;
  const auto v = ramp(1.f);
  pub.publish(v.data(), v.size(), 2.0, 2.0);  // generation 1 in slot 1

  // Flip one payload byte of slot 1 through a separate mapping (the file).
  FILE* f = std::fopen(ch.path().c_str(), "r+b");
  ASSERT_NE(f, nullptr);
  const long slot1_payload = long(sizeof(FilterHeader) + (sizeof(FilterSlot) + ((kN * 4 + 63) / 64) * 64) + sizeof(FilterSlot));
  ASSERT_EQ(std::fseek(f, slot1_payload + 17, SEEK_SET), 0);
  const int c = std::fgetc(f);
  ASSERT_EQ(std::fseek(f, slot1_payload + 17, SEEK_SET), 0);
  std::fputc(c ^ 0x40, f);
  std::fclose(f);

  std::uint64_t gen = 0;
  EXPECT_EQ(con.poll(staging, &gen), FilterStatus::rejected);
  EXPECT_EQ(con.rejects(), 1u);
  EXPECT_STREQ(con.last_reject(), "CRC mismatch");
  EXPECT_TRUE(staging == before);  // nothing kept
  EXPECT_EQ(con.poll(staging, &gen), FilterStatus::no_update);  // not retried
  EXPECT_EQ(con.rejects(), 1u);

  // The next good filter goes through.
  EXPECT_EQ(pub.publish(v.data(), v.size(), 2.0, 2.0), 2u);
  EXPECT_EQ(con.poll(staging, &gen), FilterStatus::ok);
  EXPECT_EQ(gen, 2u);
}

TEST(FilterChannel, NonFiniteIsRejected) {
  Channel ch("nan");
  auto pub = FilterPublisher::create(ch.loop, kOut, kIn, kOrder);
  auto con = FilterConsumer::open(ch.loop, kOut, kIn, kOrder);
  FilterMatrix staging = zeros();
  const FilterMatrix before = staging;
  std::uint64_t gen = 0;
  for (float bad : {std::nanf(""), INFINITY, -INFINITY}) {
    auto v = ramp(1.f);
    v[kN / 2] = bad;
    pub.publish(v.data(), v.size(), 2.0, 2.0);
    EXPECT_EQ(con.poll(staging, &gen), FilterStatus::rejected);
    EXPECT_STREQ(con.last_reject(), "non-finite value");
    EXPECT_TRUE(staging == before);
  }
  EXPECT_EQ(con.rejects(), 3u);
  EXPECT_EQ(con.accepted(), 0u);
}

TEST(FilterChannel, WrongDimsAndBadHeadersAreRefused) {
  Channel ch("dims");
  EXPECT_NE(error_of([&] { FilterConsumer::open(ch.loop, kOut, kIn, kOrder); }).find("cannot open"),
            std::string::npos);
  auto pub = FilterPublisher::create(ch.loop, kOut, kIn, kOrder);
  EXPECT_NE(error_of([&] { FilterPublisher::create(ch.loop, kOut, kIn, kOrder); }).find("cannot create"),
            std::string::npos);
  for (auto [o, i, r] : {std::array<int, 3>{kOut + 1, kIn, kOrder}, {kOut, kIn + 1, kOrder}, {kOut, kIn, kOrder + 1}}) {
    EXPECT_NE(error_of([&] { FilterConsumer::open(ch.loop, o, i, r); }).find("bad shape"), std::string::npos);
    EXPECT_NE(error_of([&] { FilterPublisher::open(ch.loop, o, i, r); }).find("bad shape"), std::string::npos);
  }
  EXPECT_NE(error_of([&] { FilterConsumer::open(ch.loop, 0, kIn, kOrder); }).find("bad dims"), std::string::npos);
  EXPECT_NE(error_of([&] { FilterPublisher::create("a/b", 1, 1, 1); }).find("invalid loop name"), std::string::npos);

  // A frame stream (or any foreign segment) under the filter name: bad magic.
  Channel other("magic");
  { auto w = ShmWriter::create(other.loop, "filter", 16, 2); }
  EXPECT_NE(error_of([&] { FilterConsumer::open(other.loop, 1, 1, 1); }).find("bad magic"), std::string::npos);

  // A bumped version.
  FILE* f = std::fopen(ch.path().c_str(), "r+b");
  ASSERT_NE(f, nullptr);
  ASSERT_EQ(std::fseek(f, 8, SEEK_SET), 0);
  std::fputc(9, f);
  std::fclose(f);
  EXPECT_NE(error_of([&] { FilterConsumer::open(ch.loop, kOut, kIn, kOrder); }).find("version"), std::string::npos);
}

// Every element of generation g equals float(g): a torn or mixed filter would
// hold two values, an old one a generation below the last accepted.
TEST(FilterChannel, TortureNoTornFilterIsEverAccepted) {
  Channel ch("torture");
  constexpr int out = 8, in = 16, order = 4, n = out * in * order;
  constexpr std::uint64_t kGens = 100000;  // about 1 s, also under ASan
  auto pub = FilterPublisher::create(ch.loop, out, in, order);
  auto con = FilterConsumer::open(ch.loop, out, in, order);
  std::atomic<bool> done{false};
  std::thread writer([&] {
    std::vector<float> v(n);
    for (std::uint64_t g = 1; g <= kGens; ++g) {
      std::fill(v.begin(), v.end(), float(g));
      if (pub.publish(v.data(), v.size(), 2.0, 2.0) != g) std::abort();
    }
    done.store(true, std::memory_order_release);
  });

  std::vector<float> z(n, 0.f), full(n);
  FilterMatrix staging(z.data(), out, in, order);
  std::uint64_t last = 0, accepted = 0, busy = 0, bad = 0, polls = 0;
  for (;;) {
    const bool finished = done.load(std::memory_order_acquire);
    std::uint64_t gen = 0;
    const FilterStatus s = con.poll(staging, &gen);
    ++polls;
    if (s == FilterStatus::ok) {
      ++accepted;
      staging.copy_to(full.data());
      for (float x : full)
        if (x != float(gen)) ++bad;
      if (gen <= last) ++bad;
      last = gen;
    } else if (s == FilterStatus::busy) {
      ++busy;
    }
    if (finished && s == FilterStatus::no_update) break;
  }
  writer.join();
  EXPECT_EQ(bad, 0u);
  EXPECT_EQ(con.rejects(), 0u);
  EXPECT_EQ(last, kGens);  // the final filter is always taken
  EXPECT_GT(accepted, 1u);
  std::printf("torture: %llu generations, %llu polls, %llu accepted, %llu busy\n", (unsigned long long)kGens,
              (unsigned long long)polls, (unsigned long long)accepted, (unsigned long long)busy);
}

TEST(FilterChannel, OnePublisherAtATime) {
  Channel ch("one");
  { auto created = FilterPublisher::create(ch.loop, kOut, kIn, kOrder); }  // as the daemon does: detached again
  testutil::HoldingChild trainer([&](const std::function<void()>& ready) {  // a live trainer
    auto p = FilterPublisher::open(ch.loop, kOut, kIn, kOrder);
    ready();
  });
  try {
    FilterPublisher::open(ch.loop, kOut, kIn, kOrder);
    ADD_FAILURE() << "a second publisher attached while the first is alive";
  } catch (const ShmError& e) {
    EXPECT_NE(std::string(e.what()).find("another writer holds it (pid"), std::string::npos) << e.what();
  }
  trainer.kill();  // killed: its pid stays behind, dead
  auto p = FilterPublisher::open(ch.loop, kOut, kIn, kOrder);
  const auto v = ramp(1.f);
  EXPECT_EQ(p.publish(v.data(), v.size(), 2.0, 2.0), 1u);
}
