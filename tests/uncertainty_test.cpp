// Tests of the uncertainty service's logic without DDS: the tracker (monitors per robot
// and episode, drops by reason) and the calibration file.
#include "uq/uncertainty.hpp"
#include "services/uncertainty/tracker.hpp"
#include "tests/topic_samples.hpp"
#include "uq/calibration.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <random>
#include <set>

namespace qualm::uncertainty {
namespace {

// The calibration file is qualm::uq's (uq/calibration.hpp); the service reads it.
using uq::Calibration;
using uq::load_calibration;
using uq::save_calibration;
using uq::ThresholdEntry;

constexpr int H = 8, D = 7;

// Chunks around 0: perturbed spread `spread`, sampled spread / 10 (none unless `sampled`).
topics::PolicyOutput output(const std::string& robot, const std::string& episode,
                            std::uint32_t step, int k, float spread, bool sampled,
                            std::mt19937_64& rng) {
  return test::policy_output(robot, episode, step, k, {0.f, spread, sampled ? 0.1f * spread : -1.f},
                             rng);
}

std::string temp_path(const std::string& name) {
  return (std::filesystem::temp_directory_path() /
          ("qualm-" + std::to_string(::getpid()) + "-" + name))
      .string();
}

TEST(Tracker, EarlyScoreAndFirstAlertStepMatchTheMonitor) {
  TrackerConfig config;
  config.perturbation_threshold = 0.5;
  UncertaintyTracker tracker(config);
  std::optional<DropReason> refused;
  tracker.on_episode_event(test::episode_event("r", "e", topics::EPISODE_START, 20), &refused);
  ASSERT_FALSE(refused);
  std::mt19937_64 rng(1);
  uq::EpisodeMonitor reference({5, 20, 0.7, 0.5});
  int alerts = 0;
  for (int q = 0; q < 10; ++q) {
    auto o = output("r", "e", std::uint32_t(2 * q), 5, 0.2f * float(q), true, rng);
    const auto expected = reference.push(2 * q, o.perturbed(), {5, H, D});
    const auto out = tracker.on_policy_output(o);
    ASSERT_TRUE(out.uncertainty);
    EXPECT_EQ(out.uncertainty->perturbation().window(), expected.window);
    EXPECT_EQ(out.uncertainty->perturbation().alert(), expected.alert);
    alerts += int(out.alerts.size());
    if (!out.alerts.empty()) {
      EXPECT_EQ(int(out.alerts[0].step()), reference.first_alert_step());
    }
  }
  EXPECT_EQ(alerts, 1);
}

TEST(Tracker, DeterministicHeadHasNoSamplingScore) {
  UncertaintyTracker tracker({});
  tracker.on_episode_event(test::episode_event("r", "e", topics::EPISODE_START));
  std::mt19937_64 rng(2);
  const auto out = tracker.on_policy_output(output("r", "e", 0, 3, 0.1f, false, rng));
  ASSERT_TRUE(out.uncertainty);
  EXPECT_TRUE(out.uncertainty->perturbation().valid());
  EXPECT_FALSE(out.uncertainty->sampling().valid());
  EXPECT_FALSE(tracker.has_thresholds());
}

TEST(Tracker, EndForgetsTheEpisodeAfterGraceAndLaterOutputsAreUnknown) {
  TrackerConfig config;
  config.keep_ended = std::chrono::milliseconds(0);
  UncertaintyTracker tracker(config);
  std::mt19937_64 rng(3);
  tracker.on_episode_event(test::episode_event("r", "e1", topics::EPISODE_START));
  EXPECT_TRUE(tracker.on_policy_output(output("r", "e1", 0, 2, 0.1f, true, rng)).uncertainty);
  tracker.on_episode_event(test::episode_event("r", "e1", topics::EPISODE_END));
  EXPECT_EQ(tracker.open_episodes(), 0u);
  // Within the grace, an output that crossed the end on the wire still counts.
  EXPECT_TRUE(tracker.on_policy_output(output("r", "e1", 4, 2, 0.1f, true, rng)).uncertainty);
  tracker.expire_held();
  const auto late = tracker.on_policy_output(output("r", "e1", 8, 2, 0.1f, true, rng));
  EXPECT_EQ(late.dropped, DropReason::kUnknownEpisode);
  // Restarting an ended id begins it afresh.
  tracker.on_episode_event(test::episode_event("r", "e1", topics::EPISODE_START));
  EXPECT_EQ(tracker.on_policy_output(output("r", "e1", 0, 2, 0.1f, true, rng)).uncertainty->query(),
            0u);
  tracker.on_episode_event(test::episode_event("r", "e1", topics::EPISODE_END));
  // A new episode starts with a fresh window and step counter.
  tracker.on_episode_event(test::episode_event("r", "e2", topics::EPISODE_START));
  const auto first = tracker.on_policy_output(output("r", "e2", 0, 2, 0.1f, true, rng));
  ASSERT_TRUE(first.uncertainty);
  EXPECT_EQ(first.uncertainty->query(), 0u);
  EXPECT_EQ(first.uncertainty->perturbation().window(), first.uncertainty->perturbation().chunk());
}

TEST(Tracker, DropsAreCountedByReasonAndChangeNothingElse) {
  UncertaintyTracker tracker({});
  std::mt19937_64 rng(4);
  tracker.on_episode_event(test::episode_event("r", "e", topics::EPISODE_START));
  auto ok = tracker.on_policy_output(output("r", "e", 8, 2, 0.1f, true, rng));
  ASSERT_TRUE(ok.uncertainty);
  const double window = ok.uncertainty->perturbation().window();

  auto bad_size = output("r", "e", 12, 2, 0.1f, true, rng);
  bad_size.sampled().resize(3);
  EXPECT_EQ(tracker.on_policy_output(bad_size).dropped, DropReason::kSizeMismatch);
  auto inf = output("r", "e", 12, 2, 0.1f, true, rng);
  inf.perturbed()[0] = INFINITY;
  EXPECT_EQ(tracker.on_policy_output(inf).dropped, DropReason::kNonFinite);
  EXPECT_EQ(tracker.on_policy_output(output("r", "e", 8, 2, 0.1f, true, rng)).dropped,
            DropReason::kStepNotIncreasing);
  auto zero_k = output("r", "e", 12, 2, 0.1f, true, rng);
  zero_k.samples(0);
  EXPECT_EQ(tracker.on_policy_output(zero_k).dropped, DropReason::kOutOfRange);
  auto malformed = test::episode_event("", "e", topics::EPISODE_START);
  std::optional<DropReason> refused;
  tracker.on_episode_event(malformed, &refused);
  EXPECT_EQ(refused, DropReason::kEmptyId);
  EXPECT_EQ(tracker.dropped_total(), 5u);

  // The episode's state is untouched: the next good query continues the same window.
  const auto next = tracker.on_policy_output(output("r", "e", 12, 2, 0.0f, true, rng));
  ASSERT_TRUE(next.uncertainty);
  EXPECT_EQ(next.uncertainty->query(), 1u);
  EXPECT_DOUBLE_EQ(next.uncertainty->perturbation().window(), window / 2);
}

TEST(Tracker, OutputsThatOvertakeTheirStartAreHeldThenScoredInOrder) {
  TrackerConfig config;
  config.hold_unknown = std::chrono::milliseconds(0);  // expire_held() drops at once
  UncertaintyTracker tracker(config);
  std::mt19937_64 rng(6);
  std::vector<topics::PolicyOutput> early;
  for (int q : {1, 0, 2})
    early.push_back(output("r", "e", std::uint32_t(4 * q), 3, 0.1f, true, rng));
  for (const auto& o : early) EXPECT_TRUE(tracker.on_policy_output(o).held);
  EXPECT_TRUE(tracker.on_policy_output(output("r", "other", 0, 3, 0.1f, true, rng)).held);
  const auto replayed =
      tracker.on_episode_event(test::episode_event("r", "e", topics::EPISODE_START));
  ASSERT_EQ(replayed.size(), 3u);
  for (int q = 0; q < 3; ++q) {
    ASSERT_TRUE(replayed[q].uncertainty);
    EXPECT_EQ(replayed[q].uncertainty->step(), std::uint32_t(4 * q));
    EXPECT_EQ(replayed[q].uncertainty->query(), std::uint32_t(q));
  }
  EXPECT_EQ(tracker.received(), 5u);  // each output counted once, the event once
  EXPECT_EQ(tracker.dropped_total(), 0u);
  tracker.expire_held();  // "other" never started
  EXPECT_EQ(tracker.dropped(DropReason::kUnknownEpisode), 1u);
}

TEST(Calibration, RoundTripsAndSelectsByMethodKSigmaAlpha) {
  Calibration c;
  c.model_id = "flow-v1";
  c.thresholds = {{"perturbation", 5, 0.25, 5, 0.1, 0.02, 100},
                  {"perturbation", 5, 0.25, 5, 0.05, 0.03, 100},
                  {"sampling", 5, 0.0, 5, 0.1, 0.01, 100},
                  {"perturbation", 2, 0.25, 5, 0.1, INFINITY, 3}};
  const std::string path = temp_path("calibration.json");
  save_calibration(c, path);
  const Calibration back = load_calibration(path);
  std::filesystem::remove(path);
  ASSERT_EQ(back.thresholds.size(), 4u);
  EXPECT_EQ(back.model_id, "flow-v1");
  EXPECT_DOUBLE_EQ(back.find("perturbation", 5, 0.25, 0.05, "flow-v1")->delta, 0.03);
  EXPECT_DOUBLE_EQ(back.find("sampling", 5, 0.9, 0.1, "")->delta, 0.01);  // sigma ignored
  EXPECT_TRUE(std::isinf(back.find("perturbation", 2, 0.25, 0.1, "flow-v1")->delta));
  EXPECT_FALSE(back.find("perturbation", 5, 0.5, 0.1, "flow-v1"));
  EXPECT_FALSE(back.find("perturbation", 5, 0.25, 0.1, "other-model"));

  // The tracker uses it: a threshold for K=5 sigma=0.25 alpha=0.1, none for K=3.
  TrackerConfig config;
  config.calibration = back;
  UncertaintyTracker tracker(config);
  tracker.on_episode_event(test::episode_event("r", "e", topics::EPISODE_START));
  std::mt19937_64 rng(5);
  auto o = output("r", "e", 0, 5, 0.1f, true, rng);
  o.model_id("flow-v1");
  const auto out = tracker.on_policy_output(o);
  EXPECT_DOUBLE_EQ(out.uncertainty->perturbation().threshold(), 0.02);
  EXPECT_DOUBLE_EQ(out.uncertainty->sampling().threshold(), 0.01);
}

// A calibration for model "flow-v1" at K = 5, sigma = 0.25, T_w = 5, alpha = 0.1 only.
Calibration one_setting_calibration() {
  Calibration c;
  c.model_id = "flow-v1";
  c.thresholds = {{"perturbation", 5, 0.25, 5, 0.1, 0.02, 100},
                  {"sampling", 5, 0.0, 5, 0.1, 0.01, 100}};
  return c;
}

TEST(Calibration, AThresholdOnlyAppliesToTheWindowItWasCalibratedWith) {
  const Calibration c = one_setting_calibration();
  EXPECT_TRUE(c.find("perturbation", 5, 0.25, 0.1, "flow-v1", 5));
  EXPECT_FALSE(c.find("perturbation", 5, 0.25, 0.1, "flow-v1", 10));
  EXPECT_TRUE(c.find("perturbation", 5, 0.25, 0.1, "flow-v1"));  // window not asked
}

TEST(Deployment, RefusesAnotherModelsCalibrationAndSettingsWithoutAThreshold) {
  TrackerConfig config;
  config.calibration = one_setting_calibration();
  const std::string path = temp_path("robots.json");
  std::ofstream(path) << R"({"defaults": {"K": 5, "sigma": 0.25},
                            "robots": {"robot-1": {"K": 2}, "robot-2": {"window": 10},
                                       "robot-3": {}}})";
  const auto robots = dds::read_robot_config(path);
  std::filesystem::remove(path);
  auto refusal = [&](const std::string& model, const std::set<std::string>& served) {
    try {
      check_deployment(config, model, &robots, served);
    } catch (const std::runtime_error& e) {
      return std::string(e.what());
    }
    return std::string();
  };
  // Another model's file: nothing in it could apply.
  EXPECT_NE(refusal("flow-kp3", {"robot-3"}).find("'flow-v1'"), std::string::npos);
  // K = 2 and T_w = 10 have no threshold; both robots are named, robot-3 is not.
  const std::string why = refusal("flow-v1", {});
  EXPECT_NE(why.find("robot-1 (K=2 sigma=0.25 T_w=5)"), std::string::npos) << why;
  EXPECT_NE(why.find("robot-2 (K=5 sigma=0.25 T_w=10)"), std::string::npos) << why;
  EXPECT_EQ(why.find("robot-3"), std::string::npos) << why;
  // A service that serves only calibrated robots starts.
  EXPECT_EQ(refusal("flow-v1", {"robot-3"}), "");
  EXPECT_EQ(refusal("", {"robot-3", "robot-9"}), "");  // robot-9: the defaults
  // An explicit threshold covers every setting; no calibration: nothing to check.
  TrackerConfig flagged = config;
  flagged.perturbation_threshold = 0.05;
  EXPECT_NO_THROW(check_deployment(flagged, "flow-v1", &robots, {}));
  EXPECT_NO_THROW(check_deployment(TrackerConfig{}, "flow-v1", &robots, {}));
}

