#pragma once
// One POSIX shared-memory segment /dev/shm/<name>: creation, opening with
// ownership and permission checks, the single-writer lock, and the guard
// against another process truncating it. The plumbing of every segment kind
// (frame streams, filter channel); none of it runs per frame.
//
// Permission model (docs/rtc.md):
//  * created with mode 0600, or 0660 and the configured group (set_shm_group);
//  * opened only if it is a regular file owned by the effective uid whose mode
//    grants nothing beyond that (a segment another user pre-created in the
//    world-writable /dev/shm, or one made 0666, is refused);
//  * fully allocated at creation (posix_fallocate): a full /dev/shm is an
//    error at start, not a SIGBUS at the first touch;
//  * one writer: the writer holds flock(LOCK_EX) on the segment for its
//    lifetime (released by the kernel when it dies); a second one is refused;
//  * readers map read-only;
//  * if another process truncates a mapped segment, the SIGBUS guard maps
//    zero pages over the mapping and marks it faulted: the owner's next call
//    sees a bad header and returns an error, and the process keeps running.
#include <sys/stat.h>
#include <sys/types.h>

#include <cstddef>
#include <cstdint>
#include <functional>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace aopredict {

struct ShmError : std::runtime_error {
  using std::runtime_error::runtime_error;
};
// Another live writer holds the segment's writer lock (its pid is in the message).
struct ShmBusyError : ShmError {
  using ShmError::ShmError;
};
// A segment could not be made (no space in /dev/shm, group not permitted, ...):
// retrying will not help.
struct ShmFatalError : ShmError {
  using ShmError::ShmError;
};

// Group of the segments this process creates and accepts: -1 (default) for
// owner-only 0600, else 0660 with group gid. Set once, before any segment.
void set_shm_group(long gid) noexcept;
long shm_group() noexcept;
// The mode created segments get and the widest one accepted at open.
unsigned shm_mode() noexcept;

// Who may own a stream file that another framework created (ImageStreamIO
// streams: any directory, mode 0666, often another user's; docs/design.md,
// "Threat model"). A file is accepted when this process's effective uid, one
// of `owners`, or (by its group) one of `groups` owns it, and, unless
// `world_writable`, when its mode lets no other user write.
struct FileOwnerPolicy {
  std::vector<uid_t> owners;
  std::vector<gid_t> groups;
  bool world_writable = true;  // ImageStreamIO creates its files 0666
};
// "" when `st` is acceptable under `policy`, else why not.
std::string check_file_owner(const struct stat& st, const FileOwnerPolicy& policy);

// The mapping of one named segment: unmapped (and its lock released) on
// destruction; move-only.
class ShmMapping {
 public:
  enum class Access { read_only, read_write, writer };  // writer: read-write, keeps the fd for lock_writer()

  // Creates /name (O_EXCL, shm_mode(), fully allocated, zero-filled), takes
  // the writer lock and maps it read-write. Throws ShmError; removes it again
  // on failure.
  static ShmMapping create(const std::string& name, std::uint64_t size);
  // Checks a header (min_size bytes, read with pread) against the segment
  // size before anything is mapped; "" when acceptable, else why not.
  using HeaderCheck = std::function<std::string(const void* header, std::uint64_t segment_size)>;
  // Opens /name (O_NONBLOCK), checks owner, mode, size >= min_size and the
  // header, and maps all of it. Throws ShmError with the reason.
  static ShmMapping open(const std::string& name, std::uint64_t min_size, Access access,
                         const HeaderCheck& check = nullptr);
  // Opens the file at `path` (any directory) as open() does, with the
  // owner check of `policy` instead of the segments' own. Access::writer
  // also takes flock(LOCK_EX) at once (ShmBusyError if another holds it):
  // advisory, so it keeps out a second aopredict writer, not other frameworks'.
  static ShmMapping open_file(const std::string& path, std::uint64_t min_size, Access access,
                              const FileOwnerPolicy& policy, const HeaderCheck& check = nullptr);
  // Takes the writer lock (Access::writer mappings). Throws ShmBusyError if
  // another writer holds it: `holder_pid_offset` is where the header keeps
  // the writer's pid, for the message.
  void lock_writer(std::size_t holder_pid_offset);

  ShmMapping(ShmMapping&& o) noexcept;
  ShmMapping& operator=(ShmMapping&&) = delete;
  ShmMapping(const ShmMapping&) = delete;
  ~ShmMapping();  // unmaps, unlocks; does not unlink

  void* base() const noexcept { return base_; }
  std::size_t size() const noexcept { return size_; }
  const std::string& name() const noexcept { return name_; }
  bool writable() const noexcept { return writable_; }
  // True once another process truncated the segment under this mapping (the
  // mapping now holds zeros). Lock-free, no syscall.
  bool faulted() const noexcept;
  // True if /dev/shm/<name> (or the file open_file mapped) is gone or is
  // another one (removed and re-created). One stat(2): not per frame.
  bool replaced() const noexcept;
  dev_t dev() const noexcept { return dev_; }
  ino_t ino() const noexcept { return ino_; }

 private:
  ShmMapping(std::string name, void* base, std::size_t size, int fd, dev_t dev, ino_t ino, bool writable);
  // What open() and open_file() share, on an opened fd (closed on failure): the owner check,
  // the size and header checks, the lock when `lock_now`, the mapping. `label` and `noun`
  // name the segment in messages.
  static ShmMapping map_opened(int fd, std::string name, std::string path, const std::string& label,
                               const char* noun, std::uint64_t min_size, Access access,
                               const std::function<std::string(const struct stat&)>& owner,
                               const HeaderCheck& check, bool lock_now);
  std::string name_;
  std::string path_;  // set by open_file: the file's path (name_ is then the path too)
  void* base_ = nullptr;
  std::size_t size_ = 0;
  int fd_ = -1;  // kept open by a writer (its lock)
  dev_t dev_ = 0;
  ino_t ino_ = 0;
  bool writable_ = false;
  int guard_ = -1;  // slot in the SIGBUS guard's table, -1 if unguarded
};

// (device, inode) of /dev/shm/<name>; (0, 0) if missing. One stat(2).
std::pair<dev_t, ino_t> shm_segment_id(const std::string& name) noexcept;

// True if a process with this pid exists (kill(pid, 0); EPERM counts as alive).
bool process_alive(std::int32_t pid) noexcept;

}  // namespace aopredict
