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
//    count, CRC, finite values, its meaning and gain limits: FilterChecks);
//    only a verified copy reaches the staging FilterMatrix. A torn, partial,
//    mixed or mismatched filter is never returned.
//  * Every filter carries its meaning: the header names the loop and the
//    dims (m_out, m_in, order), each slot the lag and the POL delay it was
//    trained for. The layout is validated once at open and kept privately.
#include <atomic>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <string>
#include <vector>

#include "aopredict/filter_matrix.hpp"
#include "aopredict/shm_stream.hpp"

namespace aopredict {

constexpr std::uint64_t kFilterMagic = 0x544c465044455250ull;  // "PREDPFLT" little-endian
constexpr std::uint32_t kFilterVersion = 2;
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
  char loop[64];  // the loop's name, NUL-padded (not terminated when 64 long)
  alignas(64) std::atomic<std::uint64_t> published;  // (generation << 1) | active slot
};

// Slot header; the row-major float32 matrix follows at offset 64.
struct alignas(64) FilterSlot {
  std::atomic<std::uint64_t> seq;  // odd while being written
  std::uint64_t generation;
  std::uint32_t count;  // floats in the payload
  std::uint32_t crc;    // CRC-32 (IEEE) of the count*4 payload bytes
  double lag;           // prediction lag the filter was trained for, frames
  double pol_delay;     // POL delay of the telemetry it was trained on, frames
};

static_assert(sizeof(FilterHeader) == 192 && sizeof(FilterSlot) == 64, "filter segment layout changed");

// corrupt: the header changed after open (re-open the channel).
enum class FilterStatus : int { ok = 0, no_update = 1, busy = 2, rejected = 3, shape_mismatch = 4, corrupt = 5 };
const char* to_string(FilterStatus s) noexcept;

// What the consumer accepts. NaN lag / pol_delay: any. The gains of F
// (m_out, order*m_in), F_j its m_out x m_in block at delay j:
//  * noise gain of a row r: sum over its columns of F[r, c]^2 (the white-noise
//    amplification of that output; 1 for the integrator [I, 0, ...]);
//  * DC gain: || sum_j F_j ||_2, the largest RMS amplification of a constant
//    (static) input (1 for the integrator): sqrt(||G||_1 ||G||_inf) when that
//    upper bound is within the limit, else power iteration from a random start.
struct FilterChecks {
  double lag = std::numeric_limits<double>::quiet_NaN();
  double pol_delay = std::numeric_limits<double>::quiet_NaN();
  double noise_gain_max = std::numeric_limits<double>::infinity();
  double dc_gain_max = std::numeric_limits<double>::infinity();
};
// Largest noise gain over the rows, and the DC gain, of a row-major F. The
// DC gain needs scratch: g (m_out*m_in), u (m_out) and v (m_in) doubles.
double filter_noise_gain(const float* rowmajor, int m_out, int m_in, int order) noexcept;
// bound_ok: a caller's limit; once the upper bound sqrt(||G||_1 ||G||_inf) is
// within it, that bound is returned without iterating.
double filter_dc_gain(const float* rowmajor, int m_out, int m_in, int order, double* g, double* u, double* v,
                      double bound_ok = 0) noexcept;
double filter_dc_gain(const float* rowmajor, int m_out, int m_in, int order);  // allocates its scratch

// CRC-32 (IEEE 802.3, reflected 0xEDB88320; equals zlib's crc32).
std::uint32_t crc32_ieee(const void* data, std::size_t bytes) noexcept;
std::uint64_t filter_total_size(std::uint32_t capacity) noexcept;
// Every header field against the segment size; "" when valid, else why not.
std::string validate_filter_header(const FilterHeader& h, std::uint64_t segment_size);
// Removes aopredict.<loop>.filter; true if it existed.
bool filter_channel_unlink(const std::string& loop);

class FilterPublisher {
 public:
  // Creates the segment (O_EXCL, shm_mode(), writer lock); throws ShmError
  // if it exists or the dims are bad.
  static FilterPublisher create(const std::string& loop, int m_out, int m_in, int order);
  // Re-attaches to an existing segment of these dims (generations continue).
  // Throws ShmError if another publisher holds the channel's writer lock (it
  // has one writer; the message names its pid), or if it is not ours.
  static FilterPublisher open(const std::string& loop, int m_out, int m_in, int order);
  FilterPublisher(FilterPublisher&& o) noexcept = default;
  // Detaches: writer_pid goes back to 0 and the lock is released.
  ~FilterPublisher();
  FilterPublisher& operator=(FilterPublisher&&) = delete;
  FilterPublisher(const FilterPublisher&) = delete;

