// Integration tests over Fast DDS: the uncertainty service in a thread with its own
// participant, a test participant playing two robots' policy services. Each test runs
// on its own domain id.
#include "services/common/dds.hpp"
#include "services/common/dispatcher.hpp"
#include "services/common/robot_filter.hpp"
#include "services/common/service_flags.hpp"
#include "services/uncertainty/service.hpp"
#include "tests/child_process.hpp"
#include "tests/topic_samples.hpp"
#include "uq/calibration.hpp"
#include "uq/uncertainty.hpp"

#include <gtest/gtest.h>

#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/publisher/qos/DataWriterQos.hpp>
#include <fastdds/dds/subscriber/DataReaderListener.hpp>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <map>
#include <random>
#include <thread>

namespace qualm {
namespace {

using namespace std::chrono_literals;
constexpr int H = 8, D = 7, K = 5;

dds::Participant make_participant(int domain, const std::string& name) {
  dds::ParticipantOptions options;
  options.domain_id = domain;
  options.name = name;
  return dds::Participant(options);
}

// Chunks whose spread grows with `scale`, so the episode has a rising score.
topics::PolicyOutput make_output(const std::string& robot, const std::string& episode,
                                 std::uint32_t step, float scale, std::mt19937_64& rng) {
  return test::policy_output(robot, episode, step, K, {0.1f, scale, 0.5f * scale}, rng);
}

template <typename T>
bool wait_matched(const dds::Writer<T>& writer, int count = 1) {
  for (int i = 0; i < 500 && writer.matched_readers() < count; ++i)
    std::this_thread::sleep_for(10ms);
  return writer.matched_readers() >= count;
}

template <typename T>
bool wait_matched(const dds::Reader<T>& reader, int count = 1) {
  for (int i = 0; i < 500 && reader.matched_writers() < count; ++i)
    std::this_thread::sleep_for(10ms);
  return reader.matched_writers() >= count;
}

// Collects samples of T until `done(all)` or the deadline.
template <typename T>
std::vector<T> collect(dds::Reader<T>& reader,
                       const std::function<bool(const std::vector<T>&)>& done,
                       std::chrono::milliseconds deadline = 10s) {
  std::vector<T> all;
  const auto end = std::chrono::steady_clock::now() + deadline;
  while (!done(all) && std::chrono::steady_clock::now() < end) {
    for (auto& s : reader.take()) all.push_back(std::move(s));
    std::this_thread::sleep_for(2ms);
  }
  return all;
}

// Runs an UncertaintyService on its own participant and thread for the test's lifetime.
class ServiceFixture {
 public:
  ServiceFixture(int domain, uncertainty::ServiceConfig config)
      : participant_(make_participant(domain, "uncertainty-under-test")),
        service_(participant_, std::move(config)),
        thread_([this] { service_.run(); }) {}
  ~ServiceFixture() {
    service_.stop();
    thread_.join();
  }

