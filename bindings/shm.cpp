// aopredict._core: shared-memory frame streams, the filter channel and segment inspection.
#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cmath>
#include <chrono>
#include <cstring>
#include <string>
#include <vector>

#include "aopredict/filter_channel.hpp"
#include "aopredict/rtc.hpp"
#include "aopredict/shm_stream.hpp"
#include "common.hpp"

namespace aopredict_bind {

namespace {

using aopredict::ElemType;
using aopredict::FilterMatrix;
using aopredict::FrameMeta;
using aopredict::ShmStatus;

ElemType parse_dtype(const std::string& dtype) {
  if (dtype == "float32") return ElemType::float32;
  if (dtype == "float64") return ElemType::float64;
  fail("dtype must be 'float32' or 'float64', got '" + dtype + "'");
}

py::dict meta_dict(const FrameMeta& m) {
  py::dict d;
  d["frame"] = m.frame;
  d["time_ns"] = m.time_ns;
  d["source_ns"] = m.source_ns;
  d["tag"] = m.tag;
  d["aux"] = m.aux;
  d["flags"] = m.flags;
  return d;
}

class PyShmWriter {
 public:
  PyShmWriter(const std::string& loop, const std::string& stream, std::uint32_t n, std::uint32_t slots,
              const std::string& dtype, bool attach)
      : w_(shm_call([&] {
          const ElemType t = parse_dtype(dtype);
          return attach ? aopredict::ShmWriter::attach(loop, stream, n, slots, t)
                        : aopredict::ShmWriter::create(loop, stream, n, slots, t);
        })) {}
  void write(const py::array& frame, std::uint64_t tag, std::uint64_t aux, std::uint64_t source_ns,
             std::uint64_t flags) {
    if (w_.type() == ElemType::float64) {
      const auto a = py::array_t<double, py::array::c_style | py::array::forcecast>::ensure(frame);
      if (!a || a.ndim() != 1 || a.shape(0) != py::ssize_t(w_.n()))
        fail("frame: expected shape (" + std::to_string(w_.n()) + ",), got " + shape_of(frame));
      w_.write(a.data(), std::size_t(a.shape(0)), tag, aux, source_ns, flags);
    } else {
      const auto a = Array::ensure(frame);
      if (!a) fail("frame: not convertible to float32");
      check_vector(a, w_.n(), "frame");
      w_.write(a.data(), std::size_t(a.shape(0)), tag, aux, source_ns, flags);
    }
  }
  aopredict::ShmWriter& core() { return w_; }

 private:
  aopredict::ShmWriter w_;
};

class PyShmReader {
 public:
  PyShmReader(const std::string& loop, const std::string& stream, std::uint32_t expected_n)
      : r_(shm_call([&] { return aopredict::ShmReader::open(loop, stream, expected_n); })) {}
  bool intact() { return r_.intact(); }

