// Fleet throughput: N simulated robots in lock-step, each with its own qualm-policy and
// qualm-uncertainty process (as `qualm demo` runs them), measured as policy queries per
// second for the whole fleet and CPU seconds per service process (utime + stime from
// /proc/<pid>/stat over the measured window, DDS threads included). The peer, measured in
// the same run: the same closed loop (simulator, renderer, model query with K perturbed
// and K sampled chunks, both detectors) without DDS, in N threads of this process
// (eval::run_rollout). ratio = fleet q/s / direct q/s: what the services and DDS cost.
//
//   bench_fleet [--robots 4,8] [--seconds 10] [--model models/flow-kp3.qvla] [--domain 90]
//
// A query is counted when its Uncertainty sample reaches this process (one per query).
#include "eval/rollout.hpp"
#include "eval/runner.hpp"
#include "model/weights.hpp"
#include "services/common/dds.hpp"

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>

#include <fcntl.h>
#include <signal.h>
#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <sstream>
#include <thread>

namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;
using Clock = std::chrono::steady_clock;

struct Child {
  std::string role;  // robot | policy | uncertainty
  pid_t pid = -1;
};

pid_t spawn(std::vector<std::string> args) {
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(a.data());
  argv.push_back(nullptr);
  const pid_t pid = fork();
  if (pid == 0) {
    const int null = ::open("/dev/null", O_WRONLY);
    if (null >= 0) dup2(null, 1);  // keep stderr: a failing service says why
    execv(argv[0], argv.data());
    _exit(127);
  }
  return pid;
}

void stop(std::vector<Child>& children, std::chrono::milliseconds grace) {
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
      std::this_thread::sleep_for(20ms);
    }
    c.pid = -1;
  }
}

// utime + stime of a process, seconds (fields 14 and 15 of /proc/<pid>/stat).
double cpu_seconds(pid_t pid) {
  std::ifstream in("/proc/" + std::to_string(pid) + "/stat");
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

std::string loadavg() {
  std::ifstream in("/proc/loadavg");
  std::string a, b, c;
  in >> a >> b >> c;
  return a + " " + b + " " + c;
}

struct FleetResult {
  double qps = 0;
  std::map<std::string, double> cpu;  // role -> CPU seconds summed over the fleet
  double seconds = 0;
};

FleetResult run_fleet(int robots, double seconds, const std::string& model, int domain,
                      const fs::path& bin) {
  const std::string d = std::to_string(domain);
  const auto service = [&](const std::string& name) {
    return (bin / "services" / name / ("qualm-" + name)).string();
  };
  qualm::dds::Participant participant({domain, "", "qualm.participant", "bench-fleet", ""});
  auto scores = participant.make_reader<qualm::topics::Uncertainty>();

  std::vector<Child> workers, fleet;
  for (int r = 1; r <= robots; ++r) {
    const std::string id = "robot-" + std::to_string(r);
    workers.push_back(
        {"uncertainty", spawn({service("uncertainty"), "--domain", d, "--robots", id,
                               "--service-id", "uncertainty/" + id, "--log-level", "warn"})});
    workers.push_back(
        {"policy", spawn({service("policy"), "--domain", d, "--model", model, "--robots", id, "--K",
                          "5", "--sigma", "0.25", "--log-level", "warn"})});
  }
  for (int r = 1; r <= robots; ++r) {
    const std::string id = "robot-" + std::to_string(r);
    fleet.push_back(
        {"robot", spawn({service("robot"), "--domain", d, "--robot-id", id, "--suites",
                         "goal,goal-env,goal-pos", "--episodes", "7", "--first-seed",
                         std::to_string(3'000'000 + 1000 * r), "--loop", "--log-level", "warn"})});
  }
  // Warm up until every robot has been answered, then measure a window.
  std::map<std::string, int> seen;
  const auto warmup_deadline = Clock::now() + 60s;
  while (int(seen.size()) < robots && Clock::now() < warmup_deadline) {
    for (const auto& u : scores.take()) ++seen[u.robot_id()];
    std::this_thread::sleep_for(20ms);
  }
  FleetResult result;
  if (int(seen.size()) < robots) {
    std::fprintf(stderr, "bench_fleet: only %zu of %d robots answered within 60 s\n", seen.size(),
                 robots);
  } else {
    std::this_thread::sleep_for(1s);
    scores.take();
    std::map<pid_t, double> before;
    for (auto* group : {&workers, &fleet}) {
      for (const auto& c : *group) before[c.pid] = cpu_seconds(c.pid);
    }
    const auto t0 = Clock::now();
    std::uint64_t queries = 0;
    while (Clock::now() - t0 < std::chrono::duration<double>(seconds)) {
      queries += scores.take().size();
      std::this_thread::sleep_for(10ms);
    }
    queries += scores.take().size();
    result.seconds = std::chrono::duration<double>(Clock::now() - t0).count();
    for (auto* group : {&workers, &fleet}) {
      for (const auto& c : *group) result.cpu[c.role] += cpu_seconds(c.pid) - before[c.pid];
    }
    result.qps = double(queries) / result.seconds;
  }
  stop(fleet, 10s);
  stop(workers, 10s);
  return result;
}

struct DirectResult {
  double qps = 0, cpu_seconds = 0, queries = 0;
};

double process_cpu_seconds() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return double(u.ru_utime.tv_sec + u.ru_stime.tv_sec) +
         1e-6 * double(u.ru_utime.tv_usec + u.ru_stime.tv_usec);
}

