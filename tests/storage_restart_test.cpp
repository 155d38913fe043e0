// The storage service killed (SIGKILL, no flush) and restarted on the same database in
// the middle of a fleet run: two simulated robots, a policy service with a tiny model and
// the uncertainty service run in this process; qualm-storage runs as a child process so
// the kill is real. Afterwards every episode start/end and every alert is stored exactly
// once, every scored step is stored, and so is every stream sample (chunk, observation)
// published while the service was down: every writer keeps a transient-local history, so
// the restarted service catches up; what it could not get would be counted in
// ingest_counters.
#include "services/policy/policy_service.hpp"
#include "services/robot/robot_service.hpp"
#include "services/uncertainty/service.hpp"
#include "storage/query.hpp"
#include "tests/tiny_model.hpp"

#include <gtest/gtest.h>

#include <fcntl.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <map>
#include <mutex>
#include <set>
#include <thread>

namespace qualm {
namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;
using Clock = std::chrono::steady_clock;

constexpr int kRobots = 2, kEpisodesPerRobot = 3;

// 82 unless the harness gives another ($QUALM_TEST_DOMAIN), e.g. to run several copies
// side by side (scripts that repeat this test under load do).
int test_domain() {
  const char* env = std::getenv("QUALM_TEST_DOMAIN");
  return env && *env ? std::atoi(env) : 82;
}
const int kDomain = test_domain();

dds::ParticipantOptions options(const std::string& name) {
  dds::ParticipantOptions o;
  o.domain_id = kDomain;
  o.name = name;
  return o;
}

// If the test has not finished within `limit` (before ctest's own timeout kills it
// silently), prints every thread's backtrace (gdb, when installed) and aborts, so a hang
// can be found.
class HangWatchdog {
 public:
  explicit HangWatchdog(std::chrono::seconds limit)
      : thread_([this, limit] {
          std::unique_lock lock(mutex_);
          if (done_cv_.wait_for(lock, limit, [this] { return done_; })) return;
          std::fprintf(stderr, "StorageRestart: no progress after %lld s; every thread:\n",
                       static_cast<long long>(limit.count()));
          const std::string cmd = "gdb -p " + std::to_string(::getpid()) +
                                  " -batch -ex 'thread apply all bt' 1>&2 2>/dev/null";
          if (std::system(cmd.c_str()) != 0) std::fprintf(stderr, "(gdb not available)\n");
          std::abort();
        }) {}
  ~HangWatchdog() {
    {
      std::lock_guard lock(mutex_);
      done_ = true;
    }
    done_cv_.notify_all();
    thread_.join();
  }

