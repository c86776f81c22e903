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

ShmHandoverSource::ShmHandoverSource(std::string loop, std::string stream, std::uint32_t n)
    : loop_(std::move(loop)), stream_(std::move(stream)), n_(n),
      current_(new ShmReader(ShmReader::open(loop_, stream_, n, ElemType::float32))) {}

ShmHandoverSource::~ShmHandoverSource() {
  delete current_.load();
  delete pending_.load();
  delete retired_.load();
}

bool ShmHandoverSource::refresh() noexcept {
  ShmReader* fresh = pending_.exchange(nullptr, std::memory_order_acq_rel);
  if (!fresh) return false;
  retired_.store(current_.exchange(fresh, std::memory_order_acq_rel), std::memory_order_release);
  return true;
}

void ShmHandoverSource::maintain() noexcept {
  delete retired_.exchange(nullptr, std::memory_order_acq_rel);
  if (pending_.load(std::memory_order_acquire) != nullptr || retired_.load(std::memory_order_acquire) != nullptr)
    return;  // a handover is under way
  // Only a re-created segment is re-opened (as for the DM): a header changed in place keeps
  // failing its reads, and the sensor stays stale, until the segment is made anew.
  if (!current_.load(std::memory_order_acquire)->mapping().replaced()) return;
  try {
    pending_.store(new ShmReader(ShmReader::open(loop_, stream_, n_, ElemType::float32)),
                   std::memory_order_release);
  } catch (...) {  // gone, or not a stream the loop can read: stale until it is back
  }
}

ShmFrameSource::ShmFrameSource(std::string loop, std::string stream, std::uint32_t n)
    : loop_(std::move(loop)), stream_(std::move(stream)), reader_(ShmReader::open(loop_, stream_, n, ElemType::float32)) {}

}  // namespace aopredict