TEST(Deployment, ShippedUnitsConfigAndCalibrationAgree) {
  // deploy/robot-config.json with the calibration of the model the policy unit serves:
  // every robot it configures must be able to alert.
  const std::string src = std::getenv("QUALM_SOURCE_DIR") ? std::getenv("QUALM_SOURCE_DIR") : ".";
  TrackerConfig config;
  config.calibration = load_calibration(src + "/models/flow-kp3.calibration.json");
  const auto robots = dds::read_robot_config(src + "/deploy/robot-config.json");
  EXPECT_NO_THROW(check_deployment(config, "flow-kp3", &robots, {}));
  EXPECT_TRUE(check_deployment(config, "flow-kp3", &robots, {}).empty())
      << "every robot of the shipped config sets K and sigma, so all are checked";
}

TEST(Health, ErrorWhileOutputsArriveThatNoThresholdCoversThenOkAgain) {
  TrackerConfig config;
  config.calibration = one_setting_calibration();
  // Alerting on perturbation as asked (no fused fallback to report).
  config.alert_methods = {"perturbation"};
  UncertaintyTracker tracker(config);
  EXPECT_EQ(tracker.take_health().state, "ok");
  std::mt19937_64 rng(3);
  tracker.on_episode_event(test::episode_event("robot-1", "e1", topics::EPISODE_START));
  auto o = output("robot-1", "e1", 0, 2, 0.1f, true, rng);  // K = 2: not calibrated
  o.model_id("flow-v1");
  ASSERT_TRUE(tracker.on_policy_output(o).uncertainty);
  const Health h = tracker.take_health();
  EXPECT_EQ(h.state, "error");
  EXPECT_NE(h.detail.find("robot-1 perturbation K=2 sigma=0.25 T_w=5 model=flow-v1"),
            std::string::npos)
      << h.detail;
  EXPECT_EQ(h.robots, std::set<std::string>{"robot-1"});
  // Said every period while such outputs keep coming, not once.
  o.step(4);
  tracker.on_policy_output(o);
  EXPECT_EQ(tracker.take_health().state, "error");
  // A period without them is ok; a calibrated robot never raises it.
  EXPECT_EQ(tracker.take_health().state, "ok");
  tracker.on_episode_event(test::episode_event("robot-2", "e2", topics::EPISODE_START));
  auto good = output("robot-2", "e2", 0, 5, 0.1f, true, rng);
  good.model_id("flow-v1");
  tracker.on_policy_output(good);
  EXPECT_EQ(tracker.take_health().state, "ok");
  // Another model's outputs cannot alert either.
  tracker.on_episode_event(test::episode_event("robot-3", "e3", topics::EPISODE_START));
  auto other = output("robot-3", "e3", 0, 5, 0.1f, true, rng);
  other.model_id("synthetic");
  tracker.on_policy_output(other);
  EXPECT_EQ(tracker.take_health().state, "error");
}

