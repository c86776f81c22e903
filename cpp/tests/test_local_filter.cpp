// LocalFilterMatrix and LocalPredictor: parity with the dense Predictor on the
// same filter (frames, bad frames, fill, skipped prepare, swap), a double
// reference, and constructor refusals.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <tuple>
#include <utility>

#include "aopredict/local_filter.hpp"
#include "aopredict/predictor.hpp"
#include "reference.hpp"

using aopredict::LocalFilterMatrix;
using aopredict::LocalPredictor;
using aopredict::Predictor;
using aopredict::Status;

namespace {

// A random block form and its dense (m_out, order*m_in) row-major equivalent.
struct Local {
  int m_out, m_in, order;
  std::vector<std::int64_t> indptr{0}, indices;
  std::vector<float> values, dense;

  // Random neighbourhoods (outputs 16..23, a whole block, and every k % 9 == 4
  // seeing nothing), or (width > 0) a row-major grid of width columns over
  // the m_in inputs, output k at input k's place, seeing the inputs within 2
  // pitches: shifted blocks in the rows' interiors, and with m_in > m_out the
  // last rows' shifted loads reach the extra inputs.
  Local(int mo, int mi, int ord, std::mt19937& rng, int width = 0) : m_out(mo), m_in(mi), order(ord) {
    std::bernoulli_distribution keep(0.3);
    for (int k = 0; k < m_out; ++k) {
      const bool empty = width == 0 && ((k >= 16 && k < 24) || k % 9 == 4);
      for (int j = 0; j < m_in && !empty; ++j) {
        const int dx = j % std::max(width, 1) - k % std::max(width, 1);
        const int dy = j / std::max(width, 1) - k / std::max(width, 1);
        if (width > 0 ? dx * dx + dy * dy <= 4 : (j == k || keep(rng))) indices.push_back(j);
      }
      indptr.push_back(std::int64_t(indices.size()));
    }
    set_values(ref::randn(indices.size() * order, rng, 0.2f));
  }
  // New values on the same structure, and their dense equivalent.
  void set_values(std::vector<float> v) {
    values = std::move(v);
    dense.assign(std::size_t(m_out) * m_in * order, 0.f);
    for (int k = 0; k < m_out; ++k)
      for (auto p = indptr[k]; p < indptr[k + 1]; ++p)
        for (int d = 0; d < order; ++d)
          dense[std::size_t(k) * m_in * order + std::size_t(d) * m_in + indices[p]] = values[p * order + d];
  }
  LocalFilterMatrix matrix() const {
    return LocalFilterMatrix(indptr.data(), indices.data(), values.data(), m_out, m_in, order);
  }
};

// Largest error of any one output, relative to the largest reference value.
double max_err(const float* a, const float* b, int n) {
  double e = 0, scale = 1e-3;
  for (int i = 0; i < n; ++i) {
    e = std::max(e, std::abs(double(a[i]) - double(b[i])));
    scale = std::max(scale, std::abs(double(b[i])));
  }
  return e / scale;
}

int shifted_blocks(const LocalFilterMatrix& f) {
  int n = 0;
  for (int b = 0; b < f.blocks(); ++b) n += f.shifted(b);
  return n;
}

// A random case (m_out, m_in) or, for width > 0, a grid of rows_out rows of
// outputs over rows_in rows of inputs, with at least min_shifted shifted blocks.
Local parity_case(int order, int width, int rows_out, int rows_in, int m_out, int m_in, std::mt19937& rng,
                  int min_shifted) {
  Local f(width ? rows_out * width : m_out, width ? rows_in * width : m_in, order, rng, width);
  EXPECT_TRUE(width == 0 || shifted_blocks(f.matrix()) > min_shifted);
  return f;
}

// (order, grid width: 0 for random neighbourhoods)
class LocalParity : public ::testing::TestWithParam<std::tuple<int, int>> {};

TEST_P(LocalParity, MatchesDensePredictorAndReference) {
  const auto [order, width] = GetParam();
  std::mt19937 rng(77 + order);
  const Local f = parity_case(order, width, 7, 9, 30, 36, rng, 4);
  const int m_out = f.m_out, m_in = f.m_in;
  LocalPredictor lp(f.matrix());
  Predictor dp(f.dense.data(), m_out, m_in, order);
  ref::Reference r(f.dense, m_out, m_in, order);
  EXPECT_EQ(lp.filter().nnz(), std::int64_t(f.indices.size()));
  std::vector<float> a(m_out), b(m_out);
  double worst = 0;
  for (int t = 0; t < 400; ++t) {
    auto w = ref::randn(m_in, rng);
    Status sa, sb;
    if (t % 7 == 3) {  // a bad frame
      w[5] = std::numeric_limits<float>::quiet_NaN();
    }
    if (t % 11 == 5) {  // a filled (missed) frame
      ASSERT_EQ(lp.fill(w.data(), w.size()), dp.fill(w.data(), w.size()));
      continue;
    }
    if (t % 5 == 0) {  // prepare skipped: the next predict computes it
      sa = lp.predict(w.data(), w.size(), a.data(), a.size());
      sb = dp.predict(w.data(), w.size(), b.data(), b.size());
    } else {
      sa = lp.push(w.data(), w.size(), a.data(), a.size());
      sb = dp.push(w.data(), w.size(), b.data(), b.size());
    }
    ASSERT_EQ(sa, sb) << "t=" << t;
    ASSERT_EQ(lp.frames(), dp.frames());
    ASSERT_EQ(lp.ready(), dp.ready());
    worst = std::max(worst, max_err(a.data(), b.data(), m_out));
  }
  EXPECT_LT(worst, 1e-5);
  EXPECT_EQ(lp.bad_frames(), dp.bad_frames());
  EXPECT_GT(lp.bad_frames(), 0u);

  // Clean frames only: against the double reference.
  lp.reset();
  double worst_ref = 0;
  for (int t = 0; t < 200; ++t) {
    auto w = ref::randn(m_in, rng);
    ASSERT_EQ(lp.push(w.data(), w.size(), a.data(), a.size()), Status::ok);
    const auto e = r.push(w);
    if (t + 1 >= order) worst_ref = std::max(worst_ref, ref::rel_err(a.data(), e.data(), m_out));
    else
      for (int i = 0; i < m_out; ++i) ASSERT_EQ(a[i], w[i]);
  }
  EXPECT_LT(worst_ref, 1e-5);
}

INSTANTIATE_TEST_SUITE_P(Orders, LocalParity,
                         ::testing::Combine(::testing::Values(1, 2, 5, 12, 13, 14, 25, 27), ::testing::Values(0, 21)));

// A filter swapped mid-stream applies to every delay from the next prediction,
// as in the dense Predictor: whether the swap comes before or after prepare(),
// after a skipped prepare, a fill or a bad frame, before the first frame, just
// after reset(), twice with no frame between, and twice within order frames.
class LocalSwapParity : public ::testing::TestWithParam<std::tuple<int, int>> {};

TEST_P(LocalSwapParity, MatchesDensePredictorThroughSwaps) {
  const auto [order, width] = GetParam();
  std::mt19937 rng(9 + order);
  const Local f = parity_case(order, width, 5, 6, 30, 34, rng, 2);
  const int m_out = f.m_out, m_in = f.m_in;
  std::vector<Local> alts;
  for (int i = 0; i < 2; ++i) {
    Local g = f;
    g.set_values(ref::randn(f.values.size(), rng, 0.2f));
    alts.push_back(g);
  }
  LocalPredictor lp(f.matrix());
  Predictor dp(f.dense.data(), m_out, m_in, order);
  std::vector<float> a(m_out), b(m_out);
  double worst = 0;
  int swaps = 0;
  auto swap = [&] {
    const Local& g = alts[std::size_t(swaps++ % 2)];
    LocalFilterMatrix nl = g.matrix();
    aopredict::FilterMatrix nd(g.dense.data(), m_out, m_in, order);
    ASSERT_EQ(lp.swap_filter(nl), Status::ok);
    ASSERT_EQ(dp.swap_filter(nd), Status::ok);
  };
  swap();  // before any frame
  for (int t = 0; t < 320; ++t) {
    if (t == 150) {  // reset, then swap at once
      lp.reset();
      dp.reset();
      swap();
    }
    auto w = ref::randn(m_in, rng);
    if (t % 13 == 6) w[2] = std::numeric_limits<float>::quiet_NaN();
    const bool fill = t % 17 == 9 || (t >= 200 && t < 200 + order + 2);  // and a run of fills
    if (fill) {
      ASSERT_EQ(lp.fill(w.data(), w.size()), dp.fill(w.data(), w.size()));
    } else {
      ASSERT_EQ(lp.predict(w.data(), w.size(), a.data(), a.size()), dp.predict(w.data(), w.size(), b.data(), b.size()));
      worst = std::max(worst, max_err(a.data(), b.data(), m_out));
    }
    // Swap between predict and prepare, or after prepare, or before a skipped prepare.
    const int phase = t % 3;
    const bool swap_now = t % 23 == 11 || t % 23 == 11 + std::max(1, order / 2) || t == 201;
    if (swap_now && phase == 0) swap();
    if (phase != 2) {
      lp.prepare();
      dp.prepare();
    }
    if (swap_now && phase != 0) swap();
    if (t % 29 == 20) {  // twice, no frame between
      swap();
      swap();
    }
  }
  EXPECT_GT(swaps, 20);
  EXPECT_LT(worst, 1e-5);
}

INSTANTIATE_TEST_SUITE_P(Orders, LocalSwapParity,
                         ::testing::Combine(::testing::Values(1, 2, 4, 12, 13, 14, 25), ::testing::Values(0, 19)));

// out may be the frame itself, as for the dense Predictor (the frame is read before
// any output is written).
TEST(LocalPredictor, InPlaceMatchesDense) {
  const int order = 6, width = 17, m = 6 * width;
  std::mt19937 rng(12);
  Local f(m, m, order, rng, width);
  LocalPredictor lp(f.matrix());
  Predictor dp(f.dense.data(), m, m, order);
  double worst = 0;
  for (int t = 0; t < 60; ++t) {
    auto a = ref::randn(m, rng);
    auto b = a;
    ASSERT_EQ(lp.push(a.data(), m, a.data(), m), dp.push(b.data(), m, b.data(), m));
    worst = std::max(worst, max_err(a.data(), b.data(), m));
  }
  EXPECT_LT(worst, 1e-5);
}

TEST(LocalPredictor, SwapNeedsTheSameStructure) {
  std::mt19937 rng(3);
  Local f(20, 20, 4, rng), g(20, 20, 4, rng);
  LocalPredictor lp(f.matrix());
  Local same = f;
  same.set_values(ref::randn(f.values.size(), rng, 0.2f));
  LocalFilterMatrix other = g.matrix();
  EXPECT_EQ(lp.swap_filter(other), Status::size_mismatch);
  LocalFilterMatrix next = same.matrix();
  EXPECT_EQ(lp.swap_filter(next), Status::ok);
  std::vector<float> values(same.values.size());
  lp.filter().copy_values_to(values.data());
  EXPECT_EQ(values, same.values);
  next.copy_values_to(values.data());
  EXPECT_EQ(values, f.values);  // the old filter came back
}

TEST(LocalPredictor, WrongSizesTouchNothing) {
  std::mt19937 rng(5);
  Local f(10, 12, 3, rng);
  LocalPredictor lp(f.matrix());
  std::vector<float> w(12, 1.f), out(10);
  EXPECT_EQ(lp.push(w.data(), 11, out.data(), 10), Status::size_mismatch);
  EXPECT_EQ(lp.push(w.data(), 12, out.data(), 9), Status::size_mismatch);
  EXPECT_EQ(lp.push(nullptr, 12, out.data(), 10), Status::size_mismatch);
  EXPECT_EQ(lp.fill(w.data(), 13), Status::size_mismatch);
  EXPECT_EQ(lp.frames(), 0u);
}

TEST(LocalFilterMatrix, Refusals) {
  const std::vector<float> v(12, 0.5f);
  auto make = [&](std::vector<std::int64_t> ptr, std::vector<std::int64_t> idx, int m_out, int m_in, int order = 2,
                  const float* values = nullptr) {
    return LocalFilterMatrix(ptr.data(), idx.data(), values ? values : v.data(), m_out, m_in, order);
  };
  EXPECT_NO_THROW(make({0, 2, 3}, {0, 1, 1}, 2, 2));
  EXPECT_THROW(make({1, 2, 3}, {0, 1, 1}, 2, 2), std::invalid_argument);     // indptr[0] != 0
  EXPECT_THROW(make({0, 2, 1}, {0, 1, 1}, 2, 2), std::invalid_argument);     // decreasing
  EXPECT_THROW(make({0, 2, 3}, {1, 0, 1}, 2, 2), std::invalid_argument);     // not increasing
  EXPECT_THROW(make({0, 2, 3}, {0, 0, 1}, 2, 2), std::invalid_argument);     // an input twice
  EXPECT_THROW(make({0, 2, 3}, {0, 2, 1}, 2, 2), std::invalid_argument);     // index >= m_in
  EXPECT_THROW(make({0, 2, 3}, {0, -1, 1}, 2, 2), std::invalid_argument);    // negative
  EXPECT_THROW(make({0, 2, 3}, {0, 1, 1}, 3, 2), std::invalid_argument);     // m_in < m_out
  EXPECT_THROW(make({0, 0, 0}, {}, 2, 2), std::invalid_argument);            // no coefficient
  std::vector<float> bad(v);
  bad[3] = std::numeric_limits<float>::infinity();
  EXPECT_THROW(make({0, 2, 3}, {0, 1, 1}, 2, 2, 2, bad.data()), std::invalid_argument);
}

}  // namespace
