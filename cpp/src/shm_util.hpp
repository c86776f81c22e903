#pragma once
// Small helpers shared by the shared-memory segments (frame streams, filter channel).
#include <cstdint>

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#endif

namespace aopredict::shm_util {

// Payload and slot alignment in bytes (a cache line).
constexpr std::uint64_t kAlign = 64;

inline std::uint64_t round_up(std::uint64_t x) { return (x + kAlign - 1) / kAlign * kAlign; }

// Spin-wait hint.
inline void cpu_relax() noexcept {
#if defined(__x86_64__) || defined(__i386__)
  _mm_pause();
#endif
}

}  // namespace aopredict::shm_util