TEST(Health, DegradedWithoutAnyThresholdAndPerRobotWindow) {
  TrackerConfig config;
  config.window_per_robot["slow"] = 2;
  UncertaintyTracker tracker(config);
  EXPECT_EQ(tracker.take_health().state, "degraded");
  EXPECT_EQ(tracker.window_for("slow"), 2);
  EXPECT_EQ(tracker.window_for("other"), 5);
  // The window is the robot's: U_t is the mean of the last 2 u_t for "slow".
  tracker.on_episode_event(test::episode_event("slow", "e", topics::EPISODE_START));
  std::mt19937_64 rng(4);
  std::vector<double> u;
  for (int q = 0; q < 3; ++q) {
    const auto out = tracker.on_policy_output(
        output("slow", "e", std::uint32_t(q), 5, 0.1f * float(q + 1), false, rng));
    u.push_back(out.uncertainty->perturbation().chunk());
    if (q == 2) {
      EXPECT_DOUBLE_EQ(out.uncertainty->perturbation().window(), (u[1] + u[2]) / 2);
    }
  }
}

// A policy output whose nominal chunk is N(0, 1) noise, so consecutive chunks disagree.
topics::PolicyOutput random_nominal(const std::string& robot, const std::string& episode,
                                    std::uint32_t step, std::mt19937_64& rng,
                                    const std::string& model = "flow-v1") {
  auto o = output(robot, episode, step, 5, 0.1f, true, rng);
  std::normal_distribution<float> noise(0.f, 1.f);
  for (auto& x : o.nominal()) x = noise(rng);
  o.model_id(model);
  return o;
}