  // Writes the inactive slot, then publishes it; returns the new generation.
  // lag (> 0) and pol_delay (>= 1) say what the filter was trained for.
  // Throws std::invalid_argument if n != m_out*m_in*order, rowmajor is null
  // or lag / pol_delay are out of range. Values are not checked here: the
  // consumer verifies.
  std::uint64_t publish(const float* rowmajor, std::size_t n, double lag, double pol_delay);

  std::uint64_t generation() const noexcept { return generation_; }
  std::uint32_t capacity() const noexcept { return capacity_; }
  const std::string& name() const noexcept { return map_.name(); }

 private:
  FilterPublisher(ShmMapping map, std::uint32_t capacity, std::uint64_t published);
  ShmMapping map_;
  FilterHeader* hdr_;
  std::uint32_t capacity_;
  std::uint64_t slot_stride_, payload_offset_;
  std::uint64_t published_;  // our last published word: only we store it
  std::uint64_t generation_;
};

class FilterConsumer {
 public:
  // Opens (read-only) and validates the header, refusing other dims or a
  // channel of another loop; throws ShmError. adopt_existing = false skips
  // the generation published at open (a stale channel's filter is not used).
  static FilterConsumer open(const std::string& loop, int m_out, int m_in, int order,
                             const FilterChecks& checks = FilterChecks{}, bool adopt_existing = true);
  FilterConsumer(FilterConsumer&& o) noexcept = default;
  FilterConsumer& operator=(FilterConsumer&&) = delete;
  FilterConsumer(const FilterConsumer&) = delete;

  // If a generation newer than the last one seen is published: copy, verify,
  // and fill staging in place (no allocation; staging must have the
  // channel's shape, else shape_mismatch). ok: staging holds it and
  // *generation its number. rejected: failed a check, counted, staging
  // untouched and that generation skipped. busy: the publisher kept
  // overwriting; retry later. no_update: nothing new. corrupt: the header
  // changed after open (latched; re-open the channel).
  FilterStatus poll(FilterMatrix& staging, std::uint64_t* generation) noexcept;
  // False once the header changed under us (latched).
  bool intact() noexcept;
  // Treat what is published now as seen (a stale channel's filter is not used).
  void skip_published() noexcept;

  std::uint64_t rejects() const noexcept { return rejects_; }
  std::uint64_t accepted() const noexcept { return accepted_; }
  // Why the last reject happened ("" if none yet).
  const char* last_reject() const noexcept { return why_; }
  std::uint64_t published_generation() const noexcept {
    return hdr_->published.load(std::memory_order_acquire) >> 1;
  }
  int m_out() const noexcept { return m_out_; }
  int m_in() const noexcept { return m_in_; }
  int order() const noexcept { return order_; }
  const FilterChecks& checks() const noexcept { return checks_; }
  const ShmMapping& mapping() const noexcept { return map_; }
  const std::string& name() const noexcept { return map_.name(); }

 private:
  FilterConsumer(ShmMapping map, int m_out, int m_in, int order, const FilterChecks& checks);
  const char* verify(std::uint64_t gen, std::uint64_t slot_gen, std::uint32_t count, std::uint32_t crc, double lag,
                     double pol_delay) noexcept;
  ShmMapping map_;
  const FilterHeader* hdr_;
  int m_out_, m_in_, order_;
  std::uint32_t capacity_;
  std::uint64_t slot_stride_, payload_offset_;
  FilterChecks checks_;
  bool corrupt_ = false;
  char why_[160] = {};      // the last reject's reason
  std::vector<float> buf_;  // private copy, preallocated at open
  std::vector<double> g_, u_, v_;  // DC-gain scratch
  std::uint64_t seen_ = 0;  // the published word last taken or rejected (0: none)
  std::uint64_t rejects_ = 0, accepted_ = 0;
};

}  // namespace aopredict
