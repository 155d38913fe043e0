// qualm::replay: replaying recorded episodes reproduces what was recorded when nothing
// changed, and shows the change when something did.
//
// Most tests share a database recorded in-process (sim + model::query + the uncertainty
// tracker into storage::EpisodeWriter, the path the services take without the DDS hops).
// Two tests run the real services over DDS, each on its own domain: one records through
// robot, policy, uncertainty and storage services (domain 75) and re-scores offline; one
// replays the shared recording open loop to policy and uncertainty services (domain 76).
// Both must reproduce the stored scores exactly.
#include "model/build_info.hpp"
#include "model/layers.hpp"
#include "replay/compare.hpp"
#include "replay/dds_replay.hpp"
#include "replay/recording.hpp"
#include "replay/rescore.hpp"
#include "services/policy/policy_service.hpp"
#include "services/robot/robot_service.hpp"
#include "services/storage/storage_service.hpp"
#include "services/uncertainty/service.hpp"
#include "storage/writer.hpp"
#include "tests/child_process.hpp"
#include "tests/tiny_model.hpp"
#include "uq/calibration.hpp"
#include "uq/uncertainty.hpp"

#include <gtest/gtest.h>

#include <unistd.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <thread>

namespace qualm {
namespace {

namespace fs = std::filesystem;

constexpr int kK = 3;
constexpr float kSigma = 0.25f;
constexpr double kThreshold = 0.0;  // every episode alerts at its first query

std::string scene_dir() {
  const char* src = std::getenv("QUALM_SOURCE_DIR");
  return std::string(src ? src : ".") + "/scenes";
}

storage::MethodScores scores_of(const topics::MethodScore& m) {
  return {m.valid(), m.chunk(), m.window(), m.running_max(), m.threshold(), m.alert()};
}

// The calibration the recording's uncertainty code runs with: the fused detector's
// references at the recorded settings (log-spaced over many decades, so the tiny model's
// scores fall inside whatever their scale), consistency and fused thresholds, and the
// perturbation threshold the recording alerts at.
uq::Calibration tiny_calibration() {
  uq::Calibration c;
  c.model_id = "tiny";
  c.fusion = uq::FusionRule::bonferroni;
  std::vector<double> reference;
  for (int i = 0; i < 60; ++i) reference.push_back(std::pow(10.0, -9.0 + 0.15 * i));
  c.references = {{"perturbation", kK, kSigma, 5, reference},
                  {"sampling", kK, 0.0, 5, reference},
                  {"consistency", 0, 0.0, 1, reference}};  // T_w 1, eval's
  c.thresholds = {{"perturbation", kK, kSigma, 5, 0.1, kThreshold, 60},
                  {"consistency", 0, 0.0, 1, 0.1, 1e-4, 60},
                  {"fused", kK, kSigma, 5, 0.1, -std::log(0.1), 60}};
  return c;
}

// One episode the way robot + policy + uncertainty + storage record it: observations at
// every query step (frames as PNG), the policy's chunks from an InferenceState seeded by
// the episode seed, the tracker's scores and alerts, the outcome.
void record_episode(storage::EpisodeWriter& writer, const model::Weights& weights,
                    const sim::SceneLibrary& library, const std::string& suite, int task,
                    std::uint64_t seed, const std::string& episode_id) {
  const std::string robot = "robot-1";
  sim::Episode ep(library, suite, task, seed, {64, 64});
  writer.put(storage::EpisodeStartRecord{episode_id, robot, suite, "", task, seed, ep.instruction(),
                                         ep.max_steps(), "tiny", 1});
  uncertainty::TrackerConfig tc;
  tc.perturbation_threshold = kThreshold;
  tc.calibration = tiny_calibration();
  uncertainty::UncertaintyTracker tracker(tc);
  topics::EpisodeEvent start;
  start.robot_id(robot);
  start.version(topics::TOPIC_VERSION);
  start.episode_id(episode_id);
  start.phase(topics::EPISODE_START);
  start.max_steps(std::uint32_t(ep.max_steps()));
  tracker.on_episode_event(start);
  model::QueryConfig q;
  q.K = kK;
  q.sigma = kSigma;
  model::InferenceState state(weights, q, seed);
  model::QueryResult r;
  while (!ep.done()) {
    const sim::Observation& obs = ep.observation();
    const int step = ep.steps();
    storage::ObservationRecord o{
        episode_id, robot, step, 2, {obs.proprio.begin(), obs.proprio.end()}, {}};
    o.frames.push_back(
        {"agentview", 64, 64, replay::encode_png_rgb8(obs.agentview.pixels, 64, 64)});
    o.frames.push_back({"wrist", 64, 64, replay::encode_png_rgb8(obs.wrist.pixels, 64, 64)});
    writer.put(std::move(o));
    model::Observation in;
    in.agentview = obs.agentview.pixels.data();
    in.wrist = obs.wrist.pixels.data();
    in.proprio = obs.proprio;
    in.instruction = obs.instruction;
    model::query(weights, state, in, r);
    topics::PolicyOutput p;
    p.robot_id(robot);
    p.version(topics::TOPIC_VERSION);
    p.episode_id(episode_id);
    p.step(std::uint32_t(step));
    p.model_id("tiny");
    p.head("flow");
    p.horizon(std::uint16_t(r.H));
    p.action_dim(std::uint16_t(r.d));
    p.samples(std::uint16_t(r.K));
    p.sigma(kSigma);
    p.nominal(r.nominal);
    p.perturbed(r.perturbed);
    p.sampled(r.sampled);
    writer.put(storage::ChunkRecord{episode_id, robot, step, "tiny", "flow", r.H, r.d, r.K, kSigma,
                                    1.0, r.nominal, r.perturbed, r.sampled, 3, model::build_isa(),
                                    model::cpu_model(), model::threads()});
    const auto t = tracker.on_policy_output(p);
    ASSERT_TRUE(t.uncertainty);
    const auto& u = *t.uncertainty;
    writer.put(storage::StepRecord{episode_id, robot, step, int(u.query()), 4,
                                   scores_of(u.perturbation()), scores_of(u.sampling()),
                                   scores_of(u.consistency()), scores_of(u.fused())});
    for (const auto& a : t.alerts) {
      writer.put(storage::AlertRecord{episode_id, robot, a.method(), int(a.step()), a.score(),
                                      a.threshold(), a.alpha(), 5});
    }
    for (int a = 0; a < 4 && !ep.done(); ++a) {
      sim::Action action{};
      for (int i = 0; i < r.d && i < int(action.size()); ++i) action[i] = r.nominal[a * r.d + i];
      ep.step(action);
    }
  }
  writer.put(storage::EpisodeEndRecord{episode_id, robot, ep.success() ? "success" : "failure",
                                       ep.steps(), "", 6});
}

std::vector<replay::RecordedEpisode> load_all(const std::string& path) {
  auto reader = storage::EpisodeReader::open(path);
  EXPECT_TRUE(reader.ok()) << reader.status().message();
  auto rows = replay::select_episodes(*reader.value(), {});
  EXPECT_TRUE(rows.ok()) << rows.status().message();
  std::vector<replay::RecordedEpisode> out;
  for (const auto& row : rows.value()) {
    auto ep = replay::load_episode(*reader.value(), row);
    EXPECT_TRUE(ep.ok()) << ep.status().message();
    out.push_back(std::move(ep).value());
  }
  return out;
}

replay::OfflineConfig recorded_settings() {
  replay::OfflineConfig c;
  c.model_id = "tiny";
  c.query.K = kK;
  c.query.sigma = kSigma;
  return c;
}

// The recorded settings and the recording's calibration (--calibration): the candidate's
// fused detector compares with the same references.
replay::OfflineConfig recorded_calibration() {
  replay::OfflineConfig c = recorded_settings();
  c.tracker.calibration = tiny_calibration();
  c.calibration_file = "tiny.calibration.json";
  return c;
}

class ReplayTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new fs::path(fs::temp_directory_path() / ("qualm-replay-" + std::to_string(::getpid())));
    fs::remove_all(*dir_);
    fs::create_directories(*dir_);
    weights_ = new model::Weights(testing::tiny_model(11));
    library_ = new sim::SceneLibrary(scene_dir());
    auto writer = storage::EpisodeWriter::open(db());
    ASSERT_TRUE(writer.ok()) << writer.status().message();
    record_episode(*writer.value(), *weights_, *library_, "spatial", 0, 100, "robot-1-e0");
    record_episode(*writer.value(), *weights_, *library_, "spatial", 1, 101, "robot-1-e1");
    ASSERT_TRUE(writer.value()->flush().ok());
  }
  static void TearDownTestSuite() {
    fs::remove_all(*dir_);
    delete library_;
    delete weights_;
    delete dir_;
  }
  static std::string db() { return (*dir_ / "recorded.db").string(); }