  // (frame number, copy of the frame); (0, None) before the first frame.
  py::tuple read_latest() {
    FrameMeta m;
    py::array out = latest(&m);
    if (m.frame == 0) return py::make_tuple(0, py::none());
    return py::make_tuple(m.frame, out);
  }
  py::object read_latest_meta() {
    FrameMeta m;
    py::array out = latest(&m);
    if (m.frame == 0) return py::none();
    return py::make_tuple(out, meta_dict(m));
  }
  // Frames first..last still in the ring, from the oldest available; stops at
  // the first frame that is missing.
  py::tuple read_range(std::uint64_t first, std::uint64_t last) {
    const std::uint64_t c = r_.frame_counter();
    if (last > c) last = c;
    if (c >= r_.slots() && first + r_.slots() <= c) first = c - r_.slots() + 1;
    if (first == 0) first = 1;
    const std::uint64_t want = last >= first ? last - first + 1 : 0;
    py::array frames = empty(py::ssize_t(want));
    py::array_t<std::uint64_t> meta({py::ssize_t(want), py::ssize_t(6)});
    auto* md = meta.mutable_data();
    char* fd = static_cast<char*>(frames.mutable_data());
    const std::size_t row = std::size_t(r_.n()) * aopredict::elem_size(std::uint32_t(r_.type()));
    std::uint64_t got = 0;
    ShmStatus status = ShmStatus::ok;
    {
      py::gil_scoped_release nogil;
      for (std::uint64_t k = first; k <= last && got < want; ++k) {
        FrameMeta m;
        ShmStatus s = r_.type() == ElemType::float64
                          ? r_.read_frame(k, reinterpret_cast<double*>(fd + got * row), r_.n(), &m)
                          : r_.read_frame(k, reinterpret_cast<float*>(fd + got * row), r_.n(), &m);
        if (s == ShmStatus::overwritten && got == 0) continue;  // lapped while reading: try the next one
        if (s == ShmStatus::corrupt) {
          status = s;
          break;
        }
        if (s != ShmStatus::ok) break;
        std::uint64_t* r = md + got * 6;
        r[0] = m.frame, r[1] = m.time_ns, r[2] = m.source_ns, r[3] = m.tag, r[4] = m.aux, r[5] = m.flags;
        ++got;
      }
    }
    if (status == ShmStatus::corrupt) throw std::runtime_error("read_range: /" + r_.name() + ": header changed");
    const py::slice head(0, py::ssize_t(got), 1);
    return py::make_tuple(frames[head], meta[head]);
  }
  // New frame counter, or None on timeout.
  py::object wait_next(std::uint64_t after, double timeout_s, const std::string& mode) {
    aopredict::WaitMode m;
    if (mode == "spin") m = aopredict::WaitMode::spin;
    else if (mode == "futex") m = aopredict::WaitMode::futex;
    else fail("mode must be 'spin' or 'futex', got '" + mode + "'");
    std::uint64_t c = 0;
    ShmStatus s;
    {
      py::gil_scoped_release nogil;
      s = r_.wait_next(after, std::chrono::nanoseconds(std::int64_t(timeout_s * 1e9)), &c, m);
    }
    if (s == ShmStatus::corrupt) throw std::runtime_error("wait_next: /" + r_.name() + ": header changed");
    if (s != ShmStatus::ok) return py::none();
    return py::int_(c);
  }
  aopredict::ShmReader& core() { return r_; }

 private:
  py::array empty(py::ssize_t rows) const {
    const py::ssize_t n = r_.n();
    if (r_.type() == ElemType::float64) return rows < 0 ? py::array_t<double>(n) : py::array_t<double>({rows, n});
    return rows < 0 ? py::array_t<float>(n) : py::array_t<float>({rows, n});
  }
  py::array latest(FrameMeta* m) {
    py::array out = empty(-1);
    ShmStatus s;
    void* p = out.mutable_data();
    {
      py::gil_scoped_release nogil;
      s = r_.type() == ElemType::float64 ? r_.read_latest(static_cast<double*>(p), r_.n(), m)
                                         : r_.read_latest(static_cast<float*>(p), r_.n(), m);
    }
    if (s == ShmStatus::no_frame) m->frame = 0;
    else if (s != ShmStatus::ok) throw std::runtime_error(std::string("read_latest: ") + aopredict::to_string(s));
    return out;
  }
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
  std::uint64_t publish(const Array& matrix, double lag, double pol_delay) {
    check_matrix(matrix, m_out_, cols_, "matrix");
    try {
      return p_.publish(matrix.data(), std::size_t(matrix.size()), lag, pol_delay);
    } catch (const std::invalid_argument& e) {
      fail(e.what());
    }
  }
  aopredict::FilterPublisher& core() { return p_; }

