// Fleet throughput: N simulated robots in lock-step over DDS, measured as policy queries
// per second for the whole fleet, in three modes measured in the same run:
//  - batched:   the policy services answer the observations that arrive together with
//               one forward pass (qualm-policy's default --max-batch 8);
//  - unbatched: the same services with --max-batch 1 (each observation its own query());
//  - direct:    the same closed loop (simulator, renderer, model query with K perturbed
//               and K sampled chunks, both detectors) without DDS, in N threads of this
//               process (eval::run_rollout), one model thread per query as each policy.
// The modes are measured interleaved, in blocks (batched, unbatched, direct) repeated
// --repeats times per fleet size, so a change of the shared machine's load between them
// falls on every mode alike; each figure is the median over the blocks with its range,
// and the ratios are medians of the blocks' paired ratios.
//
// Layout: shared (as `qualm demo --services shared`): one qualm-policy per core (the
// robots dealt out in turn: at 8 robots on 2 cores, two policies of 4), one
// qualm-uncertainty for the fleet; --per-robot runs a pair per robot instead (then a
// policy serves one robot and batched equals unbatched). One qualm-storage either way.
// Also per run: latency from an observation's send to its answer's publication (p50 /
// p95), episodes aborted, CPU seconds per process (utime + stime from /proc/<pid>/stat
// over the window, DDS threads included) and resident memory at the window's end.
//
//   bench_fleet [--robots 1,2,4,8] [--seconds 3] [--repeats 3] [--modes batched,unbatched,direct]
//               [--model models/flow-kp3.qvla] [--domain 172] [--per-robot] [--no-storage]
//               [--json PATH]
//
// A query is counted when its Uncertainty sample reaches this process (one per query).
// Each fleet run uses its own DDS domain (--domain plus, or above 229 minus, the run's index
// modulo 4), so a run never matches the previous run's participants while they stop.
#include "bench/processes.hpp"
#include "eval/rollout.hpp"
#include "eval/runner.hpp"
#include "model/weights.hpp"
#include "services/common/dds.hpp"

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include <fcntl.h>
#include <signal.h>
#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <ctime>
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

using qualm::bench::Child;
using qualm::bench::cpu_seconds;
using qualm::bench::loadavg;
using qualm::bench::rss_mib;
using qualm::bench::spawn;
using qualm::bench::stop;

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
  double start_seconds = 0, stop_seconds = 0;  // spawn to window's end minus the window; stop
};

FleetResult run_fleet(int robots, double seconds, const std::string& model, int domain,
                      const fs::path& bin, bool with_storage, bool shared, int max_batch,
                      int policies, int policy_threads, int batch_wait_ms) {
  const std::string d = std::to_string(domain);
  const auto service = [&](const std::string& name) {
    return (bin / "services" / name / ("qualm-" + name)).string();
  };
  qualm::dds::ParticipantOptions options;
  options.domain_id = domain;
  options.name = "bench-fleet";
  qualm::dds::Participant participant(options);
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
    const int pools = std::max(1, std::min<int>(robots, policies));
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
    workers.push_back({"policy", spawn({service("policy"),
                                        "--domain",
                                        d,
                                        "--model",
                                        model,
                                        "--robots",
                                        policy_groups[g],
                                        "--service-id",
                                        name,
                                        "--K",
                                        "5",
                                        "--sigma",
                                        "0.25",
                                        "--max-batch",
                                        std::to_string(max_batch),
                                        "--batch-wait-ms",
                                        std::to_string(batch_wait_ms),
                                        "--threads",
                                        std::to_string(policy_threads),
                                        "--log-level",
                                        "warn"})});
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
  const auto t_spawned = Clock::now();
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
  const auto t_stop = Clock::now();
  stop(fleet, 10s);
  stop(workers, 10s);
  result.start_seconds = std::chrono::duration<double>(t_stop - t_spawned).count() - result.seconds;
  result.stop_seconds = std::chrono::duration<double>(Clock::now() - t_stop).count();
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

// One mode's runs at one fleet size.
struct ModeRuns {
  std::vector<double> qps;
  std::vector<double> policy_ms_per_query;  // fleet modes: policy CPU per query
  std::vector<double> cpu_ms_per_query;     // every process's CPU per query (direct: this one)
  std::vector<double> p50_ms, p95_ms;
  int aborted = 0, ended = 0;
  std::string abort_reason;
};

double median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const std::size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}
double min_of(const std::vector<double>& v) {
  return v.empty() ? 0 : *std::min_element(v.begin(), v.end());
}
double max_of(const std::vector<double>& v) {
  return v.empty() ? 0 : *std::max_element(v.begin(), v.end());
}

