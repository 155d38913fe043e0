// deploy/'s systemd units, run as systemd would run them on a robot computer: the
// ExecStart command lines of qualm-policy@.service and qualm-uncertainty@.service are read
// from the unit files, %i becomes the robot id, /usr/... points into a staged install of
// this build (`cmake --install --prefix <tmp>/usr`, the package's layout) and /etc/qualm/...
// to copies of deploy/'s config, with QUALM_DOMAIN set in the copied qualm.env (the
// units' EnvironmentFile) to this test's private domain. A qualm-robot from the same
// install then runs episodes of a shifted suite the deployed policy almost always fails
// (spatial-obj: 3 % success in models/flow-kp3.md), and a FailureAlert must arrive, though
// the policy unit is killed with SIGKILL in the first episode and restarted as its
// Restart= would. The services must then stop cleanly on SIGINT, the units' KillSignal.
// They run unprivileged, as the units' User= runs them (as_unit_user below).
#include "services/common/dds.hpp"
#include "tests/child_process.hpp"

#include <gtest/gtest.h>
#include <unistd.h>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <optional>
#include <set>
#include <sstream>

namespace qualm {
namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;
using test::ChildProcess;

constexpr int kDomain = 79;
// The robot the units are instantiated for (qualm-policy@robot-1, as in docs/deploy.md).
// deploy/robot-config.json decides its K, sigma and window; the uncertainty unit refuses
// to start if flow-kp3's calibration has no threshold for them, which fails this test.
constexpr const char* kRobot = "robot-1";
// Two episodes whose failure the perturbation detector flags (checked once; the chain is
// deterministic: lock-step robot, seeded perturbations, one model thread).
constexpr const char* kSuite = "spatial-obj";
constexpr const char* kFirstSeed = "3000000";
constexpr const char* kEpisodes = "2";

struct TempDir {
  TempDir() {
    std::string pattern = (fs::temp_directory_path() / "qualm-units-test.XXXXXX").string();
    path = mkdtemp(pattern.data());
  }
  ~TempDir() { fs::remove_all(path); }
  fs::path path;
};

std::string read_file(const fs::path& file) {
  std::ifstream in(file);
  std::stringstream text;
  text << in.rdbuf();
  return text.str();
}

// The [Service] section's ExecStart= words and EnvironmentFile= paths. Continuation lines
// (a trailing backslash) are joined, as systemd does; the units use no quoting, and the
// test refuses one rather than split it wrongly.
struct Unit {
  std::vector<std::string> exec_start;
  std::vector<std::string> environment_files;  // without systemd's "-" (optional) prefix
  std::string kill_signal;
  std::string restart;      // Restart=
  std::string restart_sec;  // RestartSec= ("" : systemd's 100 ms)
  // Every [Service] setting, in order (a key may repeat; systemd appends list values).
  std::vector<std::pair<std::string, std::string>> settings;
  // The last value of `key`, or nullopt when the unit does not set it.
  std::optional<std::string> setting(const std::string& key) const {
    std::optional<std::string> value;
    for (const auto& [k, v] : settings)
      if (k == key) value = v;
    return value;
  }
  // The space-separated words of every `key=` line, in order.
  std::vector<std::string> words(const std::string& key) const {
    std::vector<std::string> out;
    for (const auto& [k, v] : settings) {
      if (k != key) continue;
      std::istringstream in(v);
      for (std::string w; in >> w;) out.push_back(w);
    }
    return out;
  }
};

Unit read_unit(const fs::path& file) {
  std::istringstream in(read_file(file));
  std::vector<std::string> lines;
  std::string joined;
  for (std::string line; std::getline(in, line);) {
    if (!line.empty() && line.back() == '\\') {
      joined += line.substr(0, line.size() - 1) + " ";
      continue;
    }
    lines.push_back(joined + line);
    joined.clear();
  }
  Unit unit;
  std::string section;
  for (const auto& line : lines) {
    if (line.empty() || line[0] == '#') continue;
    if (line[0] == '[') {
      section = line;
      continue;
    }
    if (section != "[Service]") continue;
    const auto eq = line.find('=');
    const std::string key = line.substr(0, eq), value = line.substr(eq + 1);
    unit.settings.emplace_back(key, value);
    if (key == "ExecStart") {
      EXPECT_EQ(value.find('"'), std::string::npos) << file << ": quoted ExecStart";
      std::istringstream words(value);
      for (std::string w; words >> w;) unit.exec_start.push_back(w);
    } else if (key == "EnvironmentFile") {
      unit.environment_files.push_back(value[0] == '-' ? value.substr(1) : value);
    } else if (key == "KillSignal") {
      unit.kill_signal = value;
    } else if (key == "Restart") {
      unit.restart = value;
    } else if (key == "RestartSec") {
      unit.restart_sec = value;
    }
  }
  return unit;
}

// A deployed path in the staged tree: /usr/... under `usr`, /etc/qualm/... under `etc`.
struct Staging {
  fs::path usr, etc;
  std::string rewrite(std::string word, const std::string& robot) const {
    for (auto at = word.find("%i"); at != std::string::npos; at = word.find("%i"))
      word.replace(at, 2, robot);
    if (word.rfind("/usr/", 0) == 0) return (usr / word.substr(5)).string();
    if (word.rfind("/etc/qualm/", 0) == 0) return (etc / word.substr(11)).string();
    return word;
  }
};

// KEY=VALUE lines of an environment file (comments and blank lines skipped).
std::vector<std::string> read_environment_file(const fs::path& file) {
  std::vector<std::string> env;
  std::istringstream in(read_file(file));
  for (std::string line; std::getline(in, line);) {
    if (line.empty() || line[0] == '#' || line.find('=') == std::string::npos) continue;
    env.push_back(line);
  }
  return env;
}

// The units run as the qualm user, without capabilities and with no_new_privs (User=,
// CapabilityBoundingSet=, NoNewPrivileges=). A test running as root starts their command
// lines the same way through setpriv, as nobody (65534, a user that owns nothing), so the
// services must work from files any user may read; a test not running as root is
// unprivileged already.
constexpr uid_t kUnprivileged = 65534;
constexpr const char* kSetpriv = "/usr/bin/setpriv";
std::vector<std::string> as_unit_user(std::vector<std::string> args) {
  if (geteuid() != 0) return args;
  const std::string id = std::to_string(kUnprivileged);
  args.insert(args.begin(), {kSetpriv, "--reuid=" + id, "--regid=" + id, "--clear-groups",
                             "--no-new-privs", "--bounding-set=-all", "--inh-caps=-all"});
  return args;
}

// The real user id of a running process (/proc/<pid>/status), -1 if it has none.
long uid_of(pid_t pid) {
  std::istringstream in(read_file("/proc/" + std::to_string(pid) + "/status"));
  for (std::string line; std::getline(in, line);) {
    if (line.rfind("Uid:", 0) == 0) return std::stol(line.substr(4));
  }
  return -1;
}

TEST(DeployUnits, PolicyAndUncertaintyUnitsAlertOnAFailingEpisode) {
  TempDir dir;
  if (geteuid() == 0) {
    ASSERT_TRUE(fs::exists(kSetpriv)) << "running as root, this test needs setpriv (util-linux)";
  }
  // mkdtemp's 0700 would keep the unprivileged services out of the staged install.
  fs::permissions(dir.path, fs::perms::owner_all | fs::perms::group_read | fs::perms::group_exec |
                                fs::perms::others_read | fs::perms::others_exec);
  const fs::path src = QUALM_SOURCE_TREE;
  Staging staging{dir.path / "usr", dir.path / "etc" / "qualm"};

  // The package's /usr, from this build.
  {
    ChildProcess install(
        {QUALM_CMAKE, "--install", QUALM_BUILD_TREE, "--prefix", staging.usr.string()},
        {test::environment_without({}), "/", (dir.path / "install.log").string()});
    const auto code = install.wait(60s);
    ASSERT_TRUE(code && *code == 0) << install.output();
  }
  // /etc/qualm: deploy/'s files, with this test's domain in qualm.env.
  fs::create_directories(staging.etc);
  fs::copy_file(src / "deploy" / "robot-config.json", staging.etc / "robot-config.json");
  {
    std::istringstream in(read_file(src / "deploy" / "qualm.env"));
    std::ofstream out(staging.etc / "qualm.env");
    bool domain_set = false;
    for (std::string line; std::getline(in, line);) {
      if (line.rfind("QUALM_DOMAIN=", 0) == 0) {
        line = "QUALM_DOMAIN=" + std::to_string(kDomain);
        domain_set = true;
      }
      out << line << "\n";
    }
    ASSERT_TRUE(domain_set) << "deploy/qualm.env sets no QUALM_DOMAIN";
  }

  // What systemd would start: the unit's command line and its environment file, from /.
  const auto command_of = [&](const std::string& unit_name, std::vector<std::string>& env) {
    const Unit unit = read_unit(src / "deploy" / unit_name);
    EXPECT_EQ(unit.kill_signal, "SIGINT") << unit_name;
    std::vector<std::string> args;
    for (const auto& w : unit.exec_start) {
      args.push_back(staging.rewrite(w, kRobot));
      // Every path the unit names must be in the package (or in /etc/qualm).
      if (w[0] == '/') {
        EXPECT_TRUE(fs::exists(args.back())) << unit_name << ": " << w;
      }
    }
    for (const auto& file : unit.environment_files) {
      for (auto& kv : read_environment_file(staging.rewrite(file, kRobot))) env.push_back(kv);
    }
    return args;
  };
  std::vector<std::string> env = test::environment_without(
      {"QUALM_DOMAIN", "QUALM_SOURCE_DIR", "QUALM_DATA_DIR", "QUALM_QOS_FILE",
       "QUALM_DISCOVERY_SERVER", "ROS_DISCOVERY_SERVER"});
  std::vector<std::string> policy_env = env, uncertainty_env = env;
  const auto policy_args = command_of("qualm-policy@.service", policy_env);
  const auto uncertainty_args = command_of("qualm-uncertainty@.service", uncertainty_env);
  ASSERT_FALSE(policy_args.empty());
  ASSERT_FALSE(uncertainty_args.empty());
  EXPECT_EQ(policy_args[0], (staging.usr / "bin" / "qualm-policy").string());
  EXPECT_EQ(uncertainty_args[0], (staging.usr / "bin" / "qualm-uncertainty").string());
  if (HasFailure()) return;

  dds::ParticipantOptions observer_options;
  observer_options.domain_id = kDomain;
  observer_options.name = "units-test-observer";
  dds::Participant observer(observer_options);
  auto alerts = observer.make_reader<topics::FailureAlert>();
  auto events = observer.make_reader<topics::EpisodeEvent>();

  ChildProcess uncertainty(as_unit_user(uncertainty_args),
                           {uncertainty_env, "/", (dir.path / "uncertainty.log").string()});
  auto policy = std::make_unique<ChildProcess>(
      as_unit_user(policy_args),
      ChildProcess::Options{policy_env, "/", (dir.path / "policy.log").string()});
  ChildProcess robot(
      {(staging.usr / "bin" / "qualm-robot").string(), "--robot-id", kRobot, "--suites", kSuite,
       "--episodes", kEpisodes, "--first-seed", kFirstSeed, "--log-level", "warn"},
      {policy_env, "/", (dir.path / "robot.log").string()});
  const auto logs = [&] {
    return "\n--- uncertainty:\n" + uncertainty.output() + "\n--- policy:\n" + policy->output() +
           "\n--- robot:\n" + robot.output();
  };

  // The policy unit dies (kill -9) in the first episode and comes back as Restart=
  // on-failure brings it back (systemd is not PID 1 where the tests run, so the test
  // restarts the unit's command line itself after the unit's RestartSec): the robot's
  // episode in flight must still end with a verdict.
  std::set<std::string> failed, episodes, aborted;
  const auto note_events = [&] {
    for (const auto& e : events.take()) {
      if (e.phase() != topics::EPISODE_END) continue;
      episodes.insert(e.episode_id());
      if (e.outcome() == topics::OUTCOME_FAILURE) failed.insert(e.episode_id());
      if (e.outcome() == topics::OUTCOME_ABORTED)
        aborted.insert(e.episode_id() + ": " + e.reason());
    }
  };
  auto scores = observer.make_reader<topics::Uncertainty>();
  int scored = 0;
  const auto kill_deadline = std::chrono::steady_clock::now() + 40s;
  while (scored < 5 && std::chrono::steady_clock::now() < kill_deadline) {
    scored += int(scores.take().size());
    std::this_thread::sleep_for(20ms);
  }
  ASSERT_GE(scored, 5) << "no scores within 40 s" << logs();
  if (geteuid() == 0) {
    EXPECT_EQ(uid_of(policy->pid()), long(kUnprivileged));
    EXPECT_EQ(uid_of(uncertainty.pid()), long(kUnprivileged));
  }
  EXPECT_EQ(policy->stop(SIGKILL, 5s), -SIGKILL);
  std::this_thread::sleep_for(std::chrono::milliseconds(100));  // systemd's RestartSec
  policy = std::make_unique<ChildProcess>(
      as_unit_user(policy_args),
      ChildProcess::Options{policy_env, "/", (dir.path / "policy-restarted.log").string()});

  const auto robot_code = robot.wait(75s);
  ASSERT_TRUE(robot_code.has_value()) << "the robot did not finish in 75 s" << logs();
  ASSERT_EQ(*robot_code, 0) << logs();
  ASSERT_TRUE(uncertainty.running()) << "the uncertainty unit exited" << logs();

  std::vector<topics::FailureAlert> received;
  const auto deadline = std::chrono::steady_clock::now() + 5s;
  while (std::chrono::steady_clock::now() < deadline &&
         (received.empty() || episodes.size() < std::size_t(std::atoi(kEpisodes)))) {
    for (auto& a : alerts.take()) received.push_back(a);
    note_events();
    std::this_thread::sleep_for(20ms);
  }
  EXPECT_EQ(episodes.size(), std::size_t(std::atoi(kEpisodes))) << logs();
  EXPECT_TRUE(aborted.empty()) << "aborted after the policy's restart: " << *aborted.begin()
                               << logs();
  EXPECT_FALSE(failed.empty()) << "no episode of " << kSuite << " failed" << logs();
  ASSERT_FALSE(received.empty()) << "no FailureAlert from the units" << logs();
  // The unit passes no --alert-method: fused where the shipped calibration has the fused
  // detector's references (a version 2 file), else its fallback, perturbation
  // (docs/deploy.md, "Which detector alerts").
  nlohmann::json calibration;
  std::ifstream(std::string(QUALM_SOURCE_TREE) + "/models/flow-kp3.calibration.json") >>
      calibration;
  const bool fused = calibration.contains("references") && !calibration["references"].empty();
  const std::string deployed = fused ? "fused" : "perturbation";
  bool deployed_alerted = false;
  for (const auto& a : received) {
    EXPECT_EQ(a.robot_id(), kRobot);
    EXPECT_TRUE(a.method() == "fused" || a.method() == "perturbation") << a.method();
    EXPECT_GT(a.score(), a.threshold());
    EXPECT_DOUBLE_EQ(a.alpha(), 0.1);  // the unit's --alpha
    deployed_alerted = deployed_alerted || a.method() == deployed;
    std::printf("alert: %s %s step %u: %s U=%.5f > %.5f\n", a.robot_id().c_str(),
                a.episode_id().c_str(), a.step(), a.method().c_str(), a.score(), a.threshold());
  }

  // The deployed detector, not only a baseline the calibration also covers.
  EXPECT_TRUE(deployed_alerted) << "no " << deployed << " alert";

  EXPECT_EQ(policy->stop(SIGINT, 15s), 0) << logs();
  EXPECT_EQ(uncertainty.stop(SIGINT, 15s), 0) << logs();
}

// Every unit file in deploy/, read, by file name.
std::map<std::string, Unit> deploy_units() {
  std::map<std::string, Unit> units;
  for (const auto& entry : fs::directory_iterator(fs::path(QUALM_SOURCE_TREE) / "deploy")) {
    if (entry.path().extension() == ".service")
      units.emplace(entry.path().filename().string(), read_unit(entry.path()));
  }
  return units;
}

// Every long-running unit is restarted by systemd when it dies of anything but a clean stop
// (Restart=on-failure covers kill -9 and a crash), soon (RestartSec at most 5 s, the
// robots' default answer deadline), and is stopped with SIGINT, which every service
// handles by flushing and leaving its DDS participant cleanly.
TEST(DeployUnits, EveryServiceUnitRestartsOnFailureAndStopsOnSigint) {
  const auto units = deploy_units();
  for (const auto& [name, unit] : units) {
    EXPECT_TRUE(unit.restart == "on-failure" || unit.restart == "always") << name;
    EXPECT_EQ(unit.kill_signal, "SIGINT") << name;
    if (!unit.restart_sec.empty()) {
      EXPECT_LE(std::stod(unit.restart_sec), 5.0) << name << ": RestartSec=" << unit.restart_sec;
    }
  }
  EXPECT_GE(units.size(), 5u) << "the units of deploy/";
}

bool under(const fs::path& path, const fs::path& dir) {
  const auto rel = path.lexically_normal().lexically_relative(dir.lexically_normal());
  return !rel.empty() && *rel.begin() != "..";
}

// Every long-running unit runs as the package's qualm user without capabilities, and sees
// the file system read-only but for the directories it writes (docs/deploy.md, "Running
// without root"). systemd is not PID 1 where the tests run, so this reads the settings;
// the runtime test above runs the services unprivileged.
TEST(DeployUnits, EveryServiceUnitRunsAsQualmAndWritesOnlyItsReadWritePaths) {
  const fs::path deploy = fs::path(QUALM_SOURCE_TREE) / "deploy";
  // The command-line options whose value is a file the program writes: storage's database.
  // The dashboard's --db is only read: while storage has the database open SQLite reads its
  // -shm and -wal read-only, and after storage closed it the dashboard opens it immutable
  // (ReadOnlyWal.TheDashboardReadsADatabaseItCannotWrite in dashboard_test).
  const std::map<std::string, std::set<std::string>> written_options = {
      {"/usr/bin/qualm-storage", {"--db"}}};
  // What /etc/qualm/qualm.env's QUALM_SECURITY names: keys the qualm group reads there.
  const fs::path security = "/etc/qualm/security";
  const auto units = deploy_units();
  for (const auto& [name, unit] : units) {
    EXPECT_EQ(unit.setting("User").value_or("(unset)"), "qualm") << name;
    EXPECT_EQ(unit.setting("Group").value_or("(unset)"), "qualm") << name;
    EXPECT_EQ(unit.setting("NoNewPrivileges").value_or("(unset)"), "yes") << name;
    EXPECT_EQ(unit.setting("CapabilityBoundingSet").value_or("(unset)"), "")
        << name << ": no capabilities";
    EXPECT_FALSE(unit.setting("AmbientCapabilities")) << name;
    EXPECT_EQ(unit.setting("ProtectSystem").value_or("(unset)"), "strict") << name;
    EXPECT_EQ(unit.setting("ProtectHome").value_or("(unset)"), "yes") << name;
    EXPECT_EQ(unit.setting("PrivateTmp").value_or("(unset)"), "yes") << name;
    // Fast DDS's UDP transport and its interface list (netlink).
    const auto families = unit.words("RestrictAddressFamilies");
    for (const char* family : {"AF_INET", "AF_INET6", "AF_NETLINK"}) {
      EXPECT_NE(std::find(families.begin(), families.end(), family), families.end())
          << name << ": RestrictAddressFamilies lacks " << family;
    }

    // Writable: ReadWritePaths= ("-" : ignored when missing) and StateDirectory=, which
    // systemd makes writable under ProtectSystem=strict as /var/lib/<name>.
    std::vector<fs::path> writable;
    for (auto w : unit.words("ReadWritePaths")) {
      if (w[0] == '-') w = w.substr(1);
      writable.push_back(w);
    }
    for (const auto& w : unit.words("StateDirectory")) writable.push_back("/var/lib/" + w);
    for (const auto& dir : writable) {
      EXPECT_EQ(dir, "/var/lib/qualm") << name << ": writes outside Qualm's state directory";
    }
    bool writes = false;
    const auto written = written_options.find(unit.exec_start.empty() ? "" : unit.exec_start[0]);
    for (std::size_t i = 0; i + 1 < unit.exec_start.size(); ++i) {
      if (written == written_options.end() || !written->second.count(unit.exec_start[i])) continue;
      writes = true;
      const fs::path file = unit.exec_start[i + 1];
      bool covered = false;
      for (const auto& dir : writable) covered = covered || under(file, dir);
      EXPECT_TRUE(covered) << name << ": writes " << file << ", not under its ReadWritePaths";
    }
    EXPECT_TRUE(writes || writable.empty())
        << name << ": ReadWritePaths= or StateDirectory= on a unit that writes nothing";

    // QUALM_SECURITY's directory stays readable: ProtectSystem=strict leaves /etc
    // read-only, and nothing may hide it.
    for (const char* key : {"InaccessiblePaths", "TemporaryFileSystem"}) {
      for (auto w : unit.words(key)) {
        if (w[0] == '-') w = w.substr(1);
        w = w.substr(0, w.find(':'));
        EXPECT_FALSE(under(security, w) || security == fs::path(w))
            << name << ": " << key << "=" << w << " hides " << security;
      }
    }
  }
  EXPECT_GE(units.size(), 5u) << "the units of " << deploy;
  // The commented line that says where the keys go.
  EXPECT_NE(read_file(deploy / "qualm.env").find("#QUALM_SECURITY=" + security.string()),
            std::string::npos);
}

}  // namespace
}  // namespace qualm
