// `qualm demo`: a local fleet on one machine. N simulated robots, each with its own
// policy and uncertainty service, one storage service writing SQLite, and the dashboard;
// one status line per robot; Ctrl-C stops everything in order (robots first, so their
// last episodes end cleanly, storage last, so the database holds everything).
#include "install/paths.hpp"
#include "services/common/dds.hpp"
#include "storage/database.hpp"
#include "tools/qualm/verbs.hpp"

#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <map>
#include <thread>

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
  double duration_s = 0;         // 0: until Ctrl-C
  bool dashboard = true;
  bool realtime = false;
  int K = 5;
  double sigma = 0.25;
};

volatile sig_atomic_t g_stop = 0;
void on_signal(int) { g_stop = 1; }

struct Child {
  std::string name;
  pid_t pid = -1;
};

Child spawn(const std::string& name, std::vector<std::string> args, const std::string& log) {
  const pid_t pid = fork();
  if (pid < 0) throw std::runtime_error("fork failed for " + name);
  if (pid == 0) {
    setpgid(0, 0);  // the terminal's Ctrl-C reaches the demo only; it stops children in order
    if (!log.empty()) {
      FILE* f = std::freopen(log.c_str(), "a", stdout);
      if (f) dup2(fileno(stdout), fileno(stderr));
    }
    std::vector<char*> argv;
    for (auto& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    execv(argv[0], argv.data());
    std::perror(("exec " + args[0]).c_str());
    _exit(127);
  }
  return {name, pid};
}

void stop_all(std::vector<Child>& children, std::chrono::milliseconds grace) {
  for (auto& c : children) {
    if (c.pid > 0) kill(c.pid, SIGINT);
  }
  const auto deadline = std::chrono::steady_clock::now() + grace;
  for (auto& c : children) {
    while (c.pid > 0) {
      int status = 0;
      if (waitpid(c.pid, &status, WNOHANG) == c.pid) {
        c.pid = -1;
      } else if (std::chrono::steady_clock::now() > deadline) {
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

struct RobotView {
  std::string episode, suite;
  std::uint32_t step = 0;
  double U = 0, max = 0, threshold = INFINITY;
  int episodes = 0, successes = 0, alerts = 0;
  bool alerted = false;
};

void run_demo(const DemoOptions& o) {
  if (!fs::exists(o.model)) {
    throw UsageError("model " + o.model +
                     " not found: the shipped models are in " + install::model_file("") +
                     " (or train them with scripts/train-models)");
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
  // Every child joins the same discovery; the environment variable is inherited anyway.
  const auto with_discovery = [&](std::vector<std::string> args) {
    if (!o.discovery_server.empty())
      args.insert(args.end(), {"--discovery-server", o.discovery_server});
    return args;
  };

  struct sigaction sa {};
  sa.sa_handler = on_signal;
  sigaction(SIGINT, &sa, nullptr);
  sigaction(SIGTERM, &sa, nullptr);

  std::vector<Child> robots, workers, storage, web;
  storage.push_back(spawn("storage",
                          with_discovery({service("storage"), "--domain", d, "--db", o.db}),
                          (logs / "storage.log").string()));
  if (o.dashboard) {
    const std::string dash = install::service_binary("dashboard");
    if (fs::exists(dash)) {
      web.push_back(spawn("dashboard",
                          with_discovery({dash, "--domain", d, "--db", o.db, "--port",
                                          std::to_string(o.port)}),
                          (logs / "dashboard.log").string()));
    }
  }
  for (int r = 1; r <= o.robots; ++r) {
    const std::string id = "robot-" + std::to_string(r);
    std::vector<std::string> unc = {service("uncertainty"), "--domain",         d, "--robots", id,
                                    "--service-id",         "uncertainty/" + id};
    // The served model's id (qualm-policy's default: the weights file's stem), so a
    // calibration made for another model is refused at start-up instead of never alerting.
    if (!calibration.empty()) {
      unc.insert(unc.end(), {"--calibration", calibration, "--model-id",
                             fs::path(o.model).stem().string()});
    }
    workers.push_back(spawn("uncertainty/" + id, with_discovery(unc),
                            (logs / ("uncertainty-" + id + ".log")).string()));
    workers.push_back(
        spawn("policy/" + id,
              with_discovery({service("policy"), "--domain", d, "--model", o.model, "--robots", id,
                              "--K", std::to_string(o.K), "--sigma", std::to_string(o.sigma)}),
              (logs / ("policy-" + id + ".log")).string()));
  }
  std::this_thread::sleep_for(1500ms);  // let the services discover each other before robots start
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
                                     fs::path(o.model).stem().string()};
    if (o.realtime) args.push_back("--realtime");
    robots.push_back(spawn(id, with_discovery(args), (logs / (id + ".log")).string()));
  }
  std::fprintf(stderr,
               "qualm demo: %d robots on domain %d, model %s, %s\n  database %s, logs in %s/%s\n"
               "  Ctrl-C stops everything cleanly.\n",
               o.robots, domain, o.model.c_str(),
               calibration.empty() ? "no calibration (scores only, no alerts)"
                                   : ("thresholds " + calibration).c_str(),
               o.db.c_str(), logs.c_str(),
               o.dashboard && !web.empty()
                   ? (", dashboard http://127.0.0.1:" + std::to_string(o.port)).c_str()
                   : "");

  dds::Participant participant({domain, "", "qualm.participant", "qualm-demo", o.discovery_server});
  auto scores = participant.make_reader<topics::Uncertainty>();
  auto events = participant.make_reader<topics::EpisodeEvent>();
  auto alerts = participant.make_reader<topics::FailureAlert>();
  std::map<std::string, RobotView> view;
  const auto start = std::chrono::steady_clock::now();
  while (!g_stop) {
    std::this_thread::sleep_for(1s);
    for (const auto& e : events.take()) {
      auto& v = view[e.robot_id()];
      if (e.phase() == topics::EPISODE_START) {
        v.episode = e.episode_id();
        v.suite = e.suite() + " task " + std::to_string(e.task());
        v.alerted = false;
        v.max = 0;
      } else if (e.episode_id() == v.episode) {
        ++v.episodes;
        v.successes += e.outcome() == topics::OUTCOME_SUCCESS;
      }
    }
    for (const auto& u : scores.take()) {
      auto& v = view[u.robot_id()];
      if (u.episode_id() != v.episode) continue;
      v.step = u.step();
      v.U = u.perturbation().window();
      v.max = u.perturbation().running_max();
      v.threshold = u.perturbation().threshold();
    }
    for (const auto& a : alerts.take()) {
      auto& v = view[a.robot_id()];
      ++v.alerts;
      if (a.episode_id() == v.episode) v.alerted = true;
      std::printf("  ALERT %s %s step %u: %s U=%.4g > delta=%.4g\n", a.robot_id().c_str(),
                  a.episode_id().c_str(), a.step(), a.method().c_str(), a.score(), a.threshold());
    }
    const double t =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    for (const auto& [robot, v] : view) {
      std::printf(
          "[%5.0fs] %-8s %-20s step %3u  U %.4g (max %.4g%s)%s  episodes %d (%d ok)  alerts %d\n",
          t, robot.c_str(), v.suite.c_str(), v.step, v.U, v.max,
          std::isfinite(v.threshold)
              ? (", delta " + std::to_string(v.threshold).substr(0, 7)).c_str()
              : "",
          v.alerted ? " ALERTED" : "", v.episodes, v.successes, v.alerts);
    }
    std::fflush(stdout);
    if (o.duration_s > 0 && t >= o.duration_s) break;
    for (auto* group : {&robots, &workers, &storage}) {
      for (auto& c : *group) {
        int status = 0;
        if (c.pid > 0 && waitpid(c.pid, &status, WNOHANG) == c.pid) {
          std::fprintf(stderr, "qualm demo: %s exited (status %d); see %s\n", c.name.c_str(),
                       status, logs.c_str());
          c.pid = -1;
          g_stop = 1;
        }
      }
    }
  }
  std::fprintf(stderr, "qualm demo: stopping robots, then services, then storage ...\n");
  stop_all(robots, 10s);
  stop_all(workers, 10s);
  std::this_thread::sleep_for(500ms);  // the last uncertainty samples reach storage
  stop_all(storage, 20s);
  stop_all(web, 5s);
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
  verb.add_option("--duration", o->duration_s, "stop after this many seconds (0: at Ctrl-C)")
      ->capture_default_str();
  verb.add_flag("!--no-dashboard", o->dashboard, "do not start the dashboard");
  verb.add_flag("--realtime", o->realtime, "robots control at 20 Hz instead of lock-step");
  verb.add_option("--K", o->K, "perturbed / sampled chunks per query")->capture_default_str();
  verb.add_option("--sigma", o->sigma, "perturbation scale")->capture_default_str();
  verb.callback([o] { run_demo(*o); });
}

VerbRegistrar registrar{
    "demo", "Run a local fleet: robots, policy/uncertainty per robot, storage, dashboard",
    add_demo};

}  // namespace
}  // namespace qualm::tools
