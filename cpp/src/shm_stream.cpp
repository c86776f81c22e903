// POSIX shm frame stream: validation, private layout, seqlock write/read, waiting.
#include "aopredict/shm_stream.hpp"

#include <linux/futex.h>
#include <sys/mman.h>
#include <sys/syscall.h>
#include <time.h>
#include <unistd.h>

#include <cerrno>
#include <climits>
#include <cstddef>
#include <cstring>
#include <utility>

#include "shm_util.hpp"

namespace aopredict {

namespace {

using shm_util::kAlign;
using shm_util::load_word;
using shm_util::round_up;
using shm_util::store_word;
constexpr int kReadRetries = 64;

bool valid_part(const std::string& s) {
  if (s.empty() || s.size() > 64) return false;
  for (char c : s)
    if (!((c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') || c == '_' || c == '-'))
      return false;
  return true;
}

// Slot i of a stream, from the private layout only (i < slots).
ShmSlot* slot_at(void* base, const ShmLayout& l, std::uint64_t i) {
  return reinterpret_cast<ShmSlot*>(static_cast<char*>(base) + l.payload_offset + i * l.slot_stride);
}

char* slot_data(ShmSlot* s) { return reinterpret_cast<char*>(s) + sizeof(ShmSlot); }

long futex(const std::atomic<std::uint32_t>* addr, int op, std::uint32_t val, const timespec* ts) {
  // Shared (not FUTEX_PRIVATE): waiter and writer are different processes.
  return syscall(SYS_futex, reinterpret_cast<const std::uint32_t*>(addr), op, val, ts, nullptr, 0);
}

template <class T>
T relaxed(const T& field) noexcept {
  return load_word(&field);
}

void check_shape(std::uint32_t n, std::uint32_t slots, ElemType type) {
  if (n == 0 || n > kShmMaxN) throw ShmError("n must be 1.." + std::to_string(kShmMaxN) + ", got " + std::to_string(n));
  if (slots == 0 || slots > kShmMaxSlots)
    throw ShmError("slots must be 1.." + std::to_string(kShmMaxSlots) + ", got " + std::to_string(slots));
  if (elem_size(std::uint32_t(type)) == 0) throw ShmError("unsupported element type");
}

// Maps and validates an existing stream; throws ShmError naming it. *lay
// gets the validated layout, from one private snapshot of the header.
ShmMapping open_validated(const std::string& name, ShmMapping::Access access, ShmLayout* lay, std::int32_t* pid) {
  // The size a header declares is checked before the segment is mapped (a
  // huge file is never mapped, let alone locked by mlockall).
  ShmMapping map = ShmMapping::open(name, sizeof(ShmHeader), access, [](const void* p, std::uint64_t size) {
    ShmHeader h;
    std::memcpy(static_cast<void*>(&h), p, offsetof(ShmHeader, frame_counter));
    return validate_header(h, size);
  });
  const auto* h = static_cast<const ShmHeader*>(map.base());
  // Acquire on the magic pairs with the creator's release store.
  (void)reinterpret_cast<const std::atomic<std::uint64_t>*>(&h->magic)->load(std::memory_order_acquire);
  // Validate a private snapshot: another process may rewrite the header meanwhile.
  ShmHeader snap;
  std::memcpy(static_cast<void*>(&snap), h, offsetof(ShmHeader, frame_counter));
  const std::string why = validate_header(snap, map.size());
  if (!why.empty()) throw ShmError("/" + name + ": " + why);
  *lay = ShmLayout::of(snap);
  *pid = snap.writer_pid;
  if (!lay->matches(*h)) throw ShmError("/" + name + ": header changed while being opened");
  return map;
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
    case ShmStatus::corrupt: return "corrupt";
  }
  return "unknown";
}

std::string shm_name(const std::string& loop, const std::string& stream) {
  if (!valid_part(loop)) throw ShmError("invalid loop name '" + loop + "': use 1-64 of [A-Za-z0-9_-]");
  if (!valid_part(stream)) throw ShmError("invalid stream name '" + stream + "': use 1-64 of [A-Za-z0-9_-]");
  return "aopredict." + loop + "." + stream;
}

// n <= 2^24 values of <= 8 bytes and slots <= 2^16: no product below can wrap.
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

ShmLayout ShmLayout::of(const ShmHeader& h) noexcept {
  ShmLayout l;
  l.elem_type = h.elem_type, l.n = h.n, l.slots = h.slots, l.elem_bytes = elem_size(h.elem_type);
  l.slot_stride = h.slot_stride, l.payload_offset = h.payload_offset, l.total_size = h.total_size;
  return l;
}

bool ShmLayout::matches(const ShmHeader& h) const noexcept {
  return relaxed(h.magic) == kShmMagic && relaxed(h.version) == kShmVersion &&
         relaxed(h.header_size) == sizeof(ShmHeader) && relaxed(h.elem_type) == elem_type && relaxed(h.n) == n &&
         relaxed(h.slots) == slots && relaxed(h.slot_stride) == slot_stride &&
         relaxed(h.payload_offset) == payload_offset && relaxed(h.total_size) == total_size;
}

// ---------------------------------------------------------------- writer

ShmWriter::ShmWriter(ShmMapping map, const ShmLayout& lay, std::uint64_t counter)
    : map_(std::move(map)), hdr_(static_cast<ShmHeader*>(map_.base())), lay_(lay), counter_(counter) {}

ShmWriter ShmWriter::create(const std::string& loop, const std::string& stream, std::uint32_t n,
                            std::uint32_t slots, ElemType type) {
  const std::string name = shm_name(loop, stream);
  check_shape(n, slots, type);
  const std::uint64_t size = shm_total_size(n, slots, type);
  ShmMapping map = ShmMapping::create(name, size);
  // Zero-filled: every seq and counter starts at 0.
  auto* h = static_cast<ShmHeader*>(map.base());
  h->version = kShmVersion;
  h->header_size = sizeof(ShmHeader);
  h->elem_type = std::uint32_t(type);
  h->n = n;
  h->slots = slots;
  h->writer_pid = std::int32_t(getpid());
  h->slot_stride = shm_slot_stride(n, type);
  h->payload_offset = round_up(sizeof(ShmHeader));
  h->total_size = size;
  const ShmLayout lay = ShmLayout::of(*h);  // our own writes: no other process can open it yet
  // Magic last: a reader that sees it sees every field above.
  reinterpret_cast<std::atomic<std::uint64_t>*>(&h->magic)->store(kShmMagic, std::memory_order_release);
  return ShmWriter(std::move(map), lay, 0);
}

ShmWriter ShmWriter::attach(const std::string& loop, const std::string& stream, std::uint32_t n,
                            std::uint32_t slots, ElemType type) {
  const std::string name = shm_name(loop, stream);
  check_shape(n, slots, type);
  for (int attempt = 0;; ++attempt) {
    try {
      ShmLayout lay;
      std::int32_t old_pid = 0;
      ShmMapping map = open_validated(name, ShmMapping::Access::writer, &lay, &old_pid);
      auto* h = static_cast<ShmHeader*>(map.base());
      if (lay.n != n || lay.slots != slots || lay.elem_type != std::uint32_t(type))
        throw ShmError("/" + name + ": cannot attach: exists with another shape: n = " + std::to_string(lay.n) +
                       ", slots = " + std::to_string(lay.slots) + ", " + elem_name(lay.elem_type) +
                       " (wanted n = " + std::to_string(n) + ", slots = " + std::to_string(slots) + ", " +
                       elem_name(std::uint32_t(type)) + ")");
      map.lock_writer(offsetof(ShmHeader, writer_pid));
      h->writer_pid = std::int32_t(getpid());
      // A writer killed mid-frame leaves that slot's seq odd; make it even
      // again (the slot is not published: frame_counter was not advanced for it).
      for (std::uint32_t i = 0; i < lay.slots; ++i) {
        ShmSlot* s = slot_at(map.base(), lay, i);
        const std::uint64_t seq = s->seq.load(std::memory_order_relaxed);
        if (seq & 1u) s->seq.store(seq + 1, std::memory_order_release);
      }
      const std::uint64_t counter = h->frame_counter.load(std::memory_order_acquire);
      return ShmWriter(std::move(map), lay, counter);
    } catch (const ShmError&) {
      if (attempt > 0 || ::access(("/dev/shm/" + name).c_str(), F_OK) == 0) throw;
    }
    try {
      return create(loop, stream, n, slots, type);
    } catch (const ShmError&) {
      if (::access(("/dev/shm/" + name).c_str(), F_OK) != 0) throw;  // created concurrently: attach to it
    }
  }
}

ShmStatus ShmWriter::write(const float* data, std::size_t n, std::uint64_t tag, std::uint64_t aux,
                           std::uint64_t source_ns, std::uint64_t flags) noexcept {
  return write_bytes(data, n, ElemType::float32, tag, aux, source_ns, flags);
}

ShmStatus ShmWriter::write(const double* data, std::size_t n, std::uint64_t tag, std::uint64_t aux,
                           std::uint64_t source_ns, std::uint64_t flags) noexcept {
  return write_bytes(data, n, ElemType::float64, tag, aux, source_ns, flags);
}

ShmStatus ShmWriter::write_bytes(const void* data, std::size_t n, ElemType type, std::uint64_t tag,
                                 std::uint64_t aux, std::uint64_t source_ns, std::uint64_t flags) noexcept {
  if (n != lay_.n || std::uint32_t(type) != lay_.elem_type || data == nullptr) return ShmStatus::size_mismatch;
  const std::uint64_t frame = counter_ + 1;
  ShmSlot* s = slot_at(map_.base(), lay_, (frame - 1) % lay_.slots);
  const std::uint64_t seq = s->seq.load(std::memory_order_relaxed) & ~std::uint64_t(1);
  s->seq.store(seq + 1, std::memory_order_relaxed);  // odd: being written
  std::atomic_thread_fence(std::memory_order_release);  // orders the odd seq before the data
  store_word(&s->frame, frame);
  store_word(&s->time_ns, monotonic_ns());
  store_word(&s->source_ns, source_ns);
  store_word(&s->tag, tag);
  store_word(&s->aux, aux);
  store_word(&s->flags, flags);
  shm_util::seq_copy_in(slot_data(s), data, n * lay_.elem_bytes);
  s->seq.store(seq + 2, std::memory_order_release);  // even: complete
  counter_ = frame;
  hdr_->frame_counter.store(frame, std::memory_order_release);
  hdr_->futex_word.store(std::uint32_t(frame), std::memory_order_seq_cst);
  // Always wake: a waiter count in shared memory would need readers to write,
  // and a killed reader would leave it raised forever.
  futex(&hdr_->futex_word, FUTEX_WAKE, INT_MAX, nullptr);
  return (lay_.matches(*hdr_) && !map_.faulted()) ? ShmStatus::ok : ShmStatus::corrupt;
}

// ---------------------------------------------------------------- reader

ShmReader::ShmReader(ShmMapping map, const ShmLayout& lay, std::int32_t pid)
    : map_(std::move(map)), hdr_(static_cast<const ShmHeader*>(map_.base())), lay_(lay), pid_(pid) {}

ShmReader ShmReader::open(const std::string& loop, const std::string& stream, std::uint32_t expected_n) {
  const std::string name = shm_name(loop, stream);
  ShmLayout lay;
  std::int32_t pid = 0;
  ShmMapping map = open_validated(name, ShmMapping::Access::read_only, &lay, &pid);
  ShmReader r(std::move(map), lay, pid);
  if (expected_n != 0 && r.lay_.n != expected_n)
    throw ShmError("/" + name + ": bad shape: n = " + std::to_string(r.lay_.n) + " values per frame, expected n = " +
                   std::to_string(expected_n));
  return r;
}

ShmReader ShmReader::open(const std::string& loop, const std::string& stream, std::uint32_t expected_n,
                          ElemType expected_type) {
  ShmReader r = open(loop, stream, expected_n);
  if (r.lay_.elem_type != std::uint32_t(expected_type))
    throw ShmError("/" + r.name() + ": element type " + elem_name(r.lay_.elem_type) + ", expected " +
                   elem_name(std::uint32_t(expected_type)));
  return r;
}

bool ShmReader::intact() noexcept {
  if (!corrupt_ && (map_.faulted() || !lay_.matches(*hdr_))) corrupt_ = true;
  return !corrupt_;
}

std::uint64_t ShmReader::frame_counter() const noexcept {
  return hdr_->frame_counter.load(std::memory_order_acquire);
}

ShmStatus ShmReader::copy_slot(std::uint64_t frame, void* out, FrameMeta* meta) noexcept {
  ShmSlot* s = slot_at(map_.base(), lay_, (frame - 1) % lay_.slots);
  const std::size_t bytes = std::size_t(lay_.n) * lay_.elem_bytes;
  for (int attempt = 0; attempt < kReadRetries; ++attempt) {
    const std::uint64_t s1 = s->seq.load(std::memory_order_acquire);
    if (s1 & 1u) {
      shm_util::cpu_relax();
      continue;
    }
    const FrameMeta m{load_word(&s->frame), load_word(&s->time_ns), load_word(&s->source_ns),
                      load_word(&s->tag),   load_word(&s->aux),     load_word(&s->flags)};
    shm_util::seq_copy_out(out, slot_data(s), bytes);
    std::atomic_thread_fence(std::memory_order_acquire);  // orders the copy before the re-check
    if (s->seq.load(std::memory_order_relaxed) != s1) continue;  // overwritten while copying
    if (m.frame != frame) return m.frame > frame ? ShmStatus::overwritten : ShmStatus::no_frame;
    if (meta) *meta = m;
    return ShmStatus::ok;
  }
  return ShmStatus::busy;
}

ShmStatus ShmReader::read_latest_bytes(void* out, std::size_t n, ElemType type, FrameMeta* meta) noexcept {
  if (n != lay_.n || std::uint32_t(type) != lay_.elem_type || out == nullptr) return ShmStatus::size_mismatch;
  if (!intact()) return ShmStatus::corrupt;
  for (int attempt = 0; attempt < kReadRetries; ++attempt) {
    const std::uint64_t c = hdr_->frame_counter.load(std::memory_order_acquire);
    if (c == 0) return ShmStatus::no_frame;
    const ShmStatus st = copy_slot(c, out, meta);
    if (st != ShmStatus::overwritten) return intact() ? st : ShmStatus::corrupt;
    // lapped between the counter and the copy: retry
  }
  return ShmStatus::busy;
}

ShmStatus ShmReader::read_frame_bytes(std::uint64_t frame, void* out, std::size_t n, ElemType type,
                                      FrameMeta* meta) noexcept {
  if (n != lay_.n || std::uint32_t(type) != lay_.elem_type || out == nullptr) return ShmStatus::size_mismatch;
  if (!intact()) return ShmStatus::corrupt;
  const std::uint64_t c = hdr_->frame_counter.load(std::memory_order_acquire);
  if (frame == 0 || frame > c) return ShmStatus::no_frame;
  if (c - frame >= lay_.slots) return ShmStatus::overwritten;
  const ShmStatus st = copy_slot(frame, out, meta);
  return intact() ? st : ShmStatus::corrupt;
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
    if (!intact()) return ShmStatus::corrupt;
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
    // Futex: sleep until the word changes or the time is up (at most 10 ms a
    // time, so that a header rewritten meanwhile is noticed). The writer
    // stores the counter before the word: a stale word here means a new
    // counter below, and a word changed after this load fails FUTEX_WAIT.
    auto left = timeout - used;
    if (left > std::chrono::milliseconds(10)) left = std::chrono::milliseconds(10);
    const timespec ts{time_t(left.count() / 1000000000LL), long(left.count() % 1000000000LL)};
    const std::uint32_t w = hdr_->futex_word.load(std::memory_order_seq_cst);
    if (hdr_->frame_counter.load(std::memory_order_acquire) <= after) futex(&hdr_->futex_word, FUTEX_WAIT, w, &ts);
  }
}

}  // namespace aopredict