 private:
  std::mutex mutex_;
  std::condition_variable done_cv_;
  bool done_ = false;
  std::thread thread_;
};

// qualm-storage as a child process, its output appended to `log`.
pid_t spawn_storage(const std::string& db, const std::string& log) {
  std::vector<std::string> args = {
      QUALM_STORAGE_BINARY, "--domain", std::to_string(kDomain), "--db", db,
      "--batch-ms",         "20",       "--log-level",           "warn"};
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(a.data());
  argv.push_back(nullptr);
  const pid_t pid = fork();
  if (pid == 0) {  // only async-signal-safe calls until exec: DDS threads exist in the parent
    const int fd = ::open(log.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0644);
    if (fd >= 0) {
      dup2(fd, 1);
      dup2(fd, 2);
    }
    execv(argv[0], argv.data());
    _exit(127);
  }
  return pid;
}

// Stops a child with `signal`; SIGKILL after `grace`. Returns its wait status.
int stop_child(pid_t pid, int signal, std::chrono::milliseconds grace) {
  kill(pid, signal);
  const auto deadline = Clock::now() + grace;
  int status = 0;
  while (waitpid(pid, &status, WNOHANG) != pid) {
    if (Clock::now() > deadline) {
      kill(pid, SIGKILL);
      waitpid(pid, &status, 0);
      return -1;
    }
    std::this_thread::sleep_for(10ms);
  }
  return status;
}

// A read-only look at the database while the storage service writes it (WAL).
std::int64_t count(const std::string& db, const std::string& sql) {
  auto reader = storage::EpisodeReader::open(db);
  if (!reader.ok()) return -1;
  auto st = reader.value()->database().prepare(sql);
  return st.step() ? st.int64(0) : -1;
}

// Polls `done` every 20 ms until it holds or `timeout` passes.
bool wait_for(const std::function<bool()>& done, std::chrono::milliseconds timeout) {
  const auto deadline = Clock::now() + timeout;
  while (!done()) {
    if (Clock::now() > deadline) return false;
    std::this_thread::sleep_for(20ms);
  }
  return true;
}

// Everything the fleet published on the topics storage records, seen from the side.
struct Observer {
  Observer()
      : participant(options("observer")),
        events(participant.make_reader<topics::EpisodeEvent>()),
        alerts(participant.make_reader<topics::FailureAlert>()),
        scores(participant.make_reader<topics::Uncertainty>()),
        outputs(participant.make_reader<topics::PolicyOutput>()),
        observations(participant.make_reader<topics::Observation>()) {}
  void poll() {
    for (const auto& e : events.take()) {
      (e.phase() == topics::EPISODE_START ? starts : ends).insert(e.episode_id());
    }
    for (const auto& a : alerts.take()) alert_keys.insert({a.episode_id(), a.method()});
    for (const auto& u : scores.take()) steps.insert({u.episode_id(), int(u.step())});
    for (const auto& o : outputs.take()) output_stamps.push_back(o.stamp_ns());
    for (const auto& o : observations.take()) observation_stamps.push_back(o.stamp_ns());
  }
  static std::int64_t published_between(const std::vector<std::uint64_t>& stamps,
                                        std::uint64_t from, std::uint64_t to) {
    std::int64_t n = 0;
    for (const auto s : stamps) n += s > from && s < to;
    return n;
  }

