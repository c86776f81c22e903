#pragma once
// Helpers shared by the binding files: argument checks that raise ValueError.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <string>

#include "aopredict/shm_segment.hpp"

namespace py = pybind11;

namespace aopredict_bind {

using Array = py::array_t<float, py::array::c_style | py::array::forcecast>;

[[noreturn]] inline void fail(const std::string& msg) { throw py::value_error(msg); }

inline std::string shape_of(const py::array& a) {
  std::string s = "(";
  for (py::ssize_t i = 0; i < a.ndim(); ++i) s += (i ? ", " : "") + std::to_string(a.shape(i));
  return s + (a.ndim() == 1 ? ",)" : ")");
}

inline void check_vector(const Array& a, py::ssize_t n, const char* what) {
  if (a.ndim() != 1 || a.shape(0) != n)
    fail(std::string(what) + ": expected shape (" + std::to_string(n) + ",), got " + shape_of(a));
}

inline void check_matrix(const Array& a, py::ssize_t rows, py::ssize_t cols, const char* what) {
  if (a.ndim() != 2 || (rows >= 0 && a.shape(0) != rows) || a.shape(1) != cols)
    fail(std::string(what) + ": expected shape (" + (rows >= 0 ? std::to_string(rows) : std::string("T")) + ", " +
         std::to_string(cols) + "), got " + shape_of(a));
}

// ShmError (a segment or stream refused at open or create) becomes ValueError.
template <class F>
auto shm_call(F&& f) {
  try {
    return f();
  } catch (const aopredict::ShmError& e) {
    fail(e.what());
  }
}

// Registers the shared-memory streams and the filter channel (shm.cpp).
void bind_shm(py::module_& mod);
// Registers the ImageStreamIO streams (isio.cpp).
void bind_isio(py::module_& mod);

}  // namespace aopredict_bind
