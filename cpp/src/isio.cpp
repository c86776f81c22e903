// ImageStreamIO "2.00" streams: validation, reading, writing, semaphores.
#include "aopredict/isio.hpp"

#include <fcntl.h>
#include <linux/futex.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <sys/syscall.h>
#include <time.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <utility>

#include "shm_util.hpp"

namespace aopredict::isio {

namespace {

constexpr std::uint64_t kCircularMask = 0xF000F, kCircularTemporal = 0x0001 | 0x20000;
constexpr std::uint16_t kMaxSem = 1024;

std::uint64_t round8(std::uint64_t x) { return (x + 7) / 8 * 8; }

template <class T>
T get(const void* p, std::size_t offset) {
  T v;
  std::memcpy(&v, static_cast<const unsigned char*>(p) + offset, sizeof v);
  return v;
}

// A shared field, read once with a relaxed atomic load (another process may write it).
template <class T>
T load(const unsigned char* base, std::size_t offset, int order = __ATOMIC_RELAXED) noexcept {
  return __atomic_load_n(reinterpret_cast<const T*>(base + offset), order);
}
template <class T>
void store(unsigned char* base, std::size_t offset, T v, int order = __ATOMIC_RELAXED) noexcept {
  __atomic_store_n(reinterpret_cast<T*>(base + offset), v, order);
}

// A NUL-terminated string within `max` bytes; false if none.
bool c_string(const void* p, std::size_t offset, std::size_t max, std::string* out) {
  const char* s = static_cast<const char*>(p) + offset;
  const void* nul = std::memchr(s, '\0', max);
  if (!nul) return false;
  out->assign(s, static_cast<const char*>(nul));
  return true;
}

bool dir_exists(const char* path) {
  struct stat st {};
  return path && *path && ::stat(path, &st) == 0 && S_ISDIR(st.st_mode);
}

std::uint64_t clock_ns(clockid_t clock) noexcept {
  timespec ts{};
  clock_gettime(clock, &ts);
  return std::uint64_t(ts.tv_sec) * 1000000000ull + std::uint64_t(ts.tv_nsec);
}

// ---------------------------------------------------------------- semaphores
// The in-file semaphores are glibc's process-shared unnamed semaphores (LP64:
// a 64-bit word, the value in its low 32 bits and the waiter count in its high
// 32, then an int glibc reads to choose the futex operation). glibc's sem_*
// trust that int: garbage there turns sem_post into an endless FUTEX_WAIT, an
// abort, or a deadline read as a relative timeout. So the protocol is
// implemented here on the word alone, with fixed shared futex operations and
// a deadline checked in user space: compatible with the library's sem_post and
// sem_wait, bounded whatever the bytes hold.

std::uint64_t* sem_word(unsigned char* sem) noexcept { return reinterpret_cast<std::uint64_t*>(sem); }

long futex(std::uint64_t* word, int op, std::uint32_t value, const timespec* t) noexcept {
  return syscall(SYS_futex, reinterpret_cast<std::uint32_t*>(word), op, value, t, nullptr, FUTEX_BITSET_MATCH_ANY);
}

// Posts unless the value is already `max` or more; true if posted.
bool sem_post_below(unsigned char* sem, std::uint32_t max) noexcept {
  std::uint64_t* d = sem_word(sem);
  std::uint64_t v = __atomic_load_n(d, __ATOMIC_RELAXED);
  do {
    if (std::uint32_t(v) >= max) return false;
  } while (!__atomic_compare_exchange_n(d, &v, v + 1, true, __ATOMIC_RELEASE, __ATOMIC_RELAXED));
  if ((v >> 32) != 0) futex(d, FUTEX_WAKE, 1, nullptr);  // a waiter is registered; errors ignored
  return true;
}

bool sem_take(std::uint64_t* d) noexcept {
  std::uint64_t v = __atomic_load_n(d, __ATOMIC_RELAXED);
  while (std::uint32_t(v) > 0)
    if (__atomic_compare_exchange_n(d, &v, v - 1, true, __ATOMIC_ACQUIRE, __ATOMIC_RELAXED)) return true;
  return false;
}

// Waits until posted (true) or `deadline_ns` on CLOCK_MONOTONIC (false).
bool sem_wait_until(unsigned char* sem, std::uint64_t deadline_ns) noexcept {
  std::uint64_t* d = sem_word(sem);
  if (sem_take(d)) return true;
  __atomic_fetch_add(d, std::uint64_t(1) << 32, __ATOMIC_RELAXED);  // a waiter: posters wake us
  bool got = false;
  for (int round = 0; round < 1000000 && !got; ++round) {
    if ((got = sem_take(d))) break;
    if (clock_ns(CLOCK_MONOTONIC) >= deadline_ns) break;
    const timespec abs{time_t(deadline_ns / 1000000000ull), long(deadline_ns % 1000000000ull)};
    futex(d, FUTEX_WAIT_BITSET, 0, &abs);  // absolute, CLOCK_MONOTONIC; any error: loop and re-check
  }
  __atomic_fetch_sub(d, std::uint64_t(1) << 32, __ATOMIC_RELAXED);
  return got;
}

template <class T>
void to_float(const unsigned char* src, float* out, std::size_t n) noexcept {
  for (std::size_t i = 0; i < n; ++i) {
    T v;
    std::memcpy(&v, src + i * sizeof(T), sizeof(T));
    out[i] = float(v);
  }
}

}  // namespace

std::size_t datatype_size(std::uint8_t code) noexcept {
  switch (code) {
    case uint8: case int8: return 1;
    case uint16: case int16: case float16: return 2;
    case uint32: case int32: case float32: return 4;
    case uint64: case int64: case float64: case complex64: return 8;
    case complex128: return 16;
    default: return 0;
  }
}

const char* datatype_name(std::uint8_t code) noexcept {
  switch (code) {
    case uint8: return "uint8";
    case int8: return "int8";
    case uint16: return "uint16";
    case int16: return "int16";
    case uint32: return "uint32";
    case int32: return "int32";
    case uint64: return "uint64";
    case int64: return "int64";
    case float32: return "float32";
    case float64: return "float64";
    case complex64: return "complex64";
    case complex128: return "complex128";
    case float16: return "float16";
    default: return "unknown";
  }
}

std::string shm_dir() {
  const char* env = std::getenv("MILK_SHM_DIR");
  if (dir_exists(env)) return env;
  if (dir_exists("/milk/shm")) return "/milk/shm";
  return "/tmp";
}

std::string stream_path(const std::string& name) {
  if (name.empty()) throw ShmError("ImageStreamIO stream: empty name");
  if (name.find('/') != std::string::npos) return name;
  if (name.size() >= kNameMax)
    throw ShmError("ImageStreamIO stream " + name + ": name longer than " + std::to_string(kNameMax - 1) +
                   " characters");
  return shm_dir() + "/" + name + ".im.shm";
}

// The sections' offsets and the total size, in the library's order; "" or why not.
static std::string place(Layout* lp) {
  Layout& l = *lp;
  // Every size is below 2^56: no sum wraps.
  std::uint64_t at = round8(kMetadataSize);
  l.data = at;
  at += round8(l.data_bytes);
  l.kw = at;
  at += round8(kKeywordSize * l.nkw);
  l.semfile = at;
  at += round8(kSemSize * l.nsem);
  l.semlog = at;
  at += round8(kSemSize);
  l.sem_read_pid = at;
  at += round8(4ull * l.nsem);
  l.sem_write_pid = at;
  at += round8(4ull * l.nsem);
  l.semctrl = at;
  at += round8(4ull * l.nsem);
  l.semstatus = at;
  at += round8(4ull * l.nsem);
  l.proctrace = at;
  at += round8(kProcTraceSize * l.nproctrace);
  if ((l.imagetype & kCircularMask) == kCircularTemporal)  // as the library: size[2] slices (0 below 3 axes)
    at += 2 * round8(16ull * l.size[2]) + round8(8ull * l.size[2]);
  if (l.cb_size > (1u << 20)) return "CBsize " + std::to_string(l.cb_size) + " (more than 2^20)";
  at += round8(kCircBufMdSize * l.cb_size);
  if (l.cb_size > 0) {
    if (l.data_bytes > (1ull << 40) / l.cb_size) return "circular buffer larger than 2^40 bytes";
    at += round8(l.data_bytes * l.cb_size);
  }
  l.total = at;
  return "";
}

std::string parse(const void* h, std::uint64_t file_size, Layout* out) {
  Layout l;
  std::string version;
  if (file_size < kMetadataSize)
    return "file too small for an ImageStreamIO header (" + std::to_string(file_size) + " < " +
           std::to_string(kMetadataSize) + " bytes)";
  if (!c_string(h, off::version, 32, &version) || version != kVersion ||
      std::memcmp(static_cast<const char*>(h) + off::version, "2.00\0\0\0\0", 8) != 0)
    return "version '" + (c_string(h, off::version, 32, &version) ? version : std::string("(unterminated)")) +
           "', expected '" + kVersion + "' (another ImageStreamIO version, or a stream still being created)";
  if (!c_string(h, off::name, kNameMax, &l.name)) return "name is not NUL-terminated";
  l.naxis = get<std::uint8_t>(h, off::naxis);
  if (l.naxis < 1 || l.naxis > 3) return "naxis " + std::to_string(l.naxis) + " (expected 1, 2 or 3)";
  std::uint64_t count = 1;
  for (int i = 0; i < 3; ++i) {
    l.size[i] = get<std::uint32_t>(h, off::size + 4 * i);
    if (i < l.naxis) {
      if (l.size[i] == 0) return "size[" + std::to_string(i) + "] is 0";
      if (__builtin_mul_overflow(count, std::uint64_t(l.size[i]), &count) || count > (1ull << 40))
        return "more than 2^40 elements";
    }
  }
  l.nelement = get<std::uint64_t>(h, off::nelement);
  if (l.nelement != count)
    return "nelement " + std::to_string(l.nelement) + " disagrees with the sizes (" + std::to_string(count) + ")";
  l.datatype = get<std::uint8_t>(h, off::datatype);
  const std::uint64_t elem = datatype_size(l.datatype);
  if (elem == 0) return "unknown datatype " + std::to_string(l.datatype);
  l.data_bytes = get<std::uint64_t>(h, off::imdatamemsize);
  if (l.data_bytes != elem * l.nelement)
    return "imdatamemsize " + std::to_string(l.data_bytes) + " is not " + std::to_string(l.nelement) + " x " +
           std::to_string(elem) + " bytes";
  if (get<std::uint8_t>(h, off::shared) != 1) return "not a shared-memory stream (shared != 1)";
  if (get<std::int8_t>(h, off::location) != -1)
    return "the data is in GPU memory (location " + std::to_string(get<std::int8_t>(h, off::location)) + ")";
  l.imagetype = get<std::uint64_t>(h, off::imagetype);
  if ((l.imagetype & kCircularMask) == 0x0001 && l.naxis != 3)
    return "a circular buffer (imagetype CIRCULAR_BUFFER) needs 3 axes";
  l.nsem = get<std::uint16_t>(h, off::sem);
  if (l.nsem > kMaxSem) return "sem " + std::to_string(l.nsem) + " semaphores (more than " + std::to_string(kMaxSem) + ")";
  l.nkw = get<std::uint16_t>(h, off::nb_kw);
  l.nproctrace = get<std::uint16_t>(h, off::nb_proctrace);
  l.cb_size = get<std::uint32_t>(h, off::cb_size);
  l.inode = get<std::uint64_t>(h, off::inode);
  l.creator_pid = get<std::int32_t>(h, off::creator_pid);

  if (const std::string why = place(&l); !why.empty()) return why;
  if (l.total != file_size)
    return "the header describes " + std::to_string(l.total) + " bytes, the file has " + std::to_string(file_size);
  *out = l;
  return "";
}

Stream::Stream(ShmMapping map, const Layout& lay, Role role)
    : map_(std::move(map)), lay_(lay), role_(role), me_(std::int32_t(getpid())), stage_(round8(lay.data_bytes) / 8) {}

Stream::Stream(Stream&& o) noexcept
    : map_(std::move(o.map_)), lay_(std::move(o.lay_)), role_(o.role_), me_(o.me_), sem_(std::exchange(o.sem_, -1)),
      corrupt_(o.corrupt_.load(std::memory_order_relaxed)), stage_(std::move(o.stage_)) {}

Stream::~Stream() {
  // Give the claimed semaphore back, if it is still ours.
  if (sem_ >= 0 && map_.base() && map_.writable() && !map_.faulted()) {
    std::int32_t mine = me_;
    __atomic_compare_exchange_n(reinterpret_cast<std::int32_t*>(at(lay_.sem_read_pid + 4ull * std::uint64_t(sem_))),
                                &mine, 0, false, __ATOMIC_RELEASE, __ATOMIC_RELAXED);
  }
}

// What `role` and `expect` refuse in a valid header; "" when acceptable.
static std::string refusal(const Layout& l, Stream::Role role, const Expected& expect) {
  if (role == Stream::Role::writer) {
    if (l.datatype != float32 && l.datatype != float64)
      return std::string("datatype ") + datatype_name(l.datatype) +
             " (DM commands are written to float32 or float64 streams)";
    if (l.cb_size > 0) return "a stream with a circular buffer (CBsize > 0) is not written";
  } else if (l.datatype == complex64 || l.datatype == complex128 || l.datatype == float16) {
    return std::string("datatype ") + datatype_name(l.datatype) + " cannot be read as real values";
  }
  if (expect.n != 0 && l.nelement != expect.n)
    return std::to_string(l.nelement) + " values per frame, the loop has " + std::to_string(expect.n);
  if (!expect.shape.empty()) {
    bool same = expect.shape.size() == l.naxis;
    for (std::size_t k = 0; same && k < l.naxis; ++k) same = expect.shape[k] == l.size[l.naxis - 1 - k];
    if (!same) {
      std::string got, want;
      for (int k = l.naxis - 1; k >= 0; --k) got += std::to_string(l.size[k]) + (k ? " x " : "");
      for (std::size_t k = 0; k < expect.shape.size(); ++k)
        want += std::to_string(expect.shape[k]) + (k + 1 < expect.shape.size() ? " x " : "");
      return "frame shape " + got + " (numpy order), the mask's is " + want;
    }
  }
  return "";
}

Stream Stream::open(const std::string& name_or_path, Role role, const FileOwnerPolicy& policy, const Expected& expect) {
  const std::string path = stream_path(name_or_path);
  Layout first;
  // Readers write too (their pid in semReadPID, the semaphores' counts); a writer also
  // takes an advisory lock, so that a second aopredict writer is refused.
  // The header is judged before the file is mapped: a wrong shape costs no mapping.
  ShmMapping map = ShmMapping::open_file(
      path, kMetadataSize, role == Role::writer ? ShmMapping::Access::writer : ShmMapping::Access::read_write, policy,
      [&](const void* h, std::uint64_t size) {
        std::string why = parse(h, size, &first);
        return why.empty() ? refusal(first, role, expect) : why;
      });
  // Parse again from the mapping: the file may have changed between the read and the map.
  std::vector<std::uint64_t> head(kMetadataSize / 8);
  shm_util::seq_copy_out(head.data(), map.base(), kMetadataSize);
  Layout lay;
  if (const std::string why = parse(head.data(), map.size(), &lay); !why.empty()) throw ShmError(path + ": " + why);
  if (lay.data_bytes != first.data_bytes || lay.total != first.total || lay.datatype != first.datatype ||
      lay.nelement != first.nelement || lay.naxis != first.naxis)
    throw ShmError(path + ": the header changed while it was opened");
  return Stream(std::move(map), lay, role);
}

Stream Stream::create(const std::string& name_or_path, int naxis, const std::uint32_t* size, std::uint8_t datatype,
                      int nsem, int nkw, std::uint64_t imagetype, unsigned mode) {
  const std::string path = stream_path(name_or_path);
  const std::size_t slash = path.rfind('/');
  std::string name = path.substr(slash == std::string::npos ? 0 : slash + 1);
  if (name.size() > 7 && name.compare(name.size() - 7, 7, ".im.shm") == 0) name.resize(name.size() - 7);
  if (name.empty() || name.size() >= kNameMax) throw ShmError(path + ": bad stream name");
  if (naxis < 1 || naxis > 3 || !size) throw ShmError(path + ": naxis must be 1, 2 or 3");
  if (datatype_size(datatype) == 0) throw ShmError(path + ": unknown datatype " + std::to_string(datatype));
  if (nsem < 0 || nsem > kMaxSem || nkw < 0 || nkw > 65535) throw ShmError(path + ": bad semaphore or keyword count");
  std::vector<std::uint64_t> head(kMetadataSize / 8, 0);
  auto* h = reinterpret_cast<unsigned char*>(head.data());
  const auto put = [&](std::size_t offset, const auto& v) { std::memcpy(h + offset, &v, sizeof v); };
  std::memcpy(h + off::version, kVersion, sizeof kVersion);
  std::memcpy(h + off::name, name.data(), name.size());
  put(off::naxis, std::uint8_t(naxis));
  std::uint64_t nelement = 1;
  for (int i = 0; i < naxis; ++i) {
    if (size[i] == 0) throw ShmError(path + ": size[" + std::to_string(i) + "] is 0");
    put(off::size + 4 * i, size[i]);
    nelement *= size[i];
    if (nelement > (1ull << 40)) throw ShmError(path + ": more than 2^40 elements");
  }
  put(off::nelement, nelement);
  put(off::datatype, datatype);
  put(off::imagetype, imagetype);
  put(off::shared, std::uint8_t(1));
  put(off::location, std::int8_t(-1));
  put(off::sem, std::uint16_t(nsem));
  put(off::nb_proctrace, std::uint16_t(10));
  put(off::nb_kw, std::uint16_t(nkw));
  put(off::imdatamemsize, std::uint64_t(datatype_size(datatype) * nelement));
  Layout lay;
  lay.naxis = std::uint8_t(naxis);
  lay.nelement = nelement;
  lay.data_bytes = datatype_size(datatype) * nelement;
  lay.imagetype = imagetype;
  lay.nsem = std::uint16_t(nsem);
  lay.nkw = std::uint16_t(nkw);
  lay.nproctrace = 10;
  for (int i = 0; i < naxis; ++i) lay.size[i] = size[i];
  if (const std::string why = place(&lay); !why.empty()) throw ShmError(path + ": " + why);
  const std::uint64_t total = lay.total;
  const int fd = ::open(path.c_str(), O_RDWR | O_CREAT | O_EXCL | O_CLOEXEC | O_NOFOLLOW, 0600);
  if (fd < 0) throw ShmError("cannot create " + path + ": " + std::strerror(errno));
  const auto fail = [&](const std::string& what) {
    const int err = errno;
    ::close(fd);
    ::unlink(path.c_str());
    throw ShmError("cannot " + what + " " + path + ": " + std::strerror(err));
  };
  if (fchmod(fd, mode & 0777) != 0) fail("set the mode of");
  if (ftruncate(fd, off_t(total)) != 0) fail("size");
  struct stat st {};
  if (fstat(fd, &st) != 0) fail("stat");
  void* base = mmap(nullptr, total, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
  if (base == MAP_FAILED) fail("map");
  ::close(fd);
  auto* b = static_cast<unsigned char*>(base);
  std::memcpy(b + off::name, h + off::name, kMetadataSize - off::name);  // all but the version
  const std::uint64_t now = clock_ns(CLOCK_TAI);
  for (std::size_t t : {off::creationtime, off::lastaccesstime}) {
    const std::int64_t ts[2] = {std::int64_t(now / 1000000000ull), std::int64_t(now % 1000000000ull)};
    std::memcpy(b + t, ts, sizeof ts);
  }
  const std::int32_t pid = std::int32_t(getpid());
  std::memcpy(b + off::creator_pid, &pid, 4);
  const std::uint64_t inode = std::uint64_t(st.st_ino);
  std::memcpy(b + off::inode, &inode, 8);
  for (int i = 0; i < nsem; ++i) {
    // What glibc's sem_init(pshared = 1, 0) writes: value 0, no waiter, and 128 (its
    // "shared" futex flag) in the int after the word.
    std::memset(b + lay.semfile + kSemSize * i, 0, kSemSize);
    const std::int32_t shared_flag = 128;
    std::memcpy(b + lay.semfile + kSemSize * i + 8, &shared_flag, 4);
    const std::int32_t none = -1;
    std::memcpy(b + lay.sem_read_pid + 4 * i, &none, 4);
    std::memcpy(b + lay.sem_write_pid + 4 * i, &none, 4);
  }
  for (int i = 0; i < 10; ++i) {  // STREAM_PROC_TRACE: trigsemindex = -1 (offset 48)
    const std::int32_t none = -1;
    std::memcpy(b + lay.proctrace + kProcTraceSize * i + 48, &none, 4);
  }
  for (int i = 0; i < nkw; ++i) b[lay.kw + kKeywordSize * i + 16] = 'N';
  // The version last, so that no reader takes the stream before it is complete.
  std::atomic_thread_fence(std::memory_order_release);
  shm_util::seq_copy_in(b + off::version, h + off::version, 32);
  munmap(base, total);
  return open(path, datatype == float32 || datatype == float64 ? Role::writer : Role::reader);
}

bool Stream::intact() noexcept {
  if (corrupt_.load(std::memory_order_relaxed)) return false;
  const unsigned char* b = at(0);
  bool ok = !map_.faulted() && load<std::uint64_t>(b, off::version) == get<std::uint64_t>("2.00\0\0\0\0", 0) &&
            load<std::uint8_t>(b, off::naxis) == lay_.naxis && load<std::uint64_t>(b, off::nelement) == lay_.nelement &&
            load<std::uint8_t>(b, off::datatype) == lay_.datatype &&
            load<std::uint64_t>(b, off::imdatamemsize) == lay_.data_bytes &&
            load<std::uint16_t>(b, off::sem) == lay_.nsem && load<std::uint16_t>(b, off::nb_kw) == lay_.nkw &&
            load<std::uint16_t>(b, off::nb_proctrace) == lay_.nproctrace &&
            load<std::uint32_t>(b, off::cb_size) == lay_.cb_size &&
            load<std::uint64_t>(b, off::imagetype) == lay_.imagetype;
  for (int i = 0; ok && i < 3; ++i) ok = load<std::uint32_t>(b, off::size + 4 * i) == lay_.size[i];
  if (!ok) corrupt_.store(true, std::memory_order_relaxed);
  return ok;
}

std::uint64_t Stream::cnt0() const noexcept { return load<std::uint64_t>(at(0), off::cnt0, __ATOMIC_ACQUIRE); }

int Stream::claim_semaphore() noexcept {
  if (sem_ >= 0 || lay_.nsem == 0 || !intact()) return sem_;
  const std::int32_t me = me_;
  auto* pids = reinterpret_cast<std::int32_t*>(at(lay_.sem_read_pid));
  for (int i = 0; i < lay_.nsem; ++i)
    if (__atomic_load_n(pids + i, __ATOMIC_RELAXED) == me) return sem_ = i;
  for (int i = 0; i < lay_.nsem; ++i) {
    std::int32_t held = __atomic_load_n(pids + i, __ATOMIC_RELAXED);
    if ((held <= 0 || !process_alive(held)) &&
        __atomic_compare_exchange_n(pids + i, &held, me, false, __ATOMIC_ACQ_REL, __ATOMIC_RELAXED)) {
      sem_ = i;
      drain();  // posts made before we came are not for us
      return sem_;
    }
  }
  return -1;
}

void Stream::drain() noexcept {
  if (sem_ < 0) return;
  std::uint64_t* d = sem_word(at(lay_.semfile + kSemSize * std::uint64_t(sem_)));
  for (int i = 0; i < 4 * kSemMaxValue && sem_take(d); ++i) {
  }
}

void Stream::ensure_claim() noexcept {
  if (sem_ < 0) return;
  const auto* pids = reinterpret_cast<const std::int32_t*>(at(lay_.sem_read_pid));
  if (__atomic_load_n(pids + sem_, __ATOMIC_RELAXED) == me_) return;
  sem_ = -1;  // someone took or cleared it: claim again
  claim_semaphore();
}

ShmStatus Stream::wait(std::chrono::nanoseconds timeout) noexcept {
  if (sem_ < 0) return ShmStatus::busy;
  if (!intact()) return ShmStatus::corrupt;
  const std::uint64_t deadline = clock_ns(CLOCK_MONOTONIC) + std::uint64_t(std::max<std::int64_t>(0, timeout.count()));
  return sem_wait_until(at(lay_.semfile + kSemSize * std::uint64_t(sem_)), deadline) ? ShmStatus::ok
                                                                                    : ShmStatus::timeout;
}

ShmStatus Stream::read(float* out, std::size_t n, std::uint64_t* counter) noexcept {
  if (!out || n != lay_.nelement) return ShmStatus::size_mismatch;
  if (!intact()) return ShmStatus::corrupt;
  const unsigned char* b = at(0);
  const std::uint64_t c1 = load<std::uint64_t>(b, off::cnt0, __ATOMIC_ACQUIRE);
  if (load<std::uint8_t>(b, off::write, __ATOMIC_ACQUIRE) != 0) return ShmStatus::busy;
  shm_util::seq_copy_out(stage_.data(), b + lay_.data, stage_.size() * 8);
  std::atomic_thread_fence(std::memory_order_acquire);
  if (load<std::uint8_t>(b, off::write) != 0 || load<std::uint64_t>(b, off::cnt0) != c1) return ShmStatus::busy;
  const auto* s = reinterpret_cast<const unsigned char*>(stage_.data());
  switch (lay_.datatype) {
    case float32: std::memcpy(out, s, n * 4); break;
    case float64: to_float<double>(s, out, n); break;
    case uint8: to_float<std::uint8_t>(s, out, n); break;
    case int8: to_float<std::int8_t>(s, out, n); break;
    case uint16: to_float<std::uint16_t>(s, out, n); break;
    case int16: to_float<std::int16_t>(s, out, n); break;
    case uint32: to_float<std::uint32_t>(s, out, n); break;
    case int32: to_float<std::int32_t>(s, out, n); break;
    case uint64: to_float<std::uint64_t>(s, out, n); break;
    case int64: to_float<std::int64_t>(s, out, n); break;
    default: return ShmStatus::size_mismatch;
  }
  if (counter) *counter = c1;
  return ShmStatus::ok;
}

ShmStatus Stream::write(const float* data, std::size_t n) noexcept {
  if (role_ != Role::writer) return ShmStatus::busy;
  if (!data || n != lay_.nelement) return ShmStatus::size_mismatch;
  if (!intact()) return ShmStatus::corrupt;
  unsigned char* b = at(0);
  auto* s = reinterpret_cast<unsigned char*>(stage_.data());
  if (lay_.datatype == float32) {
    std::memcpy(s, data, n * 4);
  } else {
    for (std::size_t i = 0; i < n; ++i) {
      const double v = data[i];
      std::memcpy(s + 8 * i, &v, 8);
    }
  }
  store<std::uint8_t>(b, off::write, 1);
  std::atomic_thread_fence(std::memory_order_release);
  shm_util::seq_copy_in(b + lay_.data, s, lay_.data_bytes + (lay_.data_bytes % 8 ? 8 - lay_.data_bytes % 8 : 0));
  const std::uint64_t now = clock_ns(CLOCK_TAI);
  for (std::size_t t : {off::writetime, off::atime}) {
    store<std::int64_t>(b, t, std::int64_t(now / 1000000000ull));
    store<std::int64_t>(b, t + 8, std::int64_t(now % 1000000000ull));
  }
  store<std::uint64_t>(b, off::cnt0, load<std::uint64_t>(b, off::cnt0) + 1, __ATOMIC_RELEASE);
  store<std::uint8_t>(b, off::write, 0, __ATOMIC_RELEASE);
  for (std::uint64_t i = 0; i < lay_.nsem; ++i)
    if (sem_post_below(b + lay_.semfile + kSemSize * i, kSemMaxValue))
      store<std::int32_t>(b, lay_.sem_write_pid + 4 * i, me_);
  // The log semaphore, once per frame, as the library posts it (for its stream loggers).
  sem_post_below(b + lay_.semlog, kSemMaxValue);
  return ShmStatus::ok;
}

// ---------------------------------------------------------------- frame source and sink

namespace {

constexpr int kReadRetries = 4;  // a frame being rewritten while copied: try again at once

Expected expecting(std::uint64_t n, std::vector<std::uint64_t> shape = {}) {
  Expected e;
  e.n = n;
  e.shape = std::move(shape);
  return e;
}

}  // namespace

IsioFrameSource::IsioFrameSource(std::string name, std::uint32_t n, FileOwnerPolicy policy,
                                 std::vector<std::uint32_t> index, std::uint64_t frame_size,
                                 std::vector<std::uint64_t> shape)
    : name_(std::move(name)), n_(n), policy_(std::move(policy)), index_(std::move(index)),
      frame_size_(index_.empty() ? n : frame_size), shape_(std::move(shape)), full_(index_.empty() ? 0 : frame_size_),
      stream_(Stream::open(name_, Stream::Role::reader, policy_, expecting(frame_size_, shape_))) {
  if (!index_.empty() && (index_.size() != n || index_.back() >= frame_size_))
    throw ShmError(stream_->path() + ": the valid-value index does not fit the frame");
  if (stream_->claim_semaphore() < 0)
    throw ShmError(stream_->path() + ": every semaphore is claimed by a live reader");
}

ShmStatus IsioFrameSource::wait_next(std::uint64_t after, std::chrono::nanoseconds timeout, std::uint64_t* counter,
                                     WaitMode mode) noexcept {
  const std::uint64_t deadline = monotonic_ns() + std::uint64_t(std::max<std::int64_t>(0, timeout.count()));
  stream_->ensure_claim();
  for (;;) {
    if (!stream_->intact()) return ShmStatus::corrupt;
    const std::uint64_t c = stream_->cnt0();
    if (c > after) {
      if (counter) *counter = c;
      return ShmStatus::ok;
    }
    const std::uint64_t now = monotonic_ns();
    if (now >= deadline) return ShmStatus::timeout;
    if (mode == WaitMode::spin || stream_->semaphore() < 0) {
      shm_util::cpu_relax();
      continue;
    }
    const ShmStatus s = stream_->wait(std::chrono::nanoseconds(deadline - now));
    if (s == ShmStatus::corrupt) return s;
  }
}

ShmStatus IsioFrameSource::read_latest(float* out, std::size_t n, FrameMeta* meta) noexcept {
  if (!out || n != n_) return ShmStatus::size_mismatch;
  std::uint64_t c = 0;
  ShmStatus s = ShmStatus::busy;
  for (int i = 0; i < kReadRetries && s == ShmStatus::busy; ++i)
    s = index_.empty() ? stream_->read(out, n, &c) : stream_->read(full_.data(), full_.size(), &c);
  if (s != ShmStatus::ok) return s;
  for (std::size_t i = 0; i < index_.size(); ++i) out[i] = full_[index_[i]];
  if (c == 0) return ShmStatus::no_frame;
  if (meta) {
    *meta = FrameMeta{};
    meta->frame = meta->tag = c;
    meta->time_ns = monotonic_ns();  // the library's writetime is CLOCK_TAI, and untrusted
  }
  return ShmStatus::ok;
}

void IsioFrameSource::reconnect() noexcept {
  if (!stream_->replaced() && stream_->intact()) return;
  try {
    Stream fresh = Stream::open(name_, Stream::Role::reader, policy_, expecting(frame_size_, shape_));
    const bool same_file = fresh.dev() == stream_->dev() && fresh.ino() == stream_->ino();
    if (fresh.claim_semaphore() < 0) return;
    if (same_file && fresh.semaphore() == stream_->semaphore()) stream_->forget_claim();  // it passes on
    stream_.reset();
    stream_.emplace(std::move(fresh));
  } catch (...) {  // still missing or invalid: keep the old mapping
  }
}

IsioFrameSink::IsioFrameSink(std::string name, std::uint32_t n, FileOwnerPolicy policy)
    : name_(std::move(name)), n_(n), policy_(std::move(policy)),
      current_(new Stream(Stream::open(name_, Stream::Role::writer, policy_, expecting(n_)))) {}

IsioFrameSink::~IsioFrameSink() {
  delete current_.load();
  delete pending_.load();
  delete retired_.load();
}

ShmStatus IsioFrameSink::write(const float* data, std::size_t n, std::uint64_t, std::uint64_t, std::uint64_t,
                               std::uint64_t) noexcept {
  if (Stream* fresh = pending_.exchange(nullptr, std::memory_order_acq_rel)) {
    retired_.store(current_.exchange(fresh, std::memory_order_acq_rel), std::memory_order_release);
  }
  if (lost_.load(std::memory_order_relaxed)) return ShmStatus::corrupt;
  return current_.load(std::memory_order_relaxed)->write(data, n);
}

void IsioFrameSink::maintain() noexcept {
  delete retired_.exchange(nullptr, std::memory_order_acq_rel);
  if (pending_.load(std::memory_order_acquire) != nullptr || retired_.load(std::memory_order_acquire) != nullptr)
    return;  // a handover is under way
  // Only a re-created file is re-opened: a header changed in place stays refused
  // (its writes return corrupt) until the file is made anew.
  if (!current_.load(std::memory_order_acquire)->replaced()) {
    lost_.store(false, std::memory_order_relaxed);
    return;
  }
  try {
    pending_.store(new Stream(Stream::open(name_, Stream::Role::writer, policy_, expecting(n_))),
                   std::memory_order_release);
    lost_.store(false, std::memory_order_relaxed);
  } catch (...) {  // gone, or not a stream the loop can write: commands go nowhere until it is back
    lost_.store(true, std::memory_order_relaxed);
  }
}

}  // namespace aopredict::isio
