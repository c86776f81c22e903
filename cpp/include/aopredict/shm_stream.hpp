#pragma once
// POSIX shared-memory frame stream "aopredict.<loop>.<stream>": a ring of
// slots, each guarded by a per-slot seqlock, plus one global frame counter.
// One writer process, any number of readers. Per-frame calls (write,
// read_latest, wait_next) never allocate, lock or throw; create/open throw
// ShmError with a clear message.

#include <atomic>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <stdexcept>
#include <string>
#include <utility>

namespace aopredict {

struct ShmError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

enum class ElemType : std::uint32_t { float32 = 1, float64 = 2 };
// Bytes per value; 0 for an unknown type.
std::uint32_t elem_size(std::uint32_t elem_type) noexcept;
const char* elem_name(std::uint32_t elem_type) noexcept;

// size_mismatch: wrong count or element type; overwritten: the frame asked
// for has left the ring.
enum class ShmStatus : int { ok = 0, no_frame = 1, size_mismatch = 2, busy = 3, timeout = 4, overwritten = 5 };
const char* to_string(ShmStatus s) noexcept;

enum class WaitMode : int { spin = 0, futex = 1 };

constexpr std::uint64_t kShmMagic = 0x4d48535044455250ull;  // "PREDPSHM" little-endian
constexpr std::uint32_t kShmVersion = 2;
constexpr std::uint32_t kShmMaxN = 1u << 24;      // values per frame
constexpr std::uint32_t kShmMaxSlots = 1u << 16;

// Segment header, at offset 0. Fixed fields first, counters on their own line.
struct alignas(64) ShmHeader {
  std::uint64_t magic;           // written last by the creator (release)
  std::uint32_t version;
  std::uint32_t header_size;     // sizeof(ShmHeader)
  std::uint32_t elem_type;       // ElemType
  std::uint32_t n;               // values per frame
  std::uint32_t slots;
  std::int32_t writer_pid;
  std::uint64_t slot_stride;     // bytes per slot, multiple of 64
  std::uint64_t payload_offset;  // first slot, multiple of 64
  std::uint64_t total_size;      // bytes of the segment
  alignas(64) std::atomic<std::uint64_t> frame_counter;  // frames published; latest is in slot (c-1) % slots
  std::atomic<std::uint32_t> futex_word;                 // low 32 bits of frame_counter, for FUTEX_WAIT
  std::atomic<std::uint32_t> waiters;                    // readers in FUTEX_WAIT
};

// What travels with each frame besides its values (meaning per stream: docs/rtc.md).
struct FrameMeta {
  std::uint64_t frame = 0;      // number in this stream, 1-based
  std::uint64_t time_ns = 0;    // CLOCK_MONOTONIC when written
  std::uint64_t source_ns = 0;  // e.g. arrival time of the frame this one answers
  std::uint64_t tag = 0;        // e.g. the WFS frame answered
  std::uint64_t aux = 0;        // e.g. the filter generation
};

// Slot header; the frame data follows at offset 64 within the slot.
struct alignas(64) ShmSlot {
  std::atomic<std::uint64_t> seq;  // odd while being written
  std::uint64_t frame;             // frame number held (1-based)
  std::uint64_t time_ns, source_ns, tag, aux;
};

// True if a process with this pid exists (kill(pid, 0); EPERM counts as alive).
bool process_alive(std::int32_t pid) noexcept;

// CLOCK_MONOTONIC in ns (Python's time.monotonic_ns on Linux).
std::uint64_t monotonic_ns() noexcept;

static_assert(std::atomic<std::uint64_t>::is_always_lock_free, "shm counters need lock-free 64-bit atomics");
static_assert(sizeof(ShmHeader) == 128 && sizeof(ShmSlot) == 64, "segment layout changed");

// "aopredict.<loop>.<stream>"; loop and stream: [A-Za-z0-9_-]{1,64}. Throws ShmError.
std::string shm_name(const std::string& loop, const std::string& stream);
// Layout of a stream of n values and `slots` slots.
std::uint64_t shm_slot_stride(std::uint32_t n, ElemType type = ElemType::float32) noexcept;
std::uint64_t shm_total_size(std::uint32_t n, std::uint32_t slots, ElemType type = ElemType::float32) noexcept;
// Every header field against the segment size; "" when valid, else why not.
std::string validate_header(const ShmHeader& h, std::uint64_t segment_size);
// Remove the segment; true if it existed.
bool shm_unlink(const std::string& loop, const std::string& stream);

// Plumbing shared by every segment kind (frame streams, filter channel).
// Creates /name with O_EXCL, mode 0600, sized (zero-filled) and mapped
// read-write; on failure removes it again and throws ShmError.
void* shm_create_mapped(const std::string& name, std::uint64_t size);
// Opens /name read-write and maps all of it; *size gets its size. Throws
// ShmError if it is missing or smaller than min_size.
void* shm_open_mapped(const std::string& name, std::uint64_t min_size, std::uint64_t* size);

// The mapping of one named segment: unmapped on destruction, move-only.
class ShmMapping {
 public:
  ShmMapping(std::string name, void* base, std::size_t size) noexcept
      : name_(std::move(name)), base_(base), size_(size) {}
  ShmMapping(ShmMapping&& o) noexcept;
  ShmMapping& operator=(ShmMapping&&) = delete;
  ShmMapping(const ShmMapping&) = delete;
  ~ShmMapping();  // unmaps; does not unlink

