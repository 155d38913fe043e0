// Fleet throughput: N simulated robots in lock-step, each with its own qualm-policy and
// qualm-uncertainty process (as `qualm demo` runs them) and one qualm-storage for the
// fleet, measured as policy queries per second for the whole fleet, the latency from an
// observation's send to its answer's publication (p50 / p95), episodes aborted, and CPU
// seconds (utime + stime from /proc/<pid>/stat over the measured window, DDS threads
// included) and resident memory (VmRSS at the window's end) per service process. The peer,
// measured in the same run: the same closed loop (simulator, renderer, model query with K
// perturbed and K sampled chunks, both detectors) without DDS, in N threads of this process
// (eval::run_rollout). ratio = fleet q/s / direct q/s: what the services and DDS cost.
//
//   bench_fleet [--robots 4,8] [--seconds 10] [--model models/flow-kp3.qvla] [--domain 90]
//               [--no-peer] [--no-storage] [--shared]
//
// A query is counted when its Uncertainty sample reaches this process (one per query).
// With --robots 1,2,4,8,16,32 --no-peer it is the scaling table of docs/architecture.md.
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

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <limits>
#include <map>
#include <sstream>
#include <thread>
#include <tuple>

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

// Resident memory of a process, MiB (VmRSS of /proc/<pid>/status).
double rss_mib(pid_t pid) {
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

double percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[std::size_t(q * double(v.size() - 1) + 0.5)];
}

struct FleetResult {
  double qps = 0;
  std::map<std::string, double> cpu;      // role -> CPU seconds summed over the fleet
  std::map<std::string, double> rss_sum;  // role -> MiB summed over the role's processes
  std::map<std::string, double> rss_max;  // role -> MiB of its largest process
  std::map<std::string, int> processes;   // role -> how many
  std::vector<double> latency_ms;         // observation sent -> answer published
  int episodes_ended = 0, episodes_aborted = 0;
  std::string abort_reason;  // the first one seen
  double seconds = 0;
};

