#pragma once
// Small helpers shared by the shared-memory segments (frame streams, filter channel).
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <string>

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#endif

namespace aopredict::shm_util {

// Payload and slot alignment in bytes (a cache line).
constexpr std::uint64_t kAlign = 64;

inline std::uint64_t round_up(std::uint64_t x) { return (x + kAlign - 1) / kAlign * kAlign; }

// a * b (* c) in 64 bits; false if it wraps.
inline bool mul_ok(std::uint64_t a, std::uint64_t b, std::uint64_t* out) { return !__builtin_mul_overflow(a, b, out); }
inline bool mul_ok(std::uint64_t a, std::uint64_t b, std::uint64_t c, std::uint64_t* out) {
  std::uint64_t ab = 0;
  return mul_ok(a, b, &ab) && mul_ok(ab, c, out);
}

// The checks every aopredict segment header starts with: size, magic, format
// version, header size. "" when they pass, else why not; `kind` names the
// segment kind in the message ("stream", "filter channel").
template <class Header>
std::string check_header_prefix(const Header& h, std::uint64_t segment_size, std::uint64_t magic,
                                std::uint32_t version, const char* kind) {
  if (segment_size < sizeof(Header))
    return "segment too small for a header (" + std::to_string(segment_size) + " < " +
           std::to_string(sizeof(Header)) + " bytes)";
  if (h.magic != magic) return std::string("bad magic (not an aopredict ") + kind + ", or still being created)";
  if (h.version != version)
    return "unsupported format version " + std::to_string(h.version) + " (expected " + std::to_string(version) +
           ")";
  if (h.header_size != sizeof(Header))
    return "bad header size " + std::to_string(h.header_size) + " (expected " + std::to_string(sizeof(Header)) +
           ")";
  return "";
}

// Spin-wait hint.
inline void cpu_relax() noexcept {
#if defined(__x86_64__) || defined(__i386__)
  _mm_pause();
#endif
}

// ---------------------------------------------------------------- the seqlock race
// THE ONE PLACE of the seqlock's intentional data race (see the Linux
// kernel's Documentation/locking/seqlock.rst). A reader copies a slot while
// the writer may be rewriting it, and throws the copy away if the slot's
// sequence word moved (ordering: the writer makes seq odd, fence(release),
// writes, then stores seq even with release; the reader loads seq with
// acquire, copies, fence(acquire), re-loads seq). Every shared byte a slot
// holds (payload and metadata) is therefore read and written here as
// relaxed atomic words, never with a plain memcpy: the race is benign by
// construction and defined in the C++ memory model, so ThreadSanitizer needs
// no suppression. Shared memory is 8-byte aligned; sizes are multiples of 4.

inline std::uint64_t load_word(const std::uint64_t* p) noexcept { return __atomic_load_n(p, __ATOMIC_RELAXED); }
inline void store_word(std::uint64_t* p, std::uint64_t v) noexcept { __atomic_store_n(p, v, __ATOMIC_RELAXED); }
inline std::uint32_t load_word(const std::uint32_t* p) noexcept { return __atomic_load_n(p, __ATOMIC_RELAXED); }
inline void store_word(std::uint32_t* p, std::uint32_t v) noexcept { __atomic_store_n(p, v, __ATOMIC_RELAXED); }

// Copies `bytes` out of shared memory `shm` (8-aligned) into private `dst`.
inline void seq_copy_out(void* dst, const void* shm, std::size_t bytes) noexcept {
  auto* d = static_cast<unsigned char*>(dst);
  const auto* s = static_cast<const std::uint64_t*>(shm);
  std::size_t i = 0;
  for (; i + 8 <= bytes; i += 8) {
    const std::uint64_t v = load_word(s + i / 8);
    std::memcpy(d + i, &v, 8);
  }
  if (i < bytes) {
    const std::uint32_t v = load_word(reinterpret_cast<const std::uint32_t*>(s + i / 8));
    std::memcpy(d + i, &v, 4);
  }
}

// Copies `bytes` of private `src` into shared memory `shm` (8-aligned).
inline void seq_copy_in(void* shm, const void* src, std::size_t bytes) noexcept {
  const auto* s = static_cast<const unsigned char*>(src);
  auto* d = static_cast<std::uint64_t*>(shm);
  std::size_t i = 0;
  for (; i + 8 <= bytes; i += 8) {
    std::uint64_t v;
    std::memcpy(&v, s + i, 8);
    store_word(d + i / 8, v);
  }
  if (i < bytes) {
    std::uint32_t v;
    std::memcpy(&v, s + i, 4);
    store_word(reinterpret_cast<std::uint32_t*>(d + i / 8), v);
  }
}

}  // namespace aopredict::shm_util
