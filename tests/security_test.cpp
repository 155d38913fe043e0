// DDS Security as Qualm configures it (scripts/make-certs, dds::ParticipantOptions): a
// participant without Qualm's certificates, or with certificates of another identity CA,
// matches no endpoint of a secure fleet and exchanges no sample with it either way; and
// a robot's identity can publish neither another robot's samples nor a topic it does not
// own; a peer that exchanged no endpoint is reported stalled (the watch that restarts a
// service then). Domains 122 and 123.
#include "install/paths.hpp"
#include "services/common/dds.hpp"
#include "tests/topic_samples.hpp"

#include <gtest/gtest.h>

#include <unistd.h>

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <functional>
#include <memory>
#include <set>
#include <string>
#include <thread>
#include <vector>

namespace qualm {
namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;

// Two make-certs directories for robot-1 and robot-2: the fleet's, and a rogue one whose
// CAs nobody in the fleet trusts (same names, same permissions, other keys).
class Security : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    root_ = fs::temp_directory_path() / ("qualm-security-" + std::to_string(::getpid()));
    fs::remove_all(root_);
    for (const char* name : {"fleet", "rogue"}) {
      const std::string command = "bash '" + install::make_certs_script() + "' '" +
                                  (root_ / name).string() +
                                  "' --robots robot-1,robot-2 --days 2 > /dev/null";
      ASSERT_EQ(std::system(command.c_str()), 0) << command;
    }
  }
  static void TearDownTestSuite() { fs::remove_all(root_); }

  static dds::ParticipantOptions secure(int domain, const std::string& identity,
                                        std::set<std::string> robots,
                                        const std::string& dir = "fleet") {
    dds::ParticipantOptions options;
    options.domain_id = domain;
    options.name = "test-" + identity;
    options.security_dir = (root_ / dir).string();
    options.identity = identity;
    options.robots = std::move(robots);
    return options;
  }
  static dds::ParticipantOptions plain(int domain) {
    dds::ParticipantOptions options;
    options.domain_id = domain;
    options.name = "test-plain";
    return options;
  }

  static fs::path root_;
};
fs::path Security::root_;

template <typename Endpoint>
bool eventually(const Endpoint& endpoint, int (Endpoint::*count)() const, int at_least) {
  for (int i = 0; i < 1000 && (endpoint.*count)() < at_least; ++i)
    std::this_thread::sleep_for(10ms);
  return (endpoint.*count)() >= at_least;
}

// A secure robot and its policy for robot-1 while the robot writes its events; beside them
// an outsider that listens, then (alone, so that the two outsiders, who may trust each
// other, do not count each other's samples) one that writes robot-1's events too. Nothing
// crosses between an outsider and the fleet.
void expect_no_exchange_with(const dds::ParticipantOptions& listener_options,
                             const dds::ParticipantOptions& writer_options,
                             const dds::ParticipantOptions& robot_options,
                             const dds::ParticipantOptions& policy_options) {
  dds::Participant robot(robot_options);
  dds::Participant policy(policy_options);
  auto events = robot.make_writer<topics::EpisodeEvent>();
  auto received = policy.make_reader<topics::EpisodeEvent>();
  // The fleet's own pair authenticates and matches: the outsiders are refused, not ignored
  // because nothing works.
  ASSERT_TRUE(eventually(events, &dds::Writer<topics::EpisodeEvent>::matched_readers, 1));
  ASSERT_TRUE(eventually(received, &dds::Reader<topics::EpisodeEvent>::matched_writers, 1));

  int written = 0, fleet_taken = 0, injected = 0;
  const auto run_for = [&](std::chrono::milliseconds how_long, const std::function<void()>& also) {
    const auto until = std::chrono::steady_clock::now() + how_long;
    while (std::chrono::steady_clock::now() < until) {
      events.write(test::episode_event("robot-1", "fleet-" + std::to_string(written++)));
      also();
      for (const auto& e : received.take()) {
        if (e.episode_id().rfind("injected-", 0) == 0) ++injected;
        ++fleet_taken;
      }
      std::this_thread::sleep_for(50ms);
    }
  };
  {
    dds::Participant outsider(listener_options);
    auto eavesdropper = outsider.make_reader<topics::EpisodeEvent>();
    int eavesdropped = 0;
    run_for(3s, [&] { eavesdropped += int(eavesdropper.take().size()); });
    EXPECT_EQ(eavesdropped, 0);
    EXPECT_EQ(eavesdropper.matched_writers(), 0);
  }
  {
    dds::Participant outsider(writer_options);
    auto injector = outsider.make_writer<topics::EpisodeEvent>();
    int sent = 0;
    run_for(3s, [&] {
      injector.write(test::episode_event("robot-1", "injected-" + std::to_string(sent++)));
    });
    EXPECT_EQ(injector.matched_readers(), 0);
  }
  EXPECT_GT(fleet_taken, 0);
  EXPECT_EQ(injected, 0);
  EXPECT_EQ(events.matched_readers(), 1);    // the policy only
  EXPECT_EQ(received.matched_writers(), 1);  // the robot only
}

