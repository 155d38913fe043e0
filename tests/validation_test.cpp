// Validation at every boundary: each topic's validator names the reason for every kind of
// malformed sample a foreign participant was seen to send; the uncertainty tracker, the
// episode writer, the storage service and the dispatcher refuse or survive it, count it,
// and keep a healthy robot's records. The DDS tests run a service on its own participant
// and publish from a foreign one, each on its own domain id (110-112, 114-116).
#include "services/common/dispatcher.hpp"
#include "services/common/validate.hpp"
#include "services/policy/policy_service.hpp"
#include "services/storage/storage_service.hpp"
#include "services/uncertainty/service.hpp"
#include "services/uncertainty/tracker.hpp"
#include "storage/database.hpp"
#include "storage/writer.hpp"
#include "tests/tiny_model.hpp"
#include "tests/topic_samples.hpp"

#include <gtest/gtest.h>

#include <unistd.h>

#include <chrono>
#include <cmath>
#include <filesystem>
#include <functional>
#include <limits>
#include <map>
#include <random>
#include <thread>

namespace qualm {
namespace {

using namespace std::chrono_literals;
using dds::DropReason;
constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();

std::optional<DropReason> reason_of(const std::optional<dds::Invalid>& invalid) {
  if (!invalid) return std::nullopt;
  return invalid->reason;
}

topics::PolicyOutput good_output(const std::string& robot, const std::string& episode,
                                 std::uint32_t step, std::mt19937_64& rng) {
  return test::policy_output(robot, episode, step, 2, {0.f, 0.1f, 0.05f}, rng);
}

topics::Observation good_observation(const std::string& robot, const std::string& episode,
                                     std::uint32_t step) {
  topics::Observation o;
  o.robot_id(robot);
  o.version(topics::TOPIC_VERSION);
  o.episode_id(episode);
  o.step(step);
  o.stamp_ns(dds::now_ns());
  o.suite("goal");
  o.proprio().assign(8, 0.5f);
  topics::Image image;
  image.camera("agentview");
  image.width(4);
  image.height(3);
  image.encoding("rgb8");
  image.data().assign(4 * 3 * 3, 128);
  o.images().push_back(image);
  return o;
}

topics::Uncertainty good_uncertainty(const std::string& robot, const std::string& episode,
                                     std::uint32_t step, std::uint32_t query) {
  topics::Uncertainty u;
  u.robot_id(robot);
  u.version(topics::TOPIC_VERSION);
  u.episode_id(episode);
  u.step(step);
  u.query(query);
  u.stamp_ns(dds::now_ns());
  u.perturbation().valid(true);
  u.perturbation().chunk(0.01);
  u.perturbation().window(0.01);
  u.perturbation().running_max(0.01);
  u.perturbation().threshold(std::numeric_limits<double>::infinity());  // uncalibrated
  u.sampling().valid(false);
  u.consistency() = u.perturbation();
  u.fused().valid(true);
  u.fused().chunk(0.7);  // f(t) = -ln(M * min p)
  u.fused().window(0.7);
  u.fused().running_max(0.7);
  u.fused().threshold(-std::log(0.1));
  return u;
}

topics::FailureAlert good_alert(const std::string& robot, const std::string& episode) {
  topics::FailureAlert a;
  a.robot_id(robot);
  a.version(topics::TOPIC_VERSION);
  a.episode_id(episode);
  a.step(40);
  a.method("perturbation");
  a.score(0.03);
  a.threshold(0.01);
  a.alpha(0.1);
  a.max_steps(300);
  return a;
}

topics::ServiceStatus good_status() {
  topics::ServiceStatus s;
  s.service_id("uncertainty/robot-1");
  s.version(topics::TOPIC_VERSION);
  s.state("ok");
  return s;
}

// The malformed kinds seen from a foreign participant, as one catalogue the tests share.
struct Malformed {
  topics::EpisodeEvent huge_max_steps =
      test::episode_event("bad", "bad-huge", topics::EPISODE_START, 0x80000000u);
  topics::EpisodeEvent zero_max_steps =
      test::episode_event("bad", "bad-zero", topics::EPISODE_START, 0);
  topics::EpisodeEvent empty_robot = test::episode_event("", "bad-noname");
  topics::PolicyOutput chunk_of_55, step_minus_one, nan_sigma, nan_in_chunk, oversize_id;
  topics::Observation image_size;
  explicit Malformed(std::mt19937_64& rng, const std::string& episode = "bad-ep") {
    chunk_of_55 = good_output("bad", episode, 4, rng);
    chunk_of_55.perturbed().resize(55);
    step_minus_one = good_output("bad", episode, 0xFFFFFFFFu, rng);
    nan_sigma = good_output("bad", episode, 8, rng);
    nan_sigma.sigma(kNaN);
    nan_in_chunk = good_output("bad", episode, 12, rng);
    nan_in_chunk.perturbed()[7] = kNaN;
    // An oversize episode id: a Fast DDS writer cannot even serialize a key (robot_id) over
    // 255 bytes, though another implementation's could (see the validator's own test).
    oversize_id = good_output("bad", std::string(300, 'e'), 16, rng);
    image_size = good_observation("bad", episode, 20);
    image_size.images()[0].data().resize(4 * 3 * 3 - 1);
  }
};

TEST(Validate, HealthySamplesOfEveryTopicPass) {
  std::mt19937_64 rng(1);
  EXPECT_FALSE(dds::validate(test::episode_event("r", "e")));
  EXPECT_FALSE(dds::validate(test::episode_event("r", "e", topics::EPISODE_END, 0)));
  EXPECT_FALSE(dds::validate(good_output("r", "e", 0, rng)));
  auto l1 = test::policy_output("r", "e", 4, 3, {0.f, 0.1f, -1.f}, rng, "l1");  // no sampled
  EXPECT_FALSE(dds::validate(l1));
  EXPECT_FALSE(dds::validate(good_observation("r", "e", 0)));
  EXPECT_FALSE(dds::validate(good_uncertainty("r", "e", 0, 0)));
  EXPECT_FALSE(dds::validate(good_alert("r", "e")));
  EXPECT_FALSE(dds::validate(good_status()));
}

TEST(Validate, EachMalformedKindIsNamedByItsReason) {
  std::mt19937_64 rng(2);
  Malformed m(rng);
  EXPECT_EQ(reason_of(dds::validate(m.huge_max_steps)), DropReason::kOutOfRange);
  EXPECT_EQ(reason_of(dds::validate(m.zero_max_steps)), DropReason::kOutOfRange);
  EXPECT_EQ(reason_of(dds::validate(m.empty_robot)), DropReason::kEmptyId);
  EXPECT_EQ(reason_of(dds::validate(m.chunk_of_55)), DropReason::kSizeMismatch);
  EXPECT_EQ(reason_of(dds::validate(m.step_minus_one)), DropReason::kOutOfRange);
  EXPECT_EQ(reason_of(dds::validate(m.nan_sigma)), DropReason::kNonFinite);
  EXPECT_EQ(reason_of(dds::validate(m.nan_in_chunk)), DropReason::kNonFinite);
  EXPECT_EQ(reason_of(dds::validate(m.oversize_id)), DropReason::kOutOfRange);
  EXPECT_EQ(reason_of(dds::validate(m.image_size)), DropReason::kSizeMismatch);
  auto long_robot = good_output(std::string(300, 'r'), "e", 0, rng);
  EXPECT_EQ(reason_of(dds::validate(long_robot)), DropReason::kOutOfRange);

  // The detail names the field and its value, for the log line.
  EXPECT_NE(dds::validate(m.huge_max_steps)->detail.find("max_steps 2147483648"),
            std::string::npos);
  EXPECT_NE(dds::validate(m.chunk_of_55)->detail.find("perturbed has 55 values"),
            std::string::npos);
  EXPECT_NE(dds::validate(m.image_size)->detail.find("width*height*3"), std::string::npos);
}

TEST(Validate, VersionIdsRangesEnumsAndFinitenessOfEveryTopic) {
  std::mt19937_64 rng(3);
  auto version = good_uncertainty("r", "e", 0, 0);
  version.version(topics::TOPIC_VERSION + 1);
  EXPECT_EQ(reason_of(dds::validate(version)), DropReason::kVersionMismatch);
  auto empty_episode = good_observation("r", "", 0);
  EXPECT_EQ(reason_of(dds::validate(empty_episode)), DropReason::kEmptyId);
  auto long_episode = test::episode_event("r", std::string(dds::Limits::kMaxIdBytes + 1, 'e'));
  EXPECT_EQ(reason_of(dds::validate(long_episode)), DropReason::kOutOfRange);
  auto task = test::episode_event("r", "e");
  task.task(dds::Limits::kMaxTask + 1);
  EXPECT_EQ(reason_of(dds::validate(task)), DropReason::kOutOfRange);
  auto phase = test::episode_event("r", "e");
  phase.phase(topics::EpisodePhase(7));
  EXPECT_EQ(reason_of(dds::validate(phase)), DropReason::kBadEnum);
  auto outcome = test::episode_event("r", "e", topics::EPISODE_END);
  outcome.outcome(topics::Outcome(9));
  EXPECT_EQ(reason_of(dds::validate(outcome)), DropReason::kBadEnum);

  auto k = good_output("r", "e", 0, rng);
  k.samples(65);
  EXPECT_EQ(reason_of(dds::validate(k)), DropReason::kOutOfRange);
  auto h = good_output("r", "e", 0, rng);
  h.horizon(0);
  EXPECT_EQ(reason_of(dds::validate(h)), DropReason::kOutOfRange);
  auto nominal = good_output("r", "e", 0, rng);
  nominal.nominal().pop_back();
  EXPECT_EQ(reason_of(dds::validate(nominal)), DropReason::kSizeMismatch);
  auto inference = good_output("r", "e", 0, rng);
  inference.inference_ms(std::numeric_limits<double>::infinity());
  EXPECT_EQ(reason_of(dds::validate(inference)), DropReason::kNonFinite);

  auto encoding = good_observation("r", "e", 0);
  encoding.images()[0].encoding("bgr16");
  EXPECT_EQ(reason_of(dds::validate(encoding)), DropReason::kBadEnum);
  auto zero_width = good_observation("r", "e", 0);
  zero_width.images()[0].width(0);
  EXPECT_EQ(reason_of(dds::validate(zero_width)), DropReason::kOutOfRange);
  auto proprio = good_observation("r", "e", 0);
  proprio.proprio()[2] = kNaN;
  EXPECT_EQ(reason_of(dds::validate(proprio)), DropReason::kNonFinite);

  auto score = good_uncertainty("r", "e", 0, 0);
  score.perturbation().window(std::nan(""));
  EXPECT_EQ(reason_of(dds::validate(score)), DropReason::kNonFinite);
  auto threshold = good_uncertainty("r", "e", 0, 0);
  threshold.sampling().threshold(std::nan(""));
  EXPECT_EQ(reason_of(dds::validate(threshold)), DropReason::kNonFinite);

  // The new detectors' scores are checked like the others, and named in the refusal.
  auto consistency = good_uncertainty("r", "e", 0, 0);
  consistency.consistency().chunk(kNaN);
  const auto bad_consistency = dds::validate(consistency);
  EXPECT_EQ(reason_of(bad_consistency), DropReason::kNonFinite);
  EXPECT_NE(bad_consistency->detail.find("consistency.chunk"), std::string::npos);
  auto fused = good_uncertainty("r", "e", 0, 0);
  fused.fused().running_max(kNaN);
  const auto bad_fused = dds::validate(fused);
  EXPECT_EQ(reason_of(bad_fused), DropReason::kNonFinite);
  EXPECT_NE(bad_fused->detail.find("fused.running_max"), std::string::npos);
  auto fused_threshold = good_uncertainty("r", "e", 0, 0);
  fused_threshold.fused().threshold(-std::numeric_limits<double>::infinity());
  EXPECT_EQ(reason_of(dds::validate(fused_threshold)), DropReason::kNonFinite);

  auto method = good_alert("r", "e");
  method.method("vibes");
  EXPECT_EQ(reason_of(dds::validate(method)), DropReason::kBadEnum);
  for (const char* name : {"perturbation", "sampling", "consistency", "fused"}) {
    auto known = good_alert("r", "e");
    known.method(name);
    EXPECT_FALSE(dds::validate(known)) << name;
  }
  auto alert_score = good_alert("r", "e");
  alert_score.score(std::nan(""));
  EXPECT_EQ(reason_of(dds::validate(alert_score)), DropReason::kNonFinite);
  auto alert_max = good_alert("r", "e");
  alert_max.max_steps(0);
  EXPECT_EQ(reason_of(dds::validate(alert_max)), DropReason::kOutOfRange);

  auto state = good_status();
  state.state("fine");
  EXPECT_EQ(reason_of(dds::validate(state)), DropReason::kBadEnum);
  auto service = good_status();
  service.service_id("");
  EXPECT_EQ(reason_of(dds::validate(service)), DropReason::kEmptyId);
}

TEST(Validate, ReasonNamesAreStable) {
  const std::map<DropReason, std::string> names = {
      {DropReason::kVersionMismatch, "version_mismatch"},
      {DropReason::kSizeMismatch, "size_mismatch"},
      {DropReason::kNonFinite, "non_finite"},
      {DropReason::kStepNotIncreasing, "step_not_increasing"},
      {DropReason::kUnknownEpisode, "unknown_episode"},
      {DropReason::kEmptyId, "empty_id"},
      {DropReason::kOutOfRange, "out_of_range"},
      {DropReason::kBadEnum, "bad_enum"}};
  ASSERT_EQ(int(names.size()), dds::kDropReasonCount);
  for (const auto& [reason, name] : names) EXPECT_EQ(dds::drop_reason_name(reason), name);
  // The tracker reports under the same names.
  EXPECT_STREQ(uncertainty::drop_reason_name(uncertainty::DropReason::kUnknownEpisode),
               "unknown_episode");
}

TEST(Validate, DropCountsByReasonAsServiceStatusEntries) {
  dds::DropCounts drops("test");
  drops.count(DropReason::kNonFinite, "a", "x");
  drops.count(DropReason::kNonFinite, "b", "x");
  drops.count(DropReason::kEmptyId, "", "y");
  EXPECT_EQ(drops.total(), 3u);
  EXPECT_EQ(drops[DropReason::kNonFinite], 2u);
  const auto message = drops.to_message();
  ASSERT_EQ(message.size(), 2u);
  EXPECT_EQ(message[0].reason(), "non_finite");
  EXPECT_EQ(message[0].count(), 2u);
  EXPECT_EQ(message[1].reason(), "empty_id");
}

TEST(TrackerValidation, MalformedSamplesAreDroppedByReasonAndTheHealthyRobotScores) {
  uncertainty::TrackerConfig config;
  config.hold_unknown = 0ms;
  uncertainty::UncertaintyTracker tracker(config);
  std::mt19937_64 rng(4);
  const Malformed m(rng);
  tracker.on_episode_event(test::episode_event("good", "good-ep"));
  std::optional<DropReason> refused;
  // The start that used to be cast to int and make the monitor throw.
  EXPECT_NO_THROW(tracker.on_episode_event(m.huge_max_steps, &refused));
  EXPECT_EQ(refused, DropReason::kOutOfRange);
  refused.reset();
  tracker.on_episode_event(m.zero_max_steps, &refused);
  EXPECT_EQ(refused, DropReason::kOutOfRange);
  refused.reset();
  tracker.on_episode_event(m.empty_robot, &refused);
  EXPECT_EQ(refused, DropReason::kEmptyId);
  EXPECT_EQ(tracker.open_episodes(), 1u);  // only the healthy robot's

  tracker.on_episode_event(test::episode_event("bad", "bad-ep"));
  EXPECT_EQ(tracker.on_policy_output(m.chunk_of_55).dropped, DropReason::kSizeMismatch);
  EXPECT_EQ(tracker.on_policy_output(m.step_minus_one).dropped, DropReason::kOutOfRange);
  EXPECT_EQ(tracker.on_policy_output(m.nan_sigma).dropped, DropReason::kNonFinite);
  EXPECT_EQ(tracker.on_policy_output(m.nan_in_chunk).dropped, DropReason::kNonFinite);
  EXPECT_EQ(tracker.on_policy_output(m.oversize_id).dropped, DropReason::kOutOfRange);
  // Outputs of the refused starts' episodes are of unknown episodes.
  auto of_huge = good_output("bad", "bad-huge", 0, rng);
  EXPECT_TRUE(tracker.on_policy_output(of_huge).held);
  std::this_thread::sleep_for(1ms);
  tracker.expire_held();
  EXPECT_EQ(tracker.dropped(DropReason::kUnknownEpisode), 1u);

  const auto scored = tracker.on_policy_output(good_output("good", "good-ep", 0, rng));
  ASSERT_TRUE(scored.uncertainty);
  EXPECT_TRUE(std::isfinite(scored.uncertainty->perturbation().window()));
  EXPECT_EQ(tracker.dropped(DropReason::kOutOfRange), 4u);
  EXPECT_EQ(tracker.dropped(DropReason::kNonFinite), 2u);
  EXPECT_EQ(tracker.dropped(DropReason::kSizeMismatch), 1u);
  EXPECT_EQ(tracker.dropped(DropReason::kEmptyId), 1u);
  EXPECT_EQ(tracker.dropped_total(), 9u);
}

class TempDb : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = std::filesystem::temp_directory_path() /
           ("qualm-validation-" + std::to_string(::getpid()) + "-" +
            ::testing::UnitTest::GetInstance()->current_test_info()->name());
    std::filesystem::remove_all(dir_);
    std::filesystem::create_directories(dir_);
    path_ = (dir_ / "episodes.db").string();
  }
  void TearDown() override { std::filesystem::remove_all(dir_); }

