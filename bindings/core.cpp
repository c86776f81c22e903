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

#include "aopredict/filter_channel.hpp"
#include "aopredict/pol.hpp"
#include "aopredict/predictor.hpp"
#include "aopredict/shm_stream.hpp"
#include "aopredict/timing.hpp"

namespace py = pybind11;
using aopredict::FilterMatrix;
using aopredict::PolReconstructor;
using aopredict::Predictor;
using aopredict::Status;

namespace {

using Array = py::array_t<float, py::array::c_style | py::array::forcecast>;

[[noreturn]] void fail(const std::string& msg) { throw py::value_error(msg); }

std::string shape_of(const py::array& a) {
  std::string s = "(";
  for (py::ssize_t i = 0; i < a.ndim(); ++i) s += (i ? ", " : "") + std::to_string(a.shape(i));
  return s + (a.ndim() == 1 ? ",)" : ")");
}

void check_vector(const Array& a, py::ssize_t n, const char* what) {
  if (a.ndim() != 1 || a.shape(0) != n)
    fail(std::string(what) + ": expected shape (" + std::to_string(n) + ",), got " + shape_of(a));
}

void check_matrix(const Array& a, py::ssize_t rows, py::ssize_t cols, const char* what) {
  if (a.ndim() != 2 || (rows >= 0 && a.shape(0) != rows) || a.shape(1) != cols)
    fail(std::string(what) + ": expected shape (" + (rows >= 0 ? std::to_string(rows) : std::string("T")) + ", " +
         std::to_string(cols) + "), got " + shape_of(a));
}

FilterMatrix make_filter(const Array& matrix, int order) {
  if (matrix.ndim() != 2) fail("matrix: expected a 2-D array (m_out, order*m_in), got " + shape_of(matrix));
  if (order < 1) fail("order must be >= 1, got " + std::to_string(order));
  const auto rows = matrix.shape(0), cols = matrix.shape(1);
  if (cols % order != 0)
    fail("matrix: column count " + std::to_string(cols) + " is not a multiple of order " + std::to_string(order));
  return FilterMatrix(matrix.data(), int(rows), int(cols / order), order);
}

// Predictor plus a staging buffer for [frame; inputs].
class PyPredictor {
 public:
  PyPredictor(const Array& matrix, int order) : p_(make_filter(matrix, order)), stage_(p_.m_in()) {}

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
    const int mo = p_.m_out(), p = extra();
    check_matrix(telemetry, -1, mo, "telemetry");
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
        std::copy_n(tel + t * mo, mo, stage_.data());
        if (p) std::copy_n(in + t * p, p, stage_.data() + mo);
        p_.push(stage_.data(), stage_.size(), o + t * mo, std::size_t(mo));
      }
    }
    return out;
  }

  void swap_filter(const Array& matrix) {
    FilterMatrix f = make_filter(matrix, p_.order());
    if (p_.swap_filter(f) != Status::ok)
      fail("swap_filter: expected shape (" + std::to_string(p_.m_out()) + ", " +
           std::to_string(p_.order() * p_.m_in()) + "), got " + shape_of(matrix));
  }

  py::array_t<float> last_prediction() const {
    py::array_t<float> out(p_.m_out());
    std::memcpy(out.mutable_data(), p_.last_prediction(), sizeof(float) * p_.m_out());
    return out;
  }

  py::array_t<float> matrix() const {
    // Row-major copy (m_out, order*m_in).
    const auto& f = p_.filter();
    py::array_t<float> out({py::ssize_t(f.m_out()), py::ssize_t(f.cols())});
    f.copy_to(out.mutable_data());
    return out;
  }

  Predictor& core() { return p_; }

 private:
  int extra() const { return p_.m_in() - p_.m_out(); }

  void check_inputs_given(const std::optional<Array>& inputs) const {
    if (extra() > 0 && !inputs)
      fail("inputs: this filter takes " + std::to_string(extra()) + " extra inputs per frame, got None");
    if (extra() == 0 && inputs) fail("inputs: this filter takes no extra inputs (m_in == m_out), got an array");
  }

  void stage(const Array& frame, const std::optional<Array>& inputs) {
    check_vector(frame, p_.m_out(), "frame");
    check_inputs_given(inputs);
    if (inputs) check_vector(*inputs, extra(), "inputs");
    std::copy_n(frame.data(), p_.m_out(), stage_.data());
    if (inputs) std::copy_n(inputs->data(), extra(), stage_.data() + p_.m_out());
  }

  Predictor p_;
  std::vector<float> stage_;
};

