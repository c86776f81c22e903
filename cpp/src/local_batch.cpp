#include "aopredict/local_batch.hpp"

#include <cmath>
#include <stdexcept>
#include <string>

namespace aopredict {

LocalBatchProduct::LocalBatchProduct(const std::int64_t* indptr, const std::int64_t* indices, const float* values,
                                     int m_out, int m_in, int order)
    : m_out_(m_out), m_in_(m_in), order_(order) {
  if (m_out < 1 || m_in < 1 || order < 1) throw std::invalid_argument("LocalBatchProduct: need m_out, m_in, order >= 1");
  if (indptr[0] != 0) throw std::invalid_argument("LocalBatchProduct: indptr must start at 0");
  const std::int64_t nnz = indptr[m_out];
  if (nnz < 0 || nnz > ((std::int64_t(1) << 31) - 1) / order)
    throw std::invalid_argument("LocalBatchProduct: nnz * order must stay below 2^31");
  indptr_.resize(std::size_t(m_out) + 1);
  for (int k = 0; k <= m_out; ++k) {
    if (k > 0 && indptr[k] < indptr[k - 1]) throw std::invalid_argument("LocalBatchProduct: indptr decreases");
    indptr_[std::size_t(k)] = std::int32_t(indptr[k]);
  }
  indices_.resize(std::size_t(nnz));
  for (std::int64_t p = 0; p < nnz; ++p) {
    if (indices[p] < 0 || indices[p] >= m_in)
      throw std::invalid_argument("LocalBatchProduct: input index " + std::to_string(indices[p]) +
                                  " outside [0, " + std::to_string(m_in) + ")");
    indices_[std::size_t(p)] = std::int32_t(indices[p]);
  }
  values_.assign(values, values + nnz * order);
  for (float v : values_)
    if (!std::isfinite(v)) throw std::invalid_argument("LocalBatchProduct: a coefficient is not finite");
}

namespace {

// Columns [c0, c0 + W) of y = F x, the W accumulators held in registers.
template <int W>
void apply_columns(const std::int32_t* indptr, const std::int32_t* indices, const float* values, int m_out,
                   int order, const float* x, std::ptrdiff_t nc, std::ptrdiff_t delay_stride, std::ptrdiff_t c0,
                   float* y) noexcept {
  for (int k = 0; k < m_out; ++k) {
    float acc[W] = {};
    for (std::int32_t p = indptr[k]; p < indptr[k + 1]; ++p) {
      const float* v = values + std::ptrdiff_t(p) * order;
      const float* xj = x + std::ptrdiff_t(indices[p]) * nc + c0;
      for (int d = 0; d < order; ++d) {
        const float a = v[d];
        const float* xd = xj + d * delay_stride;
        for (int b = 0; b < W; ++b) acc[b] += a * xd[b];
      }
    }
    for (int b = 0; b < W; ++b) y[k * nc + c0 + b] = acc[b];
  }
}

}  // namespace

void LocalBatchProduct::apply(const float* x, int n_cols, float* y) const noexcept {
  const std::ptrdiff_t nc = n_cols, delay_stride = std::ptrdiff_t(m_in_) * nc;
  std::ptrdiff_t c0 = 0;
  for (; c0 + 16 <= nc; c0 += 16)
    apply_columns<16>(indptr_.data(), indices_.data(), values_.data(), m_out_, order_, x, nc, delay_stride, c0, y);
  for (; c0 + 8 <= nc; c0 += 8)
    apply_columns<8>(indptr_.data(), indices_.data(), values_.data(), m_out_, order_, x, nc, delay_stride, c0, y);
  for (; c0 < nc; ++c0)
    apply_columns<1>(indptr_.data(), indices_.data(), values_.data(), m_out_, order_, x, nc, delay_stride, c0, y);
}

}  // namespace aopredict