// One_setting_calibration as a version 2 file: references for every member at K = 5,
// sigma = 0.25, T_w = 5 and the Bonferroni fused threshold -ln(0.1) at alpha 0.1.
Calibration fused_calibration() {
  Calibration c = one_setting_calibration();
  c.fusion = uq::FusionRule::bonferroni;
  c.thresholds.push_back({"consistency", 0, 0.0, 5, 0.1, 0.5, 100});
  c.thresholds.push_back({"fused", 5, 0.25, 5, 0.1, -std::log(0.1), 100});
  std::vector<double> ramp(100);
  for (int i = 0; i < 100; ++i) ramp[i] = 0.0002 * i;
  c.references = {{"perturbation", 5, 0.25, 5, ramp},
                  {"sampling", 5, 0.0, 5, ramp},
                  {"consistency", 0, 0.0, 5, std::vector<double>(100, 0.3)}};
  return c;
}

TEST(Consistency, EqualsTheOverlapDisagreementOfConsecutiveNominalChunksAsOffline) {
  EXPECT_EQ(consistency_window({}), 1);  // eval::RolloutConfig's, without a calibration
  TrackerConfig calibrated;
  calibrated.calibration = fused_calibration();
  EXPECT_EQ(consistency_window(calibrated), 5);  // its consistency reference's
  TrackerConfig config;
  config.consistency_window = 3;  // so the window is not the identity
  UncertaintyTracker tracker(config);
  tracker.on_episode_event(test::episode_event("r", "e", topics::EPISODE_START));
  std::mt19937_64 rng(11);
  // Queries 4 steps apart (the robot's open loop), one 2 apart: shift = step difference.
  const std::vector<std::uint32_t> steps = {0, 4, 8, 10, 14, 18, 22};
  std::vector<topics::PolicyOutput> outputs;
  std::vector<double> u_offline;  // as eval/rollout.cpp computes it for these chunks
  for (std::size_t q = 0; q < steps.size(); ++q) {
    outputs.push_back(random_nominal("r", "e", steps[q], rng));
    u_offline.push_back(q == 0 ? 0.0
                               : uq::overlap_disagreement(outputs[q - 1].nominal(),
                                                          outputs[q].nominal(),
                                                          int(steps[q] - steps[q - 1]), H, D));
  }
  const auto window_offline = uq::windowed_scores(u_offline, 3);
  double running = -INFINITY;
  for (std::size_t q = 0; q < steps.size(); ++q) {
    const auto out = tracker.on_policy_output(outputs[q]);
    ASSERT_TRUE(out.uncertainty);
    const auto& c = out.uncertainty->consistency();
    ASSERT_TRUE(c.valid()) << q;
    // Exact: the same uq functions on the same floats, the window summed afresh both ways.
    EXPECT_EQ(c.chunk(), u_offline[q]) << q;
    EXPECT_EQ(c.window(), window_offline[q]) << q;
    running = std::max(running, window_offline[q]);
    EXPECT_EQ(c.running_max(), running) << q;
    if (q > 0) EXPECT_GT(c.chunk(), 0.0);  // random chunks disagree
  }
}

