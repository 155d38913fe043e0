// The service processes a benchmark starts and what they cost: spawn and stop children,
// their CPU seconds and resident memory from /proc, the load average. Shared by bench_fleet and
// bench_capacity (header-only: benchmarks have no library of their own).
#pragma once

#include <fcntl.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <fstream>
#include <limits>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

namespace qualm::bench {

struct Child {
  std::string role;  // robot | policy | uncertainty | storage
  pid_t pid = -1;
};

/// Starts argv[0] with its arguments; its stdout goes to /dev/null, its stderr stays (a
/// failing service says why). The child's pid, or -1.
inline pid_t spawn(std::vector<std::string> args) {
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(a.data());
  argv.push_back(nullptr);
  const pid_t pid = fork();
  if (pid == 0) {
    const int null = ::open("/dev/null", O_WRONLY);
    if (null >= 0) dup2(null, 1);
    execv(argv[0], argv.data());
    _exit(127);
  }
  return pid;
}

/// SIGINT to every child, then SIGKILL to those still running after `grace`.
inline void stop(std::vector<Child>& children, std::chrono::milliseconds grace) {
  using Clock = std::chrono::steady_clock;
  for (auto& c : children) {
    if (c.pid > 0) kill(c.pid, SIGINT);
  }
  const auto deadline = Clock::now() + grace;
  for (auto& c : children) {
    while (c.pid > 0 && waitpid(c.pid, nullptr, WNOHANG) != c.pid) {
      if (Clock::now() > deadline) {
        kill(c.pid, SIGKILL);
        waitpid(c.pid, nullptr, 0);
        break;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
    c.pid = -1;
  }
}

/// utime + stime in a /proc stat file (fields 14 and 15), seconds; 0 if it cannot be read.
inline double stat_cpu_seconds(const std::string& stat_path) {
  std::ifstream in(stat_path);
  std::string line;
  if (!std::getline(in, line)) return 0;
  std::istringstream rest(line.substr(line.rfind(')') + 2));  // the name may hold spaces
  std::string field;
  unsigned long long utime = 0, stime = 0;
  for (int i = 3; i <= 15 && rest >> field; ++i) {
    if (i == 14) utime = std::stoull(field);
    if (i == 15) stime = std::stoull(field);
  }
  return double(utime + stime) / double(sysconf(_SC_CLK_TCK));
}

/// CPU seconds of a process (all its threads).
inline double cpu_seconds(pid_t pid) {
  return stat_cpu_seconds("/proc/" + std::to_string(pid) + "/stat");
}

/// CPU seconds of one thread of a process.
inline double cpu_seconds(pid_t pid, pid_t tid) {
  return stat_cpu_seconds("/proc/" + std::to_string(pid) + "/task/" + std::to_string(tid) +
                          "/stat");
}

/// Resident memory of a process, MiB (VmRSS of /proc/<pid>/status); 0 if unknown.
inline double rss_mib(pid_t pid) {
  std::ifstream in("/proc/" + std::to_string(pid) + "/status");
  std::string key;
  while (in >> key) {
    if (key == "VmRSS:") {
      double kib = 0;
      in >> kib;
      return kib / 1024.0;
    }
    in.ignore(std::numeric_limits<std::streamsize>::max(), '\n');
  }
  return 0;
}

/// The 1, 5 and 15 minute load averages, as /proc/loadavg prints them.
inline std::string loadavg() {
  std::ifstream in("/proc/loadavg");
  std::string a, b, c;
  in >> a >> b >> c;
  return a + " " + b + " " + c;
}

}  // namespace qualm::bench