  dds::Participant participant;
  dds::Reader<topics::EpisodeEvent> events;
  dds::Reader<topics::FailureAlert> alerts;
  dds::Reader<topics::Uncertainty> scores;
  dds::Reader<topics::PolicyOutput> outputs;
  dds::Reader<topics::Observation> observations;
  std::set<std::string> starts, ends;
  std::set<std::pair<std::string, std::string>> alert_keys;
  std::set<std::pair<std::string, int>> steps;
  std::vector<std::uint64_t> output_stamps, observation_stamps;
};

// Deleting the robots' participants at the end once hung inside Fast DDS 2.9.1 (a
// writer's heartbeat looping over a change its deinit had released, eProsima/Fast-DDS#4076);
// dds::Participant now empties each writer's history before deleting it. Run copies side by
// side with QUALM_TEST_DOMAIN; the watchdog prints every thread's stack if one hangs.
TEST(StorageRestart, KilledMidRunAndRestartedLosesNoEventAlertStepOrStreamSample) {
  HangWatchdog watchdog(std::chrono::seconds(240));
  const fs::path dir =
      fs::temp_directory_path() / ("qualm-storage-restart-" + std::to_string(::getpid()));
  fs::remove_all(dir);
  fs::create_directories(dir);
  const std::string db = (dir / "fleet.db").string();
  const std::string log = (dir / "storage.log").string();
  const auto weights = testing::tiny_model(11);
  const char* src = std::getenv("QUALM_SOURCE_DIR");
  sim::SceneLibrary library(std::string(src ? src : ".") + "/scenes");

  pid_t storage_pid = spawn_storage(db, log);
  ASSERT_GT(storage_pid, 0);
  ASSERT_TRUE(wait_for([&] { return count(db, "SELECT count(*) FROM episodes") >= 0; }, 20s))
      << "the first storage service did not open " << db << "; see " << log;

  Observer observer;
  dds::Participant p_unc(options("uncertainty"));
  uncertainty::ServiceConfig uc;
  uc.tracker.perturbation_threshold = 0.0;  // any disagreement alerts, at the first query
  uncertainty::UncertaintyService unc(p_unc, uc);
  std::thread unc_thread([&] { unc.run(); });
  dds::Participant p_policy(options("policy"));
  policy::PolicyConfig pc;
  pc.model_id = "tiny";
  pc.defaults.query.K = 3;
  policy::PolicyService pol(p_policy, weights, pc);
  std::thread policy_thread([&] { pol.run(); });

  std::vector<std::unique_ptr<dds::Participant>> robot_participants;
  for (int r = 0; r < kRobots; ++r) {
    robot_participants.push_back(
        std::make_unique<dds::Participant>(options("robot-" + std::to_string(r + 1))));
  }
  std::vector<std::vector<robot::EpisodeSummary>> done(kRobots);
  std::vector<std::thread> robots;
  for (int r = 0; r < kRobots; ++r) {
    robots.emplace_back([&, r] {
      robot::RobotConfig rc;
      rc.robot_id = "robot-" + std::to_string(r + 1);
      rc.answer_timeout = 30s;  // a loaded CI machine must not abort an episode
      rc.schedule = robot::make_schedule(library, {"spatial"}, kEpisodesPerRobot, 500 + 10 * r);
      robot::RobotService robot(*robot_participants[r], library, rc);
      done[r] = robot.run();
    });
  }

  // Kill the first service once it has committed an ended episode, mid-run.
  const bool committed = wait_for(
      [&] {
        observer.poll();
        return count(db, "SELECT count(*) FROM episodes WHERE outcome != 'running'") >= 1;
      },
      25s);
  observer.poll();
  const std::size_t ends_at_kill = observer.ends.size();
  // No ASSERT until the threads are joined: leaving with joinable threads would abort.
  const int kill_status = stop_child(storage_pid, SIGKILL, 5s);
  const std::uint64_t killed_ns = dds::now_ns();

  // While it is down, the fleet goes on: wait for an episode to end and a few queries.
  const std::size_t steps_at_kill = observer.steps.size();
  const bool progressed = wait_for(
      [&] {
        observer.poll();
        return observer.ends.size() > ends_at_kill && observer.steps.size() >= steps_at_kill + 8;
      },
      25s);
  const std::uint64_t restart_ns = dds::now_ns();
  storage_pid = spawn_storage(db, log);

  for (auto& t : robots) t.join();
  const std::size_t expected_episodes = std::size_t(kRobots * kEpisodesPerRobot);
  // Wait until the restarted service has stored everything the fleet published. The
  // robots' participants stay alive meanwhile: transient-local history lives in the
  // writer, so a robot that exits before storage is back takes its undelivered events
  // with it (its exit waits 2 s for acknowledgments, which the killed service's reader,
  // still matched until its lease expires, never gives).
  const bool caught_up = wait_for(
      [&] {
        observer.poll();
        return observer.ends.size() == expected_episodes &&
               count(db, "SELECT count(*) FROM episodes WHERE outcome != 'running'") ==
                   std::int64_t(expected_episodes) &&
               count(db, "SELECT count(*) FROM alerts") ==
                   std::int64_t(observer.alert_keys.size()) &&
               count(db, "SELECT count(*) FROM steps") == std::int64_t(observer.steps.size());
      },
      25s);
  robot_participants.clear();
  pol.stop();
  unc.stop();
  policy_thread.join();
  unc_thread.join();
  const int stop_status = storage_pid > 0 ? stop_child(storage_pid, SIGINT, 15s) : -1;
  observer.poll();

  ASSERT_TRUE(WIFSIGNALED(kill_status) && WTERMSIG(kill_status) == SIGKILL)
      << "the first storage service was not killed (status " << kill_status << "); see " << log;
  ASSERT_GT(storage_pid, 0) << "cannot fork the second storage service";
  ASSERT_TRUE(committed) << "no ended episode reached the database before the kill; see " << log;
  ASSERT_LT(ends_at_kill, expected_episodes) << "the run ended before the kill: not mid-run";
  ASSERT_TRUE(progressed) << "the fleet did not go on while storage was down";
  EXPECT_TRUE(caught_up) << "the restarted storage service did not catch up; see " << log;
  EXPECT_TRUE(WIFEXITED(stop_status) && WEXITSTATUS(stop_status) == 0)
      << "the restarted storage service did not stop cleanly; see " << log;

  // Every episode once, with the outcome its robot reported.
  auto reader = storage::EpisodeReader::open(db);
  ASSERT_TRUE(reader.ok()) << reader.status().message();
  storage::EpisodeFilter all;
  all.limit = 100;
  const auto rows = reader.value()->episodes(all).value();
  std::map<std::string, storage::EpisodeRow> stored;
  for (const auto& row : rows) stored[row.episode_id] = row;
  ASSERT_EQ(rows.size(), expected_episodes);
  ASSERT_EQ(stored.size(), expected_episodes);
  for (const auto& list : done) {
    ASSERT_EQ(list.size(), std::size_t(kEpisodesPerRobot));
    for (const auto& e : list) {
      ASSERT_EQ(stored.count(e.episode_id), 1u) << e.episode_id;
      const auto& row = stored[e.episode_id];
      EXPECT_NE(e.outcome, topics::OUTCOME_ABORTED) << e.reason;
      EXPECT_EQ(row.outcome, dds::outcome_name(e.outcome)) << e.episode_id;
      EXPECT_EQ(row.length, e.length) << e.episode_id;
      EXPECT_NE(row.started_ns, 0u) << e.episode_id << ": start event lost";
      EXPECT_NE(row.ended_ns, 0u) << e.episode_id << ": end event lost";
      EXPECT_EQ(row.suite, "spatial") << e.episode_id;
      // Every scored query is stored (recovered from the transient-local history).
      EXPECT_EQ(row.missing_queries, 0) << e.episode_id;
      EXPECT_EQ(row.queries, (row.length + 3) / 4) << e.episode_id;
    }
  }

  // Every alert the uncertainty service published, once (one per episode and method).
  std::set<std::pair<std::string, std::string>> stored_alerts;
  {
    auto st = reader.value()->database().prepare("SELECT episode_id, method FROM alerts");
    while (st.step()) stored_alerts.insert({st.text(0), st.text(1)});
  }
  EXPECT_EQ(stored_alerts, observer.alert_keys);
  EXPECT_EQ(observer.alert_keys.size(), expected_episodes);  // threshold 0: every episode
  EXPECT_EQ(count(db, "SELECT count(*) FROM steps"), std::int64_t(observer.steps.size()));

  // Stream samples come back from the writers' transient-local history (512 per robot,
  // far more than this outage's queries), so none is missing; the counters equal the
  // per-episode columns and the rows that really lack them.
  std::map<std::string, std::int64_t> counters;
  for (const auto& [name, value] : reader.value()->stats().value().counters) counters[name] = value;
  const auto lacking_chunks =
      count(db,
            "SELECT count(*) FROM steps s WHERE NOT EXISTS (SELECT 1 FROM chunks c "
            "WHERE c.episode_id = s.episode_id AND c.step = s.step)");
  const auto lacking_observations =
      count(db,
            "SELECT count(*) FROM steps s WHERE NOT EXISTS (SELECT 1 FROM observations o "
            "WHERE o.episode_id = s.episode_id AND o.step = s.step)");
  EXPECT_EQ(counters["missing_chunks"], lacking_chunks);
  EXPECT_EQ(counters["missing_observations"], lacking_observations);
  EXPECT_EQ(count(db, "SELECT sum(missing_chunks) FROM episodes"), lacking_chunks);
  EXPECT_EQ(count(db, "SELECT sum(missing_observations) FROM episodes"), lacking_observations);
  const auto outputs_while_down =
      Observer::published_between(observer.output_stamps, killed_ns, restart_ns);
  const auto observations_while_down =
      Observer::published_between(observer.observation_stamps, killed_ns, restart_ns);
  // The observer reads the stream topics keep-last 8 like any subscriber, so on a loaded
  // machine it may see few of the outage's samples; it only shows the outage had some.
  std::fprintf(stderr, "published while storage was down: %lld outputs, %lld observations\n",
               static_cast<long long>(outputs_while_down),
               static_cast<long long>(observations_while_down));
  EXPECT_EQ(lacking_chunks, 0);
  EXPECT_EQ(lacking_observations, 0);
  fs::remove_all(dir);
}

}  // namespace
}  // namespace qualm