  std::int64_t count(const std::string& sql) {
    auto db = storage::Database::open(path_, storage::OpenMode::kReadOnly);
    EXPECT_TRUE(db.ok()) << db.status().message();
    if (!db.ok()) return -1;
    auto st = db.value()->prepare(sql);
    return st.step() ? st.int64(0) : -1;
  }

  std::filesystem::path dir_;
  std::string path_;
};

TEST_F(TempDb, WriterRefusesABadRecordAloneAndCommitsTheRestOfItsBatch) {
  auto w = storage::EpisodeWriter::open(path_, {.max_batch = 4096, .max_delay = 10s});
  ASSERT_TRUE(w.ok()) << w.status().message();
  // What the old int cast of max_steps 0x80000000 produced, in the middle of a batch.
  w.value()->put(storage::EpisodeStartRecord{"good-ep", "good", "goal", "", 0, 1, "", 300, "m", 1});
  w.value()->put(
      storage::EpisodeStartRecord{"bad-ep", "bad", "goal", "", 0, 1, "", int(0x80000000u), "m", 2});
  w.value()->put(storage::EpisodeStartRecord{"noname-ep", "", "goal", "", 0, 1, "", 300, "m", 3});
  for (int q = 0; q < 5; ++q) {
    storage::StepRecord step{"good-ep", "good", 4 * q, q, 10, {}, {}};
    w.value()->put(step);
  }
  w.value()->put(storage::StepRecord{"good-ep", "good", -1, 9, 10, {}, {}});
  const auto status = w.value()->flush();
  EXPECT_FALSE(status.ok());
  EXPECT_NE(status.message().find("the rest of the batch was"), std::string::npos)
      << status.message();
  const auto stats = w.value()->stats();
  EXPECT_EQ(stats.failed, 3u);
  EXPECT_EQ(stats.errors, 0u);
  EXPECT_EQ(stats.batches, 1u);
  EXPECT_EQ(count("SELECT count(*) FROM episodes"), 1);
  EXPECT_EQ(count("SELECT queries FROM episodes WHERE episode_id = 'good-ep'"), 5);
  EXPECT_EQ(count("SELECT count(*) FROM robots WHERE robot_id = ''"), 0);
}