  static std::vector<replay::RecordedEpisode> load() { return load_all(db()); }

  static fs::path* dir_;
  static model::Weights* weights_;
  static sim::SceneLibrary* library_;
};
fs::path* ReplayTest::dir_ = nullptr;
model::Weights* ReplayTest::weights_ = nullptr;
sim::SceneLibrary* ReplayTest::library_ = nullptr;

// Every recorded u_t and U_t, and the episode scores, equal the candidate's exactly:
// perturbation, sampling and consistency (the model's chunks and the tracker's arithmetic),
// and fused when the candidate had the recording's calibration (`fused`).
void expect_reproduced(const replay::RecordedEpisode& rec, const replay::CandidateEpisode& c,
                       bool fused = false) {
  ASSERT_EQ(c.queries.size(), rec.queries.size()) << rec.row.episode_id;
  for (std::size_t i = 0; i < c.queries.size(); ++i) {
    const auto& old = rec.queries[i].scores;
    ASSERT_TRUE(rec.queries[i].has_scores);
    EXPECT_EQ(c.queries[i].step, old.step);
    EXPECT_EQ(c.queries[i].chunk[0], old.u_perturbation) << "step " << old.step;
    EXPECT_EQ(c.queries[i].window[0], old.window_perturbation) << "step " << old.step;
    EXPECT_EQ(c.queries[i].chunk[1], old.u_sampling) << "step " << old.step;
    EXPECT_EQ(c.queries[i].window[1], old.window_sampling) << "step " << old.step;
    ASSERT_TRUE(old.consistency_valid) << "step " << old.step;  // every 4 steps: overlap
    EXPECT_TRUE(c.queries[i].valid[replay::kConsistency]);
    EXPECT_EQ(c.queries[i].chunk[replay::kConsistency], old.u_consistency) << "step " << old.step;
    EXPECT_EQ(c.queries[i].window[replay::kConsistency], old.window_consistency)
        << "step " << old.step;
    if (fused) {
      ASSERT_TRUE(old.fused_valid);
      EXPECT_TRUE(c.queries[i].valid[replay::kFused]);
      EXPECT_EQ(c.queries[i].window[replay::kFused], old.window_fused) << "step " << old.step;
    }
    EXPECT_EQ(c.queries[i].nominal, old.nominal) << "step " << old.step;
  }
  EXPECT_EQ(c.score[replay::kConsistency], rec.row.score_consistency);
  EXPECT_EQ(c.early[replay::kConsistency], rec.row.early_consistency);
  if (fused) {
    EXPECT_EQ(c.score[replay::kFused], rec.row.score_fused);
    EXPECT_EQ(c.alerted[replay::kFused], rec.alerted[replay::kFused]);
    EXPECT_EQ(c.first_alert_step[replay::kFused], rec.first_alert_step[replay::kFused]);
  }
  EXPECT_EQ(c.score[0], rec.row.score_perturbation);
  EXPECT_EQ(c.early[0], rec.row.early_perturbation);
  EXPECT_EQ(c.score[1], rec.row.score_sampling);
  EXPECT_EQ(c.early[1], rec.row.early_sampling);
  EXPECT_EQ(c.alerted[0], rec.alerted[0]);
  EXPECT_EQ(c.first_alert_step[0], rec.first_alert_step[0]);
}

