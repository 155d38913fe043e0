// `qualm demo` supervises its children: its storage child killed with SIGKILL mid-run is
// restarted (said on stderr, counted in the summary), the robot goes on, the demo runs to
// its --duration and exits 0, and the database holds the robot's episodes from before and
// after the kill. Its policy and uncertainty children killed mid-episode are restarted too,
// and the episode in flight still completes: the robot sends its observation again to the
// restarted policy. With --services shared, one uncertainty service and a policy per core
// serve three robots. With --secure (DDS Security, certificates made for the run), two robots
// and their services score, alert and store as without. The real programs (qualm, qualm-storage,
// qualm-policy with the shipped model, qualm-uncertainty, qualm-robot) on this test's own domain
// and database.
#include "storage/query.hpp"
#include "tests/child_process.hpp"

#include <gtest/gtest.h>

#include <signal.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <memory>
#include <sstream>
#include <thread>
#include <tuple>

namespace qualm {
namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;
using Clock = std::chrono::steady_clock;

constexpr int kDomain = 92;
constexpr int kServicesKilledDomain = 94;
constexpr int kSharedDomain = 95;
constexpr int kSecureDomain = 120;

// The child of `parent` whose command is `program` (from /proc), or -1.
pid_t child_running(pid_t parent, const std::string& program) {
  for (const auto& entry : fs::directory_iterator("/proc")) {
    const std::string name = entry.path().filename();
    if (name.find_first_not_of("0123456789") != std::string::npos) continue;
    std::ifstream stat(entry.path() / "stat");
    std::string text((std::istreambuf_iterator<char>(stat)), {});
    // pid (comm) state ppid ...: comm may hold spaces, so parse after the last ')'.
    const auto close = text.rfind(')');
    if (close == std::string::npos) continue;
    std::istringstream rest(text.substr(close + 1));
    std::string state;
    pid_t ppid = 0;
    rest >> state >> ppid;
    if (ppid != parent || state == "Z") continue;
    std::ifstream cmdline(entry.path() / "cmdline");
    std::string argv0;
    std::getline(cmdline, argv0, '\0');
    if (fs::path(argv0).filename() == program) return pid_t(std::stol(name));
  }
  return -1;
}

std::int64_t count(const std::string& db, const std::string& sql) {
  auto reader = storage::EpisodeReader::open(db);
  if (!reader.ok()) return -1;
  auto st = reader.value()->database().prepare(sql);
  return st.step() ? st.int64(0) : -1;
}

// A demo run's own directory (its database and log; the test removes it once it passed) and the
// options its `qualm demo` child starts with: the test's environment without the
// variables that would point it at another domain, discovery, database or security
// directory, and the source tree as working directory.
struct DemoRun {
  explicit DemoRun(const std::string& name)
      : dir(fs::temp_directory_path() / (name + "-" + std::to_string(::getpid()))),
        db((dir / "demo.db").string()) {
    fs::remove_all(dir);
    fs::create_directories(dir);
    options.env = test::environment_without(
        {"QUALM_DOMAIN", "QUALM_DISCOVERY_SERVER", "QUALM_DB", "QUALM_SECURITY"});
    options.log = (dir / "demo.log").string();
    const char* src = std::getenv("QUALM_SOURCE_DIR");
    options.cwd = src ? src : ".";
  }
  const fs::path dir;
  const std::string db;
  test::ChildProcess::Options options;
};

TEST(Demo, AStorageChildKilledMidRunIsRestartedAndTheRunGoesOnToItsEnd) {
  const DemoRun run("qualm-demo");
  const fs::path& dir = run.dir;
  const std::string& db = run.db;
  constexpr int kDuration = 32;
  test::ChildProcess demo({QUALM_BINARY, "demo", "--robots", "1", "--duration",
                           std::to_string(kDuration), "--no-dashboard", "--domain",
                           std::to_string(kDomain), "--db", db, "--answer-timeout-ms", "20000"},
                          run.options);
  // On a failed assertion, Ctrl-C the demo so it stops its children (own process groups).
  struct StopDemo {
    test::ChildProcess& demo;
    ~StopDemo() {
      if (demo.running()) demo.stop(SIGINT, 40s);
    }
  } stop_demo{demo};
  const auto started = Clock::now();
  const pid_t qualm = demo.pid();

  // Kill storage once it has stored an ended episode: mid-run.
  pid_t storage = -1;
  while (Clock::now() - started < 25s) {
    storage = child_running(qualm, "qualm-storage");
    if (storage > 0 && count(db, "SELECT count(*) FROM episodes WHERE outcome != 'running'") >= 1)
      break;
    std::this_thread::sleep_for(100ms);
  }
  ASSERT_GT(storage, 0) << demo.output();
  ASSERT_GE(count(db, "SELECT count(*) FROM episodes WHERE outcome != 'running'"), 1)
      << "no episode stored within 25 s\n"
      << demo.output();
  const auto killed_at = Clock::now();
  const std::int64_t killed_ns = std::chrono::duration_cast<std::chrono::nanoseconds>(
                                     std::chrono::system_clock::now().time_since_epoch())
                                     .count();
  ASSERT_EQ(::kill(storage, SIGKILL), 0);
  ASSERT_LT(killed_at - started, std::chrono::seconds(kDuration - 8))
      << "too late in the run to see the fleet go on";

  const auto code = demo.wait(std::chrono::seconds(kDuration + 40));
  const std::string out = demo.output();
  ASSERT_TRUE(code.has_value()) << "the demo did not end\n" << out;
  EXPECT_EQ(*code, 0) << out;
  EXPECT_NE(out.find("qualm demo: storage killed by signal 9"), std::string::npos) << out;
  EXPECT_NE(out.find("qualm demo: storage restarted"), std::string::npos) << out;
  EXPECT_NE(out.find("service restarts: 1"), std::string::npos) << out;
  EXPECT_NE(out.find("robots: 1 of 1 ran to the end"), std::string::npos) << out;

  // Episodes from before the kill and from after the restart, all ended.
  EXPECT_GE(count(db, "SELECT count(*) FROM episodes WHERE robot_id = 'robot-1' AND started_ns < " +
                          std::to_string(killed_ns)),
            1);
  EXPECT_GE(count(db, "SELECT count(*) FROM episodes WHERE robot_id = 'robot-1' AND started_ns > " +
                          std::to_string(killed_ns) + " AND outcome != 'running'"),
            1)
      << out;
  EXPECT_EQ(count(db, "SELECT count(*) FROM episodes WHERE outcome = 'running'"), 0) << out;
  if (!HasFailure()) fs::remove_all(dir);
}

TEST(Demo, PolicyAndUncertaintyKilledMidEpisodeAreRestartedAndNoEpisodeIsAborted) {
  const DemoRun run("qualm-demo-services");
  const fs::path& dir = run.dir;
  const std::string& db = run.db;
  constexpr int kDuration = 34;
  // The deadline is long for a loaded machine; without the second send the observation in
  // flight would never be answered, whatever the deadline.
  test::ChildProcess demo(
      {QUALM_BINARY, "demo", "--robots", "1", "--duration", std::to_string(kDuration),
       "--no-dashboard", "--domain", std::to_string(kServicesKilledDomain), "--db", db,
       "--answer-timeout-ms", "15000"},
      run.options);
  struct StopDemo {
    test::ChildProcess& demo;
    ~StopDemo() {
      if (demo.running()) demo.stop(SIGINT, 40s);
    }
  } stop_demo{demo};
  const auto started = Clock::now();
  const pid_t qualm = demo.pid();

  // Kill both once an episode has ended and the next one has stored a few steps: mid-episode.
  const std::string mid_episode =
      "SELECT count(*) FROM episodes WHERE outcome = 'running' AND queries >= 3";
  pid_t policy = -1, uncertainty = -1;
  while (Clock::now() - started < 25s) {
    policy = child_running(qualm, "qualm-policy");
    uncertainty = child_running(qualm, "qualm-uncertainty");
    if (policy > 0 && uncertainty > 0 &&
        count(db, "SELECT count(*) FROM episodes WHERE outcome != 'running'") >= 1 &&
        count(db, mid_episode) >= 1)
      break;
    std::this_thread::sleep_for(50ms);
  }
  ASSERT_GT(policy, 0) << demo.output();
  ASSERT_GT(uncertainty, 0) << demo.output();
  ASSERT_GE(count(db, mid_episode), 1) << "no episode in flight within 25 s\n" << demo.output();
  ASSERT_EQ(::kill(policy, SIGKILL), 0);
  ASSERT_EQ(::kill(uncertainty, SIGKILL), 0);
  const std::int64_t killed_ns = std::chrono::duration_cast<std::chrono::nanoseconds>(
                                     std::chrono::system_clock::now().time_since_epoch())
                                     .count();
  ASSERT_LT(Clock::now() - started, std::chrono::seconds(kDuration - 10))
      << "too late in the run to see the fleet go on";

  const auto code = demo.wait(std::chrono::seconds(kDuration + 40));
  const std::string out = demo.output();
  ASSERT_TRUE(code.has_value()) << "the demo did not end\n" << out;
  EXPECT_EQ(*code, 0) << out;
  EXPECT_NE(out.find("qualm demo: policy/robot-1 killed by signal 9"), std::string::npos) << out;
  EXPECT_NE(out.find("qualm demo: uncertainty/robot-1 killed by signal 9"), std::string::npos)
      << out;
  EXPECT_NE(out.find("qualm demo: policy/robot-1 restarted"), std::string::npos) << out;
  EXPECT_NE(out.find("qualm demo: uncertainty/robot-1 restarted"), std::string::npos) << out;
  EXPECT_NE(out.find("service restarts: 2"), std::string::npos) << out;
  EXPECT_NE(out.find("robots: 1 of 1 ran to the end"), std::string::npos) << out;

  // Only the episode the demo's stop interrupted may be aborted; the one in flight at the
  // kill ended with a verdict, and so did one started after it.
  EXPECT_EQ(count(db,
                  "SELECT count(*) FROM episodes WHERE outcome = 'aborted' AND "
                  "reason != 'robot stopped'"),
            0)
      << out;
  EXPECT_LE(count(db, "SELECT count(*) FROM episodes WHERE outcome = 'aborted'"), 1) << out;
  EXPECT_GE(count(db, "SELECT count(*) FROM episodes WHERE started_ns < " +
                          std::to_string(killed_ns) + " AND ended_ns > " +
                          std::to_string(killed_ns) + " AND outcome IN ('success', 'failure')"),
            1)
      << out;
  EXPECT_GE(count(db, "SELECT count(*) FROM episodes WHERE started_ns > " +
                          std::to_string(killed_ns) + " AND outcome IN ('success', 'failure')"),
            1)
      << out;
  if (!HasFailure()) fs::remove_all(dir);
}

// --services shared: one uncertainty service and a policy per core serve every robot.
TEST(Demo, SharedServicesServeEveryRobot) {
  const DemoRun run("qualm-demo-shared");
  const fs::path& dir = run.dir;
  const std::string& db = run.db;
  constexpr int kRobots = 3, kDuration = 24;
  test::ChildProcess demo(
      {QUALM_BINARY, "demo", "--robots", std::to_string(kRobots), "--services", "shared",
       "--duration", std::to_string(kDuration), "--no-dashboard", "--domain",
       std::to_string(kSharedDomain), "--db", db, "--answer-timeout-ms", "15000"},
      run.options);
  const auto code = demo.wait(std::chrono::seconds(kDuration + 40));
  const std::string out = demo.output();
  ASSERT_TRUE(code.has_value()) << "the demo did not end\n" << out;
  EXPECT_EQ(*code, 0) << out;
  EXPECT_NE(out.find("shared services"), std::string::npos) << out;
  EXPECT_NE(out.find("robots: 3 of 3 ran to the end"), std::string::npos) << out;
  for (int r = 1; r <= kRobots; ++r) {
    EXPECT_GE(count(db, "SELECT count(*) FROM episodes WHERE robot_id = 'robot-" +
                            std::to_string(r) + "' AND outcome IN ('success', 'failure')"),
              1)
        << "robot-" << r << "\n"
        << out;
  }
  EXPECT_EQ(count(db,
                  "SELECT count(*) FROM episodes WHERE outcome = 'aborted' AND "
                  "reason != 'robot stopped'"),
            0)
      << out;
  EXPECT_EQ(count(db,
                  "SELECT count(*) FROM episodes WHERE outcome IN ('success', 'failure') "
                  "AND (queries != (length + 3) / 4 OR missing_queries != 0)"),
            0)
      << out;
  if (!HasFailure()) fs::remove_all(dir);
}

TEST(Demo, SecureFleetScoresAlertsAndStores) {
  // Long enough for a half-joined pair of participants to be found (15 s) and its service
  // restarted by the demo, with episodes after it (StalledPeerWatch).
  constexpr int kRobots = 2, kDuration = 34;
  const auto robot_sql = [](int r) { return "'robot-" + std::to_string(r) + "'"; };
  const auto ended = [&](const std::string& db, int r) {
    return count(db, "SELECT count(*) FROM episodes WHERE robot_id = " + robot_sql(r) +
                         " AND outcome IN ('success', 'failure')");
  };
  // Scores came through the uncertainty service of that robot, over the secure domain.
  const auto scored = [&](const std::string& db, int r) {
    return count(db,
                 "SELECT count(*) FROM steps JOIN episodes USING (episode_id) WHERE robot_id = " +
                     robot_sql(r) + " AND u_perturbation IS NOT NULL");
  };
  const auto demo_run = [&](const DemoRun& run) {
    test::ChildProcess demo(
        {QUALM_BINARY, "demo", "--secure", "--robots", std::to_string(kRobots), "--services",
         "per-robot", "--duration", std::to_string(kDuration), "--no-dashboard", "--domain",
         std::to_string(kSecureDomain), "--db", run.db, "--answer-timeout-ms", "15000"},
        run.options);
    const auto code = demo.wait(std::chrono::seconds(kDuration + 40));
    return std::make_pair(code, demo.output());
  };
  // Fast DDS 2.9 can leave a pair of secure participants half-joined in a way neither
  // retry sees (endpoints known, no data: once in about 45 secure start-ups a robot's
  // events or scores never reached storage; under a loaded CI machine twice in a row;
  // docs/deploy.md, "DDS Security"). A run with a robot missing from the database is run
  // again, up to two more times; the test fails if the third run is missing one too.
  auto run = std::make_unique<DemoRun>("qualm-demo-secure");
  auto [code, out] = demo_run(*run);
  for (int again = 1; again <= 2 && code == 0; ++again) {
    bool every_robot = true;
    for (int r = 1; r <= kRobots; ++r)
      every_robot = every_robot && ended(run->db, r) >= 1 && scored(run->db, r) >= 1;
    if (every_robot) break;
    std::printf("a robot is missing from run %d's database; running once more\n%s\n", again,
                out.c_str());
    fs::remove_all(run->dir);
    run = std::make_unique<DemoRun>("qualm-demo-secure-" + std::to_string(again));
    std::tie(code, out) = demo_run(*run);
  }
  ASSERT_TRUE(code.has_value()) << "the demo did not end\n" << out;
  EXPECT_EQ(*code, 0) << out;
  EXPECT_NE(out.find("making DDS Security certificates"), std::string::npos) << out;
  EXPECT_NE(out.find("robots: 2 of 2 ran to the end"), std::string::npos) << out;
  EXPECT_TRUE(fs::exists(run->dir / "demo-security" / "policy@robot-1" / "permissions.p7s"));
  for (int r = 1; r <= kRobots; ++r) {
    EXPECT_GE(ended(run->db, r), 1) << robot_sql(r) << "\n" << out;
    EXPECT_GE(scored(run->db, r), 1) << robot_sql(r) << "\n" << out;
  }
  // The shipped calibration (alpha 0.1) alerts on a share of the default suites' episodes:
  // in 40 s runs of this demo both robots alerted about once an episode.
  EXPECT_GE(count(run->db, "SELECT count(*) FROM alerts"), 1) << out;
  EXPECT_NE(out.find("ALERT"), std::string::npos) << out;
  if (!HasFailure()) fs::remove_all(run->dir);
}

}  // namespace
}  // namespace qualm