// Runs `s.run()` on a thread until stop() or the end of the scope (also when an ASSERT
// returns early).
template <typename S>
class Running {
 public:
  explicit Running(S& s) : s_(s), thread_([this] { s_.run(); }) {}
  ~Running() { stop(); }
  void stop() {
    if (!thread_.joinable()) return;
    s_.stop();
    thread_.join();
  }

 private:
  S& s_;
  std::thread thread_;
};

dds::Participant participant_on(int domain, const std::string& name) {
  dds::ParticipantOptions options;
  options.domain_id = domain;
  options.name = name;
  return dds::Participant(options);
}

template <typename T>
bool matched(const dds::Writer<T>& writer) {
  for (int i = 0; i < 500 && writer.matched_readers() < 1; ++i) std::this_thread::sleep_for(10ms);
  return writer.matched_readers() >= 1;
}

template <typename T>
bool matched(const dds::Reader<T>& reader) {
  for (int i = 0; i < 500 && reader.matched_writers() < 1; ++i) std::this_thread::sleep_for(10ms);
  return reader.matched_writers() >= 1;
}

// The last ServiceStatus of `service_id` whose drops satisfy `done`, within 10 s.
std::map<std::string, std::uint64_t> drops_of(
    dds::Reader<topics::ServiceStatus>& reader, const std::string& service_id,
    const std::function<bool(const std::map<std::string, std::uint64_t>&)>& done,
    topics::ServiceStatus* last = nullptr) {
  std::map<std::string, std::uint64_t> drops;
  const auto end = std::chrono::steady_clock::now() + 10s;
  while (std::chrono::steady_clock::now() < end) {
    for (const auto& s : reader.take()) {
      if (s.service_id() != service_id) continue;
      drops.clear();
      for (const auto& d : s.dropped()) drops[d.reason()] = d.count();
      if (last) *last = s;
    }
    if (done(drops)) break;
    std::this_thread::sleep_for(10ms);
  }
  return drops;
}

