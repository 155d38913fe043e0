// `qualm demo`: a local fleet on one machine. N simulated robots, each with its own
// policy and uncertainty service, one storage service writing SQLite, and the dashboard;
// one status line per robot. The demo supervises its children: a service (storage,
// policy, uncertainty, dashboard) that exits while the demo runs is restarted with
// exponential backoff, each restart logged on stderr and counted in the final summary; a
// robot is not restarted (its run is its schedule of episodes), the others go on, and
// the demo stops when no robot is left. No start-up sleep: each robot waits for its own
// services' ServiceStatus (qualm-robot --wait-services). Ctrl-C stops everything in
// order, without restarts (robots first, so their last episodes end cleanly, storage
// last, so the database holds everything).
#include "install/paths.hpp"
#include "services/common/dds.hpp"
#include "storage/database.hpp"
#include "tools/qualm/verbs.hpp"

#include <fcntl.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <map>
#include <optional>
#include <string>
#include <thread>
#include <vector>

namespace qualm::tools {
namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;

struct DemoOptions {
  int robots = 2;
  std::string model = install::deployed_model_file();
  std::string calibration;  // default: <model>.calibration.json when present
  std::string db = storage::default_database_path();
  std::string suites = "goal,goal-env,goal-pos";
  int port = 8080;
  std::optional<int> domain;
  std::string discovery_server;  // empty: $QUALM_DISCOVERY_SERVER (inherited), else multicast
  // DDS Security: an existing make-certs directory, or with `secure` one made for the run
  // beside the database; neither: $QUALM_SECURITY (inherited), else none.
  std::string security_dir;
  bool secure = false;
  double duration_s = 0;  // 0: until Ctrl-C
  bool dashboard = true;
  bool realtime = false;
  int K = 5;
  double sigma = 0.25;
  int answer_timeout_ms = 5000;  // each robot's policy answer deadline
  double wait_services_s = 120;  // each robot's start-up wait for its services
  // "per-robot": a policy and an uncertainty service per robot, as on robot computers;
  // "shared": a policy per core and one uncertainty service for the fleet; "auto":
  // per-robot up to kPerRobotUpTo robots.
  std::string services = "auto";
};

// Above this many robots on one machine, `auto` shares the services: measured with
// bench_fleet on 2 cores, per-robot services (3 processes a robot) gave 60.7 queries/s at
// 8 robots, 50.7 at 16 and 21.8 at 32 with 21 of 36 episodes aborted; shared ones (a
// policy per core) gave 77.7, 69.7 and 64.0, 1 of 55 aborted (docs/architecture.md,
// "Fleet throughput").
constexpr int kPerRobotUpTo = 8;

volatile sig_atomic_t g_stop = 0;
void on_signal(int) { g_stop = 1; }

using Clock = std::chrono::steady_clock;

// Restart backoff: the first restart after 0.5 s, doubling to 10 s while a child keeps
// failing; a child that ran 30 s before it exited is treated as healthy again.
constexpr std::chrono::milliseconds kFirstBackoff{500}, kMaxBackoff{10000};
constexpr std::chrono::seconds kHealthyAfter{30};

struct Child {
  std::string name;
  std::vector<std::string> args;
  std::string log;
  bool restartable = true;  // services; robots are not
  pid_t pid = -1;
  Clock::time_point started;
  std::optional<Clock::time_point> restart_at;  // exited, restart pending
  std::chrono::milliseconds backoff = kFirstBackoff;
  int restarts = 0;
  std::string last_exit;  // how it last ended, e.g. "killed by signal 9 (Killed)"
  bool finished = false;  // exited and not to be restarted
};

// Starts (or restarts) `c`. Everything is prepared before fork: after a restart the demo
// has DDS threads, and the child of a threaded process may only make async-signal-safe
// calls until exec.
void spawn(Child& c) {
  std::vector<char*> argv;
  for (auto& a : c.args) argv.push_back(a.data());
  argv.push_back(nullptr);
  const int log =
      c.log.empty() ? -1 : ::open(c.log.c_str(), O_WRONLY | O_CREAT | O_APPEND | O_CLOEXEC, 0644);
  const std::string failed = "qualm demo: cannot exec " + c.args[0] + "\n";
  const pid_t pid = fork();
  if (pid < 0) {
    if (log >= 0) ::close(log);
    throw std::runtime_error("fork failed for " + c.name);
  }
  if (pid == 0) {
    setpgid(0, 0);  // the terminal's Ctrl-C reaches the demo only; it stops children in order
    if (log >= 0) {
      dup2(log, 1);
      dup2(log, 2);
    }
    execv(argv[0], argv.data());
    if (::write(2, failed.data(), failed.size()) < 0) {
    }
    _exit(127);
  }
  if (log >= 0) ::close(log);
  c.pid = pid;
  c.started = Clock::now();
  c.restart_at.reset();
}

std::string describe_exit(int status) {
  if (WIFEXITED(status)) return "exited with status " + std::to_string(WEXITSTATUS(status));
  if (WIFSIGNALED(status)) {
    const int sig = WTERMSIG(status);
    return "killed by signal " + std::to_string(sig) + " (" + strsignal(sig) + ")";
  }
  return "ended (wait status " + std::to_string(status) + ")";
}

// Reaps the children of `group` that exited and restarts those due. Returns how many are
// running or waiting for a restart.
int supervise(std::vector<Child>& group) {
  const auto now = Clock::now();
  int alive = 0;
  for (auto& c : group) {
    int status = 0;
    if (c.pid > 0 && waitpid(c.pid, &status, WNOHANG) == c.pid) {
      c.pid = -1;
      c.last_exit = describe_exit(status);
      const double ran = std::chrono::duration<double>(now - c.started).count();
      if (!c.restartable) {
        c.finished = true;
        std::fprintf(stderr, "qualm demo: %s %s after %.0f s; robots are not restarted (see %s)\n",
                     c.name.c_str(), c.last_exit.c_str(), ran, c.log.c_str());
      } else {
        if (now - c.started >= kHealthyAfter) c.backoff = kFirstBackoff;
        c.restart_at = now + c.backoff;
        std::fprintf(stderr, "qualm demo: %s %s after %.1f s; restarting it in %.1f s (see %s)\n",
                     c.name.c_str(), c.last_exit.c_str(), ran, c.backoff.count() / 1000.0,
                     c.log.c_str());
        c.backoff = std::min(c.backoff * 2, kMaxBackoff);
      }
    }
    if (c.restart_at && now >= *c.restart_at) {
      spawn(c);
      ++c.restarts;
      std::fprintf(stderr, "qualm demo: %s restarted (pid %d, restart %d)\n", c.name.c_str(),
                   int(c.pid), c.restarts);
    }
    alive += !c.finished;
  }
  return alive;
}

void stop_all(std::vector<Child>& children, std::chrono::milliseconds grace) {
  for (auto& c : children) {
    c.restart_at.reset();  // stopping: a child that exited stays down
    if (c.pid > 0) kill(c.pid, SIGINT);
  }
  const auto deadline = Clock::now() + grace;
  for (auto& c : children) {
    while (c.pid > 0) {
      int status = 0;
      if (waitpid(c.pid, &status, WNOHANG) == c.pid) {
        c.pid = -1;
      } else if (Clock::now() > deadline) {
        std::fprintf(stderr, "qualm demo: %s did not stop in time; killing it\n", c.name.c_str());
        kill(c.pid, SIGKILL);
        waitpid(c.pid, nullptr, 0);
        c.pid = -1;
      } else {
        std::this_thread::sleep_for(20ms);
      }
    }
  }
}

// One robot's line in the status print: its current episode's scores, per method.
struct RobotView {
  struct Method {
    double U = 0, max = 0, threshold = INFINITY;
    bool valid = false;
  };
  std::string episode, suite;
  std::uint32_t step = 0;
  Method perturbation, fused;  // the paper's detector, and the one the service alerts on
  int episodes = 0, successes = 0, alerts = 0;
  std::string alerted_by;  // the methods that alerted in this episode, "" none
};

std::string method_status(const char* name, const RobotView::Method& m) {
  if (!m.valid) return std::string(name) + " -";
  char buf[96];
  std::snprintf(buf, sizeof buf, "%s U %.3g (max %.3g", name, m.U, m.max);
  std::string out = buf;
  if (std::isfinite(m.threshold)) {
    std::snprintf(buf, sizeof buf, ", delta %.3g", m.threshold);
    out += buf;
  }
  return out + ")";
}

// A security directory for robot-1 .. robot-<robots> (scripts/make-certs; on a second run
// it keeps the directory's CAs and re-issues the identities).
void make_demo_certificates(const std::string& dir, int robots) {
  const std::string script = install::make_certs_script();
  if (!fs::exists(script)) throw UsageError(script + " is missing: cannot make certificates");
  std::string list;
  for (int r = 1; r <= robots; ++r) list += (r > 1 ? "," : "") + ("robot-" + std::to_string(r));
  const auto quoted = [](const std::string& s) {
    std::string q = "'";
    for (char c : s) q += c == '\'' ? std::string("'\\''") : std::string(1, c);
    return q + "'";
  };
  const std::string command =
      "bash " + quoted(script) + " " + quoted(dir) + " --robots " + list + " > /dev/null";
  std::fprintf(stderr, "qualm demo: making DDS Security certificates in %s\n", dir.c_str());
  if (std::system(command.c_str()) != 0) {
    throw std::runtime_error("cannot make certificates: " + command + " failed");
  }
}

void run_demo(const DemoOptions& o) {
  if (!fs::exists(o.model)) {
    throw UsageError("model " + o.model + " not found: the shipped models are in " +
                     install::model_file("") + " (or train them with scripts/train-models)");
  }
  std::string calibration = o.calibration;
  if (calibration.empty()) {
    const auto guess = fs::path(o.model).replace_extension(".calibration.json");
    if (fs::exists(guess)) calibration = guess.string();
  }
  const int domain = dds::resolve_domain_id(o.domain);
  const auto service = [&](const std::string& name) {
    const std::string path = install::service_binary(name);
    if (!fs::exists(path))
      throw UsageError(path + " is missing: build Qualm first (scripts/build)");
    return path;
  };
  if (const auto dir = fs::path(o.db).parent_path(); !dir.empty()) fs::create_directories(dir);
  const fs::path logs = fs::path(o.db).parent_path() / "demo-logs";
  fs::create_directories(logs);
  const std::string d = std::to_string(domain);
  std::string security = dds::resolve_security_dir(o.security_dir);
  if (o.secure && o.security_dir.empty()) {
    security = (fs::path(o.db).parent_path() / "demo-security").string();
    make_demo_certificates(security, o.robots);
  }
  // Every child joins the same discovery and security; the environment variables are
  // inherited anyway.
  const auto with_discovery = [&](std::vector<std::string> args) {
    if (!o.discovery_server.empty())
      args.insert(args.end(), {"--discovery-server", o.discovery_server});
    if (!security.empty()) args.insert(args.end(), {"--security", security});
    return args;
  };

  struct sigaction sa {};
  sa.sa_handler = on_signal;
  sigaction(SIGINT, &sa, nullptr);
  sigaction(SIGTERM, &sa, nullptr);

  std::vector<Child> robots, workers, storage, web;
  const auto start_child = [&](std::vector<Child>& group, const std::string& name,
                               std::vector<std::string> args, const std::string& log_name,
                               bool restartable) {
    Child c;
    c.name = name;
    c.args = with_discovery(std::move(args));
    c.log = (logs / log_name).string();
    c.restartable = restartable;
    group.push_back(std::move(c));
    spawn(group.back());
  };
  start_child(storage, "storage", {service("storage"), "--domain", d, "--db", o.db}, "storage.log",
              true);
  if (o.dashboard) {
    const std::string dash = install::service_binary("dashboard");
    if (fs::exists(dash)) {
      start_child(web, "dashboard",
                  {dash, "--domain", d, "--db", o.db, "--port", std::to_string(o.port)},
                  "dashboard.log", true);
    }
  }
  const bool shared = o.services == "shared" || (o.services == "auto" && o.robots > kPerRobotUpTo);
  // Per robot: a pair of services for each. Shared: one uncertainty service for the fleet
  // and one single-threaded policy per core, the robots dealt out in turn (one policy
  // process answers one query at a time, so one per core keeps every core busy).
  std::vector<std::string> unc_groups, policy_groups;
  const auto robot_id = [](int r) { return "robot-" + std::to_string(r); };
  if (shared) {
    const int pools =
        std::max(1, std::min<int>(o.robots, int(std::thread::hardware_concurrency())));
    policy_groups.resize(std::size_t(pools));
    std::string all;
    for (int r = 1; r <= o.robots; ++r) {
      auto& group = policy_groups[std::size_t((r - 1) % pools)];
      group += (group.empty() ? "" : ",") + robot_id(r);
      all += (r > 1 ? "," : "") + robot_id(r);
    }
    unc_groups.push_back(all);
  } else {
    for (int r = 1; r <= o.robots; ++r) unc_groups.push_back(robot_id(r));
    policy_groups = unc_groups;
  }
  for (std::size_t g = 0; g < unc_groups.size(); ++g) {
    const std::string& id = unc_groups[g];
    const std::string name = shared ? "uncertainty" : "uncertainty/" + id;
    std::vector<std::string> unc = {service("uncertainty"), "--domain", d, "--robots", id,
                                    "--service-id",         name};
    // The served model's id (qualm-policy's default: the weights file's stem), so a
    // calibration made for another model is refused at start-up instead of never alerting.
    if (!calibration.empty()) {
      unc.insert(unc.end(),
                 {"--calibration", calibration, "--model-id", fs::path(o.model).stem().string()});
    }
    start_child(workers, name, unc, (shared ? "uncertainty" : "uncertainty-" + id) + ".log", true);
  }
  for (std::size_t g = 0; g < policy_groups.size(); ++g) {
    const std::string& id = policy_groups[g];
    const std::string name = shared ? "policy/pool-" + std::to_string(g + 1) : "policy/" + id;
    start_child(
        workers, name,
        {service("policy"), "--domain", d, "--model", o.model, "--robots", id, "--service-id", name,
         "--K", std::to_string(o.K), "--sigma", std::to_string(o.sigma)},
        (shared ? "policy-pool-" + std::to_string(g + 1) : "policy-" + id) + ".log", true);
  }
  // No sleep for the services: each robot waits for its own policy's and uncertainty
  // service's ServiceStatus before its first episode.
  for (int r = 1; r <= o.robots; ++r) {
    const std::string id = "robot-" + std::to_string(r);
    std::vector<std::string> args = {service("robot"),
                                     "--domain",
                                     d,
                                     "--robot-id",
                                     id,
                                     "--suites",
                                     o.suites,
                                     "--episodes",
                                     "7",
                                     "--first-seed",
                                     std::to_string(3'000'000 + 1000 * r),
                                     "--loop",
                                     "--model-id",
                                     fs::path(o.model).stem().string(),
                                     "--answer-timeout-ms",
                                     std::to_string(o.answer_timeout_ms),
                                     "--wait-services",
                                     std::to_string(o.wait_services_s)};
    if (o.realtime) args.push_back("--realtime");
    start_child(robots, id, args, id + ".log", false);
  }
  std::fprintf(stderr,
               "qualm demo: %d robots on domain %d (%s), model %s, %s\n  database %s, logs in "
               "%s/%s\n  Ctrl-C stops everything cleanly.\n",
               o.robots, domain,
               shared ? "shared services: a policy per core, one uncertainty service"
                      : "a policy and an uncertainty service per robot",
               o.model.c_str(),
               calibration.empty() ? "no calibration (scores only, no alerts)"
                                   : ("thresholds " + calibration).c_str(),
               o.db.c_str(), logs.c_str(),
               o.dashboard && !web.empty()
                   ? (", dashboard http://127.0.0.1:" + std::to_string(o.port)).c_str()
                   : "");
  if (!security.empty()) {
    std::fprintf(stderr, "  DDS Security: every participant authenticated with %s\n",
                 security.c_str());
  }

  dds::ParticipantOptions observer;
  observer.domain_id = domain;
  observer.name = "qualm-demo";
  observer.discovery_server = o.discovery_server;
  observer.security_dir = security;
  observer.identity = "observer";
  dds::Participant participant(observer);
  auto scores = participant.make_reader<topics::Uncertainty>();
  auto events = participant.make_reader<topics::EpisodeEvent>();
  auto alerts = participant.make_reader<topics::FailureAlert>();
  std::map<std::string, RobotView> view;
  const auto start = Clock::now();
  auto next_report = start + 1s;
  while (!g_stop) {
    // Children are watched every 100 ms, so a restart's backoff is what it says.
    std::this_thread::sleep_for(100ms);
    if (g_stop) break;  // Ctrl-C: no restart from here on
    for (auto* group : {&storage, &workers, &web}) supervise(*group);
    if (supervise(robots) == 0) {
      std::fprintf(stderr, "qualm demo: no robot is left running\n");
      break;
    }
    if (Clock::now() < next_report) continue;
    next_report += 1s;
    for (const auto& e : events.take()) {
      auto& v = view[e.robot_id()];
      if (e.phase() == topics::EPISODE_START) {
        // A new episode's line starts empty: the last episode's U is not this one's.
        v.episode = e.episode_id();
        v.suite = e.suite() + " task " + std::to_string(e.task());
        v.alerted_by.clear();
        v.step = 0;
        v.perturbation = v.fused = {};
      } else if (e.episode_id() == v.episode) {
        ++v.episodes;
        v.successes += e.outcome() == topics::OUTCOME_SUCCESS;
      }
    }
    for (const auto& u : scores.take()) {
      auto& v = view[u.robot_id()];
      if (u.episode_id() != v.episode) continue;
      v.step = u.step();
      auto take = [](const topics::MethodScore& m) {
        return RobotView::Method{m.window(), m.running_max(), m.threshold(), m.valid()};
      };
      v.perturbation = take(u.perturbation());
      v.fused = take(u.fused());
    }
    for (const auto& a : alerts.take()) {
      auto& v = view[a.robot_id()];
      ++v.alerts;
      if (a.episode_id() == v.episode && v.alerted_by.find(a.method()) == std::string::npos)
        v.alerted_by += (v.alerted_by.empty() ? "" : ", ") + a.method();
      std::printf("  ALERT %s %s step %u: %s U=%.4g > delta=%.4g\n", a.robot_id().c_str(),
                  a.episode_id().c_str(), a.step(), a.method().c_str(), a.score(), a.threshold());
    }
    const double t = std::chrono::duration<double>(Clock::now() - start).count();
    for (const auto& [robot, v] : view) {
      std::printf("[%5.0fs] %-8s %-20s step %3u  %s  %s%s  episodes %d (%d ok)  alerts %d\n", t,
                  robot.c_str(), v.suite.c_str(), v.step,
                  method_status("pert", v.perturbation).c_str(),
                  method_status("fused", v.fused).c_str(),
                  v.alerted_by.empty() ? "" : ("  ALERTED by " + v.alerted_by).c_str(), v.episodes,
                  v.successes, v.alerts);
    }
    std::fflush(stdout);
    if (o.duration_s > 0 && t >= o.duration_s) break;
  }
  const double ran = std::chrono::duration<double>(Clock::now() - start).count();
  std::fprintf(stderr, "qualm demo: stopping robots, then services, then storage ...\n");
  stop_all(robots, 10s);
  stop_all(workers, 10s);
  std::this_thread::sleep_for(500ms);  // the last uncertainty samples reach storage
  stop_all(storage, 20s);
  stop_all(web, 5s);

  std::string restarts;
  int total = 0;
  for (const auto* group : {&storage, &workers, &web}) {
    for (const auto& c : *group) {
      if (c.restarts == 0) continue;
      total += c.restarts;
      restarts +=
          "\n  " + c.name + ": " + std::to_string(c.restarts) + " (last " + c.last_exit + ")";
    }
  }
  int robots_exited = 0;
  std::string failed;  // robots that exited with an error or a signal
  for (const auto& c : robots) {
    robots_exited += c.finished;
    if (c.finished && c.last_exit != "exited with status 0")
      failed += (failed.empty() ? "" : ", ") + c.name + " " + c.last_exit;
  }
  std::fprintf(
      stderr,
      "qualm demo: ran %.0f s; service restarts: %d%s\n  robots: %d of %d ran to the end%s\n", ran,
      total, restarts.c_str(), int(robots.size()) - robots_exited, int(robots.size()),
      robots_exited ? " (the others exited on their own; see their logs)" : "");
  // A robot's failure is the run's failure (exit 1), after the fleet stopped cleanly.
  if (!failed.empty()) throw std::runtime_error("demo: " + failed + "; see " + logs.string());
  std::fprintf(stderr, "qualm demo: stopped. Try: qualm query episodes --db %s\n", o.db.c_str());
}

void add_demo(CLI::App& verb) {
  auto o = std::make_shared<DemoOptions>();
  verb.add_option("--robots", o->robots, "simulated robots")
      ->capture_default_str()
      ->check(CLI::Range(1, 32));
  verb.add_option("--model", o->model, "weights file")->capture_default_str();
  verb.add_option("--calibration", o->calibration,
                  "alert thresholds (default: <model>.calibration.json when it exists)");
  verb.add_option("--db", o->db, "episode database (default: $QUALM_DB, else data/qualm.db)")
      ->capture_default_str();
  verb.add_option("--suites", o->suites, "suites each robot cycles through")->capture_default_str();
  verb.add_option("--port", o->port, "dashboard port")->capture_default_str();
  verb.add_option("--domain", o->domain, "DDS domain id (default: $QUALM_DOMAIN, else 0)");
  verb.add_option("--discovery-server", o->discovery_server,
                  "Fast DDS discovery server(s) host:port[,...] for every child, instead of "
                  "multicast (default: $QUALM_DISCOVERY_SERVER)");
  verb.add_flag("--secure", o->secure,
                "DDS Security for the whole demo, with certificates made for it beside the "
                "database (scripts/make-certs)");
  verb.add_option("--security", o->security_dir,
                  "DDS Security with this make-certs directory (default: $QUALM_SECURITY)");
  verb.add_option("--duration", o->duration_s, "stop after this many seconds (0: at Ctrl-C)")
      ->capture_default_str();
  verb.add_flag("!--no-dashboard", o->dashboard, "do not start the dashboard");
  verb.add_flag("--realtime", o->realtime, "robots control at 20 Hz instead of lock-step");
  verb.add_option("--K", o->K, "perturbed / sampled chunks per query")->capture_default_str();
  verb.add_option("--sigma", o->sigma, "perturbation scale")->capture_default_str();
  verb.add_option("--answer-timeout-ms", o->answer_timeout_ms,
                  "each robot aborts its episode when the policy does not answer within this "
                  "(raise it when many robots overload the machine)")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  verb.add_option("--wait-services", o->wait_services_s,
                  "seconds each robot waits for its policy and uncertainty services to be up "
                  "before its first episode")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  verb.add_option("--services", o->services,
                  "per-robot (a policy and an uncertainty service per robot), shared (a policy "
                  "per core and one uncertainty service for the fleet), or auto: per-robot up "
                  "to " +
                      std::to_string(kPerRobotUpTo) + " robots, shared beyond")
      ->capture_default_str()
      ->check(CLI::IsMember({"auto", "per-robot", "shared"}));
  verb.callback([o] { run_demo(*o); });
}

VerbRegistrar registrar{
    "demo", "Run a local fleet: robots, policy/uncertainty per robot, storage, dashboard",
    add_demo};

}  // namespace
}  // namespace qualm::tools
