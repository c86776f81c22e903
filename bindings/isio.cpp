// aopredict._core: ImageStreamIO streams (aopredict/isio.hpp), for tests, tools and plants.
#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <chrono>
#include <cstring>
#include <optional>
#include <string>
#include <vector>

#include "aopredict/isio.hpp"
#include <pybind11/stl.h>

#include "common.hpp"

namespace aopredict_bind {

namespace {

namespace isio = aopredict::isio;

py::dict layout_dict(const isio::Layout& l) {
  py::dict d;
  d["name"] = l.name;
  d["naxis"] = l.naxis;
  d["size"] = py::make_tuple(l.size[0], l.size[1], l.size[2]);
  d["nelement"] = l.nelement;
  d["datatype"] = l.datatype;
  d["dtype"] = isio::datatype_name(l.datatype);
  d["imagetype"] = l.imagetype;
  d["data_bytes"] = l.data_bytes;
  d["nsem"] = l.nsem;
  d["nkw"] = l.nkw;
  d["nproctrace"] = l.nproctrace;
  d["cb_size"] = l.cb_size;
  d["inode"] = l.inode;
  d["creator_pid"] = l.creator_pid;
  py::dict o;
  o["data"] = l.data, o["kw"] = l.kw, o["semfile"] = l.semfile, o["semlog"] = l.semlog;
  o["semReadPID"] = l.sem_read_pid, o["semWritePID"] = l.sem_write_pid, o["semctrl"] = l.semctrl;
  o["semstatus"] = l.semstatus, o["streamproctrace"] = l.proctrace, o["memsize"] = l.total;
  d["offsets"] = o;
  return d;
}

aopredict::FileOwnerPolicy policy_of(const std::vector<long>& owners, const std::vector<long>& groups,
                                     bool world_writable) {
  aopredict::FileOwnerPolicy p;
  for (long u : owners) p.owners.push_back(uid_t(u));
  for (long g : groups) p.groups.push_back(gid_t(g));
  p.world_writable = world_writable;
  return p;
}

class PyIsioStream {
 public:
  explicit PyIsioStream(isio::Stream s) : s_(std::move(s)) {}
  py::array_t<float> read() {
    py::array_t<float> out(py::ssize_t(s_->n()));
    std::uint64_t c = 0;
    const auto st = s_->read(out.mutable_data(), std::size_t(s_->n()), &c);
    if (st != aopredict::ShmStatus::ok) fail(std::string("read: ") + aopredict::to_string(st));
    return out;
  }
  void write(const Array& a) {
    if (a.ndim() != 1 || std::uint64_t(a.shape(0)) != s_->n())
      fail("write: expected shape (" + std::to_string(s_->n()) + ",), got " + shape_of(a));
    const auto st = s_->write(a.data(), std::size_t(a.shape(0)));
    if (st != aopredict::ShmStatus::ok) fail(std::string("write: ") + aopredict::to_string(st));
  }
  std::string wait(double timeout_s) {
    aopredict::ShmStatus st;
    {
      py::gil_scoped_release nogil;
      st = s_->wait(std::chrono::nanoseconds(std::int64_t(timeout_s * 1e9)));
    }
    return aopredict::to_string(st);
  }
  isio::Stream& core() { return *s_; }
  void close() { s_.reset(); }

 private:
  std::optional<isio::Stream> s_;
};

// The header of the file at `path` (read with pread), parsed; "error" says why it is refused.
py::dict inspect(const std::string& path) {
  py::dict d;
  d["path"] = path;
  d["error"] = "";
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC | O_NONBLOCK | O_NOFOLLOW);
  if (fd < 0) {
    d["error"] = std::string("cannot open: ") + std::strerror(errno);
    return d;
  }
  struct stat st {};
  std::vector<std::uint64_t> head(isio::kMetadataSize / 8, 0);
  if (fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
    d["error"] = "not a regular file";
  } else if (pread(fd, head.data(), isio::kMetadataSize, 0) != ssize_t(isio::kMetadataSize)) {
    d["error"] = "file too small for an ImageStreamIO header";
  } else {
    isio::Layout l;
    const std::string why = isio::parse(head.data(), std::uint64_t(st.st_size), &l);
    d["error"] = why;
    if (why.empty()) {
      d["layout"] = layout_dict(l);
      std::uint64_t cnt0 = 0;
      std::memcpy(&cnt0, reinterpret_cast<const char*>(head.data()) + isio::off::cnt0, 8);
      d["cnt0"] = cnt0;
      // The pid that posted semaphore 0 last: the writer's.
      std::int32_t wpid = 0;
      if (l.nsem > 0 && pread(fd, &wpid, 4, off_t(l.sem_write_pid)) != 4) wpid = 0;
      d["writer_pid"] = wpid;
    }
    d["uid"] = st.st_uid;
    d["mode"] = unsigned(st.st_mode & 07777);
  }
  ::close(fd);
  return d;
}

}  // namespace