TEST(DispatcherValidation, AHandlerThatThrowsSkipsOnlyItsSample) {
  constexpr int kDomain = 110;
  auto participant = participant_on(kDomain, "dispatcher-under-test");
  auto reader = participant.make_reader<topics::EpisodeEvent>();
  auto writer = participant.make_writer<topics::EpisodeEvent>();
  ASSERT_TRUE(matched(writer));
  dds::Dispatcher dispatcher;
  // One robot, so one instance: its samples are taken in the order written.
  std::vector<std::string> handled;
  dispatcher.on<topics::EpisodeEvent>(reader, [&](topics::EpisodeEvent& e) {
    if (e.episode_id().starts_with("poison")) throw std::invalid_argument("a handler's own bug");
    handled.push_back(e.episode_id());
    if (handled.size() == 2) dispatcher.stop();
  });
  Running loop(dispatcher);
  ASSERT_TRUE(writer.write(test::episode_event("r", "first")));
  ASSERT_TRUE(writer.write(test::episode_event("r", "poison-1")));
  ASSERT_TRUE(writer.write(test::episode_event("r", "poison-2")));
  ASSERT_TRUE(writer.write(test::episode_event("r", "after")));
  for (int i = 0; i < 500 && !dispatcher.stopped(); ++i) std::this_thread::sleep_for(10ms);
  loop.stop();
  EXPECT_EQ(handled, (std::vector<std::string>{"first", "after"}));
  EXPECT_EQ(dispatcher.handler_errors(), 2u);
}

