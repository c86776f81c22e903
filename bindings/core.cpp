// aopredict._core: thin pybind11 wrappers over the C++ real-time core.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <algorithm>
#include <cstring>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include "aopredict/local_batch.hpp"
#include "aopredict/local_filter.hpp"
#include "aopredict/pol.hpp"
#include "aopredict/predictor.hpp"
#include "aopredict/timing.hpp"
#include "common.hpp"

using aopredict::FilterMatrix;
using aopredict::LocalBatchProduct;
using aopredict::LocalFilterMatrix;
using aopredict::LocalPredictor;
using aopredict::PolReconstructor;
using aopredict::Predictor;
using aopredict::Status;

namespace {

using namespace aopredict_bind;

FilterMatrix make_filter(const Array& matrix, int order) {
  if (matrix.ndim() != 2) fail("matrix: expected a 2-D array (m_out, order*m_in), got " + shape_of(matrix));
  if (order < 1) fail("order must be >= 1, got " + std::to_string(order));
  const auto rows = matrix.shape(0), cols = matrix.shape(1);
  if (cols % order != 0)
    fail("matrix: column count " + std::to_string(cols) + " is not a multiple of order " + std::to_string(order));
  return FilterMatrix(matrix.data(), int(rows), int(cols / order), order);
}

using IndexArray = py::array_t<std::int64_t, py::array::c_style>;  // no cast: a float index is refused

LocalFilterMatrix make_local(const IndexArray& indptr, const IndexArray& indices, const Array& values, int m_in) {
  if (indptr.ndim() != 1 || indptr.shape(0) < 2) fail("indptr: expected a 1-D array (m_out + 1,)");
  const auto m_out = indptr.shape(0) - 1;
  if (indices.ndim() != 1 || values.ndim() != 2 || values.shape(0) != indices.shape(0))
    fail("indices (nnz,) and values (nnz, order) must agree, got " + shape_of(indices) + " and " + shape_of(values));
  if (indptr.at(m_out) != indices.shape(0))
    fail("indptr[-1] must be the number of neighbours, " + std::to_string(indices.shape(0)));
  return LocalFilterMatrix(indptr.data(), indices.data(), values.data(), int(m_out), m_in, int(values.shape(1)));
}

// A core predictor (Predictor or LocalPredictor) plus a staging buffer for [frame; inputs].
// A frame is m_telemetry values (m_out, or more for a filter of targets), then the
// m_in - m_telemetry extra inputs.
template <class Core>
class PyPredictor {
 public:
  template <class Filter>
  explicit PyPredictor(Filter f, std::optional<int> m_telemetry = std::nullopt)
      : p_(std::move(f)), stage_(p_.m_in()), tel_(m_telemetry.value_or(p_.m_out())) {
    if (tel_ < p_.m_out() || tel_ > p_.m_in())
      fail("m_telemetry must lie between m_out = " + std::to_string(p_.m_out()) + " and m_in = " +
           std::to_string(p_.m_in()) + ", got " + std::to_string(tel_));
  }

  py::array_t<float> predict(const Array& frame, const std::optional<Array>& inputs) {
    stage(frame, inputs);
    py::array_t<float> out(p_.m_out());
    p_.predict(stage_.data(), stage_.size(), out.mutable_data(), std::size_t(p_.m_out()));
    return out;
  }

  py::array_t<float> push(const Array& frame, const std::optional<Array>& inputs) {
    auto out = predict(frame, inputs);
    p_.prepare();
    return out;
  }

  py::array_t<float> run(const Array& telemetry, const std::optional<Array>& inputs) {
    const int mo = p_.m_out(), p = extra(), n = tel_;
    check_matrix(telemetry, -1, n, "telemetry");
    const auto T = telemetry.shape(0);
    check_inputs_given(inputs);
    if (inputs) check_matrix(*inputs, T, p, "inputs");
    py::array_t<float> out({T, py::ssize_t(mo)});
    const float* tel = telemetry.data();
    const float* in = inputs ? inputs->data() : nullptr;
    float* o = out.mutable_data();
    {
      py::gil_scoped_release nogil;
      for (py::ssize_t t = 0; t < T; ++t) {
        std::copy_n(tel + t * n, n, stage_.data());
        if (p) std::copy_n(in + t * p, p, stage_.data() + n);
        p_.push(stage_.data(), stage_.size(), o + t * mo, std::size_t(mo));
      }
    }
    return out;
  }