// The report's "reproduction" verdict: exact on the same build, within a stated
// tolerance across instruction sets, and no claim when model or settings differ.
TEST(ReplayReproduction, SameBuildMustBeExactOtherInstructionSetsWithinTolerance) {
  replay::RecordedEpisode rec;
  rec.model_id = "m";
  rec.K = 5;
  rec.sigma = 0.25;
  rec.build_isa = "native avx512f+fma";
  rec.cpu_model = "recording CPU";
  rec.model_threads = 1;
  rec.row.outcome = "failure";
  auto verdict = [&](double relative_change, const std::string& replay_isa, int K = 5) {
    replay::EpisodeComparison c;
    c.recorded = &rec;
    c.baseline.score = {0.02, 0.03};
    c.candidate.model_id = "m";
    c.candidate.K = K;
    c.candidate.sigma = 0.25;
    c.candidate.score = {0.02 * (1 + relative_change), 0.03};
    replay::ReportHeader header;
    header.mode = "offline";
    header.baseline = {"recorded", "m", "flow", 5, 0.25};
    header.candidate = {"offline", "m", "flow", K, 0.25};
    header.replay_build = {replay_isa, "replay CPU", 1};
    const auto report = replay::report_json(header, {c});
    return report.at("reproduction").at("verdict").get<std::string>();
  };
  EXPECT_EQ(verdict(0, "x86-64-v3 avx2+fma"), "exact");
  EXPECT_EQ(verdict(1e-5, "x86-64-v3 avx2+fma"), "within tolerance");
  EXPECT_EQ(verdict(1e-2, "x86-64-v3 avx2+fma"), "beyond tolerance");
  // The same SIMD (another -march spelling of it) and threads: any difference is a bug.
  EXPECT_EQ(verdict(1e-5, "x86-64-v4 avx512f+fma"), "beyond tolerance");
  EXPECT_EQ(verdict(1e-5, "x86-64-v3 avx2+fma", 2), "not comparable (other model or settings)");
}

TEST_F(ReplayTest, LoadsTheRecordingWithFramesAndSettings) {
  const auto eps = load();
  ASSERT_EQ(eps.size(), 2u);
  for (const auto& e : eps) {
    EXPECT_EQ(e.K, kK);
    EXPECT_EQ(e.sigma, double(kSigma));
    EXPECT_EQ(e.head, "flow");
    EXPECT_EQ(e.model_id, "tiny");
    EXPECT_TRUE(e.sampling);
    EXPECT_EQ(e.threshold[0], kThreshold);
    EXPECT_TRUE(e.steps_without_frames().empty());
    ASSERT_FALSE(e.queries.empty());
    EXPECT_EQ(e.queries[0].image_size, 64);
    EXPECT_EQ(e.queries[0].agentview.size(), 64u * 64u * 3u);
    EXPECT_EQ(int(e.queries.size()), e.row.queries);
  }
}

