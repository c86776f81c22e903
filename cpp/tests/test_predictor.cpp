// Predictor: parity with a naive double reference, latency split, filter
// swap, bad frames, wrong sizes, reset, constructor refusals.
#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <stdexcept>
#include <tuple>

#include "aopredict/predictor.hpp"
#include "reference.hpp"

using aopredict::FilterMatrix;
using aopredict::Predictor;
using aopredict::Status;

namespace {

struct Shape {
  int m_out, m_in, order;
};

std::vector<float> random_filter(const Shape& s, std::mt19937& rng) {
  // Scaled so that predictions stay O(1).
  return ref::randn(std::size_t(s.m_out) * s.m_in * s.order, rng, 1.0f / std::sqrt(float(s.m_in * s.order)));
}

std::vector<std::vector<float>> random_frames(int n, int m_in, std::mt19937& rng) {
  std::vector<std::vector<float>> v;
  for (int t = 0; t < n; ++t) v.push_back(ref::randn(m_in, rng));
  return v;
}

class Parity : public ::testing::TestWithParam<Shape> {};

TEST_P(Parity, MatchesDoubleReference) {
  const Shape s = GetParam();
  std::mt19937 rng(1234 + s.m_out * 7 + s.m_in * 13 + s.order);
  auto F = random_filter(s, rng);
  Predictor p(F.data(), s.m_out, s.m_in, s.order);
  ref::Reference r(F, s.m_out, s.m_in, s.order);
  EXPECT_EQ(p.m_out(), s.m_out);
  EXPECT_EQ(p.m_in(), s.m_in);
  EXPECT_EQ(p.order(), s.order);
  std::vector<float> out(s.m_out);
  double worst = 0;
  for (int t = 0; t < 300; ++t) {
    auto w = ref::randn(s.m_in, rng);
    EXPECT_FALSE(p.ready() && t < s.order);
    ASSERT_EQ(p.push(w.data(), w.size(), out.data(), out.size()), Status::ok);
    auto expect = r.push(w);
    EXPECT_EQ(p.frames(), std::uint64_t(t + 1));
    EXPECT_EQ(p.ready(), t + 1 >= s.order);
    if (t + 1 < s.order) {
      for (int i = 0; i < s.m_out; ++i) ASSERT_EQ(out[i], w[i]) << "integrator before ready, t=" << t;
    } else {
      worst = std::max(worst, ref::rel_err(out.data(), expect.data(), out.size()));
    }
    for (int i = 0; i < s.m_out; ++i) ASSERT_EQ(p.last_prediction()[i], out[i]);
  }
  EXPECT_LT(worst, 1e-5);
  EXPECT_EQ(p.bad_frames(), 0u);
}

INSTANTIATE_TEST_SUITE_P(Shapes, Parity,
                         ::testing::Values(Shape{1, 1, 1}, Shape{5, 5, 1}, Shape{8, 8, 3}, Shape{6, 10, 4},
                                           Shape{3, 7, 2}, Shape{40, 40, 12}, Shape{17, 23, 5}),
                         [](const auto& i) {
                           return "o" + std::to_string(i.param.m_out) + "_i" + std::to_string(i.param.m_in) +
                                  "_n" + std::to_string(i.param.order);
                         });

TEST(Predictor, HistoryIsNewestFirst) {
  const Shape s{3, 4, 5};
  std::mt19937 rng(5);
  auto F = random_filter(s, rng);
  Predictor p(F.data(), s.m_out, s.m_in, s.order);
  auto frames = random_frames(17, s.m_in, rng);
  std::vector<float> out(s.m_out);
  for (int t = 0; t < 17; ++t) {
    p.push(frames[t].data(), s.m_in, out.data(), out.size());
    for (int j = 0; j < std::min(t + 1, s.order); ++j)
      for (int i = 0; i < s.m_in; ++i) ASSERT_EQ(p.history()[j * s.m_in + i], frames[t - j][i]);
  }
}

TEST(LatencySplit, PredictEqualsFullProductAndPrepareIsOptional) {
  const Shape s{30, 36, 6};
  std::mt19937 rng(7);
  auto F = random_filter(s, rng);
  Predictor split(F.data(), s.m_out, s.m_in, s.order);  // predict ... prepare
  Predictor lazy(F.data(), s.m_out, s.m_in, s.order);   // predict only
  Predictor twice(F.data(), s.m_out, s.m_in, s.order);  // prepare called twice
  ref::Reference r(F, s.m_out, s.m_in, s.order);
  std::vector<float> a(s.m_out), b(s.m_out), c(s.m_out);
  for (int t = 0; t < 200; ++t) {
    auto w = ref::randn(s.m_in, rng);
    ASSERT_EQ(split.predict(w.data(), w.size(), a.data(), a.size()), Status::ok);
    ASSERT_EQ(lazy.predict(w.data(), w.size(), b.data(), b.size()), Status::ok);
    ASSERT_EQ(twice.predict(w.data(), w.size(), c.data(), c.size()), Status::ok);
    auto e = r.push(w);
    if (t + 1 >= s.order) {
      EXPECT_LT(ref::rel_err(a.data(), e.data(), a.size()), 1e-5) << t;
    }
    for (int i = 0; i < s.m_out; ++i) {
      ASSERT_EQ(a[i], b[i]) << "skipped prepare differs, t=" << t;
      ASSERT_EQ(a[i], c[i]) << "repeated prepare differs, t=" << t;
    }
    split.prepare();
    twice.prepare();
    twice.prepare();
  }
}

TEST(SwapFilter, NewFilterUsedFromTheNextFrame) {
  const Shape s{12, 15, 4};
  std::mt19937 rng(11);
  auto F1 = random_filter(s, rng), F2 = random_filter(s, rng);
  Predictor p(F1.data(), s.m_out, s.m_in, s.order);
  Predictor late(F1.data(), s.m_out, s.m_in, s.order);  // swaps after prepare()
  ref::Reference r1(F1, s.m_out, s.m_in, s.order), r2(F2, s.m_out, s.m_in, s.order);
  FilterMatrix next(F2.data(), s.m_out, s.m_in, s.order), next_late = next;
  const float* storage = next.newest().data();
  std::vector<float> out(s.m_out), out_late(s.m_out);
  for (int t = 0; t < 100; ++t) {
    auto w = ref::randn(s.m_in, rng);
    p.predict(w.data(), w.size(), out.data(), out.size());
    late.predict(w.data(), w.size(), out_late.data(), out_late.size());
    auto e1 = r1.push(w), e2 = r2.push(w);
    const auto& e = t <= 50 ? e1 : e2;
    if (t + 1 >= s.order) {
      EXPECT_LT(ref::rel_err(out.data(), e.data(), out.size()), 1e-5) << t;
      EXPECT_LT(ref::rel_err(out_late.data(), e.data(), out.size()), 1e-5) << t;
    }
    if (t == 50) {
      ASSERT_EQ(p.swap_filter(next), Status::ok);
      EXPECT_EQ(p.filter().newest().data(), storage);  // O(1): storage moved, not copied
      EXPECT_TRUE(next == FilterMatrix(F1.data(), s.m_out, s.m_in, s.order));
    }
    p.prepare();
    late.prepare();
    if (t == 50) {
      ASSERT_EQ(late.swap_filter(next_late), Status::ok);
    }
  }
  std::vector<float> G(std::size_t(s.m_out) * s.m_in * (s.order - 1), 0.5f);
  FilterMatrix other_shape(G.data(), s.m_out, s.m_in, s.order - 1);
  EXPECT_EQ(p.swap_filter(other_shape), Status::size_mismatch);
  EXPECT_EQ(p.order(), s.order);
  EXPECT_EQ(other_shape.order(), s.order - 1);
}

TEST(BadFrames, ReplacedByPreviousFrameAndLastPredictionOut) {
  const Shape s{10, 13, 3};
  std::mt19937 rng(21);
  auto F = random_filter(s, rng);
  Predictor p(F.data(), s.m_out, s.m_in, s.order);
  ref::Reference r(F, s.m_out, s.m_in, s.order);
  const float nan = std::numeric_limits<float>::quiet_NaN(), inf = std::numeric_limits<float>::infinity();
  std::vector<float> out(s.m_out), last(s.m_out, 0.0f), prev(s.m_in, 0.0f);
  std::uint64_t n_bad = 0;
  for (int t = 0; t < 300; ++t) {
    auto w = ref::randn(s.m_in, rng);
    const bool bad = t == 0 || t == 1 || t % 17 == 3 || t % 29 == 5 || (t >= 100 && t < 104);
    if (bad) w[(t * 7) % s.m_in] = (t % 2) ? nan : ((t % 3) ? inf : -inf);
    const Status st = p.push(w.data(), w.size(), out.data(), out.size());
    const auto e = r.push(bad ? prev : w);
    for (float x : out) ASSERT_TRUE(std::isfinite(x)) << t;
    if (bad) {
      ++n_bad;
      ASSERT_EQ(st, Status::bad_frame);
      for (int i = 0; i < s.m_out; ++i) ASSERT_EQ(out[i], last[i]) << "bad frame must give last prediction";
    } else {
      ASSERT_EQ(st, Status::ok);
      if (p.ready()) {
        EXPECT_LT(ref::rel_err(out.data(), e.data(), out.size()), 1e-5) << t;
      } else {
        for (int i = 0; i < s.m_out; ++i) ASSERT_EQ(out[i], w[i]);
      }
      last = out;
      prev = w;
    }
    EXPECT_EQ(p.bad_frames(), n_bad);
    EXPECT_EQ(p.frames(), std::uint64_t(t + 1));
  }
}

TEST(WrongSize, RefusedWithoutStateChange) {
  const Shape s{6, 9, 3};
  std::mt19937 rng(31);
  auto F = random_filter(s, rng);
  Predictor p(F.data(), s.m_out, s.m_in, s.order), twin(F.data(), s.m_out, s.m_in, s.order);
  std::vector<float> out(s.m_out), out_twin(s.m_out), big(s.m_in + 1, 1.0f), sentinel(s.m_out + 1, -7.0f);
  for (int t = 0; t < 60; ++t) {
    auto w = ref::randn(s.m_in, rng);
    if (t % 5 == 2) {
      const auto frames = p.frames();
      EXPECT_EQ(p.push(big.data(), big.size(), sentinel.data(), s.m_out), Status::size_mismatch);
      EXPECT_EQ(p.push(w.data(), s.m_in - 1, sentinel.data(), s.m_out), Status::size_mismatch);
      EXPECT_EQ(p.predict(w.data(), w.size(), sentinel.data(), s.m_out + 1), Status::size_mismatch);
      EXPECT_EQ(p.predict(w.data(), w.size(), sentinel.data(), s.m_out - 1), Status::size_mismatch);
      EXPECT_EQ(p.push(nullptr, w.size(), sentinel.data(), s.m_out), Status::size_mismatch);
      EXPECT_EQ(p.push(w.data(), w.size(), nullptr, s.m_out), Status::size_mismatch);
      for (float x : sentinel) ASSERT_EQ(x, -7.0f) << "out touched";
      EXPECT_EQ(p.frames(), frames);
      EXPECT_EQ(p.bad_frames(), 0u);
    }
    ASSERT_EQ(p.push(w.data(), w.size(), out.data(), out.size()), Status::ok);
    twin.push(w.data(), w.size(), out_twin.data(), out_twin.size());
    for (int i = 0; i < s.m_out; ++i) ASSERT_EQ(out[i], out_twin[i]) << t;
  }
}

TEST(Reset, BehavesAsNew) {
  const Shape s{7, 7, 4};
  std::mt19937 rng(41);
  auto F = random_filter(s, rng);
  Predictor p(F.data(), s.m_out, s.m_in, s.order);
  std::vector<float> out(s.m_out), out_fresh(s.m_out);
  auto bad = ref::randn(s.m_in, rng);
  bad[0] = std::numeric_limits<float>::quiet_NaN();
  for (int t = 0; t < 23; ++t) {
    auto w = ref::randn(s.m_in, rng);
    p.push(w.data(), w.size(), out.data(), out.size());
  }
  p.push(bad.data(), bad.size(), out.data(), out.size());
  p.reset();
  EXPECT_EQ(p.frames(), 0u);
  EXPECT_EQ(p.bad_frames(), 0u);
  EXPECT_FALSE(p.ready());
  for (int i = 0; i < s.m_out; ++i) EXPECT_EQ(p.last_prediction()[i], 0.0f);
  Predictor fresh(F.data(), s.m_out, s.m_in, s.order);
  for (int t = 0; t < 30; ++t) {
    auto w = ref::randn(s.m_in, rng);
    p.push(w.data(), w.size(), out.data(), out.size());
    fresh.push(w.data(), w.size(), out_fresh.data(), out_fresh.size());
    for (int i = 0; i < s.m_out; ++i) ASSERT_EQ(out[i], out_fresh[i]) << t;
  }
}

TEST(Constructor, RefusesBadInput) {
  std::vector<float> F(4 * 6 * 3, 0.1f);
  EXPECT_THROW(Predictor(F.data(), 0, 6, 3), std::invalid_argument);
  EXPECT_THROW(Predictor(F.data(), -1, 6, 3), std::invalid_argument);
  EXPECT_THROW(Predictor(F.data(), 7, 6, 3), std::invalid_argument);  // m_in < m_out
  EXPECT_THROW(Predictor(F.data(), 4, 6, 0), std::invalid_argument);
  EXPECT_THROW(Predictor(nullptr, 4, 6, 3), std::invalid_argument);
  EXPECT_NO_THROW(Predictor(F.data(), 4, 6, 3));
  F[17] = std::numeric_limits<float>::quiet_NaN();
  EXPECT_THROW(Predictor(F.data(), 4, 6, 3), std::invalid_argument);
  F[17] = -std::numeric_limits<float>::infinity();
  EXPECT_THROW(Predictor(F.data(), 4, 6, 3), std::invalid_argument);
  try {
    Predictor(F.data(), 7, 6, 3);
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("m_in"), std::string::npos);
  }
}

