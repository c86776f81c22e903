// Shared-memory implementations of the loop's frame streams.
#include "aopredict/frame_stream.hpp"

#include <utility>

namespace aopredict {

void ShmFrameSource::reconnect() noexcept {
  try {
    reader_.emplace(ShmReader::open(loop_, stream_, reader_->n(), ElemType::float32));
  } catch (...) {  // still missing or invalid: keep the old mapping
  }
}

ShmFrameSource::ShmFrameSource(std::string loop, std::string stream, std::uint32_t n)
    : loop_(std::move(loop)), stream_(std::move(stream)), reader_(ShmReader::open(loop_, stream_, n, ElemType::float32)) {}

}  // namespace aopredict