 private:
  dds::Participant participant_;
  uncertainty::UncertaintyService service_;
  std::thread thread_;
};

struct Peer {
  explicit Peer(int domain)
      : participant(make_participant(domain, "test-robots")),
        events(participant.make_writer<topics::EpisodeEvent>()),
        outputs(participant.make_writer<topics::PolicyOutput>()),
        uncertainty(participant.make_reader<topics::Uncertainty>()),
        alerts(participant.make_reader<topics::FailureAlert>()),
        status(participant.make_reader<topics::ServiceStatus>()) {}
  bool ready() {
    return wait_matched(events) && wait_matched(outputs) && wait_matched(uncertainty) &&
           wait_matched(alerts);
  }
  dds::Participant participant;
  dds::Writer<topics::EpisodeEvent> events;
  dds::Writer<topics::PolicyOutput> outputs;
  dds::Reader<topics::Uncertainty> uncertainty;
  dds::Reader<topics::FailureAlert> alerts;
  dds::Reader<topics::ServiceStatus> status;
};

TEST(UncertaintyServiceDds, TwoRobotsScoresEqualBatchAndAlertAtRightStep) {
  constexpr int kDomain = 71;
  constexpr double kThreshold = 0.05;
  uncertainty::ServiceConfig config;
  config.tracker.perturbation_threshold = kThreshold;
  ServiceFixture service(kDomain, config);
  Peer peer(kDomain);
  ASSERT_TRUE(peer.ready());

  const std::vector<std::string> robots = {"robot-a", "robot-b"};
  std::map<std::string, std::vector<topics::PolicyOutput>> sent;
  for (const auto& r : robots)
    ASSERT_TRUE(peer.events.write(test::episode_event(r, r + "-ep1", topics::EPISODE_START, 300)));
  std::mt19937_64 rng(99);
  const int queries = 20;
  std::vector<topics::Uncertainty> received;
  for (int q = 0; q < queries; ++q) {
    for (std::size_t r = 0; r < robots.size(); ++r) {
      // robot-a's spread rises over the episode; robot-b stays calm.
      const float scale = r == 0 ? 0.02f * float(q + 1) : 0.01f;
      auto o = make_output(robots[r], robots[r] + "-ep1", std::uint32_t(4 * q), scale, rng);
      ASSERT_TRUE(peer.outputs.write(o));
      sent[robots[r]].push_back(std::move(o));
    }
    // Lock-step, as robots are: the next query after this one's scores. A burst would
    // overrun the stream topics' keep-last history on a loaded machine.
    for (auto& u : collect<topics::Uncertainty>(peer.uncertainty, [&](const auto& got) {
           return received.size() + got.size() >= 2u * (q + 1);
         })) {
      received.push_back(std::move(u));
    }
  }
  ASSERT_EQ(received.size(), 2u * queries);

  // Batch results from qualm::uq on what was sent.
  for (const auto& r : robots) {
    std::vector<double> u_pert, u_samp;
    for (const auto& o : sent[r]) {
      u_pert.push_back(uq::chunk_disagreement(o.perturbed(), {K, H, D}));
      u_samp.push_back(uq::chunk_disagreement(o.sampled(), {K, H, D}));
    }
    const auto w_pert = uq::windowed_scores(u_pert, 5);
    const auto w_samp = uq::windowed_scores(u_samp, 5);
    int q = 0;
    for (const auto& u : received) {
      if (u.robot_id() != r) continue;
      ASSERT_LT(q, queries);
      EXPECT_EQ(u.step(), std::uint32_t(4 * q));
      EXPECT_EQ(u.query(), std::uint32_t(q));
      EXPECT_NEAR(u.perturbation().chunk(), u_pert[q], 1e-9);
      EXPECT_NEAR(u.perturbation().window(), w_pert[q], 1e-9);
      EXPECT_NEAR(u.sampling().window(), w_samp[q], 1e-9);
      EXPECT_NEAR(u.perturbation().running_max(), uq::episode_score(std::span(w_pert).first(q + 1)),
                  1e-9);
      EXPECT_TRUE(std::isinf(u.sampling().threshold()));
      ++q;
    }
    EXPECT_EQ(q, queries);
  }

  // The alert: robot-a only, at the first query whose window exceeds the threshold.
  std::vector<double> u_a;
  for (const auto& o : sent["robot-a"])
    u_a.push_back(uq::chunk_disagreement(o.perturbed(), {K, H, D}));
  const auto w_a = uq::windowed_scores(u_a, 5);
  int first = -1;
  for (int q = 0; q < queries && first < 0; ++q) {
    if (w_a[q] > kThreshold) first = q;
  }
  ASSERT_GE(first, 0) << "test data never crosses the threshold";
  auto alerts =
      collect<topics::FailureAlert>(peer.alerts, [](const auto& a) { return !a.empty(); });
  std::this_thread::sleep_for(100ms);
  for (auto& a : peer.alerts.take()) alerts.push_back(a);
  ASSERT_EQ(alerts.size(), 1u);
  EXPECT_EQ(alerts[0].robot_id(), "robot-a");
  EXPECT_EQ(alerts[0].method(), "perturbation");
  EXPECT_EQ(alerts[0].step(), std::uint32_t(4 * first));
  EXPECT_NEAR(alerts[0].score(), w_a[first], 1e-9);
  EXPECT_DOUBLE_EQ(alerts[0].threshold(), kThreshold);
}

// A version 2 calibration for the test outputs' settings (model "test", K = 5, sigma =
// 0.25, T_w = 5; consistency at T_w 1): references from 1e-9 to 1e-3.1, below the test's
// scores once they rise, and the Bonferroni fused threshold.
uq::Calibration fused_test_calibration(bool with_references) {
  uq::Calibration c;
  c.model_id = "test";
  c.fusion = uq::FusionRule::bonferroni;
  std::vector<double> reference;
  for (int i = 0; i < 60; ++i) reference.push_back(std::pow(10.0, -9.0 + 0.1 * i));
  c.thresholds = {{"perturbation", K, 0.25, 5, 0.1, 0.05, 60}};
  if (with_references) {
    c.thresholds.push_back({"fused", K, 0.25, 5, 0.1, -std::log(0.1), 60});
    c.references = {{"perturbation", K, 0.25, 5, reference},
                    {"sampling", K, 0.0, 5, reference},
                    {"consistency", 0, 0.0, 1, reference}};
  }
  return c;
}

// The deployed default: alerts from the fused detector only, consistency from the sent
// nominal chunks; a version 1 calibration falls back to perturbation, said in the status.
TEST(UncertaintyServiceDds, FusedAlertsByDefaultAndAVersion1CalibrationFallsBack) {
  for (const bool v2 : {true, false}) {
    SCOPED_TRACE(v2 ? "version 2" : "version 1");
    const int domain = v2 ? 211 : 212;
    uncertainty::ServiceConfig config;
    config.tracker.calibration = fused_test_calibration(v2);
    config.status_period = 100ms;
    ServiceFixture service(domain, config);
    Peer peer(domain);
    ASSERT_TRUE(peer.ready());
    ASSERT_TRUE(
        peer.events.write(test::episode_event("robot-a", "ep", topics::EPISODE_START, 300)));
    std::mt19937_64 rng(7);
    std::normal_distribution<float> noise(0.f, 0.1f);
    std::vector<topics::PolicyOutput> sent;
    std::vector<topics::Uncertainty> received;
    constexpr int kQueries = 12;
    for (int q = 0; q < kQueries; ++q) {
      auto o = make_output("robot-a", "ep", std::uint32_t(4 * q), 0.03f * float(q + 1), rng);
      for (auto& x : o.nominal()) x = noise(rng);  // consecutive plans disagree
      ASSERT_TRUE(peer.outputs.write(o));
      sent.push_back(o);
      for (auto& u : collect<topics::Uncertainty>(peer.uncertainty, [&](const auto& got) {
             return received.size() + got.size() >= std::size_t(q + 1);
           })) {
        received.push_back(std::move(u));
      }
    }
    ASSERT_EQ(received.size(), std::size_t(kQueries));
    bool perturbation_crossed = false;
    for (int q = 0; q < kQueries; ++q) {
      const auto& c = received[q].consistency();
      ASSERT_TRUE(c.valid());
      // The same uq function on the same floats (the topic carries them bit for bit).
      EXPECT_EQ(c.chunk(), q == 0 ? 0.0
                                  : uq::overlap_disagreement(sent[q - 1].nominal(),
                                                             sent[q].nominal(), 4, H, D));
      EXPECT_EQ(received[q].fused().valid(), v2);
      perturbation_crossed = perturbation_crossed || received[q].perturbation().alert();
    }
    ASSERT_TRUE(perturbation_crossed) << "test data never crosses the perturbation threshold";
    if (v2) ASSERT_TRUE(received.back().fused().alert()) << "nor the fused one";
    auto alerts =
        collect<topics::FailureAlert>(peer.alerts, [](const auto& a) { return !a.empty(); });
    std::this_thread::sleep_for(100ms);
    for (auto& a : peer.alerts.take()) alerts.push_back(a);
    ASSERT_EQ(alerts.size(), 1u);
    EXPECT_EQ(alerts[0].method(), v2 ? "fused" : "perturbation");
    // The status says why a version 1 file alerts on perturbation.
    topics::ServiceStatus last;
    collect<topics::ServiceStatus>(peer.status, [&](const auto& got) {
      for (const auto& s : got) last = s;
      return !got.empty() && last.state() == (v2 ? "ok" : "degraded");
    });
    EXPECT_EQ(last.state(), v2 ? "ok" : "degraded") << last.detail();
    if (!v2) EXPECT_NE(last.detail().find("version 1"), std::string::npos) << last.detail();
  }
}

TEST(UncertaintyServiceDds, MalformedMessagesAreCountedAndDoNotDisturbTheOtherRobot) {
  constexpr int kDomain = 72;
  uncertainty::ServiceConfig config;
  config.status_period = 100ms;
  config.tracker.hold_unknown = 200ms;
  ServiceFixture service(kDomain, config);
  Peer peer(kDomain);
  ASSERT_TRUE(peer.ready());
  ASSERT_TRUE(
      peer.events.write(test::episode_event("good", "good-ep", topics::EPISODE_START, 300)));
  ASSERT_TRUE(peer.events.write(test::episode_event("bad", "bad-ep", topics::EPISODE_START, 300)));
  std::mt19937_64 rng(5);
  int good_sent = 0;
  auto send_good = [&] {
    ASSERT_TRUE(peer.outputs.write(make_output("good", "good-ep", 4 * good_sent, 0.05f, rng)));
    ++good_sent;
  };

  send_good();
  auto wrong_size = make_output("bad", "bad-ep", 0, 0.05f, rng);
  wrong_size.perturbed().pop_back();
  ASSERT_TRUE(peer.outputs.write(wrong_size));
  send_good();
  auto nan = make_output("bad", "bad-ep", 4, 0.05f, rng);
  nan.sampled()[3] = std::numeric_limits<float>::quiet_NaN();
  ASSERT_TRUE(peer.outputs.write(nan));
  send_good();
  ASSERT_TRUE(peer.outputs.write(make_output("bad", "bad-ep", 40, 0.05f, rng)));  // accepted
  ASSERT_TRUE(peer.outputs.write(make_output("bad", "bad-ep", 36, 0.05f, rng)));  // backwards
  send_good();
  ASSERT_TRUE(peer.outputs.write(make_output("bad", "no-such-episode", 44, 0.05f, rng)));
  auto old_version = make_output("bad", "bad-ep", 48, 0.05f, rng);
  old_version.version(topics::TOPIC_VERSION + 1);
  ASSERT_TRUE(peer.outputs.write(old_version));
  send_good();

  auto received = collect<topics::Uncertainty>(peer.uncertainty, [&](const auto& all) {
    return std::count_if(all.begin(), all.end(), [](auto& u) { return u.robot_id() == "good"; }) >=
           good_sent;
  });
  std::vector<std::uint32_t> good_steps, bad_steps;
  for (const auto& u : received)
    (u.robot_id() == "good" ? good_steps : bad_steps).push_back(u.step());
  EXPECT_EQ(good_steps, (std::vector<std::uint32_t>{0, 4, 8, 12, 16}));
  EXPECT_EQ(bad_steps, (std::vector<std::uint32_t>{40}));

  // The counters, by reason, in the service's status topic.
  std::map<std::string, std::uint64_t> drops;
  collect<topics::ServiceStatus>(peer.status, [&](const auto& all) {
    for (const auto& s : all) {
      drops.clear();
      for (const auto& d : s.dropped()) drops[d.reason()] = d.count();
    }
    return drops.size() >= 5;
  });
  EXPECT_EQ(drops["size_mismatch"], 1u);
  EXPECT_EQ(drops["non_finite"], 1u);
  EXPECT_EQ(drops["step_not_increasing"], 1u);
  EXPECT_EQ(drops["unknown_episode"], 1u);
  EXPECT_EQ(drops["version_mismatch"], 1u);
}

// make_robot_reader: a content filter on robot_id, evaluated by the writer (another
// participant here, as across processes): the reader gets every sample of its robots and
// none of the others', whatever characters the ids hold.
TEST(RobotFilter, AReaderOfSomeRobotsGetsEverySampleOfThoseAndNoneOfTheOthers) {
  constexpr int kDomain = 84;  // 77 and 78 are the install tests'
  constexpr int kPerRobot = 5;
  auto writer_side = make_participant(kDomain, "robots");
  auto reader_side = make_participant(kDomain, "service");
  auto filtered = reader_side.make_robot_reader<topics::EpisodeEvent>({"robot-1", "robot-'3"});
  auto everything = reader_side.make_robot_reader<topics::EpisodeEvent>({});
  auto events = writer_side.make_writer<topics::EpisodeEvent>();
  ASSERT_TRUE(wait_matched(events, 2));
  const std::vector<std::string> robots = {"robot-1", "robot-2", "robot-'3", "robot-4"};
  for (const auto& robot : robots) {
    for (int e = 0; e < kPerRobot; ++e) {
      ASSERT_TRUE(events.write(test::episode_event(robot, robot + "-ep" + std::to_string(e))));
    }
  }
  std::map<std::string, int> got_filtered, got_all;
  const auto of = [](const std::map<std::string, int>& got, const std::string& robot) {
    const auto it = got.find(robot);
    return it == got.end() ? 0 : it->second;
  };
  const auto deadline = std::chrono::steady_clock::now() + 10s;
  while (std::chrono::steady_clock::now() < deadline &&
         (of(got_all, "robot-4") < kPerRobot || of(got_filtered, "robot-'3") < kPerRobot)) {
    for (const auto& e : filtered.take()) ++got_filtered[e.robot_id()];
    for (const auto& e : everything.take()) ++got_all[e.robot_id()];
    std::this_thread::sleep_for(10ms);
  }
  // Let anything a broken filter would still deliver arrive before judging.
  std::this_thread::sleep_for(200ms);
  for (const auto& e : filtered.take()) ++got_filtered[e.robot_id()];
  EXPECT_EQ(got_filtered,
            (std::map<std::string, int>{{"robot-1", kPerRobot}, {"robot-'3", kPerRobot}}));
  EXPECT_EQ(got_all.size(), robots.size());
}

// The filter reads the robot id from the serialized sample alone: both byte orders, and
// nothing out of bounds for a payload that lies about its string's length.
TEST(RobotFilter, ReadsTheRobotIdOfASerializedSampleAndRefusesWhatDoesNotParse) {
  topics::EpisodeEvent e = test::episode_event("robot-7", "robot-7-ep");
  dds::TopicTraits<topics::EpisodeEvent>::PubSubType type;
  eprosima::fastrtps::rtps::SerializedPayload_t payload(type.getSerializedSizeProvider(&e)());
  ASSERT_TRUE(type.serialize(&e, &payload));
  EXPECT_EQ(dds::serialized_robot_id(payload.data, payload.length), "robot-7");
  // Big-endian CDR: representation id 0x0000 and the length's bytes reversed.
  std::vector<unsigned char> be = {0x00, 0x00, 0, 0, 0, 0, 0, 3, 'a', 'b', '\0'};
  EXPECT_EQ(dds::serialized_robot_id(be.data(), be.size()), "ab");
  std::vector<unsigned char> bytes(payload.data, payload.data + payload.length);
  EXPECT_FALSE(dds::serialized_robot_id(bytes.data(), 7));  // no room for the length
  bytes[4] = 0xff;                                          // a length beyond the payload
  EXPECT_FALSE(dds::serialized_robot_id(bytes.data(), bytes.size()));
  std::vector<unsigned char> unterminated = {0x00, 0x01, 0, 0, 2, 0, 0, 0, 'a', 'b'};
  EXPECT_FALSE(dds::serialized_robot_id(unterminated.data(), unterminated.size()));
  EXPECT_FALSE(dds::serialized_robot_id(nullptr, 0));
}

// A hostile peer's sample whose payload is not CDR at all (a bad encapsulation header, which
// Fast CDR throws on while deserializing) must not wedge the reader: it is skipped and
// the next valid sample still arrives.
class UndecodableEpisodeEvent : public eprosima::fastdds::dds::TopicDataType {
 public:
  UndecodableEpisodeEvent() {
    setName("qualm::topics::EpisodeEvent");
    m_typeSize = 64;
    m_isGetKeyDefined = true;
  }
  bool serialize(void*, eprosima::fastrtps::rtps::SerializedPayload_t* payload) override {
    const unsigned char garbage[16] = {0x7f, 0x7f, 0, 0, 3, 0, 0, 0, 'r', '-', '1', 0, 9, 9, 9, 9};
    std::memcpy(payload->data, garbage, sizeof garbage);
    payload->length = sizeof garbage;
    return true;
  }
  bool deserialize(eprosima::fastrtps::rtps::SerializedPayload_t*, void*) override { return false; }
  std::function<uint32_t()> getSerializedSizeProvider(void*) override {
    return [] { return 16u; };
  }
  void* createData() override { return new char[1]; }
  void deleteData(void* data) override { delete[] static_cast<char*>(data); }
  bool getKey(void*, eprosima::fastrtps::rtps::InstanceHandle_t* handle, bool) override {
    for (int i = 0; i < 16; ++i) handle->value[i] = 0x42;
    return true;
  }
};

TEST(HostilePeer, ASampleThatIsNotCdrIsSkippedAndTheReaderGoesOn) {
  constexpr int kDomain = 85;
  namespace fdds = eprosima::fastdds::dds;
  auto reader_side = make_participant(kDomain, "service");
  auto events = reader_side.make_reader<topics::EpisodeEvent>();
  auto honest_side = make_participant(kDomain, "robot");
  auto honest = honest_side.make_writer<topics::EpisodeEvent>();

  auto* factory = fdds::DomainParticipantFactory::get_instance();
  auto* hostile = factory->create_participant(kDomain, fdds::PARTICIPANT_QOS_DEFAULT);
  ASSERT_NE(hostile, nullptr);
  fdds::TypeSupport type(new UndecodableEpisodeEvent());
  ASSERT_EQ(type.register_type(hostile), eprosima::fastrtps::types::ReturnCode_t::RETCODE_OK);
  auto* topic = hostile->create_topic(dds::TopicTraits<topics::EpisodeEvent>::name,
                                      "qualm::topics::EpisodeEvent", fdds::TOPIC_QOS_DEFAULT);
  auto* publisher = hostile->create_publisher(fdds::PUBLISHER_QOS_DEFAULT);
  fdds::DataWriterQos wqos = fdds::DATAWRITER_QOS_DEFAULT;
  wqos.reliability().kind = fdds::RELIABLE_RELIABILITY_QOS;
  wqos.durability().kind = fdds::TRANSIENT_LOCAL_DURABILITY_QOS;
  auto* garbage = publisher->create_datawriter(topic, wqos);
  ASSERT_NE(garbage, nullptr);
  fdds::PublicationMatchedStatus matched;
  for (int i = 0; i < 500; ++i) {
    garbage->get_publication_matched_status(matched);
    if (matched.current_count > 0) break;
    std::this_thread::sleep_for(10ms);
  }
  ASSERT_GT(matched.current_count, 0);
  ASSERT_TRUE(wait_matched(honest));

  char nothing = 0;
  ASSERT_TRUE(garbage->write(&nothing));
  std::this_thread::sleep_for(200ms);
  ASSERT_TRUE(honest.write(test::episode_event("robot-1", "after-garbage")));
  std::vector<std::string> got;
  const auto deadline = std::chrono::steady_clock::now() + 10s;
  while (got.empty() && std::chrono::steady_clock::now() < deadline) {
    for (const auto& e : events.take()) got.push_back(e.episode_id());
    std::this_thread::sleep_for(10ms);
  }
  // Without dds::Participant's non-throwing type the reader got nothing more: the bad
  // sample threw at every take, ahead of the good one.
  EXPECT_EQ(got, std::vector<std::string>{"after-garbage"});
  hostile->delete_contained_entities();
  factory->delete_participant(hostile);
}

// The two roles a child process of the restart test plays (run with
// --gtest_also_run_disabled_tests; the parent sets QUALM_TEST_ROLE and QUALM_TEST_DOMAIN).
// "busy": a reader whose receiving thread is stopped inside its first sample, the state a
// service's SIGKILL finds it in while it works on a message. "receiver": a reader that
// exits 0 as soon as it takes a sample, 1 after 15 s without one.
TEST(TransportChild, DISABLED_Role) {
  const char* role = std::getenv("QUALM_TEST_ROLE");
  const char* domain = std::getenv("QUALM_TEST_DOMAIN");
  if (!role || !domain) GTEST_SKIP() << "run by Transport.ReaderRestartedAfterSigkillReceives";
  auto participant = make_participant(std::atoi(domain), std::string("child-") + role);
  auto events = participant.make_reader<topics::EpisodeEvent>();
  if (std::string(role) == "busy") {
    struct Stuck : eprosima::fastdds::dds::DataReaderListener {
      void on_data_available(eprosima::fastdds::dds::DataReader*) override {
        std::printf("busy: in the first sample\n");
        std::fflush(stdout);
        for (;;) std::this_thread::sleep_for(1h);
      }
    } stuck;
    events.raw()->set_listener(&stuck);
    for (;;) std::this_thread::sleep_for(1h);
  }
  const auto deadline = std::chrono::steady_clock::now() + 15s;
  while (std::chrono::steady_clock::now() < deadline) {
    if (!events.take().empty()) {
      std::printf("receiver: took a sample\n");
      std::fflush(stdout);
      std::_Exit(0);
    }
    std::this_thread::sleep_for(10ms);
  }
  std::_Exit(1);
}

// A service killed with SIGKILL while it handles a message and restarted (a systemd unit's
// Restart=on-failure) takes the same ports. Its peers must reach the new process: with
// Fast DDS's shared-memory transport they kept writing into the dead process's port, and
// the restarted reader matched but received nothing (eProsima/Fast-DDS#2811, #5053; the
// deploy-units test failed this way in CI), so Qualm's profile talks UDP on one host too.
TEST(Transport, ReaderRestartedAfterSigkillReceives) {
  constexpr int kDomain = 117;
  const auto child = [&](const std::string& role, const std::string& log) {
    auto env = test::environment_without({"QUALM_DOMAIN", "QUALM_DISCOVERY_SERVER"});
    env.push_back("QUALM_TEST_ROLE=" + role);
    env.push_back("QUALM_TEST_DOMAIN=" + std::to_string(kDomain));
    return std::make_unique<test::ChildProcess>(
        std::vector<std::string>{"/proc/self/exe", "--gtest_also_run_disabled_tests",
                                 "--gtest_filter=TransportChild.DISABLED_Role"},
        test::ChildProcess::Options{env, "/", log});
  };
  const std::string dir = ::testing::TempDir();
  const std::string busy_log = dir + "/qualm-transport-busy.log";
  const std::string receiver_log = dir + "/qualm-transport-receiver.log";
  std::remove(busy_log.c_str());
  std::remove(receiver_log.c_str());

  // The writer's process starts first, so the children take the next participant ids.
  auto writer_side = make_participant(kDomain, "writer");
  auto writer = writer_side.make_writer<topics::EpisodeEvent>();
  auto busy = child("busy", busy_log);
  ASSERT_TRUE(wait_matched(writer)) << busy->output();
  int written = 0;
  const auto stuck_by = std::chrono::steady_clock::now() + 10s;
  while (busy->output().find("in the first sample") == std::string::npos &&
         std::chrono::steady_clock::now() < stuck_by) {
    writer.write(test::episode_event("robot-1", "before-" + std::to_string(written++)));
    std::this_thread::sleep_for(50ms);
  }
  ASSERT_NE(busy->output().find("in the first sample"), std::string::npos) << busy->output();
  EXPECT_EQ(busy->stop(SIGKILL, 0ms), -SIGKILL);

  auto receiver = child("receiver", receiver_log);
  std::optional<int> code;
  const auto deadline = std::chrono::steady_clock::now() + 20s;
  while (!(code = receiver->wait(50ms)) && std::chrono::steady_clock::now() < deadline) {
    writer.write(test::episode_event("robot-1", "after-" + std::to_string(written++)));
  }
  ASSERT_TRUE(code.has_value()) << receiver->output();
  EXPECT_EQ(*code, 0) << "the restarted reader took nothing in 15 s\n" << receiver->output();
}

TEST(DispatcherTest, StopEndsRunFromAnotherThreadAndPeriodicTasksRun) {
  dds::Dispatcher dispatcher;
  std::atomic<int> ticks{0};
  dispatcher.every(5ms, [&] { ++ticks; });
  std::thread loop([&] { dispatcher.run(); });
  for (int i = 0; i < 400 && ticks < 3; ++i) std::this_thread::sleep_for(5ms);
  dispatcher.stop();
  loop.join();
  EXPECT_GE(ticks.load(), 3);
  EXPECT_TRUE(dispatcher.stopped());
}

// A thread that started before main() blocked the signals (a library's pool: OpenBLAS
// starts its threads while it loads, and OpenCV pulls it in where it is installed) may be
// the thread SIGINT lands on. The service must still stop through its watcher, not die.
TEST(StopOnSignalsDeathTest, ASignalOnAThreadStartedBeforeItStopsTheServiceCleanly) {
  GTEST_FLAG_SET(death_test_style, "threadsafe");
  EXPECT_EXIT(
      {
        std::atomic<bool> quit{false};
        std::thread early([&] {
          while (!quit) std::this_thread::sleep_for(1ms);
        });
        std::atomic<bool> stopped{false};
        {
          dds::StopOnSignals signals;
          auto binding = signals.stop_with([&] { stopped = true; });
          pthread_kill(early.native_handle(), SIGINT);
          for (int i = 0; i < 5000 && !stopped; ++i) std::this_thread::sleep_for(1ms);
        }
        quit = true;
        early.join();
        std::exit(stopped ? 0 : 3);
      },
      ::testing::ExitedWithCode(0), "");
}

TEST(DdsConfig, DomainIdFromFlagEnvOrDefault) {
  unsetenv("QUALM_DOMAIN");
  EXPECT_EQ(dds::resolve_domain_id(), 0);
  setenv("QUALM_DOMAIN", "17", 1);
  EXPECT_EQ(dds::resolve_domain_id(), 17);
  EXPECT_EQ(dds::resolve_domain_id(3), 3);
  setenv("QUALM_DOMAIN", "seventeen", 1);
  EXPECT_THROW(dds::resolve_domain_id(), std::runtime_error);
  unsetenv("QUALM_DOMAIN");
  EXPECT_THROW(dds::resolve_domain_id(500), std::runtime_error);
}

TEST(DdsConfig, ServiceFlagsParseIntoParticipantOptionsAndRefuseAnUnknownLogLevel) {
  auto parse = [](std::vector<std::string> args, dds::ServiceFlags& flags) {
    CLI::App app;
    flags.add_to(app);
    std::reverse(args.begin(), args.end());  // CLI11 takes them last to first
    app.parse(args);
  };
  unsetenv("QUALM_DOMAIN");
  unsetenv("QUALM_SECURITY");
  dds::ServiceFlags flags;
  parse({"--domain", "42", "--discovery-server", "127.0.0.1:11811", "--qos-file", "q.xml",
         "--security", "/etc/qualm/security", "--log-level", "warn"},
        flags);
  const auto options = flags.apply("qualm-test", "policy", {"robot-1"});
  EXPECT_EQ(options.domain_id, 42);
  EXPECT_EQ(options.discovery_server, "127.0.0.1:11811");
  EXPECT_EQ(options.qos_file, "q.xml");
  EXPECT_EQ(options.name, "qualm-test");
  EXPECT_EQ(options.security_dir, "/etc/qualm/security");
  EXPECT_EQ(options.identity, "policy@robot-1");
  EXPECT_EQ(options.robots, std::set<std::string>{"robot-1"});
  EXPECT_EQ(spdlog::get_level(), spdlog::level::warn);
  spdlog::set_level(spdlog::level::info);

  dds::ServiceFlags defaults;
  parse({}, defaults);
  EXPECT_EQ(defaults.apply("x", "storage").domain_id, 0);
  EXPECT_EQ(defaults.apply("x", "storage").security_dir, "");  // off by default
  EXPECT_EQ(dds::security_identity("policy", {"robot-1", "robot-2"}), "policy");
  spdlog::set_level(spdlog::level::info);

  dds::ServiceFlags bad;
  EXPECT_THROW(parse({"--log-level", "loud"}, bad), CLI::ValidationError);
  EXPECT_EQ(dds::robot_set({"robot-1", "", "robot-2", "robot-1"}),
            (std::set<std::string>{"robot-1", "robot-2"}));
  EXPECT_TRUE(dds::robot_set({}).empty());
}

TEST(DdsConfig, MissingQosFileIsAClearError) {
  dds::ParticipantOptions options;
  options.domain_id = 73;
  options.qos_file = "/nonexistent/qualm.xml";
  try {
    dds::Participant p(options);
    FAIL() << "expected an error";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("/nonexistent/qualm.xml"), std::string::npos);
  }
}

}  // namespace
}  // namespace qualm
