#pragma once
// ImageStreamIO (milk-org, IMAGESTRUCT_VERSION "2.00") streams without
// linking milk: the file <dir>/<name>.im.shm holding the IMAGE_METADATA
// header, then (each section rounded up to 8 bytes) the data, the keywords,
// the in-file unnamed POSIX semaphores, the log semaphore, the semaphores'
// reader and writer pid arrays, their control and status words, and the
// process traces (docs/design.md, "ImageStreamIO streams"). Offsets are those
// of the LP64 Linux ABI, checked against the real library's in
// tests/data/isio/layout.json.
//
// The header is untrusted input: open() validates it once (version, axes,
// datatype, every section against the file size) and keeps the values
// privately. Per-frame calls read only cnt0, the write flag and the data, and
// check the header still says what was validated (corrupt otherwise). They
// never allocate, lock or throw.
#include <atomic>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "aopredict/frame_stream.hpp"
#include "aopredict/shm_segment.hpp"
#include "aopredict/shm_stream.hpp"

namespace aopredict::isio {

constexpr char kVersion[] = "2.00";
constexpr std::size_t kMetadataSize = 384;  // sizeof(IMAGE_METADATA)
constexpr std::size_t kKeywordSize = 128;
constexpr std::size_t kSemSize = 32;        // sizeof(sem_t), glibc LP64
constexpr std::size_t kProcTraceSize = 64;
constexpr std::size_t kCircBufMdSize = 48;  // CBFRAMEMD: cnt0, cnt1, atime, writetime
constexpr int kSemMaxValue = 10;            // a writer posts a semaphore only below this
constexpr std::size_t kNameMax = 80;

// IMAGE_METADATA field offsets.
namespace off {
constexpr std::size_t version = 0, name = 32, naxis = 112, size = 116, nelement = 128, datatype = 136,
                      imagetype = 144, creationtime = 152, lastaccesstime = 168, atime = 184, writetime = 200,
                      creator_pid = 216, owner_pid = 220, shared = 224, inode = 232, location = 240, status = 241,
                      flag = 248, logflag = 256, sem = 258, nb_proctrace = 260, cnt0 = 264, cnt1 = 272, cnt2 = 280,
                      write = 288, nb_kw = 290, cb_size = 292, cb_index = 296, cb_cycle = 304,
                      imdatamemsize = 312, cuda_handle = 320;
}  // namespace off

enum Datatype : std::uint8_t {
  uint8 = 1, int8 = 2, uint16 = 3, int16 = 4, uint32 = 5, int32 = 6, uint64 = 7, int64 = 8,
  float32 = 9, float64 = 10, complex64 = 11, complex128 = 12, float16 = 13,
};
// Bytes per value; 0 for an unknown code.
std::size_t datatype_size(std::uint8_t code) noexcept;
const char* datatype_name(std::uint8_t code) noexcept;  // numpy's names; "unknown"

// The directory of the streams, as the library chooses it: $MILK_SHM_DIR when
// it is a directory, else /milk/shm when it is one, else /tmp.
std::string shm_dir();
// <shm_dir()>/<name>.im.shm; a name holding '/' is taken as a path. Throws
// ShmError for an empty name or one longer than the header holds.
std::string stream_path(const std::string& name);

// What a validated header said, kept privately (offsets from the file start).
struct Layout {
  std::string name;
  std::uint8_t naxis = 0, datatype = 0;
  std::uint32_t size[3] = {0, 0, 0};
  std::uint64_t nelement = 0, imagetype = 0, data_bytes = 0, inode = 0;
  std::uint16_t nsem = 0, nkw = 0, nproctrace = 0;
  std::uint32_t cb_size = 0;
  std::int32_t creator_pid = 0;
  std::uint64_t data = 0, kw = 0, semfile = 0, semlog = 0, sem_read_pid = 0, sem_write_pid = 0, semctrl = 0,
                semstatus = 0, proctrace = 0, total = 0;
};
// Checks a header (kMetadataSize bytes) against the file size; fills *out
// and returns "" when valid, else says why not.
std::string parse(const void* header, std::uint64_t file_size, Layout* out);

// What a stream must be for its user: `n` values per frame (0: any), and the
// frame's shape in numpy order, slowest axis first (empty: any).
struct Expected {
  std::uint64_t n = 0;
  std::vector<std::uint64_t> shape;
};

// One open stream. Move-only; unmaps on destruction (a reader first gives
// back the semaphore it claimed).
class Stream {
 public:
  enum class Role { reader, writer };
  // Creates the stream as the library's ImageStreamIO_createIm does (every
  // field as it sets it; semaphores initialised process-shared at 0), with
  // `mode` (the library uses 0666). Throws ShmError if the file exists or
  // cannot be made. Not for the real-time path.
  static Stream create(const std::string& name_or_path, int naxis, const std::uint32_t* size,
                       std::uint8_t datatype, int nsem = 10, int nkw = 0, std::uint64_t imagetype = 0,
                       unsigned mode = 0600);
  // Opens and validates the stream, refusing before it is mapped one that does
  // not meet `expect` (or, for a writer, is not float32/float64 or another
  // aopredict writer holds it: ShmBusyError); throws ShmError with the reason.
  static Stream open(const std::string& name_or_path, Role role, const FileOwnerPolicy& policy = {},
                     const Expected& expect = {});
  Stream(Stream&& o) noexcept;
  Stream& operator=(Stream&&) = delete;
  Stream(const Stream&) = delete;
  ~Stream();

