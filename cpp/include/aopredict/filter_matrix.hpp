#pragma once
// The filter F (m_out, order*m_in) as two row-major blocks: F_0, the newest
// frame's m_out x m_in block (the latency-critical product), and F_1.., the
// m_out x (order-1)*m_in older delays (the partial sum). Row-major because a
// dot product per output row streams F at memory speed: measured 1.9x faster
// than column-major and faster than OpenBLAS sgemv (BENCHMARKS.md).
#include <Eigen/Core>

namespace aopredict {

using RowMatrixXf = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

class FilterMatrix {
 public:
  // From row-major floats (numpy C order). Throws std::invalid_argument on
  // bad dimensions, a null pointer or non-finite values.
  FilterMatrix(const float* matrix_rowmajor, int m_out, int m_in, int order);

  int m_out() const noexcept { return m_out_; }
  int m_in() const noexcept { return m_in_; }
  int order() const noexcept { return order_; }
  int cols() const noexcept { return m_in_ * order_; }
  bool same_shape(const FilterMatrix& o) const noexcept {
    return m_out_ == o.m_out_ && m_in_ == o.m_in_ && order_ == o.order_;
  }
  bool operator==(const FilterMatrix& o) const noexcept {
    return same_shape(o) && newest_ == o.newest_ && older_ == o.older_;
  }

  // F_0: columns [0, m_in) of F.
  const RowMatrixXf& newest() const noexcept { return newest_; }
  // F_1..F_{order-1}: columns [m_in, order*m_in) of F (zero columns if order == 1).
  const RowMatrixXf& older() const noexcept { return older_; }
  // Element (row, col) of the full F.
  float coeff(int row, int col) const noexcept {
    return col < m_in_ ? newest_(row, col) : older_(row, col - m_in_);
  }
  // Write the full F, row-major (m_out, order*m_in).
  void copy_to(float* rowmajor) const noexcept;

  // Overwrite F in place from row-major (m_out, order*m_in) floats, no
  // allocation. The caller guarantees the size and finite values.
  void assign(const float* rowmajor) noexcept;

  // O(1), no allocation: exchanges the storage (and dims).
  void swap(FilterMatrix& o) noexcept;

 private:
  RowMatrixXf newest_, older_;
  int m_out_, m_in_, order_;
};

}  // namespace aopredict
