#include "aopredict/filter_matrix.hpp"

#include <stdexcept>
#include <string>
#include <utility>

namespace aopredict {

namespace {
void check_dims(const float* p, int m_out, int m_in, int order) {
  if (m_out < 1) throw std::invalid_argument("filter: m_out must be >= 1, got " + std::to_string(m_out));
  if (m_in < m_out)
    throw std::invalid_argument("filter: m_in (" + std::to_string(m_in) + ") must be >= m_out (" +
                                std::to_string(m_out) + ")");
  if (order < 1) throw std::invalid_argument("filter: order must be >= 1, got " + std::to_string(order));
  if (!p) throw std::invalid_argument("filter: null matrix pointer");
}
}  // namespace

FilterMatrix::FilterMatrix(const float* m, int m_out, int m_in, int order)
    : m_out_(m_out), m_in_(m_in), order_(order) {
  check_dims(m, m_out, m_in, order);
  using RowMajor = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  f_ = Eigen::Map<const RowMajor>(m, m_out, Eigen::Index(m_in) * order);
  if (!f_.allFinite()) throw std::invalid_argument("filter: matrix holds NaN or Inf");
}

void FilterMatrix::swap(FilterMatrix& o) noexcept {
  f_.swap(o.f_);
  std::swap(m_out_, o.m_out_);
  std::swap(m_in_, o.m_in_);
  std::swap(order_, o.order_);
}

}  // namespace aopredict
