#pragma once
// The last commands sent to the DM, by the tag each carried on the dm stream
// (the WFS frame number it answers): what a DM acknowledgement names
// (docs/rtc.md, "DM acknowledgement"). Fixed depth; no allocation, lock or
// exception after construction.
#include <cstddef>
#include <cstdint>
#include <vector>

namespace aopredict {

class CommandHistory {
 public:
  // n_act values per command, the last `depth` commands kept (both >= 1;
  // std::invalid_argument otherwise).
  CommandHistory(int n_act, int depth);

  // The command sent with `tag` (n_act values). The same tag as the newest
  // replaces it (a safe-state command sent under the last frame's tag).
  void record(std::uint64_t tag, const float* command) noexcept;
  // The newest command whose tag's low 32 bits are tag32 (an acknowledgement
  // carries 32 bits), or null if none of the last depth has it.
  const float* find(std::uint32_t tag32) const noexcept;

  int n_act() const noexcept { return n_act_; }
  int depth() const noexcept { return depth_; }

 private:
  int n_act_, depth_;
  int size_ = 0, newest_ = -1;
  std::vector<std::uint64_t> tags_;
  std::vector<float> values_;  // depth_ commands of n_act_
};

}  // namespace aopredict
