// POSIX shm frame stream: creation, validation, seqlock write/read, waiting.
#include "aopredict/shm_stream.hpp"

#include <fcntl.h>
#include <linux/futex.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <signal.h>
#include <sys/syscall.h>
#include <time.h>
#include <unistd.h>

#include <cerrno>
#include <climits>
#include <cstring>
#include <new>
#include <utility>

#include "shm_util.hpp"

namespace aopredict {

namespace {

using shm_util::kAlign;
using shm_util::round_up;
constexpr int kReadRetries = 64;

std::string errno_text(const std::string& what, const std::string& name) {
  return what + " /" + name + ": " + std::strerror(errno);
}

bool valid_part(const std::string& s) {
  if (s.empty() || s.size() > 64) return false;
  for (char c : s)
    if (!((c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') || c == '_' || c == '-'))
      return false;
  return true;
}

ShmSlot* slot_at(void* base, const ShmHeader* h, std::uint64_t i) {
  return reinterpret_cast<ShmSlot*>(static_cast<char*>(base) + h->payload_offset + i * h->slot_stride);
}

char* slot_data(ShmSlot* s) { return reinterpret_cast<char*>(s) + sizeof(ShmSlot); }

long futex(std::atomic<std::uint32_t>* addr, int op, std::uint32_t val, const timespec* ts) {
  // Shared (not FUTEX_PRIVATE): waiter and writer are different processes.
  return syscall(SYS_futex, reinterpret_cast<std::uint32_t*>(addr), op, val, ts, nullptr, 0);
}

}  // namespace

std::uint32_t elem_size(std::uint32_t elem_type) noexcept {
  switch (ElemType(elem_type)) {
    case ElemType::float32: return 4;
    case ElemType::float64: return 8;
  }
  return 0;
}

const char* elem_name(std::uint32_t elem_type) noexcept {
  switch (ElemType(elem_type)) {
    case ElemType::float32: return "float32";
    case ElemType::float64: return "float64";
  }
  return "unknown";
}

bool process_alive(std::int32_t pid) noexcept {
  if (pid <= 0) return false;
  return ::kill(pid_t(pid), 0) == 0 || errno == EPERM;
}

std::uint64_t monotonic_ns() noexcept {
  timespec t{};
  clock_gettime(CLOCK_MONOTONIC, &t);
  return std::uint64_t(t.tv_sec) * 1000000000ull + std::uint64_t(t.tv_nsec);
}

const char* to_string(ShmStatus s) noexcept {
  switch (s) {
    case ShmStatus::ok: return "ok";
    case ShmStatus::no_frame: return "no_frame";
    case ShmStatus::size_mismatch: return "size_mismatch";
    case ShmStatus::busy: return "busy";
    case ShmStatus::timeout: return "timeout";
    case ShmStatus::overwritten: return "overwritten";
  }
  return "unknown";
}

std::string shm_name(const std::string& loop, const std::string& stream) {
  if (!valid_part(loop)) throw ShmError("invalid loop name '" + loop + "': use 1-64 of [A-Za-z0-9_-]");
  if (!valid_part(stream)) throw ShmError("invalid stream name '" + stream + "': use 1-64 of [A-Za-z0-9_-]");
  return "aopredict." + loop + "." + stream;
}

std::uint64_t shm_slot_stride(std::uint32_t n, ElemType type) noexcept {
  return sizeof(ShmSlot) + round_up(std::uint64_t(n) * elem_size(std::uint32_t(type)));
}

std::uint64_t shm_total_size(std::uint32_t n, std::uint32_t slots, ElemType type) noexcept {
  return round_up(sizeof(ShmHeader)) + std::uint64_t(slots) * shm_slot_stride(n, type);
}

std::string validate_header(const ShmHeader& h, std::uint64_t segment_size) {
  std::string why = shm_util::check_header_prefix(h, segment_size, kShmMagic, kShmVersion, "stream");
  if (!why.empty()) return why;
  if (elem_size(h.elem_type) == 0)
    return "unsupported element type " + std::to_string(h.elem_type) + " (float32 = 1, float64 = 2)";
  const auto type = ElemType(h.elem_type);
  if (h.n == 0 || h.n > kShmMaxN)
    return "bad shape: n = " + std::to_string(h.n) + " values per frame (1.." + std::to_string(kShmMaxN) + ")";
  if (h.slots == 0 || h.slots > kShmMaxSlots)
    return "bad slot count " + std::to_string(h.slots) + " (1.." + std::to_string(kShmMaxSlots) + ")";
  if (h.slot_stride != shm_slot_stride(h.n, type))
    return "bad slot stride " + std::to_string(h.slot_stride) + " for n = " + std::to_string(h.n) + " (expected " +
           std::to_string(shm_slot_stride(h.n, type)) + ")";
  if (h.payload_offset != round_up(sizeof(ShmHeader)) || h.payload_offset % kAlign != 0)
    return "bad payload offset " + std::to_string(h.payload_offset);
  const std::uint64_t want = shm_total_size(h.n, h.slots, type);
  if (h.total_size != want)
    return "bad total size " + std::to_string(h.total_size) + " (expected " + std::to_string(want) + ")";
  if (segment_size != want)
    return "segment size " + std::to_string(segment_size) + " does not match the header (" + std::to_string(want) +
           ")";
  return "";
}

bool shm_unlink(const std::string& loop, const std::string& stream) {
  return ::shm_unlink(("/" + shm_name(loop, stream)).c_str()) == 0;
}

// ---------------------------------------------------------------- plumbing

void* shm_create_mapped(const std::string& name, std::uint64_t size) {
  const int fd = ::shm_open(("/" + name).c_str(), O_CREAT | O_EXCL | O_RDWR, 0600);
  if (fd < 0) throw ShmError(errno_text("cannot create", name));
  // umask can only clear bits; fchmod pins 0600 exactly anyway.
  if (fchmod(fd, 0600) != 0 || ftruncate(fd, off_t(size)) != 0) {
    const std::string err = errno_text("cannot size", name);
    ::close(fd);
    ::shm_unlink(("/" + name).c_str());
    throw ShmError(err);
  }
  void* base = mmap(nullptr, size, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
  const int map_errno = errno;
  ::close(fd);
  if (base == MAP_FAILED) {
    ::shm_unlink(("/" + name).c_str());
    errno = map_errno;
    throw ShmError(errno_text("cannot map", name));
  }
  return base;
}

void* shm_open_mapped(const std::string& name, std::uint64_t min_size, std::uint64_t* size_out) {
  const int fd = ::shm_open(("/" + name).c_str(), O_RDWR, 0);
  if (fd < 0) throw ShmError(errno_text("cannot open", name));
  struct stat st {};
  if (fstat(fd, &st) != 0) {
    const std::string err = errno_text("cannot stat", name);
    ::close(fd);
    throw ShmError(err);
  }
  const std::uint64_t size = std::uint64_t(st.st_size);
  if (size < min_size) {
    ::close(fd);
    throw ShmError("/" + name + ": segment too small for a header (" + std::to_string(size) + " bytes)");
  }
  void* base = mmap(nullptr, size, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
  const int map_errno = errno;
  ::close(fd);
  if (base == MAP_FAILED) {
    errno = map_errno;
    throw ShmError(errno_text("cannot map", name));
  }
  *size_out = size;
  return base;
}

ShmMapping::ShmMapping(ShmMapping&& o) noexcept
    : name_(std::move(o.name_)), base_(std::exchange(o.base_, nullptr)), size_(o.size_) {}

ShmMapping::~ShmMapping() {
  if (base_) munmap(base_, size_);
}

// ---------------------------------------------------------------- writer

ShmWriter::ShmWriter(std::string name, void* base, std::size_t size)
    : map_(std::move(name), base, size), hdr_(static_cast<ShmHeader*>(base)) {}

namespace {

void check_shape(std::uint32_t n, std::uint32_t slots, ElemType type) {
  if (n == 0 || n > kShmMaxN) throw ShmError("n must be 1.." + std::to_string(kShmMaxN) + ", got " + std::to_string(n));
  if (slots == 0 || slots > kShmMaxSlots)
    throw ShmError("slots must be 1.." + std::to_string(kShmMaxSlots) + ", got " + std::to_string(slots));
  if (elem_size(std::uint32_t(type)) == 0) throw ShmError("unsupported element type");
}

}  // namespace

ShmWriter ShmWriter::create(const std::string& loop, const std::string& stream, std::uint32_t n,
                            std::uint32_t slots, ElemType type) {
  const std::string name = shm_name(loop, stream);
  check_shape(n, slots, type);
  const std::uint64_t size = shm_total_size(n, slots, type);

  void* base = shm_create_mapped(name, size);

  // ftruncate zero-fills: every seq and counter starts at 0.
  auto* h = static_cast<ShmHeader*>(base);
  h->version = kShmVersion;
  h->header_size = sizeof(ShmHeader);
  h->elem_type = std::uint32_t(type);
  h->n = n;
  h->slots = slots;
  h->writer_pid = std::int32_t(getpid());
  h->slot_stride = shm_slot_stride(n, type);
  h->payload_offset = round_up(sizeof(ShmHeader));
  h->total_size = size;
  // Magic last: a reader that sees it sees every field above.
  reinterpret_cast<std::atomic<std::uint64_t>*>(&h->magic)->store(kShmMagic, std::memory_order_release);
  return ShmWriter(name, base, std::size_t(size));
}

ShmWriter ShmWriter::attach(const std::string& loop, const std::string& stream, std::uint32_t n,
                            std::uint32_t slots, ElemType type) {
  const std::string name = shm_name(loop, stream);
  check_shape(n, slots, type);
  struct stat st {};
  const std::string path = "/dev/shm/" + name;
  if (::stat(path.c_str(), &st) != 0 && errno == ENOENT) return create(loop, stream, n, slots, type);
  std::uint64_t size = 0;
  void* base = shm_open_mapped(name, sizeof(ShmHeader), &size);
  auto* h = static_cast<ShmHeader*>(base);
  (void)reinterpret_cast<const std::atomic<std::uint64_t>*>(&h->magic)->load(std::memory_order_acquire);
  std::string why = validate_header(*h, size);
  if (why.empty() && (h->n != n || h->slots != slots || h->elem_type != std::uint32_t(type)))
    why = std::string("exists with another shape: n = ") + std::to_string(h->n) + ", slots = " +
          std::to_string(h->slots) + ", " + elem_name(h->elem_type) + " (wanted n = " + std::to_string(n) +
          ", slots = " + std::to_string(slots) + ", " + elem_name(std::uint32_t(type)) + ")";
  if (why.empty() && h->writer_pid != std::int32_t(getpid()) && process_alive(h->writer_pid))
    why = "its writer (pid " + std::to_string(h->writer_pid) + ") is still running";
  if (!why.empty()) {
    munmap(base, size);
    throw ShmError("/" + name + ": cannot attach: " + why);
  }
  h->writer_pid = std::int32_t(getpid());
  // A writer killed mid-frame leaves that slot's seq odd; make it even again
  // (the slot is not published: frame_counter was not advanced for it).
  for (std::uint32_t i = 0; i < h->slots; ++i) {
    ShmSlot* s = slot_at(base, h, i);
    const std::uint64_t seq = s->seq.load(std::memory_order_relaxed);
    if (seq & 1u) s->seq.store(seq + 1, std::memory_order_release);
  }
  return ShmWriter(name, base, std::size_t(size));
}

ShmStatus ShmWriter::write(const float* data, std::size_t n, std::uint64_t tag, std::uint64_t aux,
                           std::uint64_t source_ns) noexcept {
  return write_bytes(data, n, ElemType::float32, tag, aux, source_ns);
}

ShmStatus ShmWriter::write(const double* data, std::size_t n, std::uint64_t tag, std::uint64_t aux,
                           std::uint64_t source_ns) noexcept {
  return write_bytes(data, n, ElemType::float64, tag, aux, source_ns);
}

ShmStatus ShmWriter::write_bytes(const void* data, std::size_t n, ElemType type, std::uint64_t tag,
                                 std::uint64_t aux, std::uint64_t source_ns) noexcept {
  if (n != hdr_->n || std::uint32_t(type) != hdr_->elem_type || data == nullptr) return ShmStatus::size_mismatch;
  const std::uint64_t frame = hdr_->frame_counter.load(std::memory_order_relaxed) + 1;
  ShmSlot* s = slot_at(map_.base(), hdr_, (frame - 1) % hdr_->slots);
  const std::uint64_t seq = s->seq.load(std::memory_order_relaxed) & ~std::uint64_t(1);
  s->seq.store(seq + 1, std::memory_order_relaxed);  // odd: being written
  std::atomic_thread_fence(std::memory_order_release);  // orders the odd seq before the data
  s->frame = frame;
  s->time_ns = monotonic_ns();
  s->source_ns = source_ns;
  s->tag = tag;
  s->aux = aux;
  std::memcpy(slot_data(s), data, n * elem_size(hdr_->elem_type));
  s->seq.store(seq + 2, std::memory_order_release);  // even: complete
  hdr_->frame_counter.store(frame, std::memory_order_release);
  hdr_->futex_word.store(std::uint32_t(frame), std::memory_order_seq_cst);
  if (hdr_->waiters.load(std::memory_order_seq_cst) != 0)
    futex(&hdr_->futex_word, FUTEX_WAKE, INT_MAX, nullptr);
  return ShmStatus::ok;
}

// ---------------------------------------------------------------- reader

ShmReader::ShmReader(std::string name, void* base, std::size_t size)
    : map_(std::move(name), base, size), hdr_(static_cast<ShmHeader*>(base)) {}

ShmReader ShmReader::open(const std::string& loop, const std::string& stream, std::uint32_t expected_n) {
  const std::string name = shm_name(loop, stream);
  std::uint64_t size = 0;
  void* base = shm_open_mapped(name, sizeof(ShmHeader), &size);
  const auto* h = static_cast<const ShmHeader*>(base);
  // Acquire on the magic pairs with the creator's release store.
  (void)reinterpret_cast<const std::atomic<std::uint64_t>*>(&h->magic)->load(std::memory_order_acquire);
  std::string why = validate_header(*h, size);
  if (why.empty() && expected_n != 0 && h->n != expected_n)
    why = "bad shape: n = " + std::to_string(h->n) + " values per frame, expected n = " + std::to_string(expected_n);
  if (!why.empty()) {
    munmap(base, size);
    throw ShmError("/" + name + ": " + why);
  }
  return ShmReader(name, base, std::size_t(size));
}

ShmStatus ShmReader::copy_slot(std::uint64_t frame, void* out, FrameMeta* meta) noexcept {
  ShmSlot* s = slot_at(map_.base(), hdr_, (frame - 1) % hdr_->slots);
  const std::size_t bytes = std::size_t(hdr_->n) * elem_size(hdr_->elem_type);
  for (int attempt = 0; attempt < kReadRetries; ++attempt) {
    const std::uint64_t s1 = s->seq.load(std::memory_order_acquire);
    if (s1 & 1u) {
      shm_util::cpu_relax();
      continue;
    }
    const FrameMeta m{s->frame, s->time_ns, s->source_ns, s->tag, s->aux};
    std::memcpy(out, slot_data(s), bytes);
    std::atomic_thread_fence(std::memory_order_acquire);  // orders the copy before the re-check
    if (s->seq.load(std::memory_order_relaxed) != s1) continue;  // overwritten while copying
    if (m.frame != frame) return m.frame > frame ? ShmStatus::overwritten : ShmStatus::no_frame;
    if (meta) *meta = m;
    return ShmStatus::ok;
  }
  return ShmStatus::busy;
}

ShmStatus ShmReader::read_latest_bytes(void* out, std::size_t n, ElemType type, FrameMeta* meta) noexcept {
  if (n != hdr_->n || std::uint32_t(type) != hdr_->elem_type || out == nullptr) return ShmStatus::size_mismatch;
  for (int attempt = 0; attempt < kReadRetries; ++attempt) {
    const std::uint64_t c = hdr_->frame_counter.load(std::memory_order_acquire);
    if (c == 0) return ShmStatus::no_frame;
    const ShmStatus st = copy_slot(c, out, meta);
    if (st != ShmStatus::overwritten) return st;  // lapped between the counter and the copy: retry
  }
  return ShmStatus::busy;
}

ShmStatus ShmReader::read_frame_bytes(std::uint64_t frame, void* out, std::size_t n, ElemType type,
                                      FrameMeta* meta) noexcept {
  if (n != hdr_->n || std::uint32_t(type) != hdr_->elem_type || out == nullptr) return ShmStatus::size_mismatch;
  const std::uint64_t c = hdr_->frame_counter.load(std::memory_order_acquire);
  if (frame == 0 || frame > c) return ShmStatus::no_frame;
  if (c - frame >= hdr_->slots) return ShmStatus::overwritten;
  return copy_slot(frame, out, meta);
}

ShmStatus ShmReader::read_latest(float* out, std::size_t n, FrameMeta* meta) noexcept {
  return read_latest_bytes(out, n, ElemType::float32, meta);
}

ShmStatus ShmReader::read_latest(double* out, std::size_t n, FrameMeta* meta) noexcept {
  return read_latest_bytes(out, n, ElemType::float64, meta);
}

ShmStatus ShmReader::read_latest(float* out, std::size_t n, std::uint64_t* frame) noexcept {
  FrameMeta m;
  const ShmStatus st = read_latest_bytes(out, n, ElemType::float32, &m);
  if (st == ShmStatus::ok && frame) *frame = m.frame;
  return st;
}

ShmStatus ShmReader::read_frame(std::uint64_t frame, float* out, std::size_t n, FrameMeta* meta) noexcept {
  return read_frame_bytes(frame, out, n, ElemType::float32, meta);
}

ShmStatus ShmReader::read_frame(std::uint64_t frame, double* out, std::size_t n, FrameMeta* meta) noexcept {
  return read_frame_bytes(frame, out, n, ElemType::float64, meta);
}

ShmStatus ShmReader::wait_next(std::uint64_t after, std::chrono::nanoseconds timeout, std::uint64_t* counter,
                               WaitMode mode) noexcept {
  timespec t0{};
  clock_gettime(CLOCK_MONOTONIC, &t0);
  const auto elapsed = [&t0] {
    timespec t{};
    clock_gettime(CLOCK_MONOTONIC, &t);
    return std::chrono::nanoseconds((t.tv_sec - t0.tv_sec) * 1000000000LL + (t.tv_nsec - t0.tv_nsec));
  };
  for (;;) {
    const std::uint64_t c = hdr_->frame_counter.load(std::memory_order_acquire);
    if (c > after) {
      if (counter) *counter = c;
      return ShmStatus::ok;
    }
    const auto used = elapsed();
    if (used >= timeout) return ShmStatus::timeout;
    if (mode == WaitMode::spin) {
      shm_util::cpu_relax();
      continue;
    }
    // Futex: register, re-check the word, sleep until it changes or the time is up.
    const auto left = timeout - used;
    const timespec ts{time_t(left.count() / 1000000000LL), long(left.count() % 1000000000LL)};
    hdr_->waiters.fetch_add(1, std::memory_order_seq_cst);
    const std::uint32_t w = hdr_->futex_word.load(std::memory_order_seq_cst);
    // The writer stores the counter before the word: a stale word here means a
    // new counter below, and a word changed after this load fails FUTEX_WAIT.
    if (hdr_->frame_counter.load(std::memory_order_acquire) <= after)
      futex(&hdr_->futex_word, FUTEX_WAIT, w, &ts);
    hdr_->waiters.fetch_sub(1, std::memory_order_seq_cst);
  }
}

}  // namespace aopredict