  const Layout& layout() const noexcept { return lay_; }
  const std::string& path() const noexcept { return map_.name(); }
  std::uint64_t n() const noexcept { return lay_.nelement; }

  // Reader: the semaphore index this process waits on, claimed as the
  // library's readers do (semReadPID: the one holding our pid, else one
  // holding 0, -1 or a dead process's pid). -1 when all are taken. Not per frame.
  int claim_semaphore() noexcept;
  int semaphore() const noexcept { return sem_; }
  // Waits on our semaphore until posted: ok or timeout (busy if none claimed).
  ShmStatus wait(std::chrono::nanoseconds timeout) noexcept;
  // Takes every pending post without waiting (a reader catching up).
  void drain() noexcept;
  // Reader: claims again if the semaphore's semReadPID no longer holds our
  // pid (another process took or cleared it). One load when it does.
  void ensure_claim() noexcept;
  // Forget the claim without giving it back (it passes to a re-opened Stream
  // of the same file, which found our pid there).
  void forget_claim() noexcept { sem_ = -1; }
  // cnt0: frames written so far (acquire).
  std::uint64_t cnt0() const noexcept;
  // Copies the current frame, converted to float: ok; busy if the writer
  // was writing it (write flag set, or cnt0 moved during the copy);
  // size_mismatch for another n; corrupt once the header changed.
  ShmStatus read(float* out, std::size_t n, std::uint64_t* cnt0) noexcept;
  // Writer (float32 or float64 streams): write = 1, the data, the times,
  // cnt0++, write = 0, then post every semaphore below kSemMaxValue, and
  // the log semaphore likewise.
  ShmStatus write(const float* data, std::size_t n) noexcept;
  // False once the header no longer says what was validated (latched).
  bool intact() noexcept;
  // True if the file is gone or another file now has its path (re-created).
  bool replaced() const noexcept { return map_.replaced(); }
  // The header changed after open (what intact() latched), without re-checking.
  bool known_corrupt() const noexcept { return corrupt_.load(std::memory_order_relaxed); }
  dev_t dev() const noexcept { return map_.dev(); }
  ino_t ino() const noexcept { return map_.ino(); }

 private:
  Stream(ShmMapping map, const Layout& lay, Role role);
  unsigned char* at(std::uint64_t offset) const noexcept { return static_cast<unsigned char*>(map_.base()) + offset; }
  ShmMapping map_;
  Layout lay_;
  Role role_;
  std::int32_t me_;  // getpid(), once: it is a system call
  int sem_ = -1;
  std::atomic<bool> corrupt_{false};  // latched; read by the sink's helper-thread check
  std::vector<std::uint64_t> stage_;  // the frame's bytes, rounded up to 8
};

// The loop's WFS frames from an ISIO stream (FrameSource): frame_counter is
// cnt0; waiting is on our claimed semaphore; reconnect re-opens a re-created file.
// A frame of frame_size values read through `index` (increasing, n of them)
// gives the loop's n; an empty index takes all n values.
class IsioFrameSource final : public FrameSource {
 public:
  IsioFrameSource(std::string name, std::uint32_t n, FileOwnerPolicy policy, std::vector<std::uint32_t> index = {},
                  std::uint64_t frame_size = 0, std::vector<std::uint64_t> shape = {});
  dev_t dev() const noexcept { return stream_->dev(); }
  ino_t ino() const noexcept { return stream_->ino(); }
  std::uint32_t n() const noexcept override { return n_; }
  std::uint64_t frame_counter() const noexcept override { return stream_->cnt0(); }
  ShmStatus wait_next(std::uint64_t after, std::chrono::nanoseconds timeout, std::uint64_t* counter,
                      WaitMode mode) noexcept override;
  ShmStatus read_latest(float* out, std::size_t n, FrameMeta* meta) noexcept override;
  void reconnect() noexcept override;

 private:
  std::string name_;
  std::uint32_t n_;
  FileOwnerPolicy policy_;
  std::vector<std::uint32_t> index_;
  std::uint64_t frame_size_;
  std::vector<std::uint64_t> shape_;
  std::vector<float> full_;  // one whole frame, when read through index_
  std::optional<Stream> stream_;
};

// The loop's DM commands into an ISIO stream (FrameSink), by the writer
// convention. The helper thread (maintain(), about once a second) checks
// whether the file was re-created or its header changed, opens the new one
// and hands it over through an atomic pointer; the real-time thread swaps it
// in at its next write and hands the old one back to be freed. Until a lost
// stream is back, writes return corrupt (counted as dm errors).
class IsioFrameSink final : public FrameSink {
 public:
  IsioFrameSink(std::string name, std::uint32_t n, FileOwnerPolicy policy);
  ~IsioFrameSink() override;
  std::uint32_t n() const noexcept override { return n_; }
  ShmStatus write(const float* data, std::size_t n, std::uint64_t, std::uint64_t, std::uint64_t,
                  std::uint64_t) noexcept override;
  void maintain() noexcept override;
  dev_t dev() const noexcept { return current_.load(std::memory_order_acquire)->dev(); }
  ino_t ino() const noexcept { return current_.load(std::memory_order_acquire)->ino(); }

 private:
  std::string name_;
  std::uint32_t n_;
  FileOwnerPolicy policy_;
  std::atomic<Stream*> current_;           // written by the real-time thread only
  std::atomic<Stream*> pending_{nullptr};  // helper -> real-time thread
  std::atomic<Stream*> retired_{nullptr};  // real-time thread -> helper
  std::atomic<bool> lost_{false};          // replaced or changed, and not re-opened yet
};

}  // namespace aopredict::isio