  void* base() const noexcept { return base_; }
  std::size_t size() const noexcept { return size_; }
  const std::string& name() const noexcept { return name_; }

 private:
  std::string name_;
  void* base_;
  std::size_t size_;
};

class ShmWriter {
 public:
  // Creates the segment (O_EXCL, mode 0600); throws ShmError if it exists.
  static ShmWriter create(const std::string& loop, const std::string& stream, std::uint32_t n, std::uint32_t slots,
                          ElemType type = ElemType::float32);
  // Re-attaches to an existing segment of this shape after its writer died
  // (frames continue from its counter), or creates it when missing. Throws
  // ShmError if it is invalid, of another shape, or its writer is alive.
  static ShmWriter attach(const std::string& loop, const std::string& stream, std::uint32_t n, std::uint32_t slots,
                          ElemType type = ElemType::float32);
  ShmWriter(ShmWriter&& o) noexcept = default;
  ShmWriter& operator=(ShmWriter&&) = delete;
  ShmWriter(const ShmWriter&) = delete;

  // Publishes the next frame, stamped with time_ns = now. size_mismatch if n
  // or the element type differs.
  ShmStatus write(const float* data, std::size_t n, std::uint64_t tag = 0, std::uint64_t aux = 0,
                  std::uint64_t source_ns = 0) noexcept;
  ShmStatus write(const double* data, std::size_t n, std::uint64_t tag = 0, std::uint64_t aux = 0,
                  std::uint64_t source_ns = 0) noexcept;

  std::uint32_t n() const noexcept { return hdr_->n; }
  ElemType type() const noexcept { return ElemType(hdr_->elem_type); }
  std::uint32_t slots() const noexcept { return hdr_->slots; }
  std::uint64_t frame_counter() const noexcept { return hdr_->frame_counter.load(std::memory_order_acquire); }
  const std::string& name() const noexcept { return map_.name(); }

 private:
  ShmWriter(std::string name, void* base, std::size_t size);
  ShmStatus write_bytes(const void* data, std::size_t n, ElemType type, std::uint64_t tag, std::uint64_t aux,
                        std::uint64_t source_ns) noexcept;
  ShmMapping map_;
  ShmHeader* hdr_;
};

class ShmReader {
 public:
  // Opens and validates the header; throws ShmError with the reason. Maps
  // read-write only so that a futex waiter can register in `waiters`.
  // expected_n > 0 also refuses a stream of another shape.
  static ShmReader open(const std::string& loop, const std::string& stream, std::uint32_t expected_n = 0);
  ShmReader(ShmReader&& o) noexcept = default;
  ShmReader& operator=(ShmReader&&) = delete;
  ShmReader(const ShmReader&) = delete;

  // Copies the newest frame into out (n values); *meta gets its metadata.
  // no_frame before the first write, busy if the writer kept lapping us,
  // size_mismatch for another n or element type.
  ShmStatus read_latest(float* out, std::size_t n, FrameMeta* meta) noexcept;
  ShmStatus read_latest(double* out, std::size_t n, FrameMeta* meta) noexcept;
  ShmStatus read_latest(float* out, std::size_t n, std::uint64_t* frame) noexcept;
  // Copies frame number `frame` (1-based): no_frame if not yet written,
  // overwritten if it has left the ring.
  ShmStatus read_frame(std::uint64_t frame, float* out, std::size_t n, FrameMeta* meta) noexcept;
  ShmStatus read_frame(std::uint64_t frame, double* out, std::size_t n, FrameMeta* meta) noexcept;
  // Waits until frame_counter > after; *counter gets the new value.
  ShmStatus wait_next(std::uint64_t after, std::chrono::nanoseconds timeout, std::uint64_t* counter,
                      WaitMode mode = WaitMode::spin) noexcept;

  std::uint32_t n() const noexcept { return hdr_->n; }
  ElemType type() const noexcept { return ElemType(hdr_->elem_type); }
  std::uint32_t slots() const noexcept { return hdr_->slots; }
  std::int32_t writer_pid() const noexcept { return hdr_->writer_pid; }
  std::uint64_t frame_counter() const noexcept { return hdr_->frame_counter.load(std::memory_order_acquire); }
  const ShmHeader& header() const noexcept { return *hdr_; }
  const std::string& name() const noexcept { return map_.name(); }

 private:
  ShmReader(std::string name, void* base, std::size_t size);
  ShmStatus copy_slot(std::uint64_t frame, void* out, FrameMeta* meta) noexcept;
  ShmStatus read_latest_bytes(void* out, std::size_t n, ElemType type, FrameMeta* meta) noexcept;
  ShmStatus read_frame_bytes(std::uint64_t frame, void* out, std::size_t n, ElemType type, FrameMeta* meta) noexcept;
  ShmMapping map_;
  ShmHeader* hdr_;
};

}  // namespace aopredict