  py::array_t<float> last_prediction() const {
    py::array_t<float> out(p_.m_out());
    std::memcpy(out.mutable_data(), p_.last_prediction(), sizeof(float) * p_.m_out());
    return out;
  }

  Core& core() { return p_; }

  // The methods both kinds share, on their pybind11 class.
  template <class Class>
  static Class& bind_common(Class& c) {
    return c
        .def("push", &PyPredictor::push, py::arg("frame"), py::arg("inputs") = py::none(),
             "Enter frame (m_out,) [+ inputs (p,)], return the prediction (m_out,) float32; = predict + prepare.")
        .def("predict", &PyPredictor::predict, py::arg("frame"), py::arg("inputs") = py::none(),
             "Critical path only: enter the frame, return the prediction; call prepare() afterwards.")
        .def("prepare", [](PyPredictor& p) { p.core().prepare(); },
             "Compute the partial sum for the next frame (off the critical path).")
        .def("run", &PyPredictor::run, py::arg("telemetry"), py::arg("inputs") = py::none(),
             "Push every row of telemetry (T, m_out) [+ inputs (T, p)] in C++, GIL released; return (T, m_out).")
        .def("reset", [](PyPredictor& p) { p.core().reset(); }, "Clear the history and the counters.")
        .def_property_readonly("m_in", [](PyPredictor& p) { return p.core().m_in(); })
        .def_property_readonly("m_out", [](PyPredictor& p) { return p.core().m_out(); })
        .def_property_readonly("m_telemetry", [](PyPredictor& p) { return p.tel_; },
                               "Telemetry values per frame (m_out unless the filter predicts targets).")
        .def_property_readonly("order", [](PyPredictor& p) { return p.core().order(); })
        .def_property_readonly("frames", [](PyPredictor& p) { return p.core().frames(); }, "Frames pushed since reset.")
        .def_property_readonly("bad_frames", [](PyPredictor& p) { return p.core().bad_frames(); },
                               "Frames with NaN/Inf since reset.")
        .def_property_readonly("ready", [](PyPredictor& p) { return p.core().ready(); },
                               "True once `order` frames were pushed: output is F . h.")
        .def_property_readonly("last_prediction", &PyPredictor::last_prediction);
  }

 private:
  int extra() const { return p_.m_in() - tel_; }

  void check_inputs_given(const std::optional<Array>& inputs) const {
    if (extra() > 0 && !inputs)
      fail("inputs: this filter takes " + std::to_string(extra()) + " extra inputs per frame, got None");
    if (extra() == 0 && inputs) fail("inputs: this filter takes no extra inputs, got an array");
  }

  void stage(const Array& frame, const std::optional<Array>& inputs) {
    check_vector(frame, tel_, "frame");
    check_inputs_given(inputs);
    if (inputs) check_vector(*inputs, extra(), "inputs");
    std::copy_n(frame.data(), tel_, stage_.data());
    if (inputs) std::copy_n(inputs->data(), extra(), stage_.data() + tel_);
  }

