#pragma once
// Test helpers shared by the shared-memory and daemon suites.
#include <fcntl.h>
#include <signal.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <exception>
#include <functional>
#include <stdexcept>
#include <string>

namespace testutil {

// The message of what f throws; "" if it returns.
inline std::string error_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const std::exception& e) {
    return e.what();
  }
  return "";
}

// A child process that runs `hold` (e.g. attaches to a segment as its writer)
// and, when hold calls ready(), stays alive until kill(): a live other process.
class HoldingChild {
 public:
  explicit HoldingChild(const std::function<void(const std::function<void()>& ready)>& hold) {
    if (pipe(fd_) != 0) throw std::runtime_error("pipe failed");
    pid_ = fork();
    if (pid_ < 0) throw std::runtime_error("fork failed");
    if (pid_ == 0) {  // never return into the test runner from here
      close(fd_[0]);
      try {
        hold([this] {
          char c = 1;
          (void)!write(fd_[1], &c, 1);
          for (;;) pause();
        });
      } catch (...) {
      }
      _exit(1);  // hold threw or returned without ready()
    }
    close(fd_[1]);  // only the child holds the write end: its death ends the read below
    fd_[1] = -1;
    char c = 0;
    if (read(fd_[0], &c, 1) != 1) {
      kill();
      close(fd_[0]);
      throw std::runtime_error("the child died before it was ready");
    }
  }
  HoldingChild(const HoldingChild&) = delete;
  HoldingChild& operator=(const HoldingChild&) = delete;
  ~HoldingChild() {
    kill();
    close(fd_[0]);
  }
  pid_t pid() const { return pid_; }
  // SIGKILL, as a crash: the child's pid stays behind in the segment, dead.
  void kill() {
    if (pid_ <= 0) return;
    ::kill(pid_, SIGKILL);
    waitpid(pid_, nullptr, 0);
    pid_ = 0;
  }

 private:
  int fd_[2] = {-1, -1};
  pid_t pid_ = 0;
};

// A read-write mapping of /dev/shm/<name> that bypasses every check: what a
// hostile or buggy other process sees. Throws if the segment is missing.
class RawMap {
 public:
  explicit RawMap(const std::string& name) {
    const int fd = shm_open(("/" + name).c_str(), O_RDWR, 0);
    if (fd < 0) throw std::runtime_error("RawMap: cannot open " + name);
    struct stat st {};
    fstat(fd, &st);
    size_ = std::size_t(st.st_size);
    base_ = static_cast<char*>(mmap(nullptr, size_, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0));
    close(fd);
    if (base_ == MAP_FAILED) throw std::runtime_error("RawMap: cannot map " + name);
  }
  RawMap(const RawMap&) = delete;
  RawMap& operator=(const RawMap&) = delete;
  ~RawMap() { munmap(base_, size_); }
  char* base() const { return base_; }
  std::size_t size() const { return size_; }
  template <class T>
  T* at(std::size_t offset) const {
    return reinterpret_cast<T*>(base_ + offset);
  }

 private:
  char* base_ = nullptr;
  std::size_t size_ = 0;
};

}  // namespace testutil