TEST_F(ReplayTest, OfflineWithTheRecordedModelAndSettingsReproducesStoredScoresExactly) {
  for (const auto& rec : load()) {
    const auto c = replay::rescore_offline(*weights_, rec, recorded_settings());
    expect_reproduced(rec, c);
    const auto dev = replay::action_deviation(rec, c);
    EXPECT_EQ(dev.steps, int(rec.queries.size()));
    EXPECT_EQ(dev.max, 0.0);
    // Without a calibration's references the candidate has no fused score.
    EXPECT_FALSE(c.queries[0].valid[replay::kFused]);
    EXPECT_FALSE(c.threshold[replay::kFused].note.empty());
  }
}

TEST_F(ReplayTest, OfflineWithTheRecordingsCalibrationReproducesAllFourDetectorsAndComparesFused) {
  const auto eps = load();
  std::vector<replay::EpisodeComparison> comparisons;
  for (const auto& rec : eps) {
    ASSERT_TRUE(std::isfinite(rec.threshold[replay::kFused]));
    replay::EpisodeComparison c;
    c.recorded = &rec;
    c.candidate = replay::rescore_offline(*weights_, rec, recorded_calibration());
    expect_reproduced(rec, c.candidate, true);
    EXPECT_EQ(c.candidate.threshold[replay::kFused].source, "calibration");
    EXPECT_EQ(c.candidate.threshold[replay::kFused].delta, -std::log(0.1));
    c.baseline = replay::baseline_scores(rec, 0);
    comparisons.push_back(std::move(c));
  }
  replay::ReportHeader h;
  h.mode = "offline";
  h.baseline = {"recorded", "tiny", "flow", kK, kSigma};
  h.candidate = {"same", "tiny", "flow", kK, kSigma};
  const auto report = replay::report_json(h, comparisons);
  const auto& s = report["summary"];
  EXPECT_EQ(s["alert_method"], "fused");
  EXPECT_EQ(s["alerts_compared"], 2);
  EXPECT_EQ(s["alerts_compared_on"]["fused"], 2);
  EXPECT_EQ(s["alert_agreement"], 1.0);
  EXPECT_EQ(s["auc_fused"]["baseline"], s["auc_fused"]["candidate"]);
  EXPECT_EQ(s["auc_consistency"]["baseline"], s["auc_consistency"]["candidate"]);
  const auto& e = report["episodes"][0];
  EXPECT_EQ(e["alert_method"], "fused");
  EXPECT_EQ(e["baseline"]["fused"]["score"].get<double>(), eps[0].row.score_fused);
  EXPECT_EQ(e["candidate"]["fused"]["alerted"], e["baseline"]["fused"]["alerted"]);
  EXPECT_EQ(e["candidate"]["threshold"]["delta"].get<double>(), -std::log(0.1));
  EXPECT_EQ(e["baseline"]["perturbation"]["alerted"], true);  // kThreshold 0: at once
  EXPECT_EQ(report["reproduction"]["verdict"], "exact");
  // Alerting on perturbation compares those instead.
  h.alert_method = "perturbation";
  const auto by_perturbation = replay::report_json(h, comparisons);
  EXPECT_EQ(by_perturbation["summary"]["alerts_compared_on"]["perturbation"], 2);
  EXPECT_EQ(by_perturbation["episodes"][0]["baseline"]["alerted"], true);
}

TEST_F(ReplayTest, ClosedLoopResimulationWithTheSameModelReproducesOutcomeAndScores) {
  const auto rec = load().front();
  replay::ResimConfig rc;
  rc.model_id = "tiny";
  rc.rollout.K = kK;
  rc.rollout.sigma = kSigma;
  const auto c = replay::resimulate(*weights_, *library_, rec, rc);
  ASSERT_TRUE(c.outcome);
  EXPECT_EQ(*c.outcome, rec.row.outcome);
  EXPECT_EQ(c.length, rec.row.length);
  EXPECT_EQ(c.score[0], rec.row.score_perturbation);
  EXPECT_EQ(c.early[0], rec.row.early_perturbation);
  EXPECT_EQ(c.score[1], rec.row.score_sampling);
  EXPECT_TRUE(c.alerted[0]);  // at the recorded threshold
  // Consistency from the rollout's executed chunks, fused from its member windows: the
  // same arithmetic as the recording's tracker on the same chunks.
  EXPECT_EQ(c.score[replay::kConsistency], rec.row.score_consistency);
  EXPECT_FALSE(c.queries[0].valid[replay::kFused]);  // no calibration given
  const uq::Calibration calibration = tiny_calibration();
  rc.thresholds.calibration = &calibration;
  rc.thresholds.calibration_file = "tiny.calibration.json";
  const auto fused = replay::resimulate(*weights_, *library_, rec, rc);
  ASSERT_EQ(fused.queries.size(), rec.queries.size());
  for (std::size_t i = 0; i < fused.queries.size(); ++i) {
    EXPECT_EQ(fused.queries[i].window[replay::kFused], rec.queries[i].scores.window_fused) << i;
  }
  EXPECT_EQ(fused.score[replay::kFused], rec.row.score_fused);
  EXPECT_EQ(fused.alerted[replay::kFused], rec.alerted[replay::kFused]);
}