TEST(FilterMatrix, RowMajorToBlocks) {
  // F[r, j*m_in + i] = 100 r + 10 j + i: F_0 and F_1.. are contiguous row-major blocks.
  const int mo = 2, mi = 3, order = 2;
  std::vector<float> F;
  for (int r = 0; r < mo; ++r)
    for (int j = 0; j < order; ++j)
      for (int i = 0; i < mi; ++i) F.push_back(100.f * r + 10.f * j + i);
  FilterMatrix f(F.data(), mo, mi, order);
  for (int r = 0; r < mo; ++r)
    for (int i = 0; i < mi; ++i) {
      EXPECT_EQ(f.newest().data()[r * mi + i], 100.f * r + i);
      for (int j = 1; j < order; ++j)
        EXPECT_EQ(f.older().data()[r * mi * (order - 1) + (j - 1) * mi + i], 100.f * r + 10.f * j + i);
      for (int j = 0; j < order; ++j) EXPECT_EQ(f.coeff(r, j * mi + i), 100.f * r + 10.f * j + i);
    }
  std::vector<float> back(F.size());
  f.copy_to(back.data());
  EXPECT_EQ(back, F);
}

TEST(Status, Names) {
  EXPECT_STREQ(aopredict::to_string(Status::ok), "ok");
  EXPECT_STREQ(aopredict::to_string(Status::size_mismatch), "size_mismatch");
  EXPECT_STREQ(aopredict::to_string(Status::bad_frame), "bad_frame");
}

}  // namespace