  Core p_;
  std::vector<float> stage_;
  int tel_;
};

using DensePredictor = PyPredictor<Predictor>;
using SparsePredictor = PyPredictor<LocalPredictor>;

void dense_swap(DensePredictor& p, const Array& matrix) {
  FilterMatrix f = make_filter(matrix, p.core().order());
  if (p.core().swap_filter(f) != Status::ok)
    fail("swap_filter: expected shape (" + std::to_string(p.core().m_out()) + ", " +
         std::to_string(p.core().order() * p.core().m_in()) + "), got " + shape_of(matrix));
}

py::array_t<float> dense_matrix(DensePredictor& p) {  // row-major copy (m_out, order*m_in)
  const auto& f = p.core().filter();
  py::array_t<float> out({py::ssize_t(f.m_out()), py::ssize_t(f.cols())});
  f.copy_to(out.mutable_data());
  return out;
}

void local_swap(SparsePredictor& p, const IndexArray& indptr, const IndexArray& indices, const Array& values) {
  LocalFilterMatrix f = make_local(indptr, indices, values, p.core().m_in());
  if (p.core().swap_filter(f) != Status::ok) fail("swap_filter: a local filter of the same structure is needed");
}

py::array_t<float> local_values(SparsePredictor& p) {  // (nnz, order)
  const auto& f = p.core().filter();
  py::array_t<float> out({py::ssize_t(f.nnz()), py::ssize_t(f.order())});
  f.copy_values_to(out.mutable_data());
  return out;
}

PolReconstructor make_pol(int m, double delay, const std::optional<Array>& im, float identity_scale) {
  if (!im) return PolReconstructor(m, delay, nullptr, 0, identity_scale);
  if (identity_scale != 1.0f) fail("identity_scale needs interaction_matrix=None");
  if (im->ndim() != 2 || im->shape(0) != m)
    fail("interaction_matrix: expected shape (" + std::to_string(m) + ", n_act), got " + shape_of(*im));
  return PolReconstructor(m, delay, im->data(), int(im->shape(1)));
}

py::array_t<float> pol_push(PolReconstructor& p, const Array& residual, const Array& previous_command) {
  check_vector(residual, p.m(), "residual");
  check_vector(previous_command, p.n_act(), "previous_command");
  py::array_t<float> out(p.m());
  p.push(residual.data(), std::size_t(p.m()), previous_command.data(), std::size_t(p.n_act()), out.mutable_data(),
         std::size_t(p.m()));
  return out;
}

py::array_t<float> pol_run(PolReconstructor& p, const Array& residuals, const Array& previous_commands) {
  check_matrix(residuals, -1, p.m(), "residuals");
  const auto T = residuals.shape(0);
  check_matrix(previous_commands, T, p.n_act(), "previous_commands");
  py::array_t<float> out({T, py::ssize_t(p.m())});
  const float* s = residuals.data();
  const float* u = previous_commands.data();
  float* o = out.mutable_data();
  const std::size_t m = std::size_t(p.m()), na = std::size_t(p.n_act());
  {
    py::gil_scoped_release nogil;
    for (py::ssize_t t = 0; t < T; ++t) p.push(s + t * m, m, u + t * na, na, o + t * m, m);
  }
  return out;
}

py::dict times_dict(const aopredict::PredictorTimes& r) {
  py::dict d;
  d["predict_us"] = py::array(py::cast(r.predict_us));
  d["prepare_us"] = py::array(py::cast(r.prepare_us));
  d["frame_us"] = py::array(py::cast(r.frame_us));
  d["memory_floor_us"] = py::array(py::cast(r.memory_floor_us));
  d["hot_f0_us"] = py::array(py::cast(r.hot_f0_us));
  d["swap_us"] = py::array(py::cast(r.swap_us));
  return d;
}

py::dict time_predictor(const Array& matrix, int order, int n_frames) {
  if (n_frames < 1) fail("n_frames must be >= 1");
  Predictor p(make_filter(matrix, order));
  aopredict::PredictorTimes r;
  {
    py::gil_scoped_release nogil;
    r = aopredict::time_predictor(p, n_frames);
  }
  return times_dict(r);
}

py::dict time_local_predictor(const IndexArray& indptr, const IndexArray& indices, const Array& values, int m_in,
                              int n_frames) {
  if (n_frames < 1) fail("n_frames must be >= 1");
  LocalPredictor p(make_local(indptr, indices, values, m_in));
  aopredict::PredictorTimes r;
  {
    py::gil_scoped_release nogil;
    r = aopredict::time_predictor(p, n_frames);
  }
  return times_dict(r);
}

LocalBatchProduct make_batch(const IndexArray& indptr, const IndexArray& indices, const Array& values, int m_in) {
  if (indptr.ndim() != 1 || indptr.shape(0) < 2) fail("indptr: expected a 1-D array (m_out + 1,)");
  if (indices.ndim() != 1 || values.ndim() != 2 || values.shape(0) != indices.shape(0))
    fail("indices (nnz,) and values (nnz, order) must agree, got " + shape_of(indices) + " and " + shape_of(values));
  if (indptr.at(indptr.shape(0) - 1) != indices.shape(0))
    fail("indptr[-1] must be the number of neighbours, " + std::to_string(indices.shape(0)));
  try {
    return LocalBatchProduct(indptr.data(), indices.data(), values.data(), int(indptr.shape(0) - 1), m_in,
                             int(values.shape(1)));
  } catch (const std::invalid_argument& e) {
    fail(e.what());
  }
}

using OutArray = py::array_t<float, py::array::c_style>;

void batch_apply(const LocalBatchProduct& f, const py::array& x_any, py::array& y_any) {
  // Both exactly float32 and C-contiguous: no converting copy, y written in place.
  if (!py::isinstance<OutArray>(x_any) || !py::isinstance<OutArray>(y_any) ||
      !(x_any.flags() & py::array::c_style) || !(y_any.flags() & py::array::c_style) || !y_any.writeable())
    fail("x and out must be C-contiguous float32 arrays, out writeable");
  const auto x = x_any.cast<OutArray>();
  auto y = y_any.cast<OutArray>();
  if (x.ndim() != 3 || x.shape(0) != f.order() || x.shape(1) != f.m_in())
    fail("x: expected (order, m_in, n) = (" + std::to_string(f.order()) + ", " + std::to_string(f.m_in()) +
         ", n), got " + shape_of(x));
  if (y.ndim() != 2 || y.shape(0) != f.m_out() || y.shape(1) != x.shape(2))
    fail("out: expected (m_out, n) = (" + std::to_string(f.m_out()) + ", " + std::to_string(x.shape(2)) +
         "), got " + shape_of(y));
  const auto* xb = reinterpret_cast<const char*>(x.data());
  const auto* yb = reinterpret_cast<const char*>(y.data());
  if (yb < xb + x.nbytes() && xb < yb + y.nbytes()) fail("x and out overlap");
  py::gil_scoped_release nogil;
  f.apply(x.data(), int(x.shape(2)), y.mutable_data());
}

}  // namespace