PolReconstructor make_pol(int m, double delay, const std::optional<Array>& im) {
  if (!im) return PolReconstructor(m, delay);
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

py::dict time_predictor(const Array& matrix, int order, int n_frames) {
  if (n_frames < 1) fail("n_frames must be >= 1");
  Predictor p(make_filter(matrix, order));
  aopredict::PredictorTimes r;
  {
    py::gil_scoped_release nogil;
    r = aopredict::time_predictor(p, n_frames);
  }
  py::dict d;
  d["predict_us"] = py::array(py::cast(r.predict_us));
  d["prepare_us"] = py::array(py::cast(r.prepare_us));
  d["frame_us"] = py::array(py::cast(r.frame_us));
  d["memory_floor_us"] = py::array(py::cast(r.memory_floor_us));
  d["hot_f0_us"] = py::array(py::cast(r.hot_f0_us));
  return d;
}

// Shared-memory stream wrappers: ShmError becomes ValueError at open/create.
template <class F>
auto shm_call(F&& f) {
  try {
    return f();
  } catch (const aopredict::ShmError& e) {
    fail(e.what());
  }
}

class PyShmWriter {
 public:
  PyShmWriter(const std::string& loop, const std::string& stream, std::uint32_t n, std::uint32_t slots)
      : w_(shm_call([&] { return aopredict::ShmWriter::create(loop, stream, n, slots); })) {}
  void write(const Array& frame) {
    check_vector(frame, w_.n(), "frame");
    w_.write(frame.data(), std::size_t(frame.shape(0)));
  }
  aopredict::ShmWriter& core() { return w_; }

 private:
  aopredict::ShmWriter w_;
};

class PyShmReader {
 public:
  PyShmReader(const std::string& loop, const std::string& stream, std::uint32_t expected_n)
      : r_(shm_call([&] { return aopredict::ShmReader::open(loop, stream, expected_n); })) {}
  // (frame number, copy of the frame); (0, None) before the first frame.
  py::tuple read_latest() {
    py::array_t<float> out(py::ssize_t(r_.n()));
    std::uint64_t frame = 0;
    aopredict::ShmStatus s;
    {
      py::gil_scoped_release nogil;
      s = r_.read_latest(out.mutable_data(), r_.n(), &frame);
    }
    if (s == aopredict::ShmStatus::no_frame) return py::make_tuple(0, py::none());
    if (s != aopredict::ShmStatus::ok)
      throw std::runtime_error(std::string("read_latest: ") + aopredict::to_string(s));
    return py::make_tuple(frame, out);
  }
  // New frame counter, or None on timeout.
  py::object wait_next(std::uint64_t after, double timeout_s, const std::string& mode) {
    aopredict::WaitMode m;
    if (mode == "spin") m = aopredict::WaitMode::spin;
    else if (mode == "futex") m = aopredict::WaitMode::futex;
    else fail("mode must be 'spin' or 'futex', got '" + mode + "'");
    std::uint64_t c = 0;
    aopredict::ShmStatus s;
    {
      py::gil_scoped_release nogil;
      s = r_.wait_next(after, std::chrono::nanoseconds(std::int64_t(timeout_s * 1e9)), &c, m);
    }
    if (s != aopredict::ShmStatus::ok) return py::none();
    return py::int_(c);
  }
  aopredict::ShmReader& core() { return r_; }

 private:
  aopredict::ShmReader r_;
};

class PyFilterPublisher {
 public:
  PyFilterPublisher(const std::string& loop, int m_out, int m_in, int order, bool attach)
      : p_(shm_call([&] {
          return attach ? aopredict::FilterPublisher::open(loop, m_out, m_in, order)
                        : aopredict::FilterPublisher::create(loop, m_out, m_in, order);
        })),
        m_out_(m_out), cols_(m_in * order) {}
  std::uint64_t publish(const Array& matrix) {
    check_matrix(matrix, m_out_, cols_, "matrix");
    return p_.publish(matrix.data(), std::size_t(matrix.size()));
  }
  aopredict::FilterPublisher& core() { return p_; }

 private:
  aopredict::FilterPublisher p_;
  int m_out_, cols_;
};

class PyFilterConsumer {
 public:
  PyFilterConsumer(const std::string& loop, int m_out, int m_in, int order)
      : c_(shm_call([&] { return aopredict::FilterConsumer::open(loop, m_out, m_in, order); })),
        staging_(std::vector<float>(std::size_t(m_out) * m_in * order, 0.f).data(), m_out, m_in, order) {}
  // (generation, matrix (m_out, order*m_in)) for a new verified filter, else None.
  py::object poll() {
    std::uint64_t gen = 0;
    aopredict::FilterStatus s;
    {
      py::gil_scoped_release nogil;
      s = c_.poll(staging_, &gen);
    }
    last_ = s;
    if (s != aopredict::FilterStatus::ok) return py::none();
    py::array_t<float> out({py::ssize_t(staging_.m_out()), py::ssize_t(staging_.cols())});
    staging_.copy_to(out.mutable_data());
    return py::make_tuple(gen, out);
  }
  aopredict::FilterConsumer& core() { return c_; }
  const char* last_status() const { return aopredict::to_string(last_); }

 private:
  aopredict::FilterConsumer c_;
  FilterMatrix staging_;
  aopredict::FilterStatus last_ = aopredict::FilterStatus::no_update;
};

}  // namespace

