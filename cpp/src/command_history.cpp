#include "aopredict/command_history.hpp"

#include <algorithm>
#include <stdexcept>
#include <string>

namespace aopredict {

CommandHistory::CommandHistory(int n_act, int depth) : n_act_(n_act), depth_(depth) {
  if (n_act < 1 || depth < 1)
    throw std::invalid_argument("command history: n_act and depth must be >= 1, got " + std::to_string(n_act) +
                                ", " + std::to_string(depth));
  tags_.assign(std::size_t(depth), 0);
  values_.assign(std::size_t(depth) * std::size_t(n_act), 0.f);
}

void CommandHistory::record(std::uint64_t tag, const float* command) noexcept {
  if (size_ == 0 || tags_[std::size_t(newest_)] != tag) {
    newest_ = (newest_ + 1) % depth_;
    size_ = std::min(size_ + 1, depth_);
    tags_[std::size_t(newest_)] = tag;
  }
  std::copy(command, command + n_act_, values_.begin() + std::ptrdiff_t(newest_) * n_act_);
}

const float* CommandHistory::find(std::uint32_t tag32) const noexcept {
  for (int k = 0; k < size_; ++k) {
    const int slot = (newest_ - k + depth_) % depth_;
    if (std::uint32_t(tags_[std::size_t(slot)]) == tag32) return values_.data() + std::ptrdiff_t(slot) * n_act_;
  }
  return nullptr;
}

}  // namespace aopredict
