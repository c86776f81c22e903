// Two-slot filter channel: CRC-32, header validation, publish and verified poll.
#include "aopredict/filter_channel.hpp"

#include <unistd.h>

#include <array>
#include <cmath>
#include <cstddef>
#include <cstdio>
#include <cstring>
#include <stdexcept>
#include <utility>

#include "shm_util.hpp"

namespace aopredict {

namespace {

using shm_util::load_word;
using shm_util::round_up;
using shm_util::store_word;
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

// capacity <= kFilterMaxElems (2^26): the products below cannot wrap.
std::uint64_t slot_stride(std::uint32_t capacity) {
  return sizeof(FilterSlot) + round_up(std::uint64_t(capacity) * sizeof(float));
}

FilterSlot* slot_at(void* base, std::uint64_t payload_offset, std::uint64_t stride, std::uint64_t i) {
  return reinterpret_cast<FilterSlot*>(static_cast<char*>(base) + payload_offset + i * stride);
}

float* slot_data(FilterSlot* s) { return reinterpret_cast<float*>(reinterpret_cast<char*>(s) + sizeof(FilterSlot)); }

std::uint32_t checked_capacity(int m_out, int m_in, int order) {
  if (m_out < 1 || m_in < m_out || order < 1)
    throw ShmError("filter channel: bad dims m_out = " + std::to_string(m_out) + ", m_in = " + std::to_string(m_in) +
                   ", order = " + std::to_string(order) + " (need m_out >= 1, m_in >= m_out, order >= 1)");
  std::uint64_t n = 0;
  if (!shm_util::mul_ok(std::uint64_t(m_out), std::uint64_t(m_in), std::uint64_t(order), &n) || n > kFilterMaxElems)
    throw ShmError("filter channel: m_out*m_in*order = " + std::to_string(m_out) + "*" + std::to_string(m_in) + "*" +
                   std::to_string(order) + " exceeds the limit of " + std::to_string(kFilterMaxElems) + " values");
  return std::uint32_t(n);
}

std::string loop_of(const FilterHeader& h) { return std::string(h.loop, strnlen(h.loop, sizeof h.loop)); }

// Maps and validates an existing channel with the expected dims and loop,
// from one private snapshot of the header.
ShmMapping open_validated(const std::string& loop, const std::string& name, int m_out, int m_in, int order,
                          ShmMapping::Access access, FilterHeader* snap) {
  ShmMapping map = ShmMapping::open(name, sizeof(FilterHeader), access, [](const void* p, std::uint64_t size) {
    FilterHeader h;
    std::memcpy(static_cast<void*>(&h), p, offsetof(FilterHeader, published));
    return validate_filter_header(h, size);
  });
  const auto* h = static_cast<const FilterHeader*>(map.base());
  // Acquire on the magic pairs with the creator's release store.
  (void)reinterpret_cast<const std::atomic<std::uint64_t>*>(&h->magic)->load(std::memory_order_acquire);
  std::memcpy(static_cast<void*>(snap), h, offsetof(FilterHeader, published));
  std::string why = validate_filter_header(*snap, map.size());
  if (why.empty() && (snap->m_out != std::uint32_t(m_out) || snap->m_in != std::uint32_t(m_in) ||
                      snap->order != std::uint32_t(order)))
    why = "bad shape: m_out, m_in, order = " + std::to_string(snap->m_out) + ", " + std::to_string(snap->m_in) +
          ", " + std::to_string(snap->order) + ", expected " + std::to_string(m_out) + ", " + std::to_string(m_in) +
          ", " + std::to_string(order);
  if (why.empty() && loop_of(*snap) != loop)
    why = "channel of loop '" + loop_of(*snap) + "', not '" + loop + "'";
  if (!why.empty()) throw ShmError("/" + name + ": " + why);
  return map;
}

// True while the shared header still describes the channel of these dims,
// validated at open (capacity <= kFilterMaxElems: no product below wraps).
bool same_layout(const FilterHeader& h, std::uint32_t m_out, std::uint32_t m_in, std::uint32_t order) noexcept {
  const std::uint32_t cap = m_out * m_in * order;
  return load_word(&h.magic) == kFilterMagic && load_word(&h.version) == kFilterVersion &&
         load_word(&h.header_size) == sizeof(FilterHeader) &&
         load_word(&h.elem_type) == std::uint32_t(ElemType::float32) && load_word(&h.m_out) == m_out &&
         load_word(&h.m_in) == m_in && load_word(&h.order) == order && load_word(&h.capacity) == cap &&
         load_word(&h.slot_stride) == slot_stride(cap) && load_word(&h.payload_offset) == round_up(sizeof(FilterHeader)) &&
         load_word(&h.total_size) == filter_total_size(cap);
}

}  // namespace

const char* to_string(FilterStatus s) noexcept {
  switch (s) {
    case FilterStatus::ok: return "ok";
    case FilterStatus::no_update: return "no_update";
    case FilterStatus::busy: return "busy";
    case FilterStatus::rejected: return "rejected";
    case FilterStatus::shape_mismatch: return "shape_mismatch";
    case FilterStatus::corrupt: return "corrupt";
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

double filter_noise_gain(const float* f, int m_out, int m_in, int order) noexcept {
  const std::size_t cols = std::size_t(m_in) * std::size_t(order);
  double worst = 0;
  for (int r = 0; r < m_out; ++r) {
    double g = 0;
    for (std::size_t c = 0; c < cols; ++c) g += double(f[r * cols + c]) * f[r * cols + c];
    worst = std::fmax(worst, g);
  }
  return worst;
}

double filter_dc_gain(const float* f, int m_out, int m_in, int order, double* g, double* u, double* v,
                      double bound_ok) noexcept {
  const std::size_t cols = std::size_t(m_in) * std::size_t(order);
  for (int r = 0; r < m_out; ++r)
    for (int i = 0; i < m_in; ++i) {
      double sum = 0;
      for (int j = 0; j < order; ++j) sum += f[r * cols + std::size_t(j) * m_in + i];
      g[std::size_t(r) * m_in + i] = sum;
    }
  // ||G||_2 <= sqrt(||G||_1 ||G||_inf): enough when it is already within the limit.
  double row_max = 0, col_max = 0;
  for (int i = 0; i < m_in; ++i) v[i] = 0;
  for (int r = 0; r < m_out; ++r) {
    double row = 0;
    for (int i = 0; i < m_in; ++i) {
      row += std::fabs(g[std::size_t(r) * m_in + i]);
      v[i] += std::fabs(g[std::size_t(r) * m_in + i]);
    }
    row_max = std::fmax(row_max, row);
  }
  for (int i = 0; i < m_in; ++i) col_max = std::fmax(col_max, v[i]);
  const double bound = std::sqrt(row_max * col_max);
  if (!std::isfinite(bound) || bound <= bound_ok || bound == 0) return bound;
  // Power iteration on G^T G from a random start (no fixed start vector that a
  // crafted G could be orthogonal to): sigma is a lower bound at every step and
  // tends to ||G||_2; a start with no component in G's row space is redrawn.
  static std::atomic<std::uint64_t> draws{0};
  std::uint64_t x = monotonic_ns() ^ (0x9e3779b97f4a7c15ull * (draws.fetch_add(1) + 1));
  const auto next_unit = [&x] {
    x ^= x << 13, x ^= x >> 7, x ^= x << 17;
    return double(x >> 11) * (1.0 / 9007199254740992.0) - 0.5;
  };
  double sigma = 0;
  for (int attempt = 0; attempt < 4 && sigma == 0; ++attempt) {
    for (int i = 0; i < m_in; ++i) v[i] = next_unit();
    for (int it = 0; it < 300; ++it) {
      double vn = 0;
      for (int i = 0; i < m_in; ++i) vn += v[i] * v[i];
      vn = std::sqrt(vn);
      if (!(vn > 0)) break;
      for (int i = 0; i < m_in; ++i) v[i] /= vn;
      double un = 0;
      for (int r = 0; r < m_out; ++r) {
        double s = 0;
        for (int i = 0; i < m_in; ++i) s += g[std::size_t(r) * m_in + i] * v[i];
        u[r] = s;
        un += s * s;
      }
      const double est = std::sqrt(un);
      if (!std::isfinite(est)) return est;
      for (int i = 0; i < m_in; ++i) v[i] = 0;
      for (int r = 0; r < m_out; ++r)
        for (int i = 0; i < m_in; ++i) v[i] += g[std::size_t(r) * m_in + i] * u[r];
      const bool converged = est - sigma <= 1e-10 * est && it > 5;
      sigma = std::fmax(sigma, est);
      if (converged) break;
    }
  }
  return sigma;
}

double filter_dc_gain(const float* f, int m_out, int m_in, int order) {
  std::vector<double> g(std::size_t(m_out) * std::size_t(m_in)), u(std::size_t(m_out) + 0), v(std::size_t(m_in) + 0);
  return filter_dc_gain(f, m_out, m_in, order, g.data(), u.data(), v.data());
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
  std::uint64_t cap = 0;
  if (!shm_util::mul_ok(h.m_out, h.m_in, h.order, &cap) || cap > kFilterMaxElems)
    return "bad shape: m_out*m_in*order exceeds " + std::to_string(kFilterMaxElems) + " values";
  if (h.capacity != cap)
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

FilterPublisher::FilterPublisher(ShmMapping map, std::uint32_t capacity, std::uint64_t published)
    : map_(std::move(map)), hdr_(static_cast<FilterHeader*>(map_.base())), capacity_(capacity),
      slot_stride_(slot_stride(capacity)), payload_offset_(round_up(sizeof(FilterHeader))), published_(published),
      generation_(published >> 1) {}

FilterPublisher FilterPublisher::create(const std::string& loop, int m_out, int m_in, int order) {
  const std::string name = shm_name(loop, kStream);
  const std::uint32_t cap = checked_capacity(m_out, m_in, order);
  const std::uint64_t size = filter_total_size(cap);
  ShmMapping map = ShmMapping::create(name, size);
  // Zero-filled: published word 0 (nothing yet, active slot 0), seqs 0.
  auto* h = static_cast<FilterHeader*>(map.base());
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
  std::memcpy(h->loop, loop.data(), loop.size());  // shm_name checked it: 1-64 chars, zero-padded
  reinterpret_cast<std::atomic<std::uint64_t>*>(&h->magic)->store(kFilterMagic, std::memory_order_release);
  return FilterPublisher(std::move(map), cap, 0);
}

FilterPublisher FilterPublisher::open(const std::string& loop, int m_out, int m_in, int order) {
  const std::string name = shm_name(loop, kStream);
  const std::uint32_t cap = checked_capacity(m_out, m_in, order);
  FilterHeader snap;
  ShmMapping map = open_validated(loop, name, m_out, m_in, order, ShmMapping::Access::writer, &snap);
  auto* h = static_cast<FilterHeader*>(map.base());
  if (!same_layout(*h, snap.m_out, snap.m_in, snap.order))
    throw ShmError("/" + name + ": header changed while being opened");
  map.lock_writer(offsetof(FilterHeader, writer_pid));
  h->writer_pid = std::int32_t(getpid());
  return FilterPublisher(std::move(map), cap, h->published.load(std::memory_order_acquire));
}

FilterPublisher::~FilterPublisher() {
  if (map_.base() && hdr_->writer_pid == std::int32_t(getpid())) hdr_->writer_pid = 0;
}

std::uint64_t FilterPublisher::publish(const float* rowmajor, std::size_t n, double lag, double pol_delay) {
  if (!rowmajor) throw std::invalid_argument("filter channel: null matrix pointer");
  if (n != capacity_)
    throw std::invalid_argument("filter channel: " + std::to_string(n) + " values, expected " +
                                std::to_string(capacity_) + " (m_out*m_in*order)");
  if (!(std::isfinite(lag) && lag > 0)) throw std::invalid_argument("filter channel: lag must be finite and > 0");
  if (!(std::isfinite(pol_delay) && pol_delay >= 1))
    throw std::invalid_argument("filter channel: pol_delay must be finite and >= 1 frame");
  const std::uint64_t w = published_;
  const std::uint64_t gen = (w >> 1) + 1;
  const std::uint64_t target = 1 - (w & 1u);  // never the published slot
  FilterSlot* s = slot_at(map_.base(), payload_offset_, slot_stride_, target);
  // Even base: a publisher killed mid-write left this slot's seq odd.
  const std::uint64_t seq = s->seq.load(std::memory_order_relaxed) & ~std::uint64_t(1);
  s->seq.store(seq + 1, std::memory_order_relaxed);  // odd: being written
  std::atomic_thread_fence(std::memory_order_release);  // orders the odd seq before the data
  store_word(&s->generation, gen);
  store_word(&s->count, std::uint32_t(n));
  std::uint64_t bits = 0;
  std::memcpy(&bits, &lag, 8);
  store_word(reinterpret_cast<std::uint64_t*>(&s->lag), bits);
  std::memcpy(&bits, &pol_delay, 8);
  store_word(reinterpret_cast<std::uint64_t*>(&s->pol_delay), bits);
  shm_util::seq_copy_in(slot_data(s), rowmajor, n * sizeof(float));
  store_word(&s->crc, crc32_ieee(rowmajor, n * sizeof(float)));
  s->seq.store(seq + 2, std::memory_order_release);  // even: complete
  published_ = (gen << 1) | target;
  generation_ = gen;
  hdr_->published.store(published_, std::memory_order_release);
  return gen;
}

// ---------------------------------------------------------------- consumer

FilterConsumer::FilterConsumer(ShmMapping map, int m_out, int m_in, int order, const FilterChecks& checks)
    : map_(std::move(map)), hdr_(static_cast<const FilterHeader*>(map_.base())), m_out_(m_out), m_in_(m_in),
      order_(order), capacity_(std::uint32_t(std::size_t(m_out) * m_in * order)),
      slot_stride_(slot_stride(capacity_)), payload_offset_(round_up(sizeof(FilterHeader))),
      checks_(checks), buf_(capacity_),
      g_(std::size_t(m_out) * m_in), u_(std::size_t(m_out)), v_(std::size_t(m_in)) {}

FilterConsumer FilterConsumer::open(const std::string& loop, int m_out, int m_in, int order,
                                    const FilterChecks& checks, bool adopt_existing) {
  const std::string name = shm_name(loop, kStream);
  checked_capacity(m_out, m_in, order);
  FilterHeader snap;
  ShmMapping map = open_validated(loop, name, m_out, m_in, order, ShmMapping::Access::read_only, &snap);
  FilterConsumer c(std::move(map), m_out, m_in, order, checks);
  if (!c.intact()) throw ShmError("/" + name + ": header changed while being opened");
  if (!adopt_existing) c.skip_published();
  return c;
}

void FilterConsumer::skip_published() noexcept { seen_ = hdr_->published.load(std::memory_order_acquire); }

bool FilterConsumer::intact() noexcept {
  if (!corrupt_)
    corrupt_ = map_.faulted() ||
               !same_layout(*hdr_, std::uint32_t(m_out_), std::uint32_t(m_in_), std::uint32_t(order_));
  return !corrupt_;
}

const char* FilterConsumer::verify(std::uint64_t gen, std::uint64_t slot_gen, std::uint32_t count, std::uint32_t crc,
                                   double lag, double pol_delay) noexcept {
  if (slot_gen != gen) return "slot generation does not match the published one";
  if (count != capacity_) return "element count does not match the shape";
  if (crc32_ieee(buf_.data(), std::size_t(capacity_) * sizeof(float)) != crc) return "CRC mismatch";
  for (std::uint32_t i = 0; i < capacity_; ++i)
    if (!std::isfinite(buf_[i])) return "non-finite value";
  if (!std::isnan(checks_.lag) && !(lag == checks_.lag)) {
    std::snprintf(why_, sizeof why_, "trained for lag %g, the daemon's lag is %g", lag, checks_.lag);
    return why_;
  }
  if (!std::isnan(checks_.pol_delay) && !(pol_delay == checks_.pol_delay)) {
    std::snprintf(why_, sizeof why_, "trained for pol_delay %g, the daemon's pol_delay is %g", pol_delay,
                  checks_.pol_delay);
    return why_;
  }
  const double ng = filter_noise_gain(buf_.data(), m_out_, m_in_, order_);
  if (!(ng <= checks_.noise_gain_max)) {
    std::snprintf(why_, sizeof why_, "noise gain %.4g exceeds the limit %.4g", ng, checks_.noise_gain_max);
    return why_;
  }
  const double dc =
      filter_dc_gain(buf_.data(), m_out_, m_in_, order_, g_.data(), u_.data(), v_.data(), checks_.dc_gain_max);
  if (!(dc <= checks_.dc_gain_max)) {
    std::snprintf(why_, sizeof why_, "DC gain %.4g exceeds the limit %.4g", dc, checks_.dc_gain_max);
    return why_;
  }
  return nullptr;
}

FilterStatus FilterConsumer::poll(FilterMatrix& staging, std::uint64_t* generation) noexcept {
  if (staging.m_out() != m_out_ || staging.m_in() != m_in_ || staging.order() != order_)
    return FilterStatus::shape_mismatch;
  for (int attempt = 0; attempt < kPollRetries; ++attempt) {
    if (!intact()) return FilterStatus::corrupt;  // also after a copy that met a truncation
    const std::uint64_t w = hdr_->published.load(std::memory_order_acquire);
    const std::uint64_t gen = w >> 1;
    // A new word is a new filter: a generation that jumps (another process
    // wrote the word) is judged once, and cannot hide the publisher's next ones.
    if (gen == 0 || w == seen_) return FilterStatus::no_update;
    FilterSlot* s = slot_at(map_.base(), payload_offset_, slot_stride_, w & 1u);
    const std::uint64_t s1 = s->seq.load(std::memory_order_acquire);
    if (s1 & 1u) {  // cannot happen under the rule unless we were lapped
      shm_util::cpu_relax();
      continue;
    }
    const std::uint64_t slot_gen = load_word(&s->generation);
    const std::uint32_t count = load_word(&s->count);
    const std::uint32_t crc = load_word(&s->crc);
    double lag = 0, pol_delay = 0;
    const std::uint64_t lag_bits = load_word(reinterpret_cast<const std::uint64_t*>(&s->lag));
    const std::uint64_t delay_bits = load_word(reinterpret_cast<const std::uint64_t*>(&s->pol_delay));
    std::memcpy(&lag, &lag_bits, 8);
    std::memcpy(&pol_delay, &delay_bits, 8);
    shm_util::seq_copy_out(buf_.data(), slot_data(s), std::size_t(capacity_) * sizeof(float));
    std::atomic_thread_fence(std::memory_order_acquire);  // orders the copy before the re-checks
    if (s->seq.load(std::memory_order_relaxed) != s1 || hdr_->published.load(std::memory_order_relaxed) != w) {
      shm_util::cpu_relax();
      continue;  // the publisher moved on and may have rewritten this slot
    }
    if (!intact()) return FilterStatus::corrupt;
    // A consistent copy of generation `gen`: verify it, never retry it.
    seen_ = w;
    if (const char* why = verify(gen, slot_gen, count, crc, lag, pol_delay)) {
      ++rejects_;
      if (why != why_) std::snprintf(why_, sizeof why_, "%s", why);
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
