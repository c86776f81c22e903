#pragma once
// The real-time loop's view of its frame streams. The Rtc reads WFS frames
// from a FrameSource and writes DM commands and telemetry to FrameSinks; the
// shared-memory streams are one implementation (ShmFrameSource/ShmFrameSink),
// and an ImageStreamIO/cacao or camera-SDK adapter is another, without any
// change to the loop. Per-frame calls must not allocate, lock or throw.
#include <atomic>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>

#include "aopredict/shm_stream.hpp"

namespace aopredict {

class FrameSource {
 public:
  virtual ~FrameSource() = default;
  virtual std::uint32_t n() const noexcept = 0;
  // Frames published so far (the newest frame's number).
  virtual std::uint64_t frame_counter() const noexcept = 0;
  // Wait until frame_counter() > after; ok, or timeout.
  virtual ShmStatus wait_next(std::uint64_t after, std::chrono::nanoseconds timeout, std::uint64_t* counter,
                              WaitMode mode) noexcept = 0;
  // Copy the newest frame (n values) and its metadata.
  virtual ShmStatus read_latest(float* out, std::size_t n, FrameMeta* meta) noexcept = 0;
  // Copy frame number `frame` if the source still holds it (overwritten or
  // no_frame otherwise; a source without history always says no_frame).
  virtual ShmStatus read_frame(std::uint64_t, float*, std::size_t, FrameMeta*) noexcept { return ShmStatus::no_frame; }
  // Called after a second without frames: reconnect if the producer restarted.
  virtual void reconnect() noexcept {}
  // Real-time thread, before reading: take over a stream maintain() re-opened; true when
  // one was taken (its frame numbers start anew).
  virtual bool refresh() noexcept { return false; }
  // Another thread, about once a second: re-open a re-created stream for refresh().
  virtual void maintain() noexcept {}
};

class FrameSink {
 public:
  virtual ~FrameSink() = default;
  virtual std::uint32_t n() const noexcept = 0;
  // flags: FrameFlag bits (the frame's validity word).
  virtual ShmStatus write(const float* data, std::size_t n, std::uint64_t tag, std::uint64_t aux,
                          std::uint64_t source_ns, std::uint64_t flags) noexcept = 0;
  // Called by the daemon's helper thread about once a second (not the
  // real-time thread): a sink may re-open a re-created stream here.
  virtual void maintain() noexcept {}
};

// aopredict.<loop>.<stream> read with ShmReader; reconnect() re-opens it (the
// plant may have recreated it).
class ShmFrameSource final : public FrameSource {
 public:
  // Throws ShmError if the stream is missing, invalid, not ours, not float32
  // or not n values per frame.
  ShmFrameSource(std::string loop, std::string stream, std::uint32_t n);
  std::uint32_t n() const noexcept override { return reader_->n(); }
  std::uint64_t frame_counter() const noexcept override { return reader_->frame_counter(); }
  ShmStatus wait_next(std::uint64_t after, std::chrono::nanoseconds timeout, std::uint64_t* counter,
                      WaitMode mode) noexcept override {
    return reader_->wait_next(after, timeout, counter, mode);
  }
  ShmStatus read_latest(float* out, std::size_t n, FrameMeta* meta) noexcept override {
    return reader_->read_latest(out, n, meta);
  }
  ShmStatus read_frame(std::uint64_t frame, float* out, std::size_t n, FrameMeta* meta) noexcept override {
    return reader_->read_frame(frame, out, n, meta);
  }
  void reconnect() noexcept override;

 private:
  std::string loop_, stream_;
  std::optional<ShmReader> reader_;
};

// aopredict.<loop>.<stream> read by the real-time thread, re-opened off it: maintain()
// (the helper thread) opens a re-created segment and hands it over through an atomic
// pointer; refresh() (the real-time thread) takes it and hands the old reader back to be
// freed by the next maintain(). The other sensor's stream (RtcConfig::extra_stream).
class ShmHandoverSource final : public FrameSource {
 public:
  // Throws ShmError as ShmFrameSource.
  ShmHandoverSource(std::string loop, std::string stream, std::uint32_t n);
  ~ShmHandoverSource() override;
  ShmHandoverSource(const ShmHandoverSource&) = delete;
  ShmHandoverSource& operator=(const ShmHandoverSource&) = delete;
  std::uint32_t n() const noexcept override { return n_; }
  std::uint64_t frame_counter() const noexcept override { return now()->frame_counter(); }
  ShmStatus wait_next(std::uint64_t after, std::chrono::nanoseconds timeout, std::uint64_t* counter,
                      WaitMode mode) noexcept override {
    return now()->wait_next(after, timeout, counter, mode);
  }
  ShmStatus read_latest(float* out, std::size_t n, FrameMeta* meta) noexcept override {
    return now()->read_latest(out, n, meta);
  }
  ShmStatus read_frame(std::uint64_t frame, float* out, std::size_t n, FrameMeta* meta) noexcept override {
    return now()->read_frame(frame, out, n, meta);
  }
  bool refresh() noexcept override;
  void maintain() noexcept override;

 private:
  ShmReader* now() const noexcept { return current_.load(std::memory_order_relaxed); }
  std::string loop_, stream_;
  std::uint32_t n_;
  std::atomic<ShmReader*> current_;           // written by the real-time thread only
  std::atomic<ShmReader*> pending_{nullptr};  // helper -> real-time thread
  std::atomic<ShmReader*> retired_{nullptr};  // real-time thread -> helper
};

// aopredict.<loop>.<stream> written with ShmWriter::attach (re-attached after a crash).
class ShmFrameSink final : public FrameSink {
 public:
  ShmFrameSink(const std::string& loop, const std::string& stream, std::uint32_t n, std::uint32_t slots)
      : writer_(ShmWriter::attach(loop, stream, n, slots)) {}
  std::uint32_t n() const noexcept override { return writer_.n(); }
  ShmStatus write(const float* data, std::size_t n, std::uint64_t tag, std::uint64_t aux, std::uint64_t source_ns,
                  std::uint64_t flags) noexcept override {
    return writer_.write(data, n, tag, aux, source_ns, flags);
  }

 private:
  ShmWriter writer_;
};

}  // namespace aopredict