TEST_F(TempDb, StorageServiceDropsMalformedSamplesCountsThemAndStoresTheHealthyRobot) {
  constexpr int kDomain = 111;
  storage_service::StorageConfig config;
  config.db_path = path_;
  config.status_period = 100ms;
  // Long enough for a start to overtake its samples on a loaded machine.
  config.hold_unknown = 1000ms;
  config.writer.max_delay = 20ms;
  auto service_participant = participant_on(kDomain, "storage-under-test");
  storage_service::StorageService storage(service_participant, config);
  Running loop(storage);

  auto peer = participant_on(kDomain, "foreign-robots");
  auto events = peer.make_writer<topics::EpisodeEvent>();
  auto outputs = peer.make_writer<topics::PolicyOutput>();
  auto observations = peer.make_writer<topics::Observation>();
  auto scores = peer.make_writer<topics::Uncertainty>();
  auto status = peer.make_reader<topics::ServiceStatus>();
  ASSERT_TRUE(matched(events) && matched(outputs) && matched(observations) && matched(scores) &&
              matched(status));
  std::mt19937_64 rng(5);
  const Malformed m(rng);
  ASSERT_TRUE(events.write(test::episode_event("good", "good-ep")));
  ASSERT_TRUE(events.write(test::episode_event("bad", "bad-ep")));
  for (const auto* e : {&m.huge_max_steps, &m.zero_max_steps, &m.empty_robot}) {
    ASSERT_TRUE(events.write(*e));
  }
  // The start may sit unread in its reader for a moment: the storage holds what overtakes it.
  int good = 0;
  auto send_good = [&] {
    ASSERT_TRUE(outputs.write(good_output("good", "good-ep", std::uint32_t(4 * good), rng)));
    ASSERT_TRUE(observations.write(good_observation("good", "good-ep", std::uint32_t(4 * good))));
    ASSERT_TRUE(scores.write(
        good_uncertainty("good", "good-ep", std::uint32_t(4 * good), std::uint32_t(good))));
    ++good;
  };
  send_good();
  for (const auto* o :
       {&m.chunk_of_55, &m.step_minus_one, &m.nan_sigma, &m.nan_in_chunk, &m.oversize_id}) {
    ASSERT_TRUE(outputs.write(*o));
    send_good();
  }
  ASSERT_TRUE(observations.write(m.image_size));
  ASSERT_TRUE(outputs.write(good_output("bad", "no-such-episode", 24, rng)));
  ASSERT_TRUE(outputs.write(good_output("bad", "bad-huge", 28, rng)));  // its start was refused
  auto nan_score = good_uncertainty("bad", "bad-ep", 32, 0);
  nan_score.perturbation().chunk(std::nan(""));
  ASSERT_TRUE(scores.write(nan_score));
  auto nan_consistency = good_uncertainty("bad", "bad-ep", 36, 1);
  nan_consistency.consistency().window(std::nan(""));
  ASSERT_TRUE(scores.write(nan_consistency));
  auto nan_fused = good_uncertainty("bad", "bad-ep", 40, 2);
  nan_fused.fused().chunk(std::nan(""));
  ASSERT_TRUE(scores.write(nan_fused));
  send_good();

  topics::ServiceStatus last;
  const auto drops = drops_of(
      status, "storage",
      [](const auto& d) { return d.count("unknown_episode") && d.at("unknown_episode") >= 2; },
      &last);
  EXPECT_EQ(drops.count("unknown_episode") ? drops.at("unknown_episode") : 0, 2u);
  EXPECT_EQ(drops.count("out_of_range") ? drops.at("out_of_range") : 0, 4u);
  EXPECT_EQ(drops.count("non_finite") ? drops.at("non_finite") : 0, 5u);
  EXPECT_EQ(drops.count("size_mismatch") ? drops.at("size_mismatch") : 0, 2u);
  EXPECT_EQ(drops.count("empty_id") ? drops.at("empty_id") : 0, 1u);
  EXPECT_EQ(last.state(), "ok");
  loop.stop();
  ASSERT_TRUE(storage.flush().ok());
  const auto counters = storage.counters();
  EXPECT_EQ(counters.policy_outputs, std::uint64_t(good) + 2);  // valid ones, held or stored
  EXPECT_EQ(storage.dropped(DropReason::kOutOfRange), 4u);

  // Everything of the healthy robot is stored; nothing of what was refused.
  EXPECT_EQ(count("SELECT count(*) FROM chunks WHERE episode_id = 'good-ep'"), good);
  EXPECT_EQ(count("SELECT count(*) FROM observations WHERE episode_id = 'good-ep'"), good);
  EXPECT_EQ(count("SELECT count(*) FROM frames WHERE episode_id = 'good-ep'"), good);
  EXPECT_EQ(count("SELECT queries FROM episodes WHERE episode_id = 'good-ep'"), good);
  // The new detectors' scores arrive in their columns.
  EXPECT_EQ(count("SELECT count(*) FROM steps WHERE episode_id = 'good-ep' AND fused_valid "
                  "AND max_fused = 0.7 AND consistency_valid AND u_consistency = 0.01"),
            good);
  EXPECT_EQ(count("SELECT count(*) FROM episodes"), 2);  // good-ep and bad-ep
  EXPECT_EQ(count("SELECT count(*) FROM chunks WHERE episode_id <> 'good-ep'"), 0);
  EXPECT_EQ(count("SELECT count(*) FROM observations WHERE episode_id <> 'good-ep'"), 0);
  EXPECT_EQ(count("SELECT count(*) FROM steps WHERE episode_id <> 'good-ep'"), 0);
  EXPECT_EQ(count("SELECT count(*) FROM robots WHERE robot_id = ''"), 0);
}