PYBIND11_MODULE(_core, mod) {
  mod.doc() = "aopredict real-time core (C++): predictor and pseudo-open-loop reconstructor.";
  // std::invalid_argument from the constructors becomes ValueError (pybind11 default).

  py::class_<PyPredictor>(mod, "Predictor", R"(Linear auto-regressive predictor, float32, no allocation per frame.

Prediction w_hat(t+lag) = F . h(t) with h(t) = [w(t); w(t-1); ...; w(t-order+1)]
(newest first). A frame w(t) is the m_out predicted values followed by
p = m_in - m_out extra inputs. Until `order` frames were pushed the output is
the newest frame (integrator). A frame with NaN/Inf enters the history as the
previous frame and the last prediction is returned.

Parameters
----------
matrix : array (m_out, order*m_in); column j*m_in + i is input i at delay j frames.
order : int, number of frames in the history.)")
      .def(py::init<const Array&, int>(), py::arg("matrix"), py::arg("order"))
      .def("push", &PyPredictor::push, py::arg("frame"), py::arg("inputs") = py::none(),
           "Enter frame (m_out,) [+ inputs (p,)], return the prediction (m_out,) float32; = predict + prepare.")
      .def("predict", &PyPredictor::predict, py::arg("frame"), py::arg("inputs") = py::none(),
           "Critical path only: enter the frame, return the prediction; call prepare() afterwards.")
      .def("prepare", [](PyPredictor& p) { p.core().prepare(); },
           "Compute the partial sum for the next frame (off the critical path).")
      .def("run", &PyPredictor::run, py::arg("telemetry"), py::arg("inputs") = py::none(),
           "Push every row of telemetry (T, m_out) [+ inputs (T, p)] in C++, GIL released; return (T, m_out).")
      .def("swap_filter", &PyPredictor::swap_filter, py::arg("matrix"),
           "Replace the filter by one of the same shape; used from the next frame on.")
      .def("reset", [](PyPredictor& p) { p.core().reset(); }, "Clear the history and the counters.")
      .def_property_readonly("m_in", [](PyPredictor& p) { return p.core().m_in(); })
      .def_property_readonly("m_out", [](PyPredictor& p) { return p.core().m_out(); })
      .def_property_readonly("order", [](PyPredictor& p) { return p.core().order(); })
      .def_property_readonly("frames", [](PyPredictor& p) { return p.core().frames(); }, "Frames pushed since reset.")
      .def_property_readonly("bad_frames", [](PyPredictor& p) { return p.core().bad_frames(); },
                             "Frames with NaN/Inf since reset.")
      .def_property_readonly("ready", [](PyPredictor& p) { return p.core().ready(); },
                             "True once `order` frames were pushed: output is F . h.")
      .def_property_readonly("last_prediction", &PyPredictor::last_prediction)
      .def_property_readonly("matrix", &PyPredictor::matrix, "Copy of the filter in use, (m_out, order*m_in).");

  py::class_<PolReconstructor>(mod, "PolReconstructor", R"(Pseudo-open-loop reconstruction.

w(t) = s(t) + IM . u_applied(t), u_applied = (1-f) u(t-i) + f u(t-i-1),
i = floor(delay), f = delay - i, u(t-k) the command computed at frame t-k.

Parameters
----------
m : int, WFS values per frame.
delay : float, loop delay in frames, >= 1.
interaction_matrix : array (m, n_act) or None for the identity (n_act = m).)")
      .def(py::init(&make_pol), py::arg("m"), py::arg("delay"), py::arg("interaction_matrix") = py::none())
      .def("push", &pol_push, py::arg("residual"), py::arg("previous_command"),
           "residual s(t) (m,), previous_command u(t-1) (n_act,): return the POL frame (m,) float32.")
      .def("run", &pol_run, py::arg("residuals"), py::arg("previous_commands"),
           "Rows: s(t) (T, m) and u(t-1) (T, n_act); return POL frames (T, m).")
      .def("reset", &PolReconstructor::reset, "Zero the command history.")
      .def_property_readonly("m", &PolReconstructor::m)
      .def_property_readonly("n_act", &PolReconstructor::n_act)
      .def_property_readonly("delay", &PolReconstructor::delay, "Loop delay in frames.");

  mod.def("time_predictor", &time_predictor, py::arg("matrix"), py::arg("order"), py::arg("n_frames"),
          "Per-frame timings in microseconds (predict, prepare, full frame, memory floor, hot F_0) "
          "of a C++ Predictor on synthetic frames; for benchmarks.");

  py::class_<PyShmWriter>(mod, "ShmWriter", R"(Writer of the POSIX shm frame stream aopredict.<loop>.<stream>.

Creates the segment (exclusive, mode 0600) with `slots` ring slots of `n`
float32 values; ValueError if it exists or a parameter is invalid. The
segment stays until shm_unlink(loop, stream).)")
      .def(py::init<const std::string&, const std::string&, std::uint32_t, std::uint32_t>(), py::arg("loop"),
           py::arg("stream"), py::arg("n"), py::arg("slots"))
      .def("write", &PyShmWriter::write, py::arg("frame"), "Publish frame (n,) as the next frame.")
      .def_property_readonly("n", [](PyShmWriter& w) { return w.core().n(); })
      .def_property_readonly("slots", [](PyShmWriter& w) { return w.core().slots(); })
      .def_property_readonly("frame_counter", [](PyShmWriter& w) { return w.core().frame_counter(); })
      .def_property_readonly("name", [](PyShmWriter& w) { return w.core().name(); });

  py::class_<PyShmReader>(mod, "ShmReader", R"(Reader of the shm frame stream aopredict.<loop>.<stream>.

Every header field is validated at open; a bad magic, version, header size,
element type, shape or size raises ValueError with the reason. n > 0 also
requires that many values per frame.)")
      .def(py::init<const std::string&, const std::string&, std::uint32_t>(), py::arg("loop"), py::arg("stream"),
           py::arg("n") = 0)
      .def("read_latest", &PyShmReader::read_latest,
           "(frame_counter, ndarray (n,) float32) of the newest frame, (0, None) before the first.")
      .def("wait_next", &PyShmReader::wait_next, py::arg("after"), py::arg("timeout_s"), py::arg("mode") = "spin",
           "Wait until the frame counter exceeds `after` ('spin' or 'futex'); the new counter, or None on timeout.")
      .def_property_readonly("n", [](PyShmReader& r) { return r.core().n(); })
      .def_property_readonly("slots", [](PyShmReader& r) { return r.core().slots(); })
      .def_property_readonly("frame_counter", [](PyShmReader& r) { return r.core().frame_counter(); })
      .def_property_readonly("writer_pid", [](PyShmReader& r) { return r.core().writer_pid(); })
      .def_property_readonly("name", [](PyShmReader& r) { return r.core().name(); });

  mod.def(
      "shm_unlink",
      [](const std::string& loop, const std::string& stream) {
        return shm_call([&] { return aopredict::shm_unlink(loop, stream); });
      },
      py::arg("loop"), py::arg("stream"), "Remove segment aopredict.<loop>.<stream>; True if it existed.");

  py::class_<PyFilterPublisher>(mod, "FilterPublisher", R"(Trainer side of the two-slot filter channel aopredict.<loop>.filter.

Creates the segment (0600; ValueError if it exists), or re-attaches with
attach=True. publish(matrix) writes the slot that is not published, with its
CRC-32, then publishes (slot, generation) atomically; returns the generation.)")
      .def(py::init<const std::string&, int, int, int, bool>(), py::arg("loop"), py::arg("m_out"), py::arg("m_in"),
           py::arg("order"), py::arg("attach") = false)
      .def("publish", &PyFilterPublisher::publish, py::arg("matrix"),
           "Publish matrix (m_out, order*m_in); returns its generation.")
      .def_property_readonly("generation", [](PyFilterPublisher& p) { return p.core().generation(); })
      .def_property_readonly("name", [](PyFilterPublisher& p) { return p.core().name(); });

  py::class_<PyFilterConsumer>(mod, "FilterConsumer", R"(Daemon side of the filter channel aopredict.<loop>.filter.

Opens and validates the segment (ValueError on a bad header or other dims).
poll() returns (generation, matrix) for a new filter that passed every check
(consistent copy, generation, count, CRC, finite values), else None; a failed
check is counted in rejects and that generation is skipped.)")
      .def(py::init<const std::string&, int, int, int>(), py::arg("loop"), py::arg("m_out"), py::arg("m_in"),
           py::arg("order"))
      .def("poll", &PyFilterConsumer::poll)
      .def_property_readonly("rejects", [](PyFilterConsumer& c) { return c.core().rejects(); })
      .def_property_readonly("accepted", [](PyFilterConsumer& c) { return c.core().accepted(); })
      .def_property_readonly("last_reject", [](PyFilterConsumer& c) { return std::string(c.core().last_reject()); })
      .def_property_readonly("last_status", [](PyFilterConsumer& c) { return std::string(c.last_status()); })
      .def_property_readonly("generation", [](PyFilterConsumer& c) { return c.core().published_generation(); })
      .def_property_readonly("name", [](PyFilterConsumer& c) { return c.core().name(); });

  mod.def(
      "filter_channel_unlink",
      [](const std::string& loop) { return shm_call([&] { return aopredict::filter_channel_unlink(loop); }); },
      py::arg("loop"), "Remove aopredict.<loop>.filter; True if it existed.");
  mod.def(
      "crc32",
      [](py::bytes b) {
        const std::string s = b;
        return aopredict::crc32_ieee(s.data(), s.size());
      },
      py::arg("data"), "CRC-32 (IEEE) of bytes, as stored in the filter channel.");
}
