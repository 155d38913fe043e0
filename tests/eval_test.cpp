// Tests of qualm::eval: a tiny end-to-end rollout with a small random model, resumable
// runs, the CSV export against an independent AUC computation, bootstrap CIs and the
// calibration file's round trip into the uncertainty service's tracker.
//
// Equalities between two runs here are exact: both run in this process on the same build,
// and every query runs on one model thread (use_one_thread_per_query, as the eval workers
// do), so the same kernels see the same values in the same order. The scores themselves
// depend on qualm::model's instruction set, so the rollout test bounds them only from below,
// against float rounding.
#include "eval/report.hpp"
#include "eval/runner.hpp"
#include "services/uncertainty/tracker.hpp"
#include "tests/tiny_model.hpp"
#include "uq/calibration.hpp"
#include "uq/metrics.hpp"

#include <gtest/gtest.h>

#include <algorithm>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <limits>
#include <random>
#include <sstream>

namespace qualm::eval {
namespace {

namespace fs = std::filesystem;

std::string scenes_dir() {
  const char* src = std::getenv("QUALM_SOURCE_DIR");
  return std::string(src ? src : ".") + "/scenes";
}

model::Weights tiny_model() {
  return testing::tiny_model(3, "pick up the black can and place it on the plate");
}

class EvalTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() /
           ("qualm-eval-" + std::to_string(::getpid()) + "-" +
            ::testing::UnitTest::GetInstance()->current_test_info()->name());
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override { fs::remove_all(dir_); }
  fs::path dir_;
};

TEST_F(EvalTest, RolloutScoresEveryKAndSigmaAndIsDeterministic) {
  use_one_thread_per_query();  // as the eval workers run
  const auto weights = tiny_model();
  sim::SceneLibrary library(scenes_dir());
  RolloutConfig rc;
  rc.K = 3;
  rc.sigma = 0.5f;
  rc.extra_sigmas = {1.0f};
  const EpisodeSpec spec{"spatial", 0, kTestSeedBase};
  const auto a = run_rollout(weights, library, spec, rc);
  EXPECT_EQ(a.max_steps, 220);
  EXPECT_GT(a.length, 0);
  EXPECT_EQ(a.query_steps.front(), 0);
  EXPECT_EQ(a.query_steps[1], rc.open_loop);
  EXPECT_EQ(a.window_perturbation.size(), a.query_steps.size());
  EXPECT_EQ(a.window_sampling.size(), a.query_steps.size());
  // K = 1..3 for perturbation at both sigmas and for sampling, and consistency.
  EXPECT_EQ(a.scores.size(), 3u * 3u + 1u);
  for (const auto& s : a.scores) {
    EXPECT_TRUE(std::isfinite(s.full)) << s.method << " K=" << s.K;
    EXPECT_LE(s.early, s.full);  // a max over a subset of the same values: exact
    // The random model's near-zero output layer makes its chunks barely move: perturbation
    // scores measured 2.3e-10 to 1.3e-9 at v2 / v3 / v4 / native (sampling ≈ 0.6). This
    // rollout at sigma = 0 scores float rounding between rows of the batch, ≤ 1.6e-17. 1e-13
    // sits 2000× below the first and 6000× above the second: "> 0" would pass on rounding.
    EXPECT_GT(s.full, 1e-13) << s.method << " K=" << s.K
                             << ": a random model's perturbed chunks should disagree";
  }
  const auto b = run_rollout(weights, library, spec, rc);
  EXPECT_EQ(a.window_perturbation, b.window_perturbation);
  EXPECT_EQ(a.window_sampling, b.window_sampling);
  EXPECT_EQ(a.length, b.length);
  // JSON round trip (the resumable run's file format): doubles are written in their shortest
  // round-trip form, so exact.
  const auto back = outcome_from_json(to_json(a));
  EXPECT_EQ(back.window_perturbation, a.window_perturbation);
  EXPECT_EQ(back.scores.size(), a.scores.size());
  EXPECT_EQ(back.spec.key(), a.spec.key());
}

TEST_F(EvalTest, ResumedRunEqualsUninterruptedRun) {
  const auto weights = tiny_model();
  sim::SceneLibrary library(scenes_dir());
  RolloutConfig rc;
  rc.K = 2;
  std::vector<EpisodeSpec> specs = {{"spatial", 0, 5}, {"spatial", 1, 6}, {"goal", 2, 7}};
  const auto whole = run_episodes(weights, library, specs, rc, 2, (dir_ / "a.jsonl").string());
  // "Killed" after one episode, with a torn last line, then resumed.
  run_episodes(weights, library, {specs[1]}, rc, 1, (dir_ / "b.jsonl").string());
  std::ofstream(dir_ / "b.jsonl", std::ios::app) << "{\"suite\": \"spat";
  int ran = 0;
  const auto resumed = run_episodes(weights, library, specs, rc, 2, (dir_ / "b.jsonl").string(),
                                    [&](const RunProgress&) { ++ran; });
  EXPECT_EQ(ran, 2);
  ASSERT_EQ(resumed.size(), whole.size());
  for (std::size_t i = 0; i < whole.size(); ++i) {
    EXPECT_EQ(resumed[i].spec.key(), whole[i].spec.key());
    EXPECT_EQ(resumed[i].window_perturbation, whole[i].window_perturbation);
    EXPECT_EQ(resumed[i].success, whole[i].success);
  }
  ReportConfig c;
  c.K = 2;
  // Exact: one model thread per query whatever the worker count, and the JSON round trip.
  EXPECT_EQ(results_json(resumed, c).dump(), results_json(whole, c).dump());
}

TEST_F(EvalTest, RolloutHasAConsistencyTraceThatRoundTrips) {
  use_one_thread_per_query();
  const auto weights = tiny_model();
  sim::SceneLibrary library(scenes_dir());
  RolloutConfig rc;
  rc.K = 2;
  const EpisodeSpec spec{"spatial", 0, kTestSeedBase};
  const auto a = run_rollout(weights, library, spec, rc);
  ASSERT_GT(a.query_steps.size(), 2u);
  ASSERT_EQ(a.window_consistency.size(), a.query_steps.size());
  // No previous chunk at the first query: u_0 = 0, and U_0 is the mean of {u_0}. Exact.
  EXPECT_EQ(a.window_consistency.front(), 0.0);
  // The random model's nominal chunks start from new noise at every query, so they disagree
  // on the overlap: U_1 = (0 + u_1) / 2 measured 0.23 (U_t up to 0.61 later) at x86-64-v3;
  // 1e-6 only rules out a trace of zeros or of float rounding.
  EXPECT_GT(a.window_consistency[1], 1e-6);
  int found = 0;
  for (const auto& s : a.scores) {
    if (s.method != "consistency") continue;
    ++found;
    EXPECT_EQ(s.K, 0);
    EXPECT_EQ(s.sigma, 0.f);
    // Eq. 7 over the stored windows: the same values, so exact.
    EXPECT_EQ(s.full, *std::max_element(a.window_consistency.begin(), a.window_consistency.end()));
    EXPECT_LE(s.early, s.full);
  }
  EXPECT_EQ(found, 1);
  // Both heads: the L1 head has no sampled chunks but a consistency trace.
  RolloutConfig l1 = rc;
  l1.head = model::Head::l1;
  const auto c = run_rollout(weights, library, spec, l1);
  EXPECT_TRUE(c.window_sampling.empty());
  EXPECT_EQ(c.window_consistency.size(), c.query_steps.size());

  // JSON round trip (episodes.jsonl): shortest round-trip doubles, so exact.
  const auto back = outcome_from_json(to_json(a));
  EXPECT_EQ(back.window_consistency, a.window_consistency);
  ASSERT_EQ(back.scores.size(), a.scores.size());
  EXPECT_EQ(back.scores.back().method, "consistency");
  EXPECT_EQ(back.scores.back().full, a.scores.back().full);

  // open_loop = H: every planned step is executed, nothing overlaps, no trace.
  RolloutConfig whole = rc;
  whole.open_loop = weights.config.horizon;
  const auto w = run_rollout(weights, library, spec, whole);
  EXPECT_TRUE(w.window_consistency.empty());
  for (const auto& s : w.scores) EXPECT_NE(s.method, "consistency");
}

TEST_F(EvalTest, OldEpisodeLineWithoutConsistencyLoads) {
  // A line as runs wrote it before the consistency detector (no window_consistency).
  const std::string line =
      R"({"K":1,"length":8,"max_steps":300,"query_steps":[0,4],"scores":[)"
      R"({"K":1,"early":0.5,"full":0.5,"method":"perturbation","sigma":0.25},)"
      R"({"K":1,"early":null,"full":0.25,"method":"sampling","sigma":0.0}],)"
      R"("seconds":0.1,"seed":2000001,"sigma":0.25,"success":false,"suite":"goal-pos",)"
      R"("task":1,"window_perturbation":[0.5,0.25],"window_sampling":[0.25,0.125]})";
  const std::string path = (dir_ / "episodes.jsonl").string();
  std::ofstream(path) << line << "\n" << line << "\n";
  const auto outcomes = read_outcomes(path);
  ASSERT_EQ(outcomes.size(), 2u);  // a line read_outcomes could not parse would be dropped
  const auto& o = outcomes[0];
  EXPECT_TRUE(o.window_consistency.empty());
  EXPECT_EQ(o.window_perturbation, (std::vector<double>{0.5, 0.25}));
  ASSERT_EQ(o.scores.size(), 2u);
  EXPECT_EQ(o.scores[1].early, -std::numeric_limits<double>::infinity());
  // The report has no consistency for it, and does not fail.
  ReportConfig c;
  c.K = 1;
  c.bootstrap = 20;
  const auto rows = table1(outcomes, c);
  ASSERT_EQ(rows.size(), 1u);
  EXPECT_TRUE(std::isnan(rows[0].consistency.full.auc));
  EXPECT_TRUE(results_json(outcomes, c)["table1"][0]["consistency"]["auc_full"].is_null());
}

// Synthetic outcomes with both classes: failures score higher on perturbation.
std::vector<EpisodeOutcome> synthetic_outcomes(int n, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<double> noise(0.0, 1.0);
  std::vector<EpisodeOutcome> out;
  for (int i = 0; i < n; ++i) {
    EpisodeOutcome e;
    e.spec = {i % 2 ? "goal-env" : "goal-pos", i % 3, std::uint64_t(i)};
    e.success = i % 3 != 0;
    e.length = 100;
    e.max_steps = 300;
    e.K = 2;
    e.sigma = 0.25f;
    const double shift = e.success ? 0.0 : 1.0;
    for (int q = 0; q < 10; ++q) {
      e.query_steps.push_back(4 * q);
      e.window_perturbation.push_back(std::exp(noise(rng) + shift));
      e.window_sampling.push_back(std::exp(noise(rng) + 0.3 * shift));
    }
    for (int k = 1; k <= 2; ++k) {
      e.scores.push_back(
          {"perturbation", k, 0.25f, std::exp(noise(rng) + shift * k), std::exp(noise(rng))});
      e.scores.push_back(
          {"sampling", k, 0.f, std::exp(noise(rng) + 0.3 * shift), std::exp(noise(rng))});
    }
    out.push_back(e);
  }
  return out;
}

// The same outcomes with a consistency trace, from a generator of its own (so the other
// methods' synthetic values, and the figures measured on them, do not move): failures
// score higher.
std::vector<EpisodeOutcome> with_consistency(std::vector<EpisodeOutcome> episodes,
                                             std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<double> noise(0.0, 1.0);
  for (auto& e : episodes) {
    const double shift = e.success ? 0.0 : 0.7;
    e.window_consistency.clear();
    for (std::size_t q = 0; q < e.query_steps.size(); ++q)
      e.window_consistency.push_back(q == 0 ? 0.0 : std::exp(noise(rng) + shift));
    const double full = *std::max_element(e.window_consistency.begin(), e.window_consistency.end());
    e.scores.push_back({"consistency", 0, 0.f, full, full});
  }
  return episodes;
}

TEST_F(EvalTest, ReportCarriesConsistencyBesideTheOtherMethods) {
  const auto episodes = with_consistency(synthetic_outcomes(120, 4), 40);
  ReportConfig c;
  c.K = 2;
  c.bootstrap = 200;
  // Table II's K columns are the chunk-drawing methods' only.
  EXPECT_EQ(ks_of(episodes), (std::vector<int>{1, 2}));
  EXPECT_EQ(sigmas_of(episodes), (std::vector<float>{0.25f}));
  const auto rows = table1(episodes, c);
  ASSERT_EQ(rows.size(), 3u);
  for (const auto& r : rows) {
    std::vector<double> scores;
    std::vector<std::uint8_t> failure;
    for (const auto& e : episodes) {
      if (r.suite != "pooled" && e.spec.suite != r.suite) continue;
      scores.push_back(e.scores.back().full);
      failure.push_back(!e.success);
    }
    // The same scores and labels in another order: the same pair count, exact.
    EXPECT_EQ(r.consistency.full.auc, uq::auc(scores, failure)) << r.suite;
    EXPECT_LE(r.consistency.full.ci.low, r.consistency.full.auc) << r.suite;
    EXPECT_GE(r.consistency.full.ci.high, r.consistency.full.auc) << r.suite;
    // consistency - perturbation, the same episodes: a difference of the two AUCs.
    EXPECT_NEAR(r.consistency_full.difference, r.consistency.full.auc - r.perturbation.full.auc,
                1e-12)
        << r.suite;
  }
  // Consistency is found at K = 0 whatever K the caller names (it draws no chunks).
  EXPECT_EQ(method_auc(episodes, "consistency", 0, 0), rows.back().consistency.full.auc);
  EXPECT_EQ(method_auc(episodes, "consistency", 2, 0.25f), rows.back().consistency.full.auc);
  const auto results = results_json(episodes, c);
  EXPECT_EQ(results["table1"][2]["consistency"]["auc_full"].get<double>(),
            rows[2].consistency.full.auc);
  EXPECT_EQ(results["table1"][2]["paired_consistency"]["diff_early"].get<double>(),
            rows[2].consistency_early.difference);
  for (const auto& t2 : results["table2"]) EXPECT_NE(t2["K"].get<int>(), 0);
  EXPECT_TRUE(results["roc"]["goal-pos"].contains("consistency"));

  // episodes.csv: one consistency row per episode, with its alert step when it has a
  // threshold (K = 0 is not K_max: the row must not be taken for an unstored window).
  const std::string csv = (dir_ / "episodes.csv").string();
  write_csv(csv, episodes, {{"consistency", 1.0}});
  std::ifstream in(csv);
  std::string line;
  int consistency_rows = 0, alerts = 0;
  while (std::getline(in, line)) {
    if (line.find(",consistency,0,0,") == std::string::npos) continue;
    ++consistency_rows;
    alerts += line.back() != ',';
  }
  EXPECT_EQ(consistency_rows, 120);
  EXPECT_EQ(alerts, 120);  // every row has a step, -1 when no U_t exceeded 1

  // Conformal rows for all three methods, consistency from its stored windows.
  auto nominal = with_consistency(synthetic_outcomes(200, 5), 50);
  for (auto& e : nominal) e.success = true;
  const auto conformal_rows = conformal(nominal, episodes, {0.1}, uq::FusionRule::bonferroni);
  ASSERT_EQ(conformal_rows.size(), 4u);
  EXPECT_EQ(conformal_rows[2].method, "consistency");
  EXPECT_EQ(conformal_rows[2].threshold.n, 100);  // even seeds calibrate
  EXPECT_EQ(conformal_rows[2].heldout_n, 100);
  // Fused last, from the same even seeds (Bonferroni: threshold -ln alpha), held out on
  // the odd ones.
  EXPECT_EQ(conformal_rows[3].method, "fused");
  EXPECT_DOUBLE_EQ(conformal_rows[3].threshold.delta, -std::log(0.1));
  EXPECT_EQ(conformal_rows[3].threshold.n, 100);
  EXPECT_EQ(conformal_rows[3].heldout_n, 100);
  // Fisher: references from seeds = 0 mod 4, its threshold split-conformal over the 50
  // successes with seeds = 2 mod 4; the same odd seeds held out.
  const auto fisher = conformal(nominal, episodes, {0.1}, uq::FusionRule::fisher);
  ASSERT_EQ(fisher.size(), 4u);
  EXPECT_EQ(fisher[3].threshold.n, 50);
  EXPECT_TRUE(fisher[3].threshold.finite);
  EXPECT_EQ(fisher[3].heldout_n, 100);
  EXPECT_LE(fisher[3].heldout_false_alarm, 0.1 + 3 * std::sqrt(0.1 * 0.9 / 100));
}

TEST_F(EvalTest, CsvAucsMatchAnIndependentPairCount) {
  const auto episodes = synthetic_outcomes(120, 4);
  const std::string csv = (dir_ / "episodes.csv").string();
  write_csv(csv, episodes);
  ReportConfig c;
  c.K = 2;
  const auto results = results_json(episodes, c);

  // Parse the CSV back and count pairs by brute force per suite for perturbation K=2.
  std::ifstream in(csv);
  std::string line;
  std::getline(in, line);
  EXPECT_EQ(line,
            "episode_id,suite,shift,task,seed,success,length,max_steps,method,K,sigma,score_full,"
            "score_early,first_alert_step");
  std::map<std::string, std::vector<std::pair<double, bool>>> rows;
  while (std::getline(in, line)) {
    std::vector<std::string> f;
    std::stringstream ss(line);
    std::string cell;
    while (std::getline(ss, cell, ',')) f.push_back(cell);
    if (line.back() == ',') f.push_back("");
    ASSERT_EQ(f.size(), 14u) << line;
    if (f[8] == "perturbation" && f[9] == "2") {
      rows[f[1] + "-" + f[2]].push_back({std::stod(f[11]), f[5] == "0"});
      rows["pooled"].push_back({std::stod(f[11]), f[5] == "0"});
    }
  }
  ASSERT_EQ(rows.size(), 3u);
  ASSERT_EQ(results["table1"].size(), 3u);  // two suites and the pooled row
  for (const auto& row : results["table1"]) {
    const auto& list = rows[row["suite"].get<std::string>()];
    double wins = 0, pairs = 0;
    for (const auto& [sf, ff] : list) {
      for (const auto& [so, fo] : list) {
        if (!ff || fo) continue;
        pairs += 1;
        wins += sf > so ? 1 : sf == so ? 0.5 : 0;
      }
    }
    const double auc = row["perturbation"]["auc_full"].get<double>();
    // The CSV's 9 significant digits keep the order of these continuous scores (a new tie
    // would need two of them to agree to ~1e-9), and both sides count halves and divide by
    // the same pair count: measured equal; 1e-12 is a few ulps.
    EXPECT_NEAR(auc, wins / pairs, 1e-12);
    // The bootstrap CI contains the point estimate: a fixed-seed outcome, measured 0.04 to
    // 0.09 inside each end (the same at every level).
    EXPECT_LE(row["perturbation"]["ci_full"][0].get<double>(), auc);
    EXPECT_GE(row["perturbation"]["ci_full"][1].get<double>(), auc);
  }
}

// A run's episodes.jsonl is in the order its threads finished; the bootstrap CIs must
// come out the same for any order of the same episodes.
TEST_F(EvalTest, Table1DoesNotDependOnTheEpisodesOrder) {
  const auto episodes = synthetic_outcomes(120, 8);
  auto shuffled = episodes;
  std::mt19937 rng(3);
  std::shuffle(shuffled.begin(), shuffled.end(), rng);
  std::stable_partition(shuffled.begin(), shuffled.end(),  // same suite first, as in `episodes`
                        [](const EpisodeOutcome& e) { return e.spec.suite == "goal-pos"; });
  ReportConfig c;
  c.K = 2;
  c.bootstrap = 200;
  const auto a = table1(episodes, c), b = table1(shuffled, c);
  ASSERT_EQ(a.size(), 3u);
  ASSERT_EQ(b.size(), 3u);
  for (std::size_t i = 0; i < a.size(); ++i) {
    EXPECT_EQ(a[i].suite, b[i].suite);
    EXPECT_EQ(a[i].perturbation.full.ci.low, b[i].perturbation.full.ci.low) << a[i].suite;
    EXPECT_EQ(a[i].sampling.early.ci.high, b[i].sampling.early.ci.high) << a[i].suite;
    EXPECT_EQ(a[i].paired_full.difference_ci.low, b[i].paired_full.difference_ci.low) << a[i].suite;
  }
}

TEST_F(EvalTest, ConformalRowsUseCalibrationSeedsAndReportHeldOutFalseAlarms) {
  auto nominal = synthetic_outcomes(200, 5);
  for (auto& e : nominal) e.success = true;
  const auto shifted = synthetic_outcomes(90, 6);
  const auto rows = conformal(nominal, shifted, {0.1});
  ASSERT_EQ(rows.size(), 3u);  // perturbation, sampling, fused (of those two)
  EXPECT_EQ(rows[2].method, "fused");
  EXPECT_LE(rows[2].heldout_false_alarm, 0.1 + 3 * std::sqrt(0.1 * 0.9 / 100));
  const auto& p = rows[0];
  EXPECT_EQ(p.method, "perturbation");
  // Counts are exact. The held-out false-alarm rate is a fixed-seed sampling outcome on 100
  // successes: measured 0.02 (the same at every level) against alpha + 3 SE = 0.19; the
  // pooled TPR 0.23 against an FPR of 0.
  EXPECT_EQ(p.threshold.n, 100);  // even seeds calibrate
  EXPECT_EQ(p.heldout_n, 100);    // odd seeds are held out
  EXPECT_LE(p.heldout_false_alarm, 0.1 + 3 * std::sqrt(0.1 * 0.9 / 100));
  EXPECT_GT(p.pooled.tpr,
            p.pooled.false_positives / double(p.pooled.false_positives + p.pooled.true_negatives));
}

// Fisher's fused detector needs two sets of calibration successes: the file's references
// are the even seeds' (what the fused statistic compares with), and the fused threshold is
// split-conformal over the odd seeds' statistics, so the threshold is exchangeable with a
// new success. 60 synthetic episodes: 20 successes with even seeds, 20 with odd.
TEST_F(EvalTest, FisherCalibrationSplitsReferencesFromItsThreshold) {
  const auto nominal = with_consistency(synthetic_outcomes(60, 7), 70);
  const auto c = make_calibration(nominal, {0.1}, 5, "tiny", uq::FusionRule::fisher);
  EXPECT_EQ(c.fusion, uq::FusionRule::fisher);
  const auto* reference = c.find_reference("perturbation", 2, 0.25, 5);
  ASSERT_NE(reference, nullptr);
  EXPECT_EQ(reference->scores.size(), 20u);
  const auto fused = c.find("fused", 2, 0.25, 0.1, "tiny", 5);
  ASSERT_TRUE(fused);
  EXPECT_EQ(fused->n, 20);
  EXPECT_TRUE(std::isfinite(fused->delta));
  // The per-method thresholds still use every success.
  EXPECT_EQ(c.find("perturbation", 2, 0.25, 0.1, "tiny", 5)->n, 40);
}

// Table II's fused column: at K < K_max the fused episode score is f of the members'
// episode scores at that K (f depends on running maxima only), with references at that K.
TEST_F(EvalTest, FusedScoresAtOtherKUseTheMembersScoresAtThatK) {
  auto calibration = with_consistency(synthetic_outcomes(80, 11), 12);
  auto episodes = with_consistency(synthetic_outcomes(40, 13), 14);
  const std::vector<std::string> members{"perturbation", "sampling", "consistency"};
  add_fused_at_other_settings(episodes, calibration, members, uq::FusionRule::fisher);
  auto score = [](const EpisodeOutcome& e, const std::string& method, int K) {
    for (const auto& s : e.scores)
      if (s.method == method && (method == "consistency" || s.K == K)) return s.full;
    return std::nan("");
  };
  std::vector<uq::FusionMember> refs{{"perturbation", {}}, {"sampling", {}}, {"consistency", {}}};
  for (const auto& e : calibration) {
    if (!e.success) continue;
    for (std::size_t m = 0; m < 3; ++m) refs[m].reference.push_back(score(e, members[m], 1));
  }
  const uq::Fusion fusion(refs, uq::FusionRule::fisher);
  for (const auto& e : episodes) {
    const std::vector<double> at_1{score(e, "perturbation", 1), score(e, "sampling", 1),
                                   score(e, "consistency", 1)};
    EXPECT_DOUBLE_EQ(score(e, "fused", 1), fusion.statistic(at_1));
    // K_max (the main setting) is add_fused's, from the windows: not added here.
    EXPECT_TRUE(std::isnan(score(e, "fused", 2)));
  }
  EXPECT_FALSE(std::isnan(method_auc(episodes, "fused", 1, 0.25f)));
}

// Re-windowing perturbation leaves consistency at its own T_w unless one is given.
TEST_F(EvalTest, RewindowKeepsConsistencysOwnWindowUnlessGiven) {
  EpisodeOutcome e;
  e.spec = {"goal-pos", 0, 1};
  e.K = 2;
  e.sigma = 0.25f;
  e.max_steps = 100;
  e.window = 5;
  e.consistency_window = 1;
  for (int q = 0; q < 8; ++q) {
    e.query_steps.push_back(4 * q);
    e.chunk_perturbation.push_back(0.01 * ((q * 7) % 5));
    e.chunk_consistency.push_back(q == 0 ? 0.0 : 0.02 * ((q * 3) % 4));
  }
  e.window_perturbation = uq::windowed_scores(e.chunk_perturbation, 5);
  e.window_consistency = uq::windowed_scores(e.chunk_consistency, 1);
  e.scores = {{"perturbation", 2, 0.25f, 0, 0}, {"consistency", 0, 0.f, 0, 0}};
  std::vector<EpisodeOutcome> episodes{e};
  rewindow(episodes, 3, 0);
  EXPECT_EQ(episodes[0].window, 3);
  EXPECT_EQ(episodes[0].consistency_window, 1);
  EXPECT_EQ(episodes[0].window_perturbation, uq::windowed_scores(e.chunk_perturbation, 3));
  EXPECT_EQ(episodes[0].window_consistency, e.window_consistency);
  rewindow(episodes, 3, 4);
  EXPECT_EQ(episodes[0].consistency_window, 4);
  EXPECT_EQ(episodes[0].window_consistency, uq::windowed_scores(e.chunk_consistency, 4));
}

TEST_F(EvalTest, CalibrationFileRoundTripsIntoTheUncertaintyService) {
  auto nominal = with_consistency(synthetic_outcomes(60, 7), 70);
  const auto c = make_calibration(nominal, {0.1, 0.2}, 5, "tiny", uq::FusionRule::bonferroni);
  // Every (method, K <= K_max) the run scored, at each alpha: perturbation and sampling
  // at K = 1, 2, consistency once, fused at each perturbation K: 7 x 2 (exact count);
  // one reference per (method, K): 5.
  ASSERT_EQ(c.thresholds.size(), 14u);
  ASSERT_EQ(c.references.size(), 5u);
  int fused = 0, consistency = 0;
  for (const auto& t : c.thresholds) {
    fused += t.method == "fused";
    consistency += t.method == "consistency";
    if (t.method == "fused") EXPECT_DOUBLE_EQ(t.delta, -std::log(t.alpha));
  }
  EXPECT_EQ(fused, 4);
  EXPECT_EQ(consistency, 2);
  const std::string path = (dir_ / "calibration.json").string();
  uq::save_calibration(c, path);
  const auto loaded = uq::load_calibration(path);
  const auto entry = loaded.find("perturbation", 2, 0.25, 0.1, "tiny");
  ASSERT_TRUE(entry);
  // The K = 2 threshold is the conformal quantile of the K = 2 scores of the successes
  // (the same arithmetic, so exactly equal).
  std::vector<double> k2;
  for (const auto& e : nominal) {
    for (const auto& s : e.scores) {
      if (e.success && s.method == "perturbation" && s.K == 2) k2.push_back(s.full);
    }
  }
  EXPECT_DOUBLE_EQ(entry->delta, uq::conformal_threshold(k2, 0.1).delta);
  EXPECT_TRUE(loaded.find("perturbation", 1, 0.25, 0.1, "tiny"));
  EXPECT_TRUE(loaded.find("sampling", 1, 0.0, 0.2, "tiny"));
  EXPECT_TRUE(loaded.find("consistency", 2, 0.25, 0.1, "tiny"));  // K, sigma not compared
  // The loaded references rebuild the fused detector the report uses: same statistic.
  const auto fusion = loaded.fusion_for({"perturbation", "sampling", "consistency"}, 2, 0.25, 5);
  ASSERT_TRUE(fusion);
  EXPECT_EQ(fusion->members().size(), 3u);
  // Without sampling chunks (an L1 head, sampling off) f would be on another scale than
  // the threshold calibrated with all three members: no fused detector then.
  EXPECT_FALSE(loaded.fusion_for({"perturbation", "consistency"}, 2, 0.25, 5));
  std::vector<uq::FusionMember> expected{
      {"perturbation", {}}, {"sampling", {}}, {"consistency", {}}};
  for (const auto& e : nominal) {
    for (const auto& s : e.scores) {
      if (!e.success) continue;
      if (s.method == "perturbation" && s.K == 2) expected[0].reference.push_back(s.full);
      if (s.method == "sampling" && s.K == 2) expected[1].reference.push_back(s.full);
      if (s.method == "consistency") expected[2].reference.push_back(s.full);
    }
  }
  const uq::Fusion direct(expected);
  for (const std::vector<double>& probe :
       {std::vector<double>{0.2, 0.3, 0.01}, std::vector<double>{5.0, 0.1, 9.0}}) {
    EXPECT_DOUBLE_EQ(fusion->statistic(probe), direct.statistic(probe));
  }

  uncertainty::TrackerConfig config;
  config.calibration = loaded;
  config.alpha = 0.1;
  uncertainty::UncertaintyTracker tracker(config);
  topics::EpisodeEvent start;
  start.robot_id("r");
  start.version(topics::TOPIC_VERSION);
  start.episode_id("e");
  start.phase(topics::EPISODE_START);
  start.max_steps(300);
  tracker.on_episode_event(start);
  topics::PolicyOutput o;
  o.robot_id("r");
  o.version(topics::TOPIC_VERSION);
  o.episode_id("e");
  o.model_id("tiny");
  o.horizon(8);
  o.action_dim(7);
  o.samples(2);
  o.sigma(0.25f);
  o.nominal().assign(56, 0.f);
  o.perturbed().assign(112, 0.f);
  const auto out = tracker.on_policy_output(o);
  ASSERT_TRUE(out.uncertainty);
  // The tracker reports the loaded threshold: a copy.
  EXPECT_DOUBLE_EQ(out.uncertainty->perturbation().threshold(), entry->delta);
}

}  // namespace
}  // namespace qualm::eval
