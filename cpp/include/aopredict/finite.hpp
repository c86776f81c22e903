#pragma once
#include <cmath>
#include <cstddef>

namespace aopredict {

// True when none of the n values is NaN or Inf.
inline bool all_finite(const float* p, std::size_t n) noexcept {
  for (std::size_t i = 0; i < n; ++i)
    if (!std::isfinite(p[i])) return false;
  return true;
}

}  // namespace aopredict
