// The robot service's start-up: which ServiceStatus says a service serves a robot; a
// robot started before its services waits for their ServiceStatus, so its first episode
// is answered and scored at every query; a robot facing a policy that publishes no
// ServiceStatus (not Qualm's) goes on after --wait-services. Each DDS test on its own
// domain, everything in this process.
#include "services/policy/policy_service.hpp"
#include "services/robot/robot_service.hpp"
#include "services/uncertainty/service.hpp"
#include "tests/tiny_model.hpp"

#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cstdlib>
#include <set>
#include <thread>

namespace qualm {
namespace {

using namespace std::chrono_literals;
using Clock = std::chrono::steady_clock;

dds::ParticipantOptions options(int domain, const std::string& name) {
  dds::ParticipantOptions o;
  o.domain_id = domain;
  o.name = name;
  return o;
}

sim::SceneLibrary scenes() {
  const char* src = std::getenv("QUALM_SOURCE_DIR");
  return sim::SceneLibrary(std::string(src ? src : ".") + "/scenes");
}

topics::ServiceStatus status(const std::string& id, std::vector<std::string> robots) {
  topics::ServiceStatus s;
  s.service_id(id);
  s.robots(robots);
  return s;
}

TEST(RobotReadiness, AStatusServesTheRobotsItNamesOrEveryRobotWhenItNamesNone) {
  EXPECT_TRUE(robot::serves(status("policy/robot-1", {"robot-1"}), "robot-1"));
  EXPECT_FALSE(robot::serves(status("policy/robot-1", {"robot-1"}), "robot-2"));
  EXPECT_TRUE(robot::serves(status("policy/a,b", {"robot-2", "robot-3"}), "robot-3"));
  // An empty list is the whole service: every robot, unless the id names its robots.
  EXPECT_TRUE(robot::serves(status("uncertainty", {}), "robot-7"));
  EXPECT_TRUE(robot::serves(status("uncertainty/robot-1", {}), "robot-1"));
  EXPECT_FALSE(robot::serves(status("uncertainty/robot-1", {}), "robot-2"));
  EXPECT_TRUE(robot::serves(status("policy/robot-1,robot-2", {}), "robot-2"));
  EXPECT_TRUE(robot::is_policy_service("policy/robot-1"));
  EXPECT_TRUE(robot::is_uncertainty_service("uncertainty"));
  EXPECT_FALSE(robot::is_policy_service("uncertainty/robot-1"));
  EXPECT_FALSE(robot::is_uncertainty_service("storage"));
}

TEST(RobotReadiness, ARobotStartedBeforeItsServicesWaitsAndItsFirstEpisodeIsScoredAtEveryQuery) {
  constexpr int kDomain = 91;
  const auto weights = testing::tiny_model(11);
  const auto library = scenes();

  dds::Participant p_observer(options(kDomain, "observer"));
  auto scores = p_observer.make_reader<topics::Uncertainty>();

  dds::Participant p_robot(options(kDomain, "robot-1"));
  robot::RobotConfig rc;
  rc.robot_id = "robot-1";
  rc.answer_timeout = 30s;  // a loaded CI machine must not abort an episode
  rc.wait_services = 30s;
  rc.schedule = robot::make_schedule(library, {"spatial"}, 1, 700);
  robot::RobotService robot(p_robot, library, rc);
  std::vector<robot::EpisodeSummary> done;
  const auto robot_started = Clock::now();
  std::thread robot_thread([&] { done = robot.run(); });

  // The policy comes up two seconds later, the uncertainty service two more seconds
  // after it: a robot that started on the policy alone would go unscored meanwhile.
  std::this_thread::sleep_for(2s);
  dds::Participant p_policy(options(kDomain, "policy"));
  policy::PolicyConfig pc;
  pc.model_id = "tiny";
  pc.defaults.query.K = 3;
  pc.robots = {"robot-1"};
  policy::PolicyService pol(p_policy, weights, pc);
  EXPECT_EQ(pol.service_id(), "policy/robot-1");
  std::thread policy_thread([&] { pol.run(); });
  std::this_thread::sleep_for(2s);
  const auto services_started = Clock::now();
  dds::Participant p_unc(options(kDomain, "uncertainty/robot-1"));
  uncertainty::ServiceConfig uc;
  uc.service_id = "uncertainty/robot-1";
  uc.robots = {"robot-1"};
  uncertainty::UncertaintyService unc(p_unc, uc);
  std::thread unc_thread([&] { unc.run(); });

  robot_thread.join();
  // Every query of the episode comes back scored (Uncertainty is transient-local).
  std::set<int> scored;
  const auto deadline = Clock::now() + 15s;
  const int expected = done.empty() ? 0 : (done[0].length + 3) / 4;
  while (int(scored.size()) < expected && Clock::now() < deadline) {
    for (const auto& u : scores.take()) {
      if (u.episode_id() == done[0].episode_id) scored.insert(int(u.step()));
    }
    std::this_thread::sleep_for(20ms);
  }
  pol.stop();
  unc.stop();
  policy_thread.join();
  unc_thread.join();

  ASSERT_EQ(done.size(), 1u);
  EXPECT_NE(done[0].outcome, topics::OUTCOME_ABORTED) << done[0].reason;
  EXPECT_GT(done[0].length, 0);
  EXPECT_EQ(int(scored.size()), expected) << "of the first episode's " << expected
                                          << " queries only " << scored.size() << " were scored";
  EXPECT_GE(services_started - robot_started, 4s);
}

TEST(RobotReadiness, APolicyWithoutServiceStatusIsUsedAfterTheWait) {
  constexpr int kDomain = 93;
  const auto library = scenes();

  // A bare policy, not Qualm's: answers every observation with a zero chunk, no status.
  dds::Participant p_bare(options(kDomain, "bare-policy"));
  auto observations = p_bare.make_reader<topics::Observation>();
  auto events = p_bare.make_reader<topics::EpisodeEvent>();
  auto answers = p_bare.make_writer<topics::PolicyOutput>();
  std::atomic<bool> stop{false};
  std::thread bare([&] {
    while (!stop) {
      (void)events.take();
      for (const auto& o : observations.take()) {
        topics::PolicyOutput out;
        out.robot_id(o.robot_id());
        out.version(topics::TOPIC_VERSION);
        out.episode_id(o.episode_id());
        out.step(o.step());
        out.horizon(8);
        out.action_dim(7);
        out.nominal(std::vector<float>(8 * 7, 0.0f));
        answers.write(out);
      }
      std::this_thread::sleep_for(2ms);
    }
  });

  dds::Participant p_robot(options(kDomain, "robot-1"));
  robot::RobotConfig rc;
  rc.robot_id = "robot-1";
  rc.answer_timeout = 30s;
  rc.wait_services = 1500ms;
  rc.schedule = robot::make_schedule(library, {"spatial"}, 1, 710);
  robot::RobotService robot(p_robot, library, rc);
  const auto t0 = Clock::now();
  const auto done = robot.run();
  const auto took = Clock::now() - t0;
  stop = true;
  bare.join();

  ASSERT_EQ(done.size(), 1u);
  EXPECT_NE(done[0].outcome, topics::OUTCOME_ABORTED) << done[0].reason;
  EXPECT_GE(took, 1500ms) << "the robot did not wait for the statuses";
}

}  // namespace
}  // namespace qualm