TEST(Consistency, AGapOfHStepsOrMoreIsInvalidAndNotPushed) {
  TrackerConfig config;
  config.consistency_window = 5;
  UncertaintyTracker tracker(config);
  tracker.on_episode_event(test::episode_event("r", "e", topics::EPISODE_START));
  std::mt19937_64 rng(12);
  auto a = random_nominal("r", "e", 0, rng);
  auto b = random_nominal("r", "e", 4, rng);
  auto gap = random_nominal("r", "e", 4 + H, rng);  // shift H: nothing overlaps
  auto c = random_nominal("r", "e", 8 + H, rng);
  tracker.on_policy_output(a);
  const auto ub = tracker.on_policy_output(b).uncertainty->consistency();
  const auto ugap = tracker.on_policy_output(gap).uncertainty->consistency();
  EXPECT_FALSE(ugap.valid());
  EXPECT_EQ(ugap.chunk(), 0.0);
  // The next query compares with the gap's chunk, and the window holds 0, u_b, u_c only.
  const auto uc = tracker.on_policy_output(c).uncertainty->consistency();
  ASSERT_TRUE(uc.valid());
  const double expected = uq::overlap_disagreement(gap.nominal(), c.nominal(), 4, H, D);
  EXPECT_EQ(uc.chunk(), expected);
  EXPECT_EQ(uc.window(), uq::windowed_scores(std::vector<double>{0.0, ub.chunk(), expected}, 5)[2]);
}