void bind_isio(py::module_& mod) {
  py::class_<PyIsioStream>(mod, "IsioStream", R"(An ImageStreamIO "2.00" stream <dir>/<name>.im.shm.

IsioStream.open(name, role="reader"|"writer", owners=[], groups=[],
world_writable=True) validates the header (ValueError with the reason);
IsioStream.create(name, shape, dtype, nsem=10, nkw=0, imagetype=0,
mode=0o600) makes one as the library does. A name holding '/' is a path,
else it is in isio_shm_dir(). read() copies the frame as float32; write()
follows the library's writer convention.)")
      .def_static(
          "open",
          [](const std::string& name, const std::string& role, const std::vector<long>& owners,
             const std::vector<long>& groups, bool world_writable, std::uint64_t n,
             const std::vector<std::uint64_t>& shape) {
            if (role != "reader" && role != "writer") fail("role must be 'reader' or 'writer'");
            isio::Expected expect;
            expect.n = n;
            expect.shape = shape;
            return PyIsioStream(shm_call([&] {
              return isio::Stream::open(name, role == "reader" ? isio::Stream::Role::reader : isio::Stream::Role::writer,
                                        policy_of(owners, groups, world_writable), expect);
            }));
          },
          py::arg("name"), py::arg("role") = "reader", py::arg("owners") = std::vector<long>{},
          py::arg("groups") = std::vector<long>{}, py::arg("world_writable") = true, py::arg("n") = 0,
          py::arg("shape") = std::vector<std::uint64_t>{})
      .def_static(
          "create",
          [](const std::string& name, const std::vector<std::uint32_t>& shape, int datatype, int nsem, int nkw,
             std::uint64_t imagetype, unsigned mode) {
            if (shape.empty() || shape.size() > 3) fail("shape must have 1 to 3 axes");
            if (datatype < 0 || datatype > 255) fail("datatype must be an ImageStreamIO code");
            return PyIsioStream(shm_call([&] {
              return isio::Stream::create(name, int(shape.size()), shape.data(), std::uint8_t(datatype), nsem, nkw,
                                          imagetype, mode);
            }));
          },
          py::arg("name"), py::arg("shape"), py::arg("datatype") = int(isio::float32), py::arg("nsem") = 10,
          py::arg("nkw") = 0, py::arg("imagetype") = 0, py::arg("mode") = 0600)
      .def("read", &PyIsioStream::read, "The current frame, float32 (ValueError: busy, corrupt, ...).")
      .def("write", &PyIsioStream::write, py::arg("frame"), "Publish a frame (writer).")
      .def("claim_semaphore", [](PyIsioStream& s) { return s.core().claim_semaphore(); },
           "Claim a semaphore as the library's readers do; its index, or -1.")
      .def("wait", &PyIsioStream::wait, py::arg("timeout_s"), "Wait on the claimed semaphore: 'ok' or 'timeout'.")
      .def("ensure_claim", [](PyIsioStream& s) { s.core().ensure_claim(); return s.core().semaphore(); },
           "Claim again if our semReadPID entry was taken or cleared; the index.")
      .def("intact", [](PyIsioStream& s) { return s.core().intact(); })
      .def("replaced", [](PyIsioStream& s) { return s.core().replaced(); })
      .def("close", &PyIsioStream::close)
      .def_property_readonly("cnt0", [](PyIsioStream& s) { return s.core().cnt0(); })
      .def_property_readonly("semaphore", [](PyIsioStream& s) { return s.core().semaphore(); })
      .def_property_readonly("path", [](PyIsioStream& s) { return s.core().path(); })
      .def_property_readonly("layout", [](PyIsioStream& s) { return layout_dict(s.core().layout()); });
  mod.def(
      "isio_layout",
      [] {
        namespace o = isio::off;
        py::dict f;
        const std::pair<const char*, std::size_t> fields[] = {
            {"version", o::version}, {"name", o::name}, {"naxis", o::naxis}, {"size", o::size},
            {"nelement", o::nelement}, {"datatype", o::datatype}, {"imagetype", o::imagetype},
            {"creationtime", o::creationtime}, {"lastaccesstime", o::lastaccesstime}, {"atime", o::atime},
            {"writetime", o::writetime}, {"creatorPID", o::creator_pid}, {"ownerPID", o::owner_pid},
            {"shared", o::shared}, {"inode", o::inode}, {"location", o::location}, {"status", o::status},
            {"flag", o::flag}, {"logflag", o::logflag}, {"sem", o::sem}, {"NBproctrace", o::nb_proctrace},
            {"cnt0", o::cnt0}, {"cnt1", o::cnt1}, {"cnt2", o::cnt2}, {"write", o::write}, {"NBkw", o::nb_kw},
            {"CBsize", o::cb_size}, {"CBindex", o::cb_index}, {"CBcycle", o::cb_cycle},
            {"imdatamemsize", o::imdatamemsize}, {"cudaMemHandle", o::cuda_handle}};
        for (const auto& [k, v] : fields) f[k] = v;
        py::dict d;
        d["fields"] = f;
        d["IMAGE_METADATA"] = isio::kMetadataSize, d["IMAGE_KEYWORD"] = isio::kKeywordSize;
        d["sem_t"] = isio::kSemSize, d["STREAM_PROC_TRACE"] = isio::kProcTraceSize;
        d["version"] = std::string(isio::kVersion);
        return d;
      },
      "The IMAGE_METADATA offsets and structure sizes this build uses.");
  mod.def("isio_inspect", &inspect, py::arg("path"),
          "Header of an ImageStreamIO file as a dict; 'error' is why it is refused ('' when valid).");
  mod.def("isio_shm_dir", &isio::shm_dir, "Where ImageStreamIO streams live: $MILK_SHM_DIR, /milk/shm or /tmp.");
  mod.def("isio_stream_path", [](const std::string& n) { return shm_call([&] { return isio::stream_path(n); }); },
          py::arg("name"));
}

}  // namespace aopredict_bind
