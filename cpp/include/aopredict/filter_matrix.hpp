#pragma once
// The filter F (m_out, order*m_in), stored column-major so that block j
// (columns j*m_in ...) is a contiguous m_out x m_in matrix.
#include <Eigen/Core>

namespace aopredict {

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

  const Eigen::MatrixXf& matrix() const noexcept { return f_; }
  // Column-major values, m_out * order * m_in floats.
  const float* data() const noexcept { return f_.data(); }

  // O(1), no allocation: exchanges the storage (and dims).
  void swap(FilterMatrix& o) noexcept;

 private:
  Eigen::MatrixXf f_;
  int m_out_, m_in_, order_;
};

}  // namespace aopredict