// The same closed loop without DDS: `threads` robots as threads of this process.
DirectResult run_direct(int threads, double seconds, const std::string& model_path) {
  const auto weights = qualm::model::Weights::load(model_path);
  qualm::sim::SceneLibrary library(std::string(QUALM_SOURCE_DIR) + "/scenes");
  qualm::eval::use_one_thread_per_query();  // as each qualm-policy runs (--threads 1)
  qualm::eval::RolloutConfig config;        // K = 5, sigma = 0.25, flow: as the fleet
  std::atomic<std::uint64_t> queries{0};
  const double cpu0 = process_cpu_seconds();
  const auto t0 = Clock::now();
  const auto deadline = t0 + std::chrono::duration<double>(seconds);
  std::vector<std::thread> workers;
  for (int t = 0; t < threads; ++t) {
    workers.emplace_back([&, t] {
      const std::vector<std::string> suites = {"goal", "goal-env", "goal-pos"};
      for (int i = 0; Clock::now() < deadline; ++i) {
        const auto& suite = suites[std::size_t(i) % suites.size()];
        const auto specs =
            qualm::eval::spread_episodes(library, suite, 7, 3'000'000 + 1000 * (t + 1));
        const auto outcome =
            qualm::eval::run_rollout(weights, library, specs[std::size_t(i) % 7], config);
        queries += outcome.query_steps.size();
      }
    });
  }
  for (auto& w : workers) w.join();
  // Whole episodes run past the deadline; they are counted against the time they took.
  DirectResult r;
  r.queries = double(queries.load());
  r.qps = r.queries / std::chrono::duration<double>(Clock::now() - t0).count();
  r.cpu_seconds = process_cpu_seconds() - cpu0;
  return r;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"Fleet queries/s and CPU per service over DDS, against the same loop without DDS"};
  std::vector<int> robot_counts = {4, 8};
  double seconds = 10;
  std::string model = std::string(QUALM_SOURCE_DIR) + "/models/flow-kp3.qvla";
  int domain = 90;
  app.add_option("--robots", robot_counts, "fleet sizes to measure")->delimiter(',');
  app.add_option("--seconds", seconds, "measured window per fleet size")->capture_default_str();
  app.add_option("--model", model, "weights file")->capture_default_str();
  app.add_option("--domain", domain, "DDS domain id for the run")->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  spdlog::set_level(spdlog::level::warn);
  const fs::path bin = fs::canonical("/proc/self/exe").parent_path().parent_path();

  std::printf("load average at start: %s (%u cores)\n", loadavg().c_str(),
              std::thread::hardware_concurrency());
  std::printf("%6s %10s %10s %6s | %28s | %34s\n", "robots", "fleet q/s", "direct q/s", "ratio",
              "fleet CPU s: robot policy unc", "CPU ms/query: robot policy unc direct");
  for (const int n : robot_counts) {
    auto fleet = run_fleet(n, seconds, model, domain, bin);
    const auto direct = run_direct(n, seconds, model);
    const double queries = fleet.qps * fleet.seconds;
    const auto per_query = [&](double cpu) { return queries > 0 ? 1000.0 * cpu / queries : 0.0; };
    std::printf("%6d %10.1f %10.1f %6.2f | %8.2f %8.2f %10.2f | %8.2f %6.2f %4.2f %6.2f\n", n,
                fleet.qps, direct.qps, direct.qps > 0 ? fleet.qps / direct.qps : 0.0,
                fleet.cpu["robot"], fleet.cpu["policy"], fleet.cpu["uncertainty"],
                per_query(fleet.cpu["robot"]), per_query(fleet.cpu["policy"]),
                per_query(fleet.cpu["uncertainty"]),
                direct.queries > 0 ? 1000.0 * direct.cpu_seconds / direct.queries : 0.0);
    std::fflush(stdout);
  }
  std::printf("load average at end: %s\n", loadavg().c_str());
  return 0;
}