// Robot ids are the sender's to choose: samples of unknown episodes from invented robots are
// held only up to a total over every robot, and past it dropped at once (and counted).
TEST_F(TempDb, StorageHoldsSamplesOfUnknownEpisodesOnlyUpToATotalOverAllRobots) {
  constexpr int kDomain = 115;
  constexpr int kInventedRobots = 16;
  storage_service::StorageConfig config;
  config.db_path = path_;
  config.status_period = 100ms;
  config.hold_unknown = 60000ms;  // nothing expires during the test
  config.max_held_total = 10;
  config.writer.max_delay = 20ms;
  auto service_participant = participant_on(kDomain, "storage-under-test");
  storage_service::StorageService storage(service_participant, config);
  Running loop(storage);

  auto peer = participant_on(kDomain, "invented-robots");
  auto events = peer.make_writer<topics::EpisodeEvent>();
  auto observations = peer.make_writer<topics::Observation>();
  auto status = peer.make_reader<topics::ServiceStatus>();
  ASSERT_TRUE(matched(events) && matched(observations) && matched(status));
  for (int r = 0; r < kInventedRobots; ++r) {
    const std::string robot = "invented-" + std::to_string(r);
    ASSERT_TRUE(observations.write(good_observation(robot, robot + "-ep", 0)));
  }
  const auto drops = drops_of(status, "storage", [](const auto& d) {
    return d.count("unknown_episode") && d.at("unknown_episode") >= kInventedRobots - 10;
  });
  EXPECT_EQ(drops.count("unknown_episode") ? drops.at("unknown_episode") : 0,
            std::uint64_t(kInventedRobots - 10));
  // A held sample is still stored when its start comes (robot 0's was held: the first ten were).
  ASSERT_TRUE(events.write(test::episode_event("invented-0", "invented-0-ep")));
  // The writer commits within max_delay; give a loaded machine far longer.
  for (int i = 0; i < 250 && count("SELECT count(*) FROM observations") < 1; ++i) {
    std::this_thread::sleep_for(20ms);
  }
  loop.stop();
  ASSERT_TRUE(storage.flush().ok());
  EXPECT_EQ(count("SELECT count(*) FROM observations WHERE episode_id = 'invented-0-ep'"), 1);
  EXPECT_EQ(count("SELECT count(*) FROM observations"), 1);
}

TEST(UncertaintyServiceValidation, MalformedMessagesOverDdsLeaveTheServiceAliveAndScoring) {
  constexpr int kDomain = 112;
  uncertainty::ServiceConfig config;
  config.status_period = 100ms;
  config.tracker.hold_unknown = 1000ms;
  auto service_participant = participant_on(kDomain, "uncertainty-under-test");
  uncertainty::UncertaintyService service(service_participant, config);
  Running loop(service);

  auto peer = participant_on(kDomain, "foreign-participant");
  auto events = peer.make_writer<topics::EpisodeEvent>();
  auto outputs = peer.make_writer<topics::PolicyOutput>();
  auto scores = peer.make_reader<topics::Uncertainty>();
  auto status = peer.make_reader<topics::ServiceStatus>();
  ASSERT_TRUE(matched(events) && matched(outputs) && matched(scores) && matched(status));
  std::mt19937_64 rng(6);
  const Malformed m(rng);
  // What used to end the process: a start whose max_steps the tracker cast to int.
  ASSERT_TRUE(events.write(m.huge_max_steps));
  ASSERT_TRUE(events.write(m.zero_max_steps));
  ASSERT_TRUE(events.write(m.empty_robot));
  ASSERT_TRUE(events.write(test::episode_event("bad", "bad-ep")));
  ASSERT_TRUE(outputs.write(good_output("bad", "bad-huge", 0, rng)));
  for (const auto* o :
       {&m.chunk_of_55, &m.step_minus_one, &m.nan_sigma, &m.nan_in_chunk, &m.oversize_id}) {
    ASSERT_TRUE(outputs.write(*o));
  }
  const auto drops = drops_of(status, "uncertainty", [](const auto& d) {
    return d.count("unknown_episode") && d.count("out_of_range") && d.at("out_of_range") >= 4;
  });
  EXPECT_EQ(drops.count("out_of_range") ? drops.at("out_of_range") : 0, 4u);
  EXPECT_EQ(drops.count("non_finite") ? drops.at("non_finite") : 0, 2u);
  EXPECT_EQ(drops.count("size_mismatch") ? drops.at("size_mismatch") : 0, 1u);
  EXPECT_EQ(drops.count("empty_id") ? drops.at("empty_id") : 0, 1u);
  EXPECT_EQ(drops.count("unknown_episode") ? drops.at("unknown_episode") : 0, 1u);

  // Still alive, and scoring another robot.
  ASSERT_TRUE(events.write(test::episode_event("good", "good-ep")));
  std::vector<topics::Uncertainty> good;
  for (std::uint32_t q = 0; q < 3; ++q) {
    ASSERT_TRUE(outputs.write(good_output("good", "good-ep", 4 * q, rng)));
    const auto end = std::chrono::steady_clock::now() + 10s;
    while (good.size() <= q && std::chrono::steady_clock::now() < end) {
      for (auto& u : scores.take()) {
        if (u.robot_id() == "good") good.push_back(std::move(u));
      }
      std::this_thread::sleep_for(5ms);
    }
  }
  ASSERT_EQ(good.size(), 3u);
  EXPECT_EQ(good[2].query(), 2u);
  EXPECT_TRUE(std::isfinite(good[2].perturbation().window()));
  loop.stop();
}

