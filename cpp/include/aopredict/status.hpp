#pragma once
// Result of a per-frame call. Per-frame calls never throw; constructors do.

namespace aopredict {

enum class Status : int { ok = 0, size_mismatch = 1, bad_frame = 2 };

inline const char* to_string(Status s) noexcept {
  switch (s) {
    case Status::ok: return "ok";
    case Status::size_mismatch: return "size_mismatch";
    case Status::bad_frame: return "bad_frame";
  }
  return "unknown";
}

}  // namespace aopredict