std::string now_utc() {
  const std::time_t t = std::time(nullptr);
  char buf[32];
  std::strftime(buf, sizeof buf, "%Y-%m-%dT%H:%M:%SZ", std::gmtime(&t));
  return buf;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{
      "Fleet queries/s over DDS with the policy's batching on and off, against the same loop "
      "without DDS, interleaved in blocks"};
  std::vector<int> robot_counts = {1, 2, 4, 8};
  std::vector<std::string> modes = {"batched", "unbatched", "direct"};
  double seconds = 3;
  int repeats = 3;
  std::string model = std::string(QUALM_SOURCE_DIR) + "/models/flow-kp3.qvla", json_path;
  int domain = 172;
  bool with_storage = true, per_robot = false;
  int policies = int(std::thread::hardware_concurrency()), policy_threads = 1;
  int batch_wait_ms = 5;
  app.add_option("--robots", robot_counts, "fleet sizes to measure")->delimiter(',');
  app.add_option("--modes", modes, "modes of each block: batched, unbatched, direct")
      ->delimiter(',')
      ->check(CLI::IsMember({"batched", "unbatched", "direct"}));
  app.add_option("--seconds", seconds, "measured window per run")->capture_default_str();
  app.add_option("--repeats", repeats, "blocks per fleet size (each runs every mode once)")
      ->capture_default_str()
      ->check(CLI::Range(1, 100));
  app.add_option("--model", model, "weights file")->capture_default_str();
  app.add_option("--domain", domain,
                 "first DDS domain id: the runs use it to +3 (to -3 above 229; Fast DDS takes "
                 "0-232)")
      ->capture_default_str()
      ->check(CLI::Range(0, 232));
  app.add_flag("!--no-storage", with_storage, "run the fleet without qualm-storage");
  app.add_flag("--per-robot", per_robot,
               "a policy and an uncertainty service per robot (batching then has nothing to "
               "batch), not a policy per core and one uncertainty service");
  app.add_option("--policies", policies, "shared layout: policy processes (default one per core)")
      ->capture_default_str()
      ->check(CLI::Range(1, 256));
  app.add_option("--policy-threads", policy_threads,
                 "model threads per policy process (qualm-policy --threads; 2: queries and "
                 "batches in halves)")
      ->capture_default_str()
      ->check(CLI::Range(1, 64));
  app.add_option("--batch-wait-ms", batch_wait_ms, "batched mode: qualm-policy --batch-wait-ms")
      ->capture_default_str()
      ->check(CLI::Range(0, 1000));
  app.add_option("--json", json_path, "also write the figures as one JSON object to this file");
  bool no_peer = false;
  app.add_flag("--no-peer", no_peer, "skip the direct mode (as --modes batched,unbatched)");
  app.add_flag_callback(
      "--shared", [] {}, "the default layout (kept for older command lines)");
  CLI11_PARSE(app, argc, argv);
  if (no_peer) modes.erase(std::remove(modes.begin(), modes.end(), "direct"), modes.end());
  spdlog::set_level(spdlog::level::warn);
  const fs::path bin = fs::canonical("/proc/self/exe").parent_path().parent_path();
  const bool shared = !per_robot;

  const std::string load_start = loadavg();
  const auto t_start = Clock::now();
  std::printf(
      "load average at start: %s (%u cores); %s layout (%d policy processes of %d model "
      "threads), %d blocks of %.0f s per mode\n",
      load_start.c_str(), std::thread::hardware_concurrency(), shared ? "shared" : "per-robot",
      policies, policy_threads, repeats, seconds);
  std::fflush(stdout);
  std::map<int, std::map<std::string, ModeRuns>> runs;              // robots -> mode -> runs
  std::map<int, std::vector<double>> ratio_bu, ratio_bd, ratio_ud;  // per block
  int run_index = 0;
  double last_start = 0, last_stop = 0;
  for (const int n : robot_counts) {
    for (int block = 0; block < repeats; ++block) {
      std::map<std::string, double> block_qps;
      for (const auto& mode : modes) {
        ModeRuns& m = runs[n][mode];
        if (mode == "direct") {
          const auto direct = run_direct(n, seconds, model);
          m.qps.push_back(direct.qps);
          m.cpu_ms_per_query.push_back(
              direct.queries > 0 ? 1000.0 * direct.cpu_seconds / direct.queries : 0.0);
        } else {
          const auto fleet =
              run_fleet(n, seconds, model,
                        domain <= 229 ? domain + run_index++ % 4 : domain - run_index++ % 4, bin,
                        with_storage, shared, mode == "batched" ? 8 : 1, policies, policy_threads,
                        batch_wait_ms);
          const double queries = fleet.qps * fleet.seconds;
          last_start = fleet.start_seconds, last_stop = fleet.stop_seconds;
          double cpu = 0;
          for (const auto& [role, s] : fleet.cpu) cpu += s;
          m.qps.push_back(fleet.qps);
          m.policy_ms_per_query.push_back(queries > 0 ? 1000.0 * fleet.cpu.at("policy") / queries
                                                      : 0.0);
          m.cpu_ms_per_query.push_back(queries > 0 ? 1000.0 * cpu / queries : 0.0);
          m.p50_ms.push_back(percentile(fleet.latency_ms, 0.5));
          m.p95_ms.push_back(percentile(fleet.latency_ms, 0.95));
          m.aborted += fleet.episodes_aborted;
          m.ended += fleet.episodes_ended;
          if (m.abort_reason.empty()) m.abort_reason = fleet.abort_reason;
        }
        block_qps[mode] = m.qps.back();
        if (mode != "direct")
          std::fprintf(stderr, "bench_fleet: start-up %.1f s, stop %.1f s\n", last_start,
                       last_stop);
        std::fprintf(stderr, "bench_fleet: %d robots, block %d, %s: %.1f queries/s (load %s)\n", n,
                     block + 1, mode.c_str(), m.qps.back(), loadavg().c_str());
      }
      const auto ratio = [&](const char* a, const char* b, std::vector<double>& into) {
        if (block_qps.count(a) && block_qps.count(b) && block_qps[b] > 0)
          into.push_back(block_qps[a] / block_qps[b]);
      };
      ratio("batched", "unbatched", ratio_bu[n]);
      ratio("batched", "direct", ratio_bd[n]);
      ratio("unbatched", "direct", ratio_ud[n]);
    }
  }
  const std::string load_end = loadavg();
  const double wall = std::chrono::duration<double>(Clock::now() - t_start).count();

  // queries/s: median [min-max] over the blocks.
  const auto cell = [](const ModeRuns* m) {
    char buf[64];
    if (!m || m->qps.empty()) return std::string("-");
    std::snprintf(buf, sizeof buf, "%.1f [%.1f-%.1f]", median(m->qps), min_of(m->qps),
                  max_of(m->qps));
    return std::string(buf);
  };
  const auto find = [&](int n, const char* mode) -> const ModeRuns* {
    auto it = runs[n].find(mode);
    return it == runs[n].end() ? nullptr : &it->second;
  };
  std::printf("\nqueries/s, median [min-max] of %d blocks; ratios: median of the blocks' ratios\n",
              repeats);
  std::printf("%6s | %20s | %20s | %20s | %8s %8s | %13s %13s | %9s %9s | %11s\n", "robots",
              "batched", "unbatched", "direct", "b/unb", "b/direct", "p50/p95 ms b", "p50/p95 unb",
              "policy b", "ms/q unb", "aborted b/u");
  for (const int n : robot_counts) {
    const ModeRuns *b = find(n, "batched"), *u = find(n, "unbatched"), *d = find(n, "direct");
    const auto lat = [](const ModeRuns* m) {
      char buf[32];
      if (!m) return std::string("-");
      std::snprintf(buf, sizeof buf, "%.0f / %.0f", median(m->p50_ms), median(m->p95_ms));
      return std::string(buf);
    };
    const auto ms = [](const ModeRuns* m) { return m ? median(m->policy_ms_per_query) : 0.0; };
    std::printf("%6d | %20s | %20s | %20s | %8.2f %8.2f | %13s %13s | %9.1f %9.1f | %5d/%-5d\n", n,
                cell(b).c_str(), cell(u).c_str(), cell(d).c_str(), median(ratio_bu[n]),
                median(ratio_bd[n]), lat(b).c_str(), lat(u).c_str(), ms(b), ms(u),
                b ? b->aborted : 0, u ? u->aborted : 0);
    for (const auto* m : {b, u})
      if (m && !m->abort_reason.empty())
        std::printf("%6s first abort (%s): %s\n", "", m == b ? "batched" : "unbatched",
                    m->abort_reason.c_str());
  }
  std::printf("load average at end: %s; %.0f s in all\n", load_end.c_str(), wall);

  if (!json_path.empty()) {
    nlohmann::json j;
    j["bench"] = "fleet";
    j["date"] = now_utc();
    j["cores"] = std::thread::hardware_concurrency();
    j["layout"] = shared ? "shared" : "per-robot";
    j["policy_processes"] = policies;
    j["policy_threads"] = policy_threads;
    j["batch_wait_ms"] = batch_wait_ms;
    j["seconds_per_run"] = seconds;
    j["blocks"] = repeats;
    j["load_average_start"] = load_start;
    j["load_average_end"] = load_end;
    j["wall_seconds"] = wall;
    j["results"] = nlohmann::json::array();
    j["ratios"] = nlohmann::json::array();
    for (const int n : robot_counts) {
      for (const auto& [mode, m] : runs[n]) {
        nlohmann::json r = {{"robots", n},
                            {"mode", mode},
                            {"qps", median(m.qps)},
                            {"qps_min", min_of(m.qps)},
                            {"qps_max", max_of(m.qps)},
                            {"qps_blocks", m.qps},
                            {"cpu_ms_per_query", median(m.cpu_ms_per_query)}};
        if (mode != "direct") {
          r["policy_cpu_ms_per_query"] = median(m.policy_ms_per_query);
          r["p50_ms"] = median(m.p50_ms);
          r["p95_ms"] = median(m.p95_ms);
          r["episodes_aborted"] = m.aborted;
          r["episodes_ended"] = m.ended;
        }
        j["results"].push_back(r);
      }
      j["ratios"].push_back({{"robots", n},
                             {"batched_over_unbatched", median(ratio_bu[n])},
                             {"batched_over_direct", median(ratio_bd[n])},
                             {"unbatched_over_direct", median(ratio_ud[n])}});
    }
    std::ofstream f(json_path);
    f << j.dump() << "\n";
    if (!f) {
      std::fprintf(stderr, "bench_fleet: cannot write %s\n", json_path.c_str());
      return 1;
    }
  }
  return 0;
}