// An observation the policy can run: good_observation's, with both cameras at the
// model's image size.
topics::Observation model_observation(const std::string& robot, const std::string& episode,
                                      std::uint32_t step, int size) {
  auto o = good_observation(robot, episode, step);
  o.images().clear();
  for (const char* camera : {"agentview", "wrist"}) {
    topics::Image image;
    image.camera(camera);
    image.width(std::uint16_t(size));
    image.height(std::uint16_t(size));
    image.encoding("rgb8");
    image.data().assign(std::size_t(size) * size * 3, 100);
    o.images().push_back(image);
  }
  return o;
}

// The policy refuses what every other reader refuses: an observation with NaN proprio
// is dropped as non_finite (no query runs on it), and the next good one is answered.
TEST(PolicyServiceValidation, AnObservationWithNaNIsRefusedAndTheNextOneAnswered) {
  constexpr int kDomain = 114;
  const auto weights = testing::tiny_model();
  policy::PolicyConfig config;
  config.model_id = "tiny";
  config.defaults.query.K = 2;
  config.status_period = 100ms;
  auto service_participant = participant_on(kDomain, "policy-under-test");
  policy::PolicyService service(service_participant, weights, config);
  Running loop(service);

  auto peer = participant_on(kDomain, "foreign-participant");
  auto events = peer.make_writer<topics::EpisodeEvent>();
  auto observations = peer.make_writer<topics::Observation>();
  auto answers = peer.make_reader<topics::PolicyOutput>();
  auto status = peer.make_reader<topics::ServiceStatus>();
  ASSERT_TRUE(matched(events) && matched(observations) && matched(answers) && matched(status));
  ASSERT_TRUE(events.write(test::episode_event("r", "ep")));
  auto observation = [&](std::uint32_t step) {
    return model_observation("r", "ep", step, weights.config.image_size);
  };
  auto poisoned = observation(0);
  poisoned.proprio()[3] = std::nanf("");
  std::this_thread::sleep_for(200ms);  // the start before the observations
  ASSERT_TRUE(observations.write(poisoned));
  ASSERT_TRUE(observations.write(observation(4)));
  std::vector<topics::PolicyOutput> got;
  const auto end = std::chrono::steady_clock::now() + 10s;
  while (got.empty() && std::chrono::steady_clock::now() < end) {
    for (auto& a : answers.take()) got.push_back(std::move(a));
    std::this_thread::sleep_for(5ms);
  }
  ASSERT_EQ(got.size(), 1u);
  EXPECT_EQ(got[0].step(), 4u);  // the poisoned step 0 got no answer
  const auto drops =
      drops_of(status, "policy", [](const auto& d) { return d.count("non_finite"); });
  EXPECT_EQ(drops.count("non_finite") ? drops.at("non_finite") : 0, 1u);
  loop.stop();
}

// An observation that overtakes its episode's start (two writers, which DDS does not order)
// is answered when the start comes, not dropped: its robot waits for that answer. Only a
// held observation that a newer one replaces is counted unknown_episode.
TEST(PolicyServiceValidation, AnObservationThatOvertakesItsStartIsAnsweredWhenTheStartComes) {
  constexpr int kDomain = 116;
  const auto weights = testing::tiny_model();
  policy::PolicyConfig config;
  config.model_id = "tiny";
  config.defaults.query.K = 2;
  config.status_period = 100ms;
  auto service_participant = participant_on(kDomain, "policy-under-test");
  policy::PolicyService service(service_participant, weights, config);
  Running loop(service);

  auto peer = participant_on(kDomain, "robot");
  auto events = peer.make_writer<topics::EpisodeEvent>();
  auto observations = peer.make_writer<topics::Observation>();
  auto answers = peer.make_reader<topics::PolicyOutput>();
  auto status = peer.make_reader<topics::ServiceStatus>();
  ASSERT_TRUE(matched(events) && matched(observations) && matched(answers) && matched(status));
  auto observation = [&](const std::string& episode, std::uint32_t step) {
    return model_observation("r", episode, step, weights.config.image_size);
  };
  ASSERT_TRUE(observations.write(observation("stale", 0)));  // replaced: counted
  ASSERT_TRUE(observations.write(observation("ep", 0)));     // before its start
  std::this_thread::sleep_for(300ms);
  ASSERT_TRUE(events.write(test::episode_event("r", "ep")));
  std::vector<topics::PolicyOutput> got;
  const auto end = std::chrono::steady_clock::now() + 10s;
  while (got.empty() && std::chrono::steady_clock::now() < end) {
    for (auto& a : answers.take()) got.push_back(std::move(a));
    std::this_thread::sleep_for(5ms);
  }
  ASSERT_EQ(got.size(), 1u);
  EXPECT_EQ(got[0].episode_id(), "ep");
  EXPECT_EQ(got[0].step(), 0u);
  const auto drops =
      drops_of(status, "policy", [](const auto& d) { return d.count("unknown_episode"); });
  EXPECT_EQ(drops.count("unknown_episode") ? drops.at("unknown_episode") : 0, 1u);
  loop.stop();
}

