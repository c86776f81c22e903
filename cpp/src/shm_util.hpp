#pragma once
// Small helpers shared by the shared-memory segments (frame streams, filter channel).
#include <cstdint>
#include <string>

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#endif

namespace aopredict::shm_util {

// Payload and slot alignment in bytes (a cache line).
constexpr std::uint64_t kAlign = 64;

inline std::uint64_t round_up(std::uint64_t x) { return (x + kAlign - 1) / kAlign * kAlign; }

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

}  // namespace aopredict::shm_util