TEST_F(ReplayTest, ADifferentSigmaChangesTheScoresButNotTheNominalActions) {
  auto settings = recorded_settings();
  settings.query.sigma = 0.1f;
  for (const auto& rec : load()) {
    const auto c = replay::rescore_offline(*weights_, rec, settings);
    ASSERT_EQ(c.queries.size(), rec.queries.size());
    EXPECT_NE(c.score[0], rec.row.score_perturbation);
    EXPECT_LT(c.score[0], rec.row.score_perturbation);  // less noise, less disagreement
    EXPECT_NE(c.queries[3].chunk[0], rec.queries[3].scores.u_perturbation);
    // The flow head's start noise and the sampled chunks do not depend on sigma.
    EXPECT_EQ(c.score[1], rec.row.score_sampling);
    EXPECT_EQ(replay::action_deviation(rec, c).max, 0.0);
  }
}

TEST_F(ReplayTest, ReportHasTheDocumentedShapeAndIsStoredInTheDatabase) {
  const auto eps = load();
  std::vector<replay::EpisodeComparison> comparisons;
  auto settings = recorded_settings();
  settings.query.K = 2;
  settings.tracker.perturbation_threshold = 1e9;  // the candidate never alerts
  for (const auto& rec : eps) {
    replay::EpisodeComparison c;
    c.recorded = &rec;
    c.candidate = replay::rescore_offline(*weights_, rec, settings);
    c.baseline = replay::baseline_scores(rec, 0);
    c.deviation = replay::action_deviation(rec, c.candidate);
    comparisons.push_back(std::move(c));
  }
  replay::ReportHeader h;
  h.database = "recorded.db";
  h.mode = "offline";
  h.baseline = {"recorded", "tiny", "flow", kK, kSigma};
  h.candidate = {"K=2", "tiny", "flow", 2, kSigma};
  const auto report = replay::report_json(h, comparisons);
  // The keys docs/api.md documents (what the dashboard reads).
  for (const char* key : {"source", "baseline", "candidate", "summary", "episodes"})
    EXPECT_TRUE(report.contains(key)) << key;
  EXPECT_EQ(report["source"]["episodes"], 2);
  EXPECT_EQ(report["candidate"]["K"], 2);
  EXPECT_EQ(report["candidate"]["label"], "K=2");
  EXPECT_EQ(report["summary"]["episodes"], 2);
  EXPECT_TRUE(report["summary"]["auc"].contains("baseline"));
  EXPECT_TRUE(report["summary"]["auc"].contains("candidate"));
  EXPECT_EQ(report["summary"]["alert_agreement"], 0.0);
  EXPECT_EQ(report["summary"]["alerts_lost"], 2);
  const auto& e = report["episodes"][0];
  EXPECT_EQ(e["episode_id"], eps[0].row.episode_id);
  EXPECT_EQ(e["suite"], "spatial");
  EXPECT_EQ(e["outcome"], eps[0].row.outcome);
  EXPECT_EQ(e["baseline"]["score"].get<double>(), eps[0].row.score_perturbation);
  EXPECT_EQ(e["baseline"]["first_alert_step"], 0);
  EXPECT_EQ(e["candidate"]["alerted"], false);
  EXPECT_EQ(e["candidate"]["score"].get<double>(), comparisons[0].candidate.score[0]);
  EXPECT_EQ(e["alert_change"], "lost");
  // The executed (nominal) chunk depends on the episode seed alone, not on K: its start
  // noise has a stream of its own (model/vla.hpp). What may remain is float rounding of a
  // batch of another size (another GEMM blocking), far below an action's scale of 1.
  EXPECT_LE(e["action_deviation"]["max"].get<double>(), 1e-3);
  EXPECT_EQ(e["action_deviation"]["steps"], int(eps[0].queries.size()));
  EXPECT_NE(replay::report_table(report).find("AUC"), std::string::npos);

  const std::string copy = (*dir_ / "report.db").string();
  fs::copy_file(db(), copy, fs::copy_options::overwrite_existing);
  ASSERT_TRUE(replay::store_report(copy, "r1", {{"K", 2}}, report).ok());
  EXPECT_FALSE(replay::store_report(copy, "r1", {}, report).ok());  // ids are unique
  auto reader = storage::EpisodeReader::open(copy);
  ASSERT_TRUE(reader.ok());
  const auto t = reader.value()->sql("SELECT report FROM replay_reports WHERE report_id = 'r1'");
  ASSERT_TRUE(t.ok());
  ASSERT_EQ(t.value().rows.size(), 1u);
  EXPECT_EQ(nlohmann::json::parse(t.value().rows[0][0].get<std::string>()), report);
}

TEST_F(ReplayTest, StartOffsetSkipsQueriesOnBothSides) {
  const auto rec = load().front();
  auto settings = recorded_settings();
  settings.start_offset = 10;
  const auto c = replay::rescore_offline(*weights_, rec, settings);
  EXPECT_EQ(c.queries.size(), rec.queries.size() - 10);
  EXPECT_EQ(c.queries.front().step, rec.queries[10].step);
  // The baseline is re-windowed over the same stretch (U restarts at the offset).
  const auto b = replay::baseline_scores(rec, 10);
  std::vector<double> u;
  for (std::size_t i = 10; i < rec.queries.size(); ++i)
    u.push_back(rec.queries[i].scores.u_perturbation);
  EXPECT_EQ(b.score[0], uq::episode_score(uq::windowed_scores(u, 5)));
  EXPECT_EQ(replay::baseline_scores(rec, 0).score[0], rec.row.score_perturbation);
}

