// Child processes for tests that run Qualm's executables as a deployment would: spawn
// with arguments, environment, working directory and a log file; stop with a signal
// (SIGKILL after a grace period); wait for an exit with a timeout. A ChildProcess that
// is still running when it goes out of scope is killed, so a failed assertion leaves no
// stray service behind on the test's DDS domain.
#pragma once

#include <fcntl.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <fstream>
#include <optional>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

namespace qualm::test {

class ChildProcess {
 public:
  struct Options {
    std::vector<std::string> env;  // "KEY=VALUE"; the whole environment of the child
    std::string cwd = "/";
    std::string log;  // stdout and stderr appended here; empty: /dev/null
  };

  ChildProcess(std::vector<std::string> args, const Options& options) : log_(options.log) {
    // Everything exec needs is prepared before fork: the child of a process with DDS
    // threads may only make async-signal-safe calls.
    std::vector<char*> argv, envp;
    for (auto& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    std::vector<std::string> env = options.env;
    for (auto& e : env) envp.push_back(e.data());
    envp.push_back(nullptr);
    const std::string log = options.log.empty() ? "/dev/null" : options.log;
    pid_ = fork();
    if (pid_ == 0) {
      const int fd = ::open(log.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0644);
      if (fd >= 0) {
        dup2(fd, 1);
        dup2(fd, 2);
      }
      if (chdir(options.cwd.c_str()) != 0) _exit(126);
      execve(argv[0], argv.data(), envp.data());
      _exit(127);
    }
  }
  ~ChildProcess() {
    if (running()) stop(SIGKILL, std::chrono::milliseconds(0));
  }
  ChildProcess(const ChildProcess&) = delete;
  ChildProcess& operator=(const ChildProcess&) = delete;

  bool running() {
    if (pid_ <= 0 || status_) return false;
    int status = 0;
    if (waitpid(pid_, &status, WNOHANG) == pid_) status_ = status;
    return !status_;
  }

  /// Waits up to `timeout` for the child to exit: its exit code (-signal if a signal ended
  /// it), or nullopt if it is still running.
  std::optional<int> wait(std::chrono::milliseconds timeout) {
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    while (running()) {
      if (std::chrono::steady_clock::now() > deadline) return std::nullopt;
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
    return exit_code();
  }

  /// Sends `signal`, waits up to `grace`, then kills. The exit code (-signal if killed).
  int stop(int signal, std::chrono::milliseconds grace) {
    if (running()) kill(pid_, signal);
    if (auto code = wait(grace)) return *code;
    kill(pid_, SIGKILL);
    int status = 0;
    waitpid(pid_, &status, 0);
    status_ = status;
    return exit_code();
  }

  pid_t pid() const { return pid_; }

  /// What the child wrote so far (its log file).
  std::string output() const {
    std::ifstream in(log_);
    std::stringstream text;
    text << in.rdbuf();
    return text.str();
  }

 private:
  int exit_code() const {
    if (!status_) return -1;
    return WIFEXITED(*status_) ? WEXITSTATUS(*status_) : -WTERMSIG(*status_);
  }

  pid_t pid_ = -1;
  std::optional<int> status_;
  std::string log_;
};

/// This process's environment as "KEY=VALUE" strings, without the variables in `drop`.
inline std::vector<std::string> environment_without(const std::vector<std::string>& drop) {
  std::vector<std::string> env;
  for (char** e = environ; *e; ++e) {
    const std::string entry = *e;
    const std::string key = entry.substr(0, entry.find('='));
    bool dropped = false;
    for (const auto& d : drop) dropped = dropped || key == d;
    if (!dropped) env.push_back(entry);
  }
  return env;
}

}  // namespace qualm::test
