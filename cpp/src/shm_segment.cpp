// POSIX shm segments: permissions, allocation, writer lock, SIGBUS guard.
#include "aopredict/shm_segment.hpp"

#include <fcntl.h>
#include <signal.h>
#include <sys/file.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <utility>
#include <vector>

namespace aopredict {

namespace {

std::atomic<long> g_group{-1};

std::string errno_text(const std::string& what, const std::string& name, int err) {
  return what + " /" + name + ": " + std::strerror(err);
}

// ---------------------------------------------------------------- SIGBUS guard
// A fixed table of guarded mappings, read by the signal handler without locks.
constexpr int kGuardSlots = 256;
struct GuardSlot {
  std::atomic<std::uintptr_t> base{0};
  std::atomic<std::size_t> size{0};
  std::atomic<bool> faulted{false};
};
GuardSlot g_guard[kGuardSlots];
struct sigaction g_previous {};
std::atomic<bool> g_installed{false};

constexpr std::uintptr_t kClaimed = 1;  // a slot being filled in: never an address of ours

void on_sigbus(int sig, siginfo_t* info, void* context) {
  const int saved_errno = errno;
  // Only a fault the kernel raised for an access (not a kill(2)) can be a truncated segment.
  if (info->si_code > 0) {
    const auto addr = reinterpret_cast<std::uintptr_t>(info->si_addr);
    for (auto& s : g_guard) {
      const std::uintptr_t b = s.base.load(std::memory_order_acquire);
      if (b == 0 || b == kClaimed) continue;
      const std::size_t n = s.size.load(std::memory_order_acquire);
      if (addr >= b && addr < b + n) {
        // The segment was truncated under us: zero pages over the whole mapping
        // (mmap is a plain syscall, safe here), then the access is retried.
        void* p = mmap(reinterpret_cast<void*>(b), n, PROT_READ | PROT_WRITE,
                       MAP_FIXED | MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
        if (p != MAP_FAILED) {
          s.faulted.store(true, std::memory_order_release);
          errno = saved_errno;
          return;
        }
      }
    }
  }
  // Not ours: whoever handled SIGBUS before, else the default action.
  errno = saved_errno;
  if (g_previous.sa_flags & SA_SIGINFO) {
    if (g_previous.sa_sigaction) return g_previous.sa_sigaction(sig, info, context);
  } else if (g_previous.sa_handler != SIG_DFL && g_previous.sa_handler != SIG_IGN && g_previous.sa_handler) {
    return g_previous.sa_handler(sig);
  } else if (g_previous.sa_handler == SIG_IGN && info->si_code <= 0) {
    return;  // a sent SIGBUS that was ignored before us stays ignored
  }
  signal(SIGBUS, SIG_DFL);
  raise(SIGBUS);  // a sent signal ends the process now; a fault, when the access is retried
}

int guard_add(void* base, std::size_t size) {
  if (!g_installed.exchange(true)) {
    struct sigaction sa {};
    sa.sa_sigaction = on_sigbus;
    sa.sa_flags = SA_SIGINFO | SA_NODEFER;
    sigemptyset(&sa.sa_mask);
    sigaction(SIGBUS, &sa, &g_previous);
  }
  for (int i = 0; i < kGuardSlots; ++i) {
    std::uintptr_t expected = 0;
    // Claim the slot first, fill it in, then publish the address.
    if (g_guard[i].base.compare_exchange_strong(expected, kClaimed, std::memory_order_acq_rel)) {
      g_guard[i].size.store(size, std::memory_order_relaxed);
      g_guard[i].faulted.store(false, std::memory_order_relaxed);
      g_guard[i].base.store(reinterpret_cast<std::uintptr_t>(base), std::memory_order_release);
      return i;
    }
  }
  return -1;  // table full: this mapping is not guarded
}

void guard_remove(int i) {
  if (i >= 0) g_guard[i].base.store(0, std::memory_order_release);
}

// Owner, type and mode of an opened segment; "" when acceptable.
std::string check_owner(const struct stat& st) {
  if (!S_ISREG(st.st_mode)) return "not a regular file";
  if (st.st_uid != geteuid())
    return "owned by uid " + std::to_string(st.st_uid) + ", not by this process's uid " +
           std::to_string(geteuid()) + " (refused: another user may have planted it)";
  const unsigned mode = unsigned(st.st_mode & 07777);
  if (mode & ~shm_mode()) {
    char m[16], want[16];
    std::snprintf(m, sizeof m, "%04o", mode);
    std::snprintf(want, sizeof want, "%04o", shm_mode());
    return std::string("mode ") + m + " grants more than the configured " + want;
  }
  const long g = shm_group();
  if (g >= 0 && (mode & 0070) && st.st_gid != gid_t(g))
    return "group " + std::to_string(st.st_gid) + " is not the configured group " + std::to_string(g);
  return "";
}

}  // namespace

std::string check_file_owner(const struct stat& st, const FileOwnerPolicy& policy) {
  if (!S_ISREG(st.st_mode)) return "not a regular file";
  const bool owner_ok = st.st_uid == geteuid() ||
                        std::find(policy.owners.begin(), policy.owners.end(), st.st_uid) != policy.owners.end() ||
                        std::find(policy.groups.begin(), policy.groups.end(), st.st_gid) != policy.groups.end();
  if (!owner_ok)
    return "owned by uid " + std::to_string(st.st_uid) + " (group " + std::to_string(st.st_gid) +
           "), neither this process's uid " + std::to_string(geteuid()) +
           " nor an accepted owner or group (refused: configure the accepted owners)";
  if ((st.st_mode & 0002) && !policy.world_writable) {
    char m[16];
    std::snprintf(m, sizeof m, "%04o", unsigned(st.st_mode & 07777));
    return std::string("mode ") + m + " lets any user write it, and world-writable files are refused";
  }
  return "";
}

void set_shm_group(long gid) noexcept { g_group.store(gid < 0 ? -1 : gid, std::memory_order_relaxed); }
long shm_group() noexcept { return g_group.load(std::memory_order_relaxed); }
unsigned shm_mode() noexcept { return shm_group() >= 0 ? 0660u : 0600u; }

bool process_alive(std::int32_t pid) noexcept {
  if (pid <= 0) return false;
  return ::kill(pid_t(pid), 0) == 0 || errno == EPERM;
}

ShmMapping::ShmMapping(std::string name, void* base, std::size_t size, int fd, dev_t dev, ino_t ino, bool writable)
    : name_(std::move(name)), base_(base), size_(size), fd_(fd), dev_(dev), ino_(ino), writable_(writable),
      guard_(guard_add(base, size)) {}

ShmMapping::ShmMapping(ShmMapping&& o) noexcept
    : name_(std::move(o.name_)), path_(std::move(o.path_)), base_(std::exchange(o.base_, nullptr)), size_(o.size_),
      fd_(std::exchange(o.fd_, -1)), dev_(o.dev_), ino_(o.ino_), writable_(o.writable_),
      guard_(std::exchange(o.guard_, -1)) {}

ShmMapping::~ShmMapping() {
  guard_remove(guard_);
  if (base_) munmap(base_, size_);
  if (fd_ >= 0) ::close(fd_);  // releases the writer lock
}

bool ShmMapping::faulted() const noexcept {
  return guard_ >= 0 && g_guard[guard_].faulted.load(std::memory_order_acquire);
}

std::pair<dev_t, ino_t> shm_segment_id(const std::string& name) noexcept {
  struct stat st {};
  if (::stat(("/dev/shm/" + name).c_str(), &st) != 0) return {0, 0};
  return {st.st_dev, st.st_ino};
}

bool ShmMapping::replaced() const noexcept {
  if (path_.empty()) return shm_segment_id(name_) != std::make_pair(dev_, ino_);
  struct stat st {};
  if (::stat(path_.c_str(), &st) != 0) return true;
  return std::make_pair(st.st_dev, st.st_ino) != std::make_pair(dev_, ino_);
}

ShmMapping ShmMapping::create(const std::string& name, std::uint64_t size) {
  const std::string path = "/" + name;
  // Owner-only until it has its group: no moment with the creator's primary group.
  const int fd = ::shm_open(path.c_str(), O_CREAT | O_EXCL | O_RDWR | O_CLOEXEC, 0600);
  if (fd < 0) throw ShmError(errno_text("cannot create", name, errno));
  const auto fail = [&](const std::string& what, int err) {
    ::close(fd);
    ::shm_unlink(path.c_str());
    throw ShmFatalError(errno_text(what, name, err));
  };
  if (shm_group() >= 0 && fchown(fd, uid_t(-1), gid_t(shm_group())) != 0) fail("cannot set the group of", errno);
  // umask can only clear bits; fchmod pins the mode exactly.
  if (fchmod(fd, shm_mode()) != 0) fail("cannot set the mode of", errno);
  if (flock(fd, LOCK_EX | LOCK_NB) != 0) fail("cannot lock", errno);
  if (ftruncate(fd, off_t(size)) != 0) fail("cannot size", errno);
  // Real pages now: a full /dev/shm fails here, not with SIGBUS later.
  if (const int err = posix_fallocate(fd, 0, off_t(size)); err != 0) fail("cannot allocate", err);
  struct stat st {};
  if (fstat(fd, &st) != 0) fail("cannot stat", errno);
  void* base = mmap(nullptr, size, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
  if (base == MAP_FAILED) fail("cannot map", errno);
  return ShmMapping(name, base, std::size_t(size), fd, st.st_dev, st.st_ino, true);
}

ShmMapping ShmMapping::map_opened(int fd, std::string name, std::string path, const std::string& label,
                                  const char* noun, std::uint64_t min_size, Access access,
                                  const std::function<std::string(const struct stat&)>& owner,
                                  const HeaderCheck& check, bool lock_now) {
  const bool rw = access != Access::read_only;
  const auto fail = [&](const std::string& why) {
    ::close(fd);
    throw ShmError(label + ": " + why);
  };
  struct stat st {};
  if (fstat(fd, &st) != 0) fail(std::string("cannot stat: ") + std::strerror(errno));
  if (const std::string why = owner(st); !why.empty()) fail(why);
  const std::uint64_t size = std::uint64_t(st.st_size);
  if (size < min_size) fail(std::string(noun) + " too small for a header (" + std::to_string(size) + " bytes)");
  if (check) {  // the header, read once, decides whether the size is worth mapping
    std::vector<unsigned char> head(min_size);
    if (pread(fd, head.data(), head.size(), 0) != ssize_t(head.size())) fail("cannot read the header");
    if (const std::string why = check(head.data(), size); !why.empty()) fail(why);
  }
  if (lock_now && flock(fd, LOCK_EX | LOCK_NB) != 0) {
    const int err = errno;
    ::close(fd);
    if (err == EWOULDBLOCK) throw ShmBusyError(label + ": another aopredict writer holds it");
    throw ShmError(label + ": cannot lock: " + std::strerror(err));
  }
  void* base = mmap(nullptr, size, rw ? PROT_READ | PROT_WRITE : PROT_READ, MAP_SHARED, fd, 0);
  if (base == MAP_FAILED) fail(std::string("cannot map: ") + std::strerror(errno));
  if (access != Access::writer) ::close(fd);
  ShmMapping m(std::move(name), base, std::size_t(size), access == Access::writer ? fd : -1, st.st_dev, st.st_ino,
               rw);
  m.path_ = std::move(path);
  return m;
}

ShmMapping ShmMapping::open(const std::string& name, std::uint64_t min_size, Access access,
                            const HeaderCheck& check) {
  const bool rw = access != Access::read_only;
  // O_NONBLOCK: a FIFO planted under the name would block a read-only open for ever.
  const int fd = ::shm_open(("/" + name).c_str(), (rw ? O_RDWR : O_RDONLY) | O_CLOEXEC | O_NONBLOCK, 0);
  if (fd < 0) throw ShmError(errno_text("cannot open", name, errno));
  // The writer lock is taken by lock_writer(), which names the holder.
  return map_opened(fd, name, "", "/" + name, "segment", min_size, access, check_owner, check, false);
}

ShmMapping ShmMapping::open_file(const std::string& path, std::uint64_t min_size, Access access,
                                 const FileOwnerPolicy& policy, const HeaderCheck& check) {
  const bool rw = access != Access::read_only;
  const int fd = ::open(path.c_str(), (rw ? O_RDWR : O_RDONLY) | O_CLOEXEC | O_NONBLOCK | O_NOFOLLOW);
  if (fd < 0) throw ShmError("cannot open " + path + ": " + std::strerror(errno));
  return map_opened(
      fd, path, path, path, "file", min_size, access,
      [&](const struct stat& st) { return check_file_owner(st, policy); }, check, access == Access::writer);
}

void ShmMapping::lock_writer(std::size_t holder_pid_offset) {
  if (fd_ < 0) throw ShmError("/" + name_ + ": not opened for writing");
  if (flock(fd_, LOCK_EX | LOCK_NB) == 0) return;
  const int err = errno;
  if (err != EWOULDBLOCK) throw ShmError(errno_text("cannot lock", name_, err));
  std::int32_t pid = 0;
  if (holder_pid_offset + 4 <= size_) std::memcpy(&pid, static_cast<const char*>(base_) + holder_pid_offset, 4);
  throw ShmBusyError("/" + name_ + ": another writer holds it (pid " + std::to_string(pid) +
                     (process_alive(pid) ? ", running)" : ")"));
}

}  // namespace aopredict