TEST_F(ReplayTest, NoMatchingEpisodeIsAClearError) {
  auto reader = storage::EpisodeReader::open(db());
  ASSERT_TRUE(reader.ok());
  replay::Selection s;
  s.filter.suite = "goal-env";
  auto rows = replay::select_episodes(*reader.value(), s);
  ASSERT_FALSE(rows.ok());
  EXPECT_NE(rows.status().message().find("no episode"), std::string::npos)
      << rows.status().message();
  EXPECT_NE(rows.status().message().find("goal-env"), std::string::npos);
  replay::Selection by_id;
  by_id.episode_ids = {"robot-1-e0", "nope"};
  rows = replay::select_episodes(*reader.value(), by_id);
  ASSERT_FALSE(rows.ok());
  EXPECT_NE(rows.status().message().find("'nope'"), std::string::npos);
}

TEST_F(ReplayTest, MissingFramesNameTheEpisodeAndStep) {
  const std::string copy = (*dir_ / "thinned.db").string();
  fs::copy_file(db(), copy, fs::copy_options::overwrite_existing);
  {
    auto rw = storage::Database::open(copy);
    ASSERT_TRUE(rw.ok());
    rw.value()->exec("DELETE FROM frames WHERE episode_id = 'robot-1-e1' AND step = 8");
  }
  const auto eps = load_all(copy);
  ASSERT_EQ(eps.size(), 2u);
  EXPECT_TRUE(eps[0].steps_without_frames().empty());
  EXPECT_EQ(eps[1].steps_without_frames(), std::vector<int>{8});
  try {
    replay::rescore_offline(*weights_, eps[1], recorded_settings());
    FAIL() << "re-scored an episode without frames";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("'robot-1-e1' step 8"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("frame-every"), std::string::npos) << e.what();
  }
}

// A replay at settings the recorded thresholds were not made for: the candidate gets no
// threshold (the tiny model has no calibration), says so naming both settings, and the
// report compares its scores but not its alerts.
TEST_F(ReplayTest, OtherKIsNotComparedAgainstTheRecordedThresholds) {
  const auto eps = load();
  auto settings = recorded_settings();
  settings.query.K = 2;
  std::vector<replay::EpisodeComparison> comparisons;
  for (const auto& rec : eps) {
    replay::EpisodeComparison c;
    c.recorded = &rec;
    c.candidate = replay::rescore_offline(*weights_, rec, settings);
    c.baseline = replay::baseline_scores(rec, 0);
    const auto& t = c.candidate.threshold[replay::kPerturbation];
    EXPECT_EQ(t.source, "");
    EXPECT_NE(t.note.find("recorded for tiny K=3 sigma=0.25"), std::string::npos) << t.note;
    EXPECT_NE(t.note.find("candidate's tiny K=2 sigma=0.25"), std::string::npos) << t.note;
    EXPECT_FALSE(c.candidate.alerted[0]);  // no threshold: it cannot alert
    EXPECT_EQ(replay::alerts_not_comparable(rec, c.candidate), t.note);
    comparisons.push_back(std::move(c));
  }
  replay::ReportHeader h;
  h.mode = "offline";
  h.baseline = {"recorded", "tiny", "flow", kK, kSigma};
  h.candidate = {"K=2", "tiny", "flow", 2, kSigma};
  const auto report = replay::report_json(h, comparisons);
  EXPECT_TRUE(report["summary"]["alerts_lost"].is_null());
  EXPECT_EQ(report["summary"]["alerts_compared"], 0);
  EXPECT_EQ(report["summary"]["alerts_not_comparable"]["episodes"], 2);
  EXPECT_TRUE(report["summary"]["auc"].contains("candidate"));
  // The recorded settings again: the recorded thresholds, compared.
  const auto same = replay::rescore_offline(*weights_, eps[0], recorded_settings());
  EXPECT_EQ(same.threshold[replay::kPerturbation].source, "recorded");
  EXPECT_EQ(replay::alerts_not_comparable(eps[0], same), "");
}

