#pragma once
// A local filter (block form, local_filter.hpp) applied to many state vectors
// at once: y(k, b) = sum over p in N(k), d < order of values(p, d) x(d, j_p, b),
// x (order, m_in, n_cols) and y (m_out, n_cols) row-major float32. The
// closed-loop stability analysis (aopredict.stability) steps one such product
// per frame for all its (delay, gain) cases together; it costs the filter's
// nonzeros times n_cols, a tenth of scipy.sparse's time at 404 elements.
#include <cstdint>
#include <vector>

namespace aopredict {

class LocalBatchProduct {
 public:
  // The same arguments as LocalFilterMatrix; throws std::invalid_argument on a
  // malformed form or a non-finite value.
  LocalBatchProduct(const std::int64_t* indptr, const std::int64_t* indices, const float* values, int m_out,
                    int m_in, int order);

  int m_out() const noexcept { return m_out_; }
  int m_in() const noexcept { return m_in_; }
  int order() const noexcept { return order_; }
  // y = F x for n_cols columns; no allocation. x and y must not overlap.
  void apply(const float* x, int n_cols, float* y) const noexcept;

 private:
  std::vector<std::int32_t> indptr_, indices_;
  std::vector<float> values_;  // (nnz, order)
  int m_out_, m_in_, order_;
};

}  // namespace aopredict
