#pragma once
// POSIX shared-memory frame stream "aopredict.<loop>.<stream>": a ring of
// slots, each guarded by a per-slot seqlock, plus one global frame counter.
// One writer process (it holds the segment's writer lock), any number of
// readers (read-only mappings). Per-frame calls (write, read_latest,
// read_frame, wait_next) never allocate, lock or throw; create/open throw
// ShmError with a clear message.
//
// Layout fields are validated once at open and copied into the object; no
// layout field is ever read from shared memory again. A header that changes
// afterwards (another process rewrote it, or truncated the segment) makes
// every later call return ShmStatus::corrupt.
#include <atomic>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <string>
#include <utility>

#include "aopredict/shm_segment.hpp"

namespace aopredict {

enum class ElemType : std::uint32_t { float32 = 1, float64 = 2 };
// Bytes per value; 0 for an unknown type.
std::uint32_t elem_size(std::uint32_t elem_type) noexcept;
const char* elem_name(std::uint32_t elem_type) noexcept;

// size_mismatch: wrong count or element type; overwritten: the frame asked
// for has left the ring; corrupt: the header changed after open (the stream
// is unusable until re-opened).
enum class ShmStatus : int { ok = 0, no_frame = 1, size_mismatch = 2, busy = 3, timeout = 4, overwritten = 5, corrupt = 6 };
const char* to_string(ShmStatus s) noexcept;

enum class WaitMode : int { spin = 0, futex = 1 };

constexpr std::uint64_t kShmMagic = 0x4d48535044455250ull;  // "PREDPSHM" little-endian
constexpr std::uint32_t kShmVersion = 3;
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
  std::int32_t writer_pid;       // informational: the writer lock is the authority
  std::uint64_t slot_stride;     // bytes per slot, multiple of 64
  std::uint64_t payload_offset;  // first slot, multiple of 64
  std::uint64_t total_size;      // bytes of the segment
  alignas(64) std::atomic<std::uint64_t> frame_counter;  // frames published; latest is in slot (c-1) % slots
  std::atomic<std::uint32_t> futex_word;                 // low 32 bits of frame_counter, for FUTEX_WAIT
  std::uint32_t reserved;                                // zero
};

// Per-frame flags (FrameMeta::flags). On the daemon's dm and telemetry
// streams they say how the frame was made (docs/rtc.md, "Validity word").
enum FrameFlag : std::uint64_t {
  frame_replaced = 1u << 0,  // bad WFS frame (NaN/Inf): the last good one was used
  frame_gap = 1u << 1,       // first frame after missed WFS frames (history filled or reset)
  frame_swap = 1u << 2,      // first frame predicted with a newly swapped filter
  frame_clipped = 1u << 3,   // command clipped (or a non-finite value held)
  frame_reset = 1u << 4,     // history and POL state reset (long gap, stall or resume)
  frame_stale = 1u << 5,     // WFS frame older than the newest (re-delivered) or clock jumped back
  frame_unacked = 1u << 6,   // dm_ack on, but the WFS frame names no command the daemon knows
  frame_saturated = 1u << 7, // command limited at the DM's stroke (dm_stroke)
  frame_fallback = 1u << 8,  // command from the fallback filter: the other sensor was stale
};
// Frames whose POL must not be learned from (the trainer also skips the
// order + lag frames after each).
constexpr std::uint64_t kFrameInvalid =
    frame_replaced | frame_gap | frame_reset | frame_stale | frame_unacked | frame_saturated;

// What travels with each frame besides its values (meaning per stream: docs/rtc.md).
struct FrameMeta {
  std::uint64_t frame = 0;      // number in this stream, 1-based
  std::uint64_t time_ns = 0;    // CLOCK_MONOTONIC when written
  std::uint64_t source_ns = 0;  // e.g. arrival time of the frame this one answers
  std::uint64_t tag = 0;        // e.g. the WFS frame answered
  std::uint64_t aux = 0;        // e.g. the filter generation
  std::uint64_t flags = 0;      // FrameFlag bits
};

// Slot header; the frame data follows at offset 64 within the slot. Every
// field but seq is accessed through shm_util's seqlock word copies.
struct alignas(64) ShmSlot {
  std::atomic<std::uint64_t> seq;  // odd while being written
  std::uint64_t frame;             // frame number held (1-based)
  std::uint64_t time_ns, source_ns, tag, aux, flags;
};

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

// The layout of a stream, validated once and kept privately.
struct ShmLayout {
  std::uint32_t elem_type = 0, n = 0, slots = 0, elem_bytes = 0;
  std::uint64_t slot_stride = 0, payload_offset = 0, total_size = 0;
  static ShmLayout of(const ShmHeader& h) noexcept;
  // True while the shared header still says exactly this.
  bool matches(const ShmHeader& h) const noexcept;
};