// `qualm replay --offline --gate` as a CI runs it: its exit status, the gates on stderr,
// in the JSON report and in the JUnit file.
class ReplayGateCli : public ReplayTest {
 protected:
  struct Run {
    int code;
    std::string output;  // stdout and stderr
  };
  static Run replay_cli(const std::vector<std::string>& extra) {
    const fs::path model = *dir_ / "tiny.qvla";  // model id "tiny", as recorded
    if (!fs::exists(model)) weights_->save(model.string());
    // The recording ran at QueryConfig's start noise 1, not the deployed 0.5.
    std::vector<std::string> args = {QUALM_BINARY,    "replay",  "--db",         db(),
                                     "--offline",     "--model", model.string(), "--no-store",
                                     "--start-noise", "1"};
    args.insert(args.end(), extra.begin(), extra.end());
    const std::string log = (*dir_ / "cli.log").string();
    fs::remove(log);
    test::ChildProcess child(args, {test::environment_without({}), dir_->string(), log});
    const auto code = child.wait(std::chrono::seconds(120));
    EXPECT_TRUE(code) << "qualm replay did not end";
    return {code.value_or(-1), child.output()};
  }
  static nlohmann::json read_json(const fs::path& path) {
    std::ifstream in(path);
    return nlohmann::json::parse(in);
  }
  static std::string read_text(const fs::path& path) {
    std::ifstream in(path);
    return {std::istreambuf_iterator<char>(in), {}};
  }
};

TEST_F(ReplayGateCli, PassingGatesExitZeroAndFailingOnesExitThree) {
  const fs::path report = *dir_ / "gate.json", junit = *dir_ / "gate.xml";
  // The recording's own model and settings: nothing changed, every gate holds. (Both
  // recorded episodes have the same outcome, so there is no AUC to gate on here.)
  auto run = replay_cli({"--gate", "action_deviation_max<=0,alerts_lost<=0", "--report",
                         report.string(), "--junit", junit.string()});
  EXPECT_EQ(run.code, 0) << run.output;
  EXPECT_NE(run.output.find("gate action_deviation_max<=0"), std::string::npos) << run.output;
  EXPECT_NE(run.output.find("action_deviation_max = 0, bound <= 0: pass"), std::string::npos)
      << run.output;
  auto j = read_json(report);
  EXPECT_EQ(j["gate"]["passed"], true);
  EXPECT_EQ(j["gate"]["expression"], "action_deviation_max<=0,alerts_lost<=0");
  ASSERT_EQ(j["gate"]["results"].size(), 2u);
  EXPECT_EQ(j["gate"]["results"][1]["value"], 0);
  EXPECT_EQ(read_text(junit).find("<failure"), std::string::npos);

  // A candidate that never alerts loses both recorded alerts: <= 2 holds at the bound,
  // <= 1 fails with exit 3, and the report and JUnit file still come out.
  run = replay_cli({"--threshold-perturbation", "1e9", "--gate", "alerts_lost<=2"});
  EXPECT_EQ(run.code, 0) << run.output;
  run =
      replay_cli({"--threshold-perturbation", "1e9", "--gate", "action_deviation_mean<=0", "--gate",
                  "alerts_lost<=1", "--report", report.string(), "--junit", junit.string()});
  EXPECT_EQ(run.code, 3) << run.output;
  EXPECT_NE(run.output.find("alerts_lost = 2, bound <= 1: FAIL"), std::string::npos) << run.output;
  EXPECT_NE(run.output.find("1 of 2 gates"), std::string::npos) << run.output;
  j = read_json(report);
  EXPECT_EQ(j["gate"]["passed"], false);
  EXPECT_EQ(j["gate"]["results"][0]["passed"], true);
  EXPECT_EQ(j["gate"]["results"][1]["passed"], false);
  const std::string xml = read_text(junit);
  EXPECT_NE(xml.find("testsuite name=\"qualm-replay-gate\" tests=\"2\" failures=\"1\""),
            std::string::npos)
      << xml;
  EXPECT_NE(xml.find("<failure message=\"alerts_lost = 2, bound &lt;= 1: FAIL\""),
            std::string::npos)
      << xml;
}

TEST_F(ReplayGateCli, OtherKWarnsAndItsAlertGateFails) {
  const auto run = replay_cli({"--K", "2", "--gate", "action_deviation_max<=100,alerts_lost<=100"});
  EXPECT_EQ(run.code, 3) << run.output;
  EXPECT_NE(run.output.find("thresholds recorded for tiny K=3 sigma=0.25 do not fit the "
                            "candidate's tiny K=2 sigma=0.25"),
            std::string::npos)
      << run.output;
  EXPECT_NE(run.output.find("alerts: not comparable"), std::string::npos) << run.output;
  // Scores and actions are still compared: only the alert gate fails.
  EXPECT_NE(run.output.find("bound <= 100: pass"), std::string::npos) << run.output;
  EXPECT_NE(run.output.find("1 of 2 gates"), std::string::npos) << run.output;
  EXPECT_NE(run.output.find("alerts_lost = n/a"), std::string::npos) << run.output;
}

TEST_F(ReplayGateCli, BadGatesAreUsageErrorsBeforeAnyReplay) {
  auto run = replay_cli({"--gate", "auc>=0,recall>=0.5"});
  EXPECT_EQ(run.code, 2) << run.output;
  EXPECT_NE(run.output.find("unknown metric 'recall'"), std::string::npos) << run.output;
  EXPECT_NE(run.output.find("success, auc, auc_early"), std::string::npos) << run.output;
  EXPECT_EQ(run.output.find("[1/2]"), std::string::npos) << "replayed anyway: " << run.output;
  run = replay_cli({"--gate", "auc=>0"});
  EXPECT_EQ(run.code, 2) << run.output;
  run = replay_cli({"--gate", "success>=-0.02"});  // no outcomes change offline
  EXPECT_EQ(run.code, 2) << run.output;
  EXPECT_NE(run.output.find("--resim"), std::string::npos) << run.output;
  run = replay_cli({"--junit", (*dir_ / "x.xml").string()});
  EXPECT_EQ(run.code, 2) << run.output;
}