TEST(Fused, EqualsTheFusionStatisticOfTheRunningMaximaAndAlertsOnlyForTheAlertMethod) {
  TrackerConfig config;
  config.calibration = fused_calibration();  // alert_methods: fused (the default)
  UncertaintyTracker tracker(config);
  tracker.on_episode_event(test::episode_event("r", "e", topics::EPISODE_START));
  const uq::Fusion fusion = *config.calibration->fusion_for(
      {"perturbation", "sampling", "consistency"}, 5, 0.25, 5, "flow-v1");
  ASSERT_EQ(fusion.members().size(), 3u);
  std::mt19937_64 rng(13);
  std::vector<std::string> alerted;
  bool perturbation_flag = false;
  double previous = -INFINITY;
  for (int q = 0; q < 12; ++q) {
    // Spread grows: perturbation crosses 0.02 and the fused p-values fall.
    auto o = random_nominal("r", "e", std::uint32_t(4 * q), rng);
    std::normal_distribution<float> noise(0.f, 1.f);
    for (auto& x : o.perturbed()) x = 0.03f * float(q) * noise(rng);
    const auto out = tracker.on_policy_output(o);
    ASSERT_TRUE(out.uncertainty);
    const auto& u = *out.uncertainty;
    const auto& f = u.fused();
    ASSERT_TRUE(f.valid());
    // Exact: the same Fusion::statistic on the very running maxima the message carries.
    const double expected = fusion.statistic(std::vector<double>{
        u.perturbation().running_max(), u.sampling().running_max(), u.consistency().running_max()});
    EXPECT_EQ(f.chunk(), expected) << q;
    EXPECT_EQ(f.window(), expected);
    EXPECT_EQ(f.running_max(), expected);
    EXPECT_GE(f.running_max(), previous);  // never falls
    previous = f.running_max();
    EXPECT_DOUBLE_EQ(f.threshold(), -std::log(0.1));
    EXPECT_EQ(f.alert(), expected > -std::log(0.1));
    for (const auto& a : out.alerts) alerted.push_back(a.method());
    perturbation_flag = u.perturbation().alert();
  }
  // Perturbation crossed its threshold too (its flag is set) but only fused alerts.
  EXPECT_TRUE(perturbation_flag);
  EXPECT_EQ(alerted, std::vector<std::string>{"fused"});
  EXPECT_EQ(tracker.take_health().state, "ok");
}

