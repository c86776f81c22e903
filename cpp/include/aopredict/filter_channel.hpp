#pragma once
// The filter channel "aopredict.<loop>.filter": one publisher (the live
// trainer), one consumer (the daemon's helper thread), two slots.
//
// Protocol (DESIGN.md, "Shared memory"):
//  * The published word packs (generation << 1) | active slot into one
//    64-bit atomic, stored with release ordering. Generation 0: nothing yet.
//  * RULE: the publisher only ever writes slot 1 - active, the slot that is
//    not published; the consumer only ever reads the active slot. Each slot
//    carries its generation, element count, CRC-32 (IEEE) of the payload and
//    a seqlock word (odd while being written).
//  * The consumer copies the active slot into a private buffer, then
//    re-checks the slot's seqlock and the published word: if either moved
//    (the publisher published again and began rewriting that slot), the copy
//    is discarded and retried. Only a consistent copy is verified (generation,
//    count, CRC, finite values); only a verified copy reaches the staging
//    FilterMatrix. A torn, partial or mixed filter is never returned.
#include <atomic>
#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "aopredict/filter_matrix.hpp"
#include "aopredict/shm_stream.hpp"

namespace aopredict {

constexpr std::uint64_t kFilterMagic = 0x544c465044455250ull;  // "PREDPFLT" little-endian
constexpr std::uint32_t kFilterVersion = 1;
constexpr std::uint32_t kFilterMaxElems = 1u << 26;

struct alignas(64) FilterHeader {
  std::uint64_t magic;  // written last by the creator (release)
  std::uint32_t version;
  std::uint32_t header_size;  // sizeof(FilterHeader)
  std::uint32_t elem_type;    // ElemType::float32
  std::uint32_t m_out;
  std::uint32_t m_in;
  std::uint32_t order;
  std::uint32_t capacity;  // floats per slot = m_out * m_in * order
  std::int32_t writer_pid;
  std::uint64_t slot_stride;     // bytes per slot, multiple of 64
  std::uint64_t payload_offset;  // slot 0, multiple of 64
  std::uint64_t total_size;
  alignas(64) std::atomic<std::uint64_t> published;  // (generation << 1) | active slot
};

// Slot header; the row-major float32 matrix follows at offset 64.
struct alignas(64) FilterSlot {
  std::atomic<std::uint64_t> seq;  // odd while being written
  std::uint64_t generation;
  std::uint32_t count;  // floats in the payload
  std::uint32_t crc;    // CRC-32 (IEEE) of the count*4 payload bytes
};

static_assert(sizeof(FilterHeader) == 128 && sizeof(FilterSlot) == 64, "filter segment layout changed");

enum class FilterStatus : int { ok = 0, no_update = 1, busy = 2, rejected = 3, shape_mismatch = 4 };
const char* to_string(FilterStatus s) noexcept;

// CRC-32 (IEEE 802.3, reflected 0xEDB88320; equals zlib's crc32).
std::uint32_t crc32_ieee(const void* data, std::size_t bytes) noexcept;
std::uint64_t filter_total_size(std::uint32_t capacity) noexcept;
// Every header field against the segment size; "" when valid, else why not.
std::string validate_filter_header(const FilterHeader& h, std::uint64_t segment_size);
// Removes aopredict.<loop>.filter; true if it existed.
bool filter_channel_unlink(const std::string& loop);

class FilterPublisher {
 public:
  // Creates the segment (O_EXCL, 0600); throws ShmError if it exists or the dims are bad.
  static FilterPublisher create(const std::string& loop, int m_out, int m_in, int order);
  // Re-attaches to an existing segment of these dims (generations continue).
  // Throws ShmError if another publisher process is still attached: the
  // channel has one writer.
  static FilterPublisher open(const std::string& loop, int m_out, int m_in, int order);
  FilterPublisher(FilterPublisher&& o) noexcept = default;
  // Detaches: writer_pid goes back to 0, so that the next publisher may open.
  ~FilterPublisher();
  FilterPublisher& operator=(FilterPublisher&&) = delete;
  FilterPublisher(const FilterPublisher&) = delete;

  // Writes the inactive slot, then publishes it; returns the new generation.
  // Throws std::invalid_argument if n != m_out*m_in*order or rowmajor is null.
  // Values are not checked here: the consumer verifies.
  std::uint64_t publish(const float* rowmajor, std::size_t n);

  std::uint64_t generation() const noexcept { return hdr_->published.load(std::memory_order_acquire) >> 1; }
  std::uint32_t capacity() const noexcept { return hdr_->capacity; }
  const std::string& name() const noexcept { return map_.name(); }

 private:
  FilterPublisher(std::string name, void* base, std::size_t size);
  ShmMapping map_;
  FilterHeader* hdr_;
};

class FilterConsumer {
 public:
  // Opens and validates the header, refusing other dims; throws ShmError.
  static FilterConsumer open(const std::string& loop, int m_out, int m_in, int order);
  FilterConsumer(FilterConsumer&& o) noexcept = default;
  FilterConsumer& operator=(FilterConsumer&&) = delete;
  FilterConsumer(const FilterConsumer&) = delete;

  // If a generation newer than the last one seen is published: copy, verify,
  // and fill staging in place (no allocation; staging must have the
  // channel's shape, else shape_mismatch). ok: staging holds it and
  // *generation its number. rejected: failed a check, counted, staging
  // untouched and that generation skipped. busy: the publisher kept
  // overwriting; retry later. no_update: nothing new.
  FilterStatus poll(FilterMatrix& staging, std::uint64_t* generation) noexcept;

  std::uint64_t rejects() const noexcept { return rejects_; }
  std::uint64_t accepted() const noexcept { return accepted_; }
  // Why the last reject happened ("" if none yet).
  const char* last_reject() const noexcept { return last_reject_; }
  std::uint64_t published_generation() const noexcept {
    return hdr_->published.load(std::memory_order_acquire) >> 1;
  }
  int m_out() const noexcept { return int(hdr_->m_out); }
  int m_in() const noexcept { return int(hdr_->m_in); }
  int order() const noexcept { return int(hdr_->order); }
  const std::string& name() const noexcept { return map_.name(); }

 private:
  FilterConsumer(std::string name, void* base, std::size_t size);
  ShmMapping map_;
  FilterHeader* hdr_;
  std::vector<float> buf_;  // private copy, preallocated at open
  std::uint64_t seen_ = 0;  // newest generation taken or rejected
  std::uint64_t rejects_ = 0, accepted_ = 0;
  const char* last_reject_ = "";
};

}  // namespace aopredict
