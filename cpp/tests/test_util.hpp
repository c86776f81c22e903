#pragma once
// Test helpers shared by the shared-memory and daemon suites.
#include <signal.h>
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
    if (pid_ == 0) {  // never return into the test runner from here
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
    char c = 0;
    if (read(fd_[0], &c, 1) != 1) throw std::runtime_error("the child died before it was ready");
  }
  HoldingChild(const HoldingChild&) = delete;
  HoldingChild& operator=(const HoldingChild&) = delete;
  ~HoldingChild() {
    kill();
    close(fd_[0]);
    close(fd_[1]);
  }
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

}  // namespace testutil