TEST(Fused, TheAlertMethodsSelectWhichFailureAlertsArePublished) {
  TrackerConfig config;
  config.calibration = fused_calibration();
  config.alert_methods = {"perturbation", "sampling"};
  UncertaintyTracker tracker(config);
  tracker.on_episode_event(test::episode_event("r", "e", topics::EPISODE_START));
  std::mt19937_64 rng(14);
  std::set<std::string> alerted, flagged;
  for (int q = 0; q < 6; ++q) {
    // Perturbed spread 3, sampled 0.3: U far above both deltas (0.02, 0.01).
    auto o = output("r", "e", std::uint32_t(4 * q), 5, 3.0f, true, rng);
    o.model_id("flow-v1");
    const auto out = tracker.on_policy_output(o);
    for (const auto& a : out.alerts) alerted.insert(a.method());
    if (out.uncertainty->fused().alert()) flagged.insert("fused");
    if (out.uncertainty->perturbation().alert()) flagged.insert("perturbation");
  }
  EXPECT_EQ(alerted, (std::set<std::string>{"perturbation", "sampling"}));
  EXPECT_EQ(flagged, (std::set<std::string>{"fused", "perturbation"}));  // shown, not published
}

TEST(Fused, AVersion1CalibrationFallsBackToPerturbationAndReportsDegraded) {
  // A version 1 file: thresholds, no references.
  const std::string path = temp_path("v1.calibration.json");
  std::ofstream(path) << R"({"format": "qualm-calibration", "version": 1, "model_id": "flow-v1",
    "thresholds": [{"method": "perturbation", "K": 5, "sigma": 0.25, "window": 5,
                    "alpha": 0.1, "delta": 0.02, "N": 100}]})";
  TrackerConfig config;
  config.calibration = load_calibration(path);
  std::filesystem::remove(path);
  UncertaintyTracker tracker(config);
  EXPECT_EQ(tracker.take_health().state, "ok");
  tracker.on_episode_event(test::episode_event("robot-1", "e", topics::EPISODE_START));
  std::mt19937_64 rng(15);
  std::vector<std::string> alerted;
  for (int q = 0; q < 3; ++q) {
    auto o = output("robot-1", "e", std::uint32_t(4 * q), 5, 1.0f, true, rng);
    o.model_id("flow-v1");
    const auto out = tracker.on_policy_output(o);
    EXPECT_FALSE(out.uncertainty->fused().valid());
    EXPECT_TRUE(std::isinf(out.uncertainty->fused().threshold()));
    for (const auto& a : out.alerts) alerted.push_back(a.method());
  }
  EXPECT_EQ(alerted, std::vector<std::string>{"perturbation"});
  const Health h = tracker.take_health();
  EXPECT_EQ(h.state, "degraded");
  EXPECT_NE(h.detail.find("robot-1 K=5 sigma=0.25 T_w=5 model=flow-v1"), std::string::npos)
      << h.detail;
  EXPECT_NE(h.detail.find("version 1"), std::string::npos) << h.detail;
  EXPECT_NE(h.detail.find("alert on perturbation instead"), std::string::npos) << h.detail;
  EXPECT_EQ(h.robots, std::set<std::string>{"robot-1"});
  EXPECT_EQ(tracker.take_health().state, "ok");  // said while such outputs arrive
  // A fused threshold missing at these settings falls back the same way, naming it.
  TrackerConfig no_fused;
  no_fused.calibration = fused_calibration();
  std::erase_if(no_fused.calibration->thresholds,
                [](const ThresholdEntry& t) { return t.method == "fused"; });
  UncertaintyTracker other(no_fused);
  other.on_episode_event(test::episode_event("robot-2", "e2", topics::EPISODE_START));
  other.on_policy_output(random_nominal("robot-2", "e2", 0, rng));
  const Health h2 = other.take_health();
  EXPECT_EQ(h2.state, "degraded");
  EXPECT_NE(h2.detail.find("no fused threshold"), std::string::npos) << h2.detail;
}