PYBIND11_MODULE(_core, mod) {
  mod.doc() = "aopredict real-time core (C++): predictor and pseudo-open-loop reconstructor.";
  // std::invalid_argument from the constructors becomes ValueError (pybind11 default).

  py::class_<DensePredictor> dense(mod, "Predictor", R"(Linear auto-regressive predictor, float32, no allocation per frame.

Prediction w_hat(t+lag) = F . h(t) with h(t) = [w(t); w(t-1); ...; w(t-order+1)]
(newest first). A frame w(t) is m_telemetry telemetry values (the m_out predicted ones, unless
the filter predicts other targets) followed by p = m_in - m_telemetry extra
inputs. Until `order` frames were pushed the output is the newest frame's first
m_out values (the integrator). A frame with NaN/Inf enters the history as the
previous frame and the last prediction is returned.

Parameters
----------
matrix : array (m_out, order*m_in); column j*m_in + i is input i at delay j frames.
order : int, number of frames in the history.
m_telemetry : int, optional; telemetry values per frame, m_out <= m_telemetry <= m_in (default m_out).)");
  dense.def(py::init([](const Array& matrix, int order, std::optional<int> m_telemetry) {
              return DensePredictor(make_filter(matrix, order), m_telemetry);
            }),
            py::arg("matrix"), py::arg("order"), py::arg("m_telemetry") = py::none())
      .def("swap_filter", &dense_swap, py::arg("matrix"),
           "Replace the filter by one of the same shape; used from the next frame on.")
      .def_property_readonly("matrix", &dense_matrix, "Copy of the filter in use, (m_out, order*m_in).");
  DensePredictor::bind_common(dense);

  py::class_<SparsePredictor> local(mod, "LocalPredictor", R"(Predictor of a local filter (paper §5.2), float32, no allocation per frame.

The same interface and latency split as Predictor. Output k is predicted from the
inputs indices[indptr[k]:indptr[k+1]] (increasing) at every delay; values[p, d]
multiplies input indices[p] at delay d (aopredict.local_form).

Parameters
----------
indptr : int array (m_out + 1,); indices : int array (nnz,); values : array (nnz, order);
m_in : int, values per input frame (>= m_out).)");
  local.def(py::init([](const IndexArray& indptr, const IndexArray& indices, const Array& values, int m_in) {
              return SparsePredictor(make_local(indptr, indices, values, m_in));
            }),
            py::arg("indptr"), py::arg("indices"), py::arg("values"), py::arg("m_in"))
      .def("swap_filter", &local_swap, py::arg("indptr"), py::arg("indices"), py::arg("values"),
           "Replace the filter by one of the same structure; used from the next frame on.")
      .def_property_readonly("values", &local_values, "Copy of the coefficients in use, (nnz, order).")
      .def_property_readonly("nnz", [](SparsePredictor& p) { return p.core().filter().nnz(); });
  SparsePredictor::bind_common(local);

  py::class_<PolReconstructor>(mod, "PolReconstructor", R"(Pseudo-open-loop reconstruction.

w(t) = s(t) + IM . u_applied(t), u_applied = (1-f) u(t-i) + f u(t-i-1),
i = floor(delay), f = delay - i, u(t-k) the command computed at frame t-k.

Parameters
----------
m : int, WFS values per frame.
delay : float, loop delay in frames, >= 1.
interaction_matrix : array (m, n_act) or None for identity_scale times the identity (n_act = m).
identity_scale : float, non-zero; -1 for a loop whose residual grows with the command.)")
      .def(py::init(&make_pol), py::arg("m"), py::arg("delay"), py::arg("interaction_matrix") = py::none(),
           py::arg("identity_scale") = 1.0f)
      .def("push", &pol_push, py::arg("residual"), py::arg("previous_command"),
           "residual s(t) (m,), previous_command u(t-1) (n_act,): return the POL frame (m,) float32.")
      .def("run", &pol_run, py::arg("residuals"), py::arg("previous_commands"),
           "Rows: s(t) (T, m) and u(t-1) (T, n_act); return POL frames (T, m).")
      .def("reset", py::overload_cast<>(&PolReconstructor::reset), "Zero the command history.")
      .def_property_readonly("m", &PolReconstructor::m)
      .def_property_readonly("n_act", &PolReconstructor::n_act)
      .def_property_readonly("delay", &PolReconstructor::delay, "Loop delay in frames.")
      .def_property_readonly("identity_scale", &PolReconstructor::identity_scale);

  py::class_<LocalBatchProduct>(mod, "LocalBatchProduct",
                                 R"(A local filter (block form) applied to many columns at once, float32:
apply(x, out) writes out[k, b] = sum_{p in N(k), d} values[p, d] x[d, indices[p], b], x (order, m_in, n),
out (m_out, n). For the closed-loop stability analysis (aopredict.stability).)")
      .def(py::init(&make_batch), py::arg("indptr"), py::arg("indices"), py::arg("values"), py::arg("m_in"))
      .def("apply", &batch_apply, py::arg("x"), py::arg("out"))
      .def_property_readonly("m_out", &LocalBatchProduct::m_out)
      .def_property_readonly("m_in", &LocalBatchProduct::m_in)
      .def_property_readonly("order", &LocalBatchProduct::order);

  mod.def("time_predictor", &time_predictor, py::arg("matrix"), py::arg("order"), py::arg("n_frames"),
          "Per-frame timings in microseconds (predict, prepare, full frame, memory floor, hot F_0) "
          "of a C++ Predictor on synthetic frames; for benchmarks.");

  mod.def("time_local_predictor", &time_local_predictor, py::arg("indptr"), py::arg("indices"), py::arg("values"),
          py::arg("m_in"), py::arg("n_frames"),
          "time_predictor for a local filter (block form); memory_floor_us reads its coefficients once.");

  bind_shm(mod);
  bind_isio(mod);
}