// Robots in lock-step are answered by one forward pass, each as its own query() would
// answer it: at step 0 nobody has been answered, so each is answered at once; at step 1
// the three are expected and go out as one batch (one inference time for all three),
// with the chunks of a local query() on states of the same seeds. A robot whose peers
// stay silent is answered after batch_wait.
TEST(PolicyServiceBatching, LockStepRobotsShareOnePassAndGetTheirOwnAnswers) {
  constexpr int kDomain = 171;
  const auto weights = testing::tiny_model();
  policy::PolicyConfig config;
  config.model_id = "tiny";
  config.defaults.query.K = 2;
  config.max_batch = 4;
  config.batch_wait = 300ms;  // long, so the batch cannot split on a busy machine
  auto service_participant = participant_on(kDomain, "policy-under-test");
  policy::PolicyService service(service_participant, weights, config);
  Running loop(service);

  auto peer = participant_on(kDomain, "lock-step-robots");
  auto events = peer.make_writer<topics::EpisodeEvent>();
  auto observations = peer.make_writer<topics::Observation>();
  auto answers = peer.make_reader<topics::PolicyOutput>();
  ASSERT_TRUE(matched(events) && matched(observations) && matched(answers));
  const std::vector<std::string> robots = {"r1", "r2", "r3"};
  for (std::size_t i = 0; i < robots.size(); ++i) {
    auto e = test::episode_event(robots[i], "ep-" + robots[i]);
    e.seed(500 + i);
    ASSERT_TRUE(events.write(e));
  }
  std::this_thread::sleep_for(200ms);  // the starts before the observations
  auto observation = [&](std::size_t i, std::uint32_t step) {
    auto o = model_observation(robots[i], "ep-" + robots[i], step, weights.config.image_size);
    o.proprio()[0] = 0.1f * float(i) + 0.01f * float(step);
    o.images()[0].data()[7] = std::uint8_t(30 * i);
    return o;
  };
  auto answers_for = [&](std::size_t n) {
    std::vector<topics::PolicyOutput> got;
    const auto end = std::chrono::steady_clock::now() + 10s;
    while (got.size() < n && std::chrono::steady_clock::now() < end) {
      for (auto& a : answers.take()) got.push_back(std::move(a));
      std::this_thread::sleep_for(5ms);
    }
    return got;
  };
  std::map<std::string, std::vector<topics::PolicyOutput>> by_robot;
  for (std::uint32_t step : {0u, 1u}) {
    for (std::size_t i = 0; i < robots.size(); ++i)
      ASSERT_TRUE(observations.write(observation(i, step)));
    const auto got = answers_for(robots.size());
    ASSERT_EQ(got.size(), robots.size()) << "step " << step;
    for (const auto& a : got) {
      EXPECT_EQ(a.step(), step);
      by_robot[a.robot_id()].push_back(a);
    }
    if (step == 1) {  // one pass: its time is every member's inference time
      for (const auto& a : got) EXPECT_EQ(a.inference_ms(), got[0].inference_ms()) << a.robot_id();
    }
  }
  for (std::size_t i = 0; i < robots.size(); ++i) {
    model::QueryConfig q = config.defaults.query;
    model::InferenceState state(weights, q, 500 + i);
    const auto& got = by_robot[robots[i]];
    ASSERT_EQ(got.size(), 2u) << robots[i];
    for (std::uint32_t step : {0u, 1u}) {
      const auto o = observation(i, step);
      model::Observation input;
      input.agentview = o.images()[0].data().data();
      input.wrist = o.images()[1].data().data();
      input.image_size = weights.config.image_size;
      std::copy(o.proprio().begin(), o.proprio().end(), input.proprio.begin());
      input.instruction = o.instruction();
      model::QueryResult want;
      model::query(weights, state, input, want);
      // Float rounding: the batch puts the robot's rows elsewhere (model_test's QueryBatch).
      for (std::size_t k = 0; k < want.nominal.size(); ++k)
        EXPECT_NEAR(got[step].nominal()[k], want.nominal[k], 1e-5) << robots[i] << " step " << step;
      ASSERT_EQ(got[step].perturbed().size(), want.perturbed.size());
      for (std::size_t k = 0; k < want.perturbed.size(); ++k)
        EXPECT_NEAR(got[step].perturbed()[k], want.perturbed[k], 1e-5) << robots[i];
      ASSERT_EQ(got[step].sampled().size(), want.sampled.size());
      for (std::size_t k = 0; k < want.sampled.size(); ++k)
        EXPECT_NEAR(got[step].sampled()[k], want.sampled[k], 1e-5) << robots[i];
    }
  }
  // r1 alone: r2 and r3 stay silent, so it is answered once batch_wait has passed.
  const auto sent = std::chrono::steady_clock::now();
  ASSERT_TRUE(observations.write(observation(0, 2)));
  const auto got = answers_for(1);
  ASSERT_EQ(got.size(), 1u);
  EXPECT_EQ(got[0].robot_id(), "r1");
  EXPECT_EQ(got[0].step(), 2u);
  EXPECT_GE(std::chrono::steady_clock::now() - sent, 250ms);
  loop.stop();
}

}  // namespace
}  // namespace qualm