dds::ParticipantOptions on(int domain, const std::string& name) {
  dds::ParticipantOptions o;
  o.domain_id = domain;
  o.name = name;
  return o;
}

// Policy and uncertainty services as the recording had them, on `domain`, until destroyed.
struct Services {
  Services(int domain, const model::Weights& weights)
      : p_policy(on(domain, "policy")), p_unc(on(domain, "uncertainty")) {
    policy::PolicyConfig pc;
    pc.model_id = "tiny";
    pc.defaults.query.K = kK;
    pc.defaults.query.sigma = kSigma;
    pol = std::make_unique<policy::PolicyService>(p_policy, weights, pc);
    uncertainty::ServiceConfig uc;
    uc.tracker.perturbation_threshold = kThreshold;
    uc.tracker.calibration = tiny_calibration();
    unc = std::make_unique<uncertainty::UncertaintyService>(p_unc, uc);
    threads.emplace_back([this] { pol->run(); });
    threads.emplace_back([this] { unc->run(); });
  }
  ~Services() {
    pol->stop();
    unc->stop();
    for (auto& t : threads) t.join();
  }
  dds::Participant p_policy, p_unc;
  std::unique_ptr<policy::PolicyService> pol;
  std::unique_ptr<uncertainty::UncertaintyService> unc;
  std::vector<std::thread> threads;
};

TEST_F(ReplayTest, OpenLoopOverDdsLockStepReproducesTheRecordedScores) {
  constexpr int kDomain = 76;
  const auto eps = load();
  Services services(kDomain, *weights_);
  dds::Participant participant(on(kDomain, "replay"));
  replay::DdsReplayConfig rc;
  rc.rate_hz = 0;
  rc.answer_timeout = std::chrono::seconds(20);  // a loaded CI machine must not time out
  rc.settle_timeout = std::chrono::seconds(10);
  replay::Replayer replayer(participant, rc);
  replayer.wait_for_services();
  // wait_for_services sees the policy and uncertainty services from the replayer's side;
  // the two services must also have matched each other, or the uncertainty service misses
  // the first outputs (seen once under ctest -j2: 55 outputs, 54 scores). Let their
  // discovery settle.
  std::this_thread::sleep_for(std::chrono::seconds(2));
  for (const auto& rec : eps) {
    const auto c = replayer.replay(rec);
    EXPECT_TRUE(c.notes.empty()) << c.notes.front();
    EXPECT_EQ(c.episode_id.rfind(rec.row.episode_id + "-replay-", 0), 0u) << c.episode_id;
    EXPECT_EQ(replayer.robot_id_for(rec), "replay-robot-1");
    EXPECT_EQ(c.model_id, "tiny");
    EXPECT_EQ(c.K, kK);
    expect_reproduced(rec, c, true);  // the service has the recording's calibration
    EXPECT_EQ(c.first_alert_step[0], rec.first_alert_step[0]);
  }
}

TEST(ReplayRealPath, RecordedByTheServicesOverDdsIsReproducedOffline) {
  constexpr int kDomain = 75;
  const fs::path dir =
      fs::temp_directory_path() / ("qualm-replay-real-" + std::to_string(::getpid()));
  fs::remove_all(dir);
  fs::create_directories(dir);
  const std::string db = (dir / "fleet.db").string();
  const auto weights = testing::tiny_model(11);
  sim::SceneLibrary library(scene_dir());
  {
    dds::Participant p_storage(on(kDomain, "storage"));
    storage_service::StorageConfig sc;
    sc.db_path = db;
    storage_service::StorageService storage(p_storage, sc);
    std::thread storage_thread([&] { storage.run(); });
    {
      Services services(kDomain, weights);
      dds::Participant p_robot(on(kDomain, "robot"));
      robot::RobotConfig rc;
      rc.answer_timeout = std::chrono::seconds(30);
      rc.schedule = {{"spatial", 2, 102}};
      robot::RobotService robot(p_robot, library, rc);
      const auto done = robot.run();
      ASSERT_EQ(done.size(), 1u);
      ASSERT_NE(done[0].outcome, topics::OUTCOME_ABORTED) << done[0].reason;
      std::this_thread::sleep_for(std::chrono::milliseconds(1500));  // last scores to storage
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(500));
    storage.stop();
    storage_thread.join();
  }
  const auto eps = load_all(db);
  ASSERT_EQ(eps.size(), 1u);
  ASSERT_EQ(eps[0].row.missing_queries, 0);
  const auto c = replay::rescore_offline(weights, eps[0], recorded_calibration());
  expect_reproduced(eps[0], c, true);
  fs::remove_all(dir);
}

}  // namespace
}  // namespace qualm