FleetResult run_fleet(int robots, double seconds, const std::string& model, int domain,
                      const fs::path& bin, bool with_storage, bool shared) {
  const std::string d = std::to_string(domain);
  const auto service = [&](const std::string& name) {
    return (bin / "services" / name / ("qualm-" + name)).string();
  };
  qualm::dds::Participant participant({domain, "", "qualm.participant", "bench-fleet", ""});
  auto scores = participant.make_reader<qualm::topics::Uncertainty>();
  auto observations = participant.make_reader<qualm::topics::Observation>();
  auto outputs = participant.make_reader<qualm::topics::PolicyOutput>();
  auto events = participant.make_reader<qualm::topics::EpisodeEvent>();

  const fs::path db_dir =
      fs::temp_directory_path() / ("qualm-bench-fleet-" + std::to_string(::getpid()));
  std::vector<Child> workers, fleet;
  if (with_storage) {
    fs::remove_all(db_dir);
    fs::create_directories(db_dir);
    workers.push_back({"storage", spawn({service("storage"), "--domain", d, "--db",
                                         (db_dir / "fleet.db").string(), "--log-level", "warn"})});
  }
  // Per robot (as on robot computers), or shared as `qualm demo --services shared` runs a
  // fleet larger than its machine: one uncertainty service, a policy per core.
  std::vector<std::string> unc_groups, policy_groups;
  const auto robot_id = [](int r) { return "robot-" + std::to_string(r); };
  if (shared) {
    const int pools = std::max(1, std::min<int>(robots, int(std::thread::hardware_concurrency())));
    policy_groups.resize(std::size_t(pools));
    std::string all;
    for (int r = 1; r <= robots; ++r) {
      auto& group = policy_groups[std::size_t((r - 1) % pools)];
      group += (group.empty() ? "" : ",") + robot_id(r);
      all += (r > 1 ? "," : "") + robot_id(r);
    }
    unc_groups.push_back(all);
  } else {
    for (int r = 1; r <= robots; ++r) unc_groups.push_back(robot_id(r));
    policy_groups = unc_groups;
  }
  for (std::size_t g = 0; g < unc_groups.size(); ++g) {
    const std::string name = shared ? "uncertainty" : "uncertainty/" + unc_groups[g];
    workers.push_back(
        {"uncertainty", spawn({service("uncertainty"), "--domain", d, "--robots", unc_groups[g],
                               "--service-id", name, "--log-level", "warn"})});
  }
  for (std::size_t g = 0; g < policy_groups.size(); ++g) {
    const std::string name =
        shared ? "policy/pool-" + std::to_string(g + 1) : "policy/" + policy_groups[g];
    workers.push_back({"policy", spawn({service("policy"), "--domain", d, "--model", model,
                                        "--robots", policy_groups[g], "--service-id", name, "--K",
                                        "5", "--sigma", "0.25", "--log-level", "warn"})});
  }
  // The robots wait for their services' ServiceStatus (as in `qualm demo`, with its
  // 120 s), then run lock-step with the default answer deadline.
  for (int r = 1; r <= robots; ++r) {
    const std::string id = "robot-" + std::to_string(r);
    fleet.push_back({"robot", spawn({service("robot"), "--domain", d, "--robot-id", id, "--suites",
                                     "goal,goal-env,goal-pos", "--episodes", "7", "--first-seed",
                                     std::to_string(3'000'000 + 1000 * r), "--loop",
                                     "--wait-services", "120", "--log-level", "warn"})});
  }
  FleetResult result;
  // Every episode end from the start on: an aborted first episode counts too.
  const auto count_events = [&] {
    for (const auto& e : events.take()) {
      if (e.phase() != qualm::topics::EPISODE_END) continue;
      ++result.episodes_ended;
      if (e.outcome() == qualm::topics::OUTCOME_ABORTED) {
        ++result.episodes_aborted;
        if (result.abort_reason.empty()) result.abort_reason = e.reason();
      }
    }
  };
  // Warm up until every robot has been answered, then measure a window.
  std::map<std::string, int> seen;
  const auto warmup_deadline = Clock::now() + 150s;
  while (int(seen.size()) < robots && Clock::now() < warmup_deadline) {
    for (const auto& u : scores.take()) ++seen[u.robot_id()];
    observations.take();
    outputs.take();
    count_events();
    std::this_thread::sleep_for(20ms);
  }
  if (int(seen.size()) < robots) {
    std::fprintf(stderr, "bench_fleet: only %zu of %d robots answered within 150 s\n", seen.size(),
                 robots);
  } else {
    std::this_thread::sleep_for(1s);
    scores.take();
    observations.take();
    outputs.take();
    count_events();
    std::map<pid_t, double> before;
    for (auto* group : {&workers, &fleet}) {
      for (const auto& c : *group) before[c.pid] = cpu_seconds(c.pid);
    }
    // (robot, episode, step) -> observation stamp, until its answer comes.
    std::map<std::tuple<std::string, std::string, std::uint32_t>, std::uint64_t> sent;
    std::vector<qualm::topics::PolicyOutput> unmatched;
    const auto t0 = Clock::now();
    std::uint64_t queries = 0;
    const auto poll = [&] {
      queries += scores.take().size();
      for (const auto& o : observations.take()) {
        sent[{o.robot_id(), o.episode_id(), o.step()}] = o.stamp_ns();
      }
      auto answers = outputs.take();
      answers.insert(answers.end(), unmatched.begin(), unmatched.end());
      unmatched.clear();
      for (auto& a : answers) {
        const auto it = sent.find({a.robot_id(), a.episode_id(), a.step()});
        if (it == sent.end()) {
          if (unmatched.size() < 4096) unmatched.push_back(std::move(a));
          continue;
        }
        result.latency_ms.push_back(1e-6 * double(std::int64_t(a.stamp_ns() - it->second)));
        sent.erase(it);
      }
      if (sent.size() > 100000) sent.clear();  // observations between queries never match
      count_events();
    };
    while (Clock::now() - t0 < std::chrono::duration<double>(seconds)) {
      poll();
      std::this_thread::sleep_for(5ms);
    }
    poll();
    result.seconds = std::chrono::duration<double>(Clock::now() - t0).count();
    for (auto* group : {&workers, &fleet}) {
      for (const auto& c : *group) {
        result.cpu[c.role] += cpu_seconds(c.pid) - before[c.pid];
        const double rss = rss_mib(c.pid);
        result.rss_sum[c.role] += rss;
        result.rss_max[c.role] = std::max(result.rss_max[c.role], rss);
        ++result.processes[c.role];
      }
    }
    result.qps = double(queries) / result.seconds;
  }
  // Not counted from here on: a robot stopped mid-episode ends it aborted ("shutdown").
  stop(fleet, 10s);
  stop(workers, 10s);
  fs::remove_all(db_dir);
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
  CLI::App app{
      "Fleet queries/s, latency, aborts and memory per service over DDS, against the "
      "same loop without DDS"};
  std::vector<int> robot_counts = {4, 8};
  double seconds = 10;
  std::string model = std::string(QUALM_SOURCE_DIR) + "/models/flow-kp3.qvla";
  int domain = 90;
  bool peer = true, with_storage = true, shared = false;
  app.add_option("--robots", robot_counts, "fleet sizes to measure")->delimiter(',');
  app.add_option("--seconds", seconds, "measured window per fleet size")->capture_default_str();
  app.add_option("--model", model, "weights file")->capture_default_str();
  app.add_option("--domain", domain, "DDS domain id for the run")->capture_default_str();
  app.add_flag("!--no-peer", peer, "skip the direct loop (the ratio column)");
  app.add_flag("!--no-storage", with_storage, "run the fleet without qualm-storage");
  app.add_flag("--shared", shared,
               "services shared by the fleet (a policy per core, one uncertainty service), not "
               "a pair per robot");
  CLI11_PARSE(app, argc, argv);
  spdlog::set_level(spdlog::level::warn);
  const fs::path bin = fs::canonical("/proc/self/exe").parent_path().parent_path();

  std::printf("load average at start: %s (%u cores)\n", loadavg().c_str(),
              std::thread::hardware_concurrency());
  std::printf("%6s %9s %9s %6s %8s %8s %9s | %26s | %36s | %31s\n", "robots", "fleet q/s", "direct",
              "ratio", "p50 ms", "p95 ms", "aborted", "CPU s: robot policy unc",
              "CPU ms/query: robot policy unc direct", "RSS MiB/proc: robot policy unc");
  for (const int n : robot_counts) {
    auto fleet = run_fleet(n, seconds, model, domain, bin, with_storage, shared);
    const auto direct = peer ? run_direct(n, seconds, model) : DirectResult{};
    const double queries = fleet.qps * fleet.seconds;
    const auto per_query = [&](double cpu) { return queries > 0 ? 1000.0 * cpu / queries : 0.0; };
    const auto rss_mean = [&](const std::string& role) {
      return fleet.processes[role] ? fleet.rss_sum[role] / fleet.processes[role] : 0.0;
    };
    std::printf(
        "%6d %9.1f %9.1f %6.2f %8.1f %8.1f %4d/%-4d | %8.2f %8.2f %8.2f | %8.2f %6.2f %6.2f "
        "%6.2f | %8.0f %8.0f %8.0f\n",
        n, fleet.qps, direct.qps, direct.qps > 0 ? fleet.qps / direct.qps : 0.0,
        percentile(fleet.latency_ms, 0.5), percentile(fleet.latency_ms, 0.95),
        fleet.episodes_aborted, fleet.episodes_ended, fleet.cpu["robot"], fleet.cpu["policy"],
        fleet.cpu["uncertainty"], per_query(fleet.cpu["robot"]), per_query(fleet.cpu["policy"]),
        per_query(fleet.cpu["uncertainty"]),
        direct.queries > 0 ? 1000.0 * direct.cpu_seconds / direct.queries : 0.0, rss_mean("robot"),
        rss_mean("policy"), rss_mean("uncertainty"));
    if (with_storage) {
      std::printf("%6s storage: RSS %.0f MiB, CPU %.2f s\n", "", fleet.rss_max["storage"],
                  fleet.cpu["storage"]);
    }
    if (!fleet.abort_reason.empty()) {
      std::printf("%6s first abort: %s\n", "", fleet.abort_reason.c_str());
    }
    std::fflush(stdout);
  }
  std::printf("load average at end: %s\n", loadavg().c_str());
  return 0;
}