TEST_F(Security, AParticipantWithoutCertificatesNeitherReadsNorInjects) {
  constexpr int kDomain = 122;
  expect_no_exchange_with(plain(kDomain), plain(kDomain),
                          secure(kDomain, "robot@robot-1", {"robot-1"}),
                          secure(kDomain, "policy@robot-1", {"robot-1"}));
}

TEST_F(Security, AnIdentityOfAnotherCaNeitherReadsNorInjects) {
  constexpr int kDomain = 123;
  // The rogue directory's observer would read everything, and its robot-1 write robot-1's
  // events, were their CA trusted.
  expect_no_exchange_with(secure(kDomain, "observer", {}, "rogue"),
                          secure(kDomain, "robot@robot-1", {"robot-1"}, "rogue"),
                          secure(kDomain, "robot@robot-1", {"robot-1"}),
                          secure(kDomain, "policy@robot-1", {"robot-1"}));
}

TEST_F(Security, ARobotIdentityPublishesOnlyItsOwnTopicsForItsOwnRobot) {
  constexpr int kDomain = 123;
  {
    // robot-1's certificate claiming robot-2's partition: its permissions grant robot-1 only.
    dds::Participant impostor(secure(kDomain, "robot@robot-1", {"robot-2"}));
    EXPECT_THROW(impostor.make_writer<topics::Observation>(), std::runtime_error);
    EXPECT_THROW(impostor.make_writer<topics::EpisodeEvent>(), std::runtime_error);
    EXPECT_THROW(impostor.make_reader<topics::PolicyOutput>(), std::runtime_error);
  }
  dds::Participant robot(secure(kDomain, "robot@robot-1", {"robot-1"}));
  EXPECT_NO_THROW(robot.make_writer<topics::Observation>());
  EXPECT_NO_THROW(robot.make_writer<topics::EpisodeEvent>());
  // A robot does not answer for its policy nor score itself.
  EXPECT_THROW(robot.make_writer<topics::PolicyOutput>(), std::runtime_error);
  EXPECT_THROW(robot.make_writer<topics::FailureAlert>(), std::runtime_error);
  // Storage only subscribes (and says it is up).
  dds::Participant storage(secure(kDomain, "storage", {}));
  EXPECT_NO_THROW(storage.make_reader<topics::Observation>());
  EXPECT_NO_THROW(storage.make_writer<topics::ServiceStatus>());
  EXPECT_THROW(storage.make_writer<topics::EpisodeEvent>(), std::runtime_error);
}

TEST_F(Security, APeerThatExchangedNoEndpointIsReportedStalled) {
  constexpr int kDomain = 122;
  // What a half-joined peer looks like from here: authenticated, no endpoint known. An
  // observer with no reader yet stands in for it.
  dds::Participant service(secure(kDomain, "storage", {}));
  auto statuses = service.make_reader<topics::ServiceStatus>();
  auto peer = std::make_unique<dds::Participant>(secure(kDomain, "observer", {}));
  std::vector<std::string> stalled;
  for (int i = 0; i < 500 && stalled.empty(); ++i) {
    std::this_thread::sleep_for(20ms);
    stalled = service.stalled_peers(1s);
  }
  ASSERT_EQ(stalled.size(), 1u);
  EXPECT_TRUE(service.stalled_peers(3600s).empty());  // not for that long
  // Once the peer has an endpoint, it is joined.
  auto peer_reader = peer->make_reader<topics::ServiceStatus>();
  for (int i = 0; i < 500 && !service.stalled_peers(1s).empty(); ++i)
    std::this_thread::sleep_for(20ms);
  EXPECT_TRUE(service.stalled_peers(1s).empty());
  // Outsiders (without certificates, or of another CA) are refused, not stalled: were
  // they counted, anyone on the network could make the fleet's services restart.
  dds::Participant outsider(plain(kDomain));
  auto outsider_reader = outsider.make_reader<topics::ServiceStatus>();
  dds::Participant rogue(secure(kDomain, "observer", {}, "rogue"));
  auto rogue_reader = rogue.make_reader<topics::ServiceStatus>();
  std::this_thread::sleep_for(3s);
  EXPECT_TRUE(service.stalled_peers(1s).empty());
  EXPECT_FALSE(outsider.secure());
}

TEST_F(Security, AMissingFileIsNamed) {
  auto options = secure(122, "policy@robot-9", {"robot-9"});
  try {
    dds::Participant participant(options);
    FAIL() << "a participant without its certificate was created";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("policy@robot-9/cert.pem"), std::string::npos) << e.what();
  }
}

}  // namespace
}  // namespace qualm