TEST(Deployment, AFusedDetectorCoversSettingsWithoutAPerturbationThreshold) {
  TrackerConfig config;
  config.calibration = fused_calibration();
  std::erase_if(config.calibration->thresholds,
                [](const ThresholdEntry& t) { return t.method == "perturbation"; });
  const std::string path = temp_path("robots-fused.json");
  std::ofstream(path)
      << R"({"defaults": {"K": 5, "sigma": 0.25}, "robots": {"robot-1": {"K": 2}}})";
  const auto robots = dds::read_robot_config(path);
  std::filesystem::remove(path);
  EXPECT_NO_THROW(check_deployment(config, "flow-v1", &robots, {"robot-9"}));
  // Alerting on perturbation only: the same settings are not covered.
  TrackerConfig perturbation = config;
  perturbation.alert_methods = {"perturbation"};
  EXPECT_THROW(check_deployment(perturbation, "flow-v1", &robots, {"robot-9"}), std::runtime_error);
  // K = 2 has neither a fused detector nor a perturbation threshold.
  try {
    check_deployment(config, "flow-v1", &robots, {"robot-1"});
    ADD_FAILURE() << "accepted K = 2";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("neither a fused detector nor"), std::string::npos)
        << e.what();
  }
}

TEST(RobotConfig, NamesTheFileFieldAndReasonOfABadValue) {
  const std::string path = temp_path("robots-bad.json");
  auto error_of = [&](const std::string& text) {
    std::ofstream(path) << text;
    try {
      dds::read_robot_config(path);
    } catch (const std::runtime_error& e) {
      return std::string(e.what());
    }
    return std::string();
  };
  EXPECT_NE(error_of(R"({"robots": {"r": {"K": 0}}})").find("robots.r.K"), std::string::npos);
  EXPECT_NE(error_of(R"({"defaults": {"sigmaa": 0.1}})").find("defaults.sigmaa: unknown field"),
            std::string::npos);
  EXPECT_NE(
      error_of(R"({"defaults": {"window": "5"}})").find("defaults.window: has the wrong type"),
      std::string::npos);
  EXPECT_NE(error_of(R"({"robot": {}})").find("robot: unknown field"), std::string::npos);
  EXPECT_NE(error_of("[1, 2]").find("must be a JSON object"), std::string::npos);
  EXPECT_EQ(error_of(R"({"defaults": {"K": 3}, "robots": {"r": {"sigma": 0.1}}})"), "");
  const auto c = dds::read_robot_config(path);
  EXPECT_EQ(*c.settings_for("r").samples, 3);  // the defaults carry over
  EXPECT_FLOAT_EQ(*c.settings_for("r").sigma, 0.1f);
  EXPECT_FALSE(c.settings_for("other").sigma);
  std::filesystem::remove(path);
}

TEST(Calibration, BadFilesNameTheFieldAndReason) {
  const std::string path = temp_path("bad.json");
  auto expect_error = [&](const std::string& text, const std::string& needle) {
    std::ofstream(path) << text;
    try {
      load_calibration(path);
      ADD_FAILURE() << "accepted: " << text;
    } catch (const std::runtime_error& e) {
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
    }
  };
  expect_error("{not json", "not valid JSON");
  expect_error(R"({"format":"x","version":1,"thresholds":[]})", "format");
  expect_error(R"({"format":"qualm-calibration","version":9,"thresholds":[]})", "version");
  expect_error(R"({"format":"qualm-calibration","version":1,"thresholds":[{"method":"dropout"}]})",
               "thresholds[0].method");
  expect_error(
      R"({"format":"qualm-calibration","version":1,"thresholds":[{"method":"sampling","K":5,"alpha":2,"delta":1}]})",
      "thresholds[0].alpha");
  expect_error(
      R"({"format":"qualm-calibration","version":1,"thresholds":[{"method":"sampling","K":"five","alpha":0.1,"delta":1}]})",
      "thresholds[0].K");
  std::filesystem::remove(path);
  EXPECT_THROW(load_calibration("/nonexistent/calibration.json"), std::runtime_error);
}

}  // namespace
}  // namespace qualm::uncertainty