 private:
  aopredict::FilterPublisher p_;
  int m_out_, cols_;
};

class PyFilterConsumer {
 public:
  PyFilterConsumer(const std::string& loop, int m_out, int m_in, int order, double lag, double pol_delay,
                   double noise_gain_max, double dc_gain_max, bool adopt_existing)
      : c_(shm_call([&] {
          aopredict::FilterChecks checks;
          checks.lag = lag, checks.pol_delay = pol_delay;
          checks.noise_gain_max = noise_gain_max, checks.dc_gain_max = dc_gain_max;
          return aopredict::FilterConsumer::open(loop, m_out, m_in, order, checks, adopt_existing);
        })),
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

// Header of any aopredict segment, read-only, for `aopredict shm ls/show`.
py::dict inspect_segment(const std::string& name) {
  if (name.rfind("aopredict.", 0) != 0 || name.find('/') != std::string::npos)
    fail("not an aopredict segment name: '" + name + "'");
  // Read with pread into private snapshots (no mapping: another process may
  // truncate or rewrite the segment meanwhile; O_NONBLOCK: it may be a FIFO).
  const int fd = ::shm_open(("/" + name).c_str(), O_RDONLY | O_NONBLOCK | O_CLOEXEC, 0);
  if (fd < 0) fail("cannot open /" + name + ": " + std::strerror(errno));
  struct stat st {};
  if (fstat(fd, &st) != 0) {
    ::close(fd);
    fail("cannot stat /" + name);
  }
  py::dict d;
  d["name"] = name;
  d["size"] = std::uint64_t(st.st_size);
  d["mode"] = unsigned(st.st_mode & 07777);
  d["uid"] = unsigned(st.st_uid);
  d["kind"] = "unknown";
  d["valid"] = false;
  d["error"] = "segment too small for a header";
  alignas(64) unsigned char head[sizeof(aopredict::FilterHeader)] = {};
  const ssize_t got = S_ISREG(st.st_mode) ? pread(fd, head, sizeof head, 0) : -1;
  const auto size = std::uint64_t(st.st_size);
  if (!S_ISREG(st.st_mode)) d["error"] = "not a regular file";
  std::uint64_t magic = 0;
  if (got >= 8) std::memcpy(&magic, head, 8);
  if (got >= ssize_t(sizeof(aopredict::ShmHeader)) && magic == aopredict::kShmMagic) {
    aopredict::ShmHeader h;
    std::memcpy(static_cast<void*>(&h), head, sizeof h);
    d["kind"] = "stream";
    d["error"] = aopredict::validate_header(h, size);
    d["version"] = h.version, d["header_size"] = h.header_size, d["elem_type"] = h.elem_type;
    d["dtype"] = aopredict::elem_name(h.elem_type);
    d["n"] = h.n, d["slots"] = h.slots, d["writer_pid"] = h.writer_pid;
    d["slot_stride"] = h.slot_stride, d["payload_offset"] = h.payload_offset, d["total_size"] = h.total_size;
    d["frame_counter"] = h.frame_counter.load(std::memory_order_relaxed);
  } else if (got >= ssize_t(sizeof(aopredict::FilterHeader)) && magic == aopredict::kFilterMagic) {
    aopredict::FilterHeader h;
    std::memcpy(static_cast<void*>(&h), head, sizeof h);
    d["kind"] = "filter";
    d["error"] = aopredict::validate_filter_header(h, size);
    d["version"] = h.version, d["header_size"] = h.header_size, d["elem_type"] = h.elem_type;
    d["dtype"] = aopredict::elem_name(h.elem_type);
    d["m_out"] = h.m_out, d["m_in"] = h.m_in, d["order"] = h.order, d["capacity"] = h.capacity;
    d["writer_pid"] = h.writer_pid, d["slot_stride"] = h.slot_stride, d["payload_offset"] = h.payload_offset;
    d["total_size"] = h.total_size;
    const std::uint64_t p = h.published.load(std::memory_order_relaxed);
    d["generation"] = p >> 1, d["active_slot"] = unsigned(p & 1u);
    d["loop"] = std::string(h.loop, strnlen(h.loop, sizeof h.loop));
    // What the published filter was trained for: the slot header at an offset
    // from the validated snapshot (not seqlock-checked: for display).
    aopredict::FilterSlot slot;
    if (d["error"].cast<std::string>().empty() && (p >> 1) != 0 &&
        pread(fd, static_cast<void*>(&slot), sizeof slot, off_t(h.payload_offset + (p & 1u) * h.slot_stride)) ==
            ssize_t(sizeof slot))
      d["lag"] = slot.lag, d["pol_delay"] = slot.pol_delay;
  } else if (magic == aopredict::kShmMagic || magic == aopredict::kFilterMagic) {
    d["kind"] = magic == aopredict::kShmMagic ? "stream" : "filter";  // the error stays "too small"
  } else if (got >= 8) {
    d["error"] = "bad magic (not an aopredict segment, or still being created)";
  }
  ::close(fd);
  d["valid"] = d["error"].cast<std::string>().empty();
  return d;
}

}  // namespace

void bind_shm(py::module_& mod) {
  py::class_<PyShmWriter>(mod, "ShmWriter", R"(Writer of the POSIX shm frame stream aopredict.<loop>.<stream>.

Creates the segment (exclusive, mode 0600) with `slots` ring slots of `n`
values of `dtype` ("float32" or "float64"); ValueError if it exists or a
parameter is invalid. attach=True re-attaches to an existing segment of this
shape whose writer is dead (frames continue), or creates it when missing.
The segment stays until shm_unlink(loop, stream).)")
      .def(py::init<const std::string&, const std::string&, std::uint32_t, std::uint32_t, const std::string&, bool>(),
           py::arg("loop"), py::arg("stream"), py::arg("n"), py::arg("slots"), py::arg("dtype") = "float32",
           py::arg("attach") = false)
      .def("write", &PyShmWriter::write, py::arg("frame"), py::arg("tag") = 0, py::arg("aux") = 0,
           py::arg("source_ns") = 0, py::arg("flags") = 0,
           "Publish frame (n,) as the next frame, stamped with the monotonic clock; flags: FRAME_FLAGS bits.")
      .def_property_readonly("n", [](PyShmWriter& w) { return w.core().n(); })
      .def_property_readonly("slots", [](PyShmWriter& w) { return w.core().slots(); })
      .def_property_readonly("dtype", [](PyShmWriter& w) { return aopredict::elem_name(std::uint32_t(w.core().type())); })
      .def_property_readonly("frame_counter", [](PyShmWriter& w) { return w.core().frame_counter(); })
      .def_property_readonly("name", [](PyShmWriter& w) { return w.core().name(); });

  py::class_<PyShmReader>(mod, "ShmReader", R"(Reader of the shm frame stream aopredict.<loop>.<stream>.

Maps read-only. Every header field is validated once at open and kept
privately; a bad magic, version, header size, element type, shape or size, a
segment not owned by this uid or with a mode wider than configured, raises
ValueError with the reason. n > 0 also requires that many values per frame.
A header changed after open makes reads raise RuntimeError (see `intact`).)")
      .def(py::init<const std::string&, const std::string&, std::uint32_t>(), py::arg("loop"), py::arg("stream"),
           py::arg("n") = 0)
      .def("read_latest", &PyShmReader::read_latest,
           "(frame number, ndarray (n,)) of the newest frame, (0, None) before the first.")
      .def("read_latest_meta", &PyShmReader::read_latest_meta,
           "(ndarray (n,), meta dict: frame, time_ns, source_ns, tag, aux, flags) of the newest frame, or None.")
      .def("read_range", &PyShmReader::read_range, py::arg("first"), py::arg("last"),
           "(frames (k, n), meta (k, 6) uint64: frame, time_ns, source_ns, tag, aux, flags) for frames "
           "first..last still in the ring, from the oldest available.")
      .def_property_readonly("intact", &PyShmReader::intact,
                             "False once the header changed after open (the stream must be re-opened).")
      .def("wait_next", &PyShmReader::wait_next, py::arg("after"), py::arg("timeout_s"), py::arg("mode") = "spin",
           "Wait until the frame counter exceeds `after` ('spin' or 'futex'); the new counter, or None on timeout.")
      .def_property_readonly("n", [](PyShmReader& r) { return r.core().n(); })
      .def_property_readonly("slots", [](PyShmReader& r) { return r.core().slots(); })
      .def_property_readonly("dtype", [](PyShmReader& r) { return aopredict::elem_name(std::uint32_t(r.core().type())); })
      .def_property_readonly("frame_counter", [](PyShmReader& r) { return r.core().frame_counter(); })
      .def_property_readonly("writer_pid", [](PyShmReader& r) { return r.core().writer_pid(); })
      .def_property_readonly("name", [](PyShmReader& r) { return r.core().name(); });

  mod.def(
      "shm_unlink",
      [](const std::string& loop, const std::string& stream) {
        return shm_call([&] { return aopredict::shm_unlink(loop, stream); });
      },
      py::arg("loop"), py::arg("stream"), "Remove segment aopredict.<loop>.<stream>; True if it existed.");
  mod.def("shm_inspect", &inspect_segment, py::arg("name"),
          "Header of segment `name` (aopredict.<loop>.<stream>) as a dict: kind ('stream', 'filter' or "
          "'unknown'), valid, error (why not valid), mode, uid and every header field. Read-only.");
  py::tuple status_fields(std::size_t(aopredict::kStatusFields));
  for (int i = 0; i < aopredict::kStatusFields; ++i) status_fields[std::size_t(i)] = aopredict::kStatusFieldNames[i];
  mod.attr("STATUS_FIELDS") = status_fields;  // the daemon's status stream values, in order
  py::dict flags;
  flags["replaced"] = std::uint64_t(aopredict::frame_replaced);
  flags["gap"] = std::uint64_t(aopredict::frame_gap);
  flags["swap"] = std::uint64_t(aopredict::frame_swap);
  flags["clipped"] = std::uint64_t(aopredict::frame_clipped);
  flags["reset"] = std::uint64_t(aopredict::frame_reset);
  flags["stale"] = std::uint64_t(aopredict::frame_stale);
  flags["unacked"] = std::uint64_t(aopredict::frame_unacked);
  flags["saturated"] = std::uint64_t(aopredict::frame_saturated);
  flags["fallback"] = std::uint64_t(aopredict::frame_fallback);
  mod.attr("FRAME_FLAGS") = flags;  // the validity word's bits (docs/rtc.md)
  mod.attr("FRAME_INVALID") = std::uint64_t(aopredict::kFrameInvalid);
  mod.def("ack_word", &aopredict::ack_word, py::arg("newer_tag"), py::arg("older_tag"),
          "A WFS frame's DM acknowledgement (its aux, read with dm_ack): the low 32 bits of the dm tag of the "
          "command held for u(t-i), and in the high 32 bits that of u(t-i-1); 0 names the DM's zero.");
  mod.def("set_shm_group", &aopredict::set_shm_group, py::arg("gid"),
          "Segments created from now on get mode 0660 and group gid (-1: 0600), and open accepts no wider.");
  mod.def("shm_mode", &aopredict::shm_mode, "Mode of created segments, and the widest accepted at open.");
  mod.def("monotonic_ns", &aopredict::monotonic_ns, "CLOCK_MONOTONIC in ns, the clock of the frame timestamps.");
  mod.def("process_alive", &aopredict::process_alive, py::arg("pid"), "True if process `pid` exists.");

  py::class_<PyFilterPublisher>(mod, "FilterPublisher", R"(Trainer side of the two-slot filter channel aopredict.<loop>.filter.

Creates the segment (0600; ValueError if it exists), or re-attaches with
attach=True (ValueError while another publisher holds it). publish(matrix,
lag, pol_delay) writes the slot that is not published, with its CRC-32 and
what it was trained for, then publishes (slot, generation) atomically;
returns the generation.)")
      .def(py::init<const std::string&, int, int, int, bool>(), py::arg("loop"), py::arg("m_out"), py::arg("m_in"),
           py::arg("order"), py::arg("attach") = false)
      .def("publish", &PyFilterPublisher::publish, py::arg("matrix"), py::arg("lag"), py::arg("pol_delay"),
           "Publish matrix (m_out, order*m_in), trained for `lag` frames ahead on POL of `pol_delay`; returns "
           "its generation.")
      .def_property_readonly("generation", [](PyFilterPublisher& p) { return p.core().generation(); })
      .def_property_readonly("name", [](PyFilterPublisher& p) { return p.core().name(); });

  py::class_<PyFilterConsumer>(mod, "FilterConsumer", R"(Daemon side of the filter channel aopredict.<loop>.filter.

Opens read-only and validates the segment (ValueError on a bad header, other
dims or loop). poll() returns (generation, matrix) for a new filter that
passed every check (consistent copy, generation, count, CRC, finite values,
lag and pol_delay when given, noise and DC gain limits), else None; a failed
check is counted in rejects and that generation is skipped. adopt=False
skips the generation published at open.)")
      .def(py::init<const std::string&, int, int, int, double, double, double, double, bool>(), py::arg("loop"),
           py::arg("m_out"), py::arg("m_in"), py::arg("order"), py::arg("lag") = std::nan(""),
           py::arg("pol_delay") = std::nan(""), py::arg("noise_gain_max") = INFINITY,
           py::arg("dc_gain_max") = INFINITY, py::arg("adopt") = true)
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

}  // namespace aopredict_bind