class ShmWriter {
 public:
  // Creates the segment (O_EXCL, shm_mode(), fully allocated, writer lock);
  // throws ShmError if it exists.
  static ShmWriter create(const std::string& loop, const std::string& stream, std::uint32_t n, std::uint32_t slots,
                          ElemType type = ElemType::float32);
  // Re-attaches to an existing segment of this shape whose writer is gone
  // (frames continue from its counter), or creates it when missing. Throws
  // ShmError if it is invalid, not ours, of another shape, or another writer
  // holds its lock (the message names that writer's pid).
  static ShmWriter attach(const std::string& loop, const std::string& stream, std::uint32_t n, std::uint32_t slots,
                          ElemType type = ElemType::float32);
  ShmWriter(ShmWriter&& o) noexcept = default;
  ShmWriter& operator=(ShmWriter&&) = delete;
  ShmWriter(const ShmWriter&) = delete;

  // Publishes the next frame, stamped with time_ns = now. size_mismatch if n
  // or the element type differs. corrupt: the frame was written (with the
  // private layout), but the shared header no longer matches it, so readers
  // will refuse the stream.
  ShmStatus write(const float* data, std::size_t n, std::uint64_t tag = 0, std::uint64_t aux = 0,
                  std::uint64_t source_ns = 0, std::uint64_t flags = 0) noexcept;
  ShmStatus write(const double* data, std::size_t n, std::uint64_t tag = 0, std::uint64_t aux = 0,
                  std::uint64_t source_ns = 0, std::uint64_t flags = 0) noexcept;

  std::uint32_t n() const noexcept { return lay_.n; }
  ElemType type() const noexcept { return ElemType(lay_.elem_type); }
  std::uint32_t slots() const noexcept { return lay_.slots; }
  std::uint64_t frame_counter() const noexcept { return counter_; }
  const std::string& name() const noexcept { return map_.name(); }

 private:
  ShmWriter(ShmMapping map, const ShmLayout& lay, std::uint64_t counter);
  ShmStatus write_bytes(const void* data, std::size_t n, ElemType type, std::uint64_t tag, std::uint64_t aux,
                        std::uint64_t source_ns, std::uint64_t flags) noexcept;
  ShmMapping map_;
  ShmHeader* hdr_;
  ShmLayout lay_;
  std::uint64_t counter_;  // frames published: ours alone, never re-read
};

class ShmReader {
 public:
  // Opens (read-only) and validates the header; throws ShmError with the
  // reason. expected_n > 0 also refuses a stream of another shape, and
  // expected_type one of another element type.
  static ShmReader open(const std::string& loop, const std::string& stream, std::uint32_t expected_n = 0);
  static ShmReader open(const std::string& loop, const std::string& stream, std::uint32_t expected_n,
                        ElemType expected_type);
  ShmReader(ShmReader&& o) noexcept = default;
  ShmReader& operator=(ShmReader&&) = delete;
  ShmReader(const ShmReader&) = delete;

  // Copies the newest frame into out (n values); *meta gets its metadata.
  // no_frame before the first write, busy if the writer kept lapping us,
  // size_mismatch for another n or element type, corrupt if the header changed.
  ShmStatus read_latest(float* out, std::size_t n, FrameMeta* meta) noexcept;
  ShmStatus read_latest(double* out, std::size_t n, FrameMeta* meta) noexcept;
  ShmStatus read_latest(float* out, std::size_t n, std::uint64_t* frame) noexcept;
  // Copies frame number `frame` (1-based): no_frame if not yet written,
  // overwritten if it has left the ring.
  ShmStatus read_frame(std::uint64_t frame, float* out, std::size_t n, FrameMeta* meta) noexcept;
  ShmStatus read_frame(std::uint64_t frame, double* out, std::size_t n, FrameMeta* meta) noexcept;
  // Waits until frame_counter > after; *counter gets the new value. The
  // futex wait needs no write to the segment (the writer always wakes).
  ShmStatus wait_next(std::uint64_t after, std::chrono::nanoseconds timeout, std::uint64_t* counter,
                      WaitMode mode = WaitMode::spin) noexcept;

  // False once the header changed under us (latched).
  bool intact() noexcept;
  std::uint32_t n() const noexcept { return lay_.n; }
  ElemType type() const noexcept { return ElemType(lay_.elem_type); }
  std::uint32_t slots() const noexcept { return lay_.slots; }
  std::int32_t writer_pid() const noexcept { return pid_; }
  std::uint64_t frame_counter() const noexcept;
  const ShmLayout& layout() const noexcept { return lay_; }
  const ShmMapping& mapping() const noexcept { return map_; }
  const std::string& name() const noexcept { return map_.name(); }

 private:
  ShmReader(ShmMapping map, const ShmLayout& lay, std::int32_t pid);
  ShmStatus copy_slot(std::uint64_t frame, void* out, FrameMeta* meta) noexcept;
  ShmStatus read_latest_bytes(void* out, std::size_t n, ElemType type, FrameMeta* meta) noexcept;
  ShmStatus read_frame_bytes(std::uint64_t frame, void* out, std::size_t n, ElemType type, FrameMeta* meta) noexcept;
  ShmMapping map_;
  const ShmHeader* hdr_;
  ShmLayout lay_;
  std::int32_t pid_;
  bool corrupt_ = false;
};

}  // namespace aopredict
