// Two-slot filter channel: CRC-32, header validation, publish and verified poll.
#include "aopredict/filter_channel.hpp"

#include <sys/mman.h>
#include <unistd.h>

#include <array>
#include <cmath>
#include <cstring>
#include <stdexcept>
#include <utility>

#include "shm_util.hpp"

namespace aopredict {

namespace {

using shm_util::kAlign;
using shm_util::round_up;
constexpr int kPollRetries = 16;
const char* const kStream = "filter";

constexpr std::array<std::uint32_t, 256> make_crc_table() {
  std::array<std::uint32_t, 256> t{};
  for (std::uint32_t i = 0; i < 256; ++i) {
    std::uint32_t c = i;
    for (int k = 0; k < 8; ++k) c = (c & 1u) ? (0xEDB88320u ^ (c >> 1)) : (c >> 1);
    t[i] = c;
  }
  return t;
}
constexpr std::array<std::uint32_t, 256> kCrcTable = make_crc_table();

std::uint64_t slot_stride(std::uint32_t capacity) {
  return sizeof(FilterSlot) + round_up(std::uint64_t(capacity) * sizeof(float));
}

FilterSlot* slot_at(void* base, const FilterHeader* h, std::uint64_t i) {
  return reinterpret_cast<FilterSlot*>(static_cast<char*>(base) + h->payload_offset + i * h->slot_stride);
}

float* slot_data(FilterSlot* s) { return reinterpret_cast<float*>(reinterpret_cast<char*>(s) + sizeof(FilterSlot)); }

std::uint32_t checked_capacity(int m_out, int m_in, int order) {
  if (m_out < 1 || m_in < m_out || order < 1)
    throw ShmError("filter channel: bad dims m_out = " + std::to_string(m_out) + ", m_in = " + std::to_string(m_in) +
                   ", order = " + std::to_string(order) + " (need m_out >= 1, m_in >= m_out, order >= 1)");
  const std::uint64_t n = std::uint64_t(m_out) * std::uint64_t(m_in) * std::uint64_t(order);
  if (n > kFilterMaxElems)
    throw ShmError("filter channel: " + std::to_string(n) + " values exceed the limit of " +
                   std::to_string(kFilterMaxElems));
  return std::uint32_t(n);
}

// Maps and validates an existing channel with the expected dims.
void* open_validated(const std::string& name, int m_out, int m_in, int order, std::uint64_t* size) {
  void* base = shm_open_mapped(name, sizeof(FilterHeader), size);
  const auto* h = static_cast<const FilterHeader*>(base);
  // Acquire on the magic pairs with the creator's release store.
  (void)reinterpret_cast<const std::atomic<std::uint64_t>*>(&h->magic)->load(std::memory_order_acquire);
  std::string why = validate_filter_header(*h, *size);
  if (why.empty() && (h->m_out != std::uint32_t(m_out) || h->m_in != std::uint32_t(m_in) ||
                      h->order != std::uint32_t(order)))
    why = "bad shape: m_out, m_in, order = " + std::to_string(h->m_out) + ", " + std::to_string(h->m_in) + ", " +
          std::to_string(h->order) + ", expected " + std::to_string(m_out) + ", " + std::to_string(m_in) + ", " +
          std::to_string(order);
  if (!why.empty()) {
    munmap(base, *size);
    throw ShmError("/" + name + ": " + why);
  }
  return base;
}

}  // namespace

const char* to_string(FilterStatus s) noexcept {
  switch (s) {
    case FilterStatus::ok: return "ok";
    case FilterStatus::no_update: return "no_update";
    case FilterStatus::busy: return "busy";
    case FilterStatus::rejected: return "rejected";
    case FilterStatus::shape_mismatch: return "shape_mismatch";
  }
  return "unknown";
}

std::uint32_t crc32_ieee(const void* data, std::size_t bytes) noexcept {
  const auto* p = static_cast<const unsigned char*>(data);
  std::uint32_t c = 0xFFFFFFFFu;
  for (std::size_t i = 0; i < bytes; ++i) c = kCrcTable[(c ^ p[i]) & 0xFFu] ^ (c >> 8);
  return c ^ 0xFFFFFFFFu;
}

std::uint64_t filter_total_size(std::uint32_t capacity) noexcept {
  return round_up(sizeof(FilterHeader)) + 2 * slot_stride(capacity);
}

std::string validate_filter_header(const FilterHeader& h, std::uint64_t segment_size) {
  std::string why =
      shm_util::check_header_prefix(h, segment_size, kFilterMagic, kFilterVersion, "filter channel");
  if (!why.empty()) return why;
  if (h.elem_type != std::uint32_t(ElemType::float32))
    return "unsupported element type " + std::to_string(h.elem_type) + " (only float32 = 1)";
  if (h.m_out == 0 || h.m_in < h.m_out || h.order == 0)
    return "bad shape: m_out, m_in, order = " + std::to_string(h.m_out) + ", " + std::to_string(h.m_in) + ", " +
           std::to_string(h.order);
  const std::uint64_t cap = std::uint64_t(h.m_out) * h.m_in * h.order;
  if (cap > kFilterMaxElems || h.capacity != cap)
    return "bad capacity " + std::to_string(h.capacity) + " (expected m_out*m_in*order = " + std::to_string(cap) +
           ")";
  if (h.slot_stride != slot_stride(h.capacity))
    return "bad slot stride " + std::to_string(h.slot_stride) + " (expected " +
           std::to_string(slot_stride(h.capacity)) + ")";
  if (h.payload_offset != round_up(sizeof(FilterHeader)))
    return "bad payload offset " + std::to_string(h.payload_offset);
  const std::uint64_t want = filter_total_size(h.capacity);
  if (h.total_size != want)
    return "bad total size " + std::to_string(h.total_size) + " (expected " + std::to_string(want) + ")";
  if (segment_size != want)
    return "segment size " + std::to_string(segment_size) + " does not match the header (" + std::to_string(want) +
           ")";
  return "";
}

bool filter_channel_unlink(const std::string& loop) { return shm_unlink(loop, kStream); }

// ---------------------------------------------------------------- publisher

FilterPublisher::FilterPublisher(std::string name, void* base, std::size_t size)
    : map_(std::move(name), base, size), hdr_(static_cast<FilterHeader*>(base)) {}

FilterPublisher FilterPublisher::create(const std::string& loop, int m_out, int m_in, int order) {
  const std::string name = shm_name(loop, kStream);
  const std::uint32_t cap = checked_capacity(m_out, m_in, order);
  const std::uint64_t size = filter_total_size(cap);
  void* base = shm_create_mapped(name, size);
  // Zero-filled: published word 0 (nothing yet, active slot 0), seqs 0.
  auto* h = static_cast<FilterHeader*>(base);
  h->version = kFilterVersion;
  h->header_size = sizeof(FilterHeader);
  h->elem_type = std::uint32_t(ElemType::float32);
  h->m_out = std::uint32_t(m_out);
  h->m_in = std::uint32_t(m_in);
  h->order = std::uint32_t(order);
  h->capacity = cap;
  h->writer_pid = std::int32_t(getpid());
  h->slot_stride = slot_stride(cap);
  h->payload_offset = round_up(sizeof(FilterHeader));
  h->total_size = size;
  reinterpret_cast<std::atomic<std::uint64_t>*>(&h->magic)->store(kFilterMagic, std::memory_order_release);
  return FilterPublisher(name, base, std::size_t(size));
}

FilterPublisher FilterPublisher::open(const std::string& loop, int m_out, int m_in, int order) {
  const std::string name = shm_name(loop, kStream);
  checked_capacity(m_out, m_in, order);
  std::uint64_t size = 0;
  void* base = open_validated(name, m_out, m_in, order, &size);
  auto* h = static_cast<FilterHeader*>(base);
  // A killed publisher leaves its pid behind: only a live one blocks us.
  if (h->writer_pid != 0 && h->writer_pid != std::int32_t(getpid()) && process_alive(h->writer_pid)) {
    const std::int32_t pid = h->writer_pid;
    munmap(base, size);
    throw ShmError("/" + name + ": another publisher (pid " + std::to_string(pid) + ") is attached");
  }
  h->writer_pid = std::int32_t(getpid());
  return FilterPublisher(name, base, std::size_t(size));
}

FilterPublisher::~FilterPublisher() {
  if (map_.base() && hdr_->writer_pid == std::int32_t(getpid())) hdr_->writer_pid = 0;
}

std::uint64_t FilterPublisher::publish(const float* rowmajor, std::size_t n) {
  if (!rowmajor) throw std::invalid_argument("filter channel: null matrix pointer");
  if (n != hdr_->capacity)
    throw std::invalid_argument("filter channel: " + std::to_string(n) + " values, expected " +
                                std::to_string(hdr_->capacity) + " (m_out*m_in*order)");
  const std::uint64_t w = hdr_->published.load(std::memory_order_relaxed);  // only we store it
  const std::uint64_t gen = (w >> 1) + 1;
  const std::uint64_t target = 1 - (w & 1u);  // never the published slot
  FilterSlot* s = slot_at(map_.base(), hdr_, target);
  // Even base: a publisher killed mid-write left this slot's seq odd.
  const std::uint64_t seq = s->seq.load(std::memory_order_relaxed) & ~std::uint64_t(1);
  s->seq.store(seq + 1, std::memory_order_relaxed);  // odd: being written
  std::atomic_thread_fence(std::memory_order_release);  // orders the odd seq before the data
  s->generation = gen;
  s->count = std::uint32_t(n);
  std::memcpy(slot_data(s), rowmajor, n * sizeof(float));
  s->crc = crc32_ieee(rowmajor, n * sizeof(float));
  s->seq.store(seq + 2, std::memory_order_release);  // even: complete
  hdr_->published.store((gen << 1) | target, std::memory_order_release);
  return gen;
}

// ---------------------------------------------------------------- consumer

FilterConsumer::FilterConsumer(std::string name, void* base, std::size_t size)
    : map_(std::move(name), base, size), hdr_(static_cast<FilterHeader*>(base)),
      buf_(hdr_->capacity) {}

FilterConsumer FilterConsumer::open(const std::string& loop, int m_out, int m_in, int order) {
  const std::string name = shm_name(loop, kStream);
  checked_capacity(m_out, m_in, order);
  std::uint64_t size = 0;
  void* base = open_validated(name, m_out, m_in, order, &size);
  return FilterConsumer(name, base, std::size_t(size));
}

FilterStatus FilterConsumer::poll(FilterMatrix& staging, std::uint64_t* generation) noexcept {
  if (staging.m_out() != m_out() || staging.m_in() != m_in() || staging.order() != order())
    return FilterStatus::shape_mismatch;
  const std::uint32_t cap = hdr_->capacity;
  for (int attempt = 0; attempt < kPollRetries; ++attempt) {
    const std::uint64_t w = hdr_->published.load(std::memory_order_acquire);
    const std::uint64_t gen = w >> 1;
    if (gen == 0 || gen <= seen_) return FilterStatus::no_update;
    FilterSlot* s = slot_at(map_.base(), hdr_, w & 1u);
    const std::uint64_t s1 = s->seq.load(std::memory_order_acquire);
    if (s1 & 1u) {  // cannot happen under the rule unless we were lapped
      shm_util::cpu_relax();
      continue;
    }
    const std::uint64_t slot_gen = s->generation;
    const std::uint32_t count = s->count;
    const std::uint32_t crc = s->crc;
    std::memcpy(buf_.data(), slot_data(s), std::size_t(cap) * sizeof(float));
    std::atomic_thread_fence(std::memory_order_acquire);  // orders the copy before the re-checks
    if (s->seq.load(std::memory_order_relaxed) != s1 || hdr_->published.load(std::memory_order_relaxed) != w) {
      shm_util::cpu_relax();
      continue;  // the publisher moved on and may have rewritten this slot
    }
    // A consistent copy of generation `gen`: verify it, never retry it.
    seen_ = gen;
    const char* why = nullptr;
    if (slot_gen != gen)
      why = "slot generation does not match the published one";
    else if (count != cap)
      why = "element count does not match the shape";
    else if (crc32_ieee(buf_.data(), std::size_t(cap) * sizeof(float)) != crc)
      why = "CRC mismatch";
    else
      for (std::uint32_t i = 0; i < cap; ++i)
        if (!std::isfinite(buf_[i])) {
          why = "non-finite value";
          break;
        }
    if (why) {
      ++rejects_;
      last_reject_ = why;
      return FilterStatus::rejected;
    }
    staging.assign(buf_.data());
    ++accepted_;
    if (generation) *generation = gen;
    return FilterStatus::ok;
  }
  return FilterStatus::busy;
}

}  // namespace aopredict
