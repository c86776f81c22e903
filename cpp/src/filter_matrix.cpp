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
  const Eigen::Map<const RowMatrixXf> full(m, m_out, Eigen::Index(m_in) * order);
  if (!full.allFinite()) throw std::invalid_argument("filter: matrix holds NaN or Inf");
  newest_ = full.leftCols(m_in);
  older_ = full.rightCols(Eigen::Index(m_in) * (order - 1));
}

void FilterMatrix::copy_to(float* rowmajor) const noexcept {
  Eigen::Map<RowMatrixXf> full(rowmajor, m_out_, cols());
  full.leftCols(m_in_) = newest_;
  full.rightCols(older_.cols()) = older_;
}

void FilterMatrix::assign(const float* rowmajor) noexcept {
  const Eigen::Map<const RowMatrixXf> full(rowmajor, m_out_, cols());
  newest_ = full.leftCols(m_in_);
  older_ = full.rightCols(older_.cols());
}

void FilterMatrix::swap(FilterMatrix& o) noexcept {
  newest_.swap(o.newest_);
  older_.swap(o.older_);
  std::swap(m_out_, o.m_out_);
  std::swap(m_in_, o.m_in_);
  std::swap(order_, o.order_);
}

}  // namespace aopredict
