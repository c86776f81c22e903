#pragma once
// Reader of NumPy .npy files holding a little-endian float32 matrix in C
// order: the form in which `aopredict rtc` hands FITS matrices to the daemon.
#include <stdexcept>
#include <string>
#include <vector>

namespace aopredict {

struct NpyError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

struct NpyMatrix {
  long rows = 0, cols = 0;  // a 1-D array is one row
  std::vector<float> data;  // rows*cols, row-major
};

// Throws NpyError naming the file and the problem (not .npy, dtype, order,
// shape, truncated or trailing bytes).
NpyMatrix read_npy_matrix(const std::string& path);

}  // namespace aopredict
