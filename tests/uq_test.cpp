// Tests of qualm::uq: Eq. 5-7 on hand-computed cases, streaming vs batch, the early
// cut, exact AUC against a brute-force pair count, bootstrap, conformal coverage and
// detection metrics.
//
// qualm::uq computes in double, and its test data are small exact values or draws from
// seeded std:: generators (the same numbers for every instruction set: an -march changes at
// most their last bits, never an order or a count). Every value measured below was the same
// at x86-64-v2, v3, v4 and native. Tolerances are exact for counts, ranks, copies and
// halves; a few ulps of double where values are sums or quotients; and, for the
// statistical tests, a margin in standard errors around a fixed-seed outcome.
#include "uq/fusion.hpp"
#include "uq/metrics.hpp"
#include "uq/uncertainty.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <random>
#include <vector>

namespace qualm::uq {
namespace {

// Hand-computed cases: small exact floats, means and variances in double. DOUBLE_EQ (4 ulps)
// and 1e-12 are a few ulps; measured exactly equal.
TEST(ChunkDisagreement, HandComputedTwoSamples) {
  // K = 2, H = 1, d = 2. Entry 0: values 0 and 2 -> population variance 1.
  // Entry 1: values 1 and 1 -> 0. Mean over H*d = 2 entries: 0.5.
  const std::vector<float> chunks = {0.f, 1.f, 2.f, 1.f};
  EXPECT_DOUBLE_EQ(chunk_disagreement(chunks, {2, 1, 2}), 0.5);
}

TEST(ChunkDisagreement, HandComputedThreeSamplesTwoSteps) {
  // K = 3, H = 2, d = 1: step 0 values {1, 2, 3} -> var 2/3; step 1 values {0, 0, 3}
  // -> mean 1, var (1 + 1 + 4) / 3 = 2. Mean over 2 entries: (2/3 + 2) / 2 = 4/3.
  const std::vector<float> chunks = {1.f, 0.f, 2.f, 0.f, 3.f, 3.f};
  EXPECT_NEAR(chunk_disagreement(chunks, {3, 2, 1}), 4.0 / 3.0, 1e-12);
}

TEST(ChunkDisagreement, IdenticalChunksAndSingleSampleGiveZero) {
  std::vector<float> same(5 * 8 * 7, 0.3f);
  EXPECT_DOUBLE_EQ(chunk_disagreement(same, {5, 8, 7}), 0.0);
  std::vector<float> one(8 * 7, 0.9f);
  EXPECT_DOUBLE_EQ(chunk_disagreement(one, {1, 8, 7}), 0.0);
}

TEST(ChunkDisagreement, RejectsWrongSize) {
  std::vector<float> chunks(10);
  EXPECT_THROW(chunk_disagreement(chunks, {2, 8, 7}), std::invalid_argument);
  EXPECT_THROW(chunk_disagreement(chunks, {0, 5, 2}), std::invalid_argument);
}

// Small exact floats: sums of quarters of squared differences, exact in double.
TEST(OverlapDisagreement, HandComputed) {
  // H = 3, d = 2, shift 1: previous rows 1..2 against current rows 0..1.
  const std::vector<float> previous = {9.f, 9.f, 1.f, 2.f, 3.f, 4.f};
  const std::vector<float> current = {1.f, 4.f, 5.f, 4.f, 7.f, 7.f};
  // Differences 0, -2, -2, 0 -> (a - b)^2 / 4 = 0, 1, 1, 0; mean over 4 entries: 0.5. The
  // previous chunk's executed row (9, 9) and the current one's last row (7, 7) do not count.
  EXPECT_DOUBLE_EQ(overlap_disagreement(previous, current, 1, 3, 2), 0.5);
  // shift 2: previous row 2 (3, 4) against current row 0 (1, 4): (4 + 0) / 4 / 2 = 0.5.
  EXPECT_DOUBLE_EQ(overlap_disagreement(previous, current, 2, 3, 2), 0.5);
}

TEST(OverlapDisagreement, EqualsChunkDisagreementOfTheOverlapPair) {
  // The same scale as Eq. 5: the K = 2 population variance over the overlapping steps.
  std::mt19937_64 rng(7);
  std::normal_distribution<float> n(0.f, 1.f);
  const int H = 8, d = 7, shift = 4;
  std::vector<float> previous(H * d), current(H * d);
  for (auto& v : previous) v = n(rng);
  for (auto& v : current) v = n(rng);
  std::vector<float> pair(previous.begin() + shift * d, previous.end());
  pair.insert(pair.end(), current.begin(), current.begin() + (H - shift) * d);
  EXPECT_NEAR(overlap_disagreement(previous, current, shift, H, d),
              chunk_disagreement(pair, {2, H - shift, d}), 1e-12);
}

TEST(OverlapDisagreement, IdenticalPlansGiveZeroAndOrderDoesNotMatter) {
  // A policy that keeps its plan: the current chunk is the previous one moved by `shift`.
  const int H = 8, d = 7, shift = 4;
  std::vector<float> previous(H * d), current(H * d, -5.f);
  for (int i = 0; i < H * d; ++i) previous[i] = 0.1f * float(i);
  std::copy(previous.begin() + shift * d, previous.end(), current.begin());
  EXPECT_DOUBLE_EQ(overlap_disagreement(previous, current, shift, H, d), 0.0);
  // Symmetric: exchanging the two plans of the overlapping steps (the previous chunk's rows
  // [shift, H) with the current chunk's rows [0, H - shift)) gives the same value, exactly
  // ((a - b)^2 = (b - a)^2 in every term, summed in the same order).
  std::mt19937_64 rng(3);
  std::normal_distribution<float> n(0.f, 1.f);
  for (auto& v : previous) v = n(rng);
  for (auto& v : current) v = n(rng);
  std::vector<float> swapped_previous(H * d, 0.f), swapped_current(H * d, 0.f);
  std::copy(current.begin(), current.begin() + (H - shift) * d,
            swapped_previous.begin() + shift * d);
  std::copy(previous.begin() + shift * d, previous.end(), swapped_current.begin());
  const double u = overlap_disagreement(previous, current, shift, H, d);
  EXPECT_GT(u, 0.0);
  EXPECT_EQ(u, overlap_disagreement(swapped_previous, swapped_current, shift, H, d));
}

TEST(OverlapDisagreement, RejectsBadSizesAndShifts) {
  const std::vector<float> chunk(8 * 7), short_chunk(8 * 7 - 1);
  EXPECT_THROW(overlap_disagreement(short_chunk, chunk, 4, 8, 7), std::invalid_argument);
  EXPECT_THROW(overlap_disagreement(chunk, short_chunk, 4, 8, 7), std::invalid_argument);
  EXPECT_THROW(overlap_disagreement(chunk, chunk, 8, 8, 7), std::invalid_argument);  // no overlap
  EXPECT_THROW(overlap_disagreement(chunk, chunk, 9, 8, 7), std::invalid_argument);
  EXPECT_THROW(overlap_disagreement(chunk, chunk, 0, 8, 7), std::invalid_argument);
  EXPECT_THROW(overlap_disagreement(chunk, chunk, 4, 0, 7), std::invalid_argument);
  EXPECT_NO_THROW(overlap_disagreement(chunk, chunk, 7, 8, 7));
}

// Means of small integers, maxima and integer step limits: exact.
TEST(WindowedScore, PartialWindowAtStartThenSliding) {
  WindowedScore w(3);
  EXPECT_DOUBLE_EQ(w.push(3.0), 3.0);  // mean of {3}
  EXPECT_DOUBLE_EQ(w.push(6.0), 4.5);  // mean of {3, 6}
  EXPECT_DOUBLE_EQ(w.push(0.0), 3.0);  // {3, 6, 0}
  EXPECT_DOUBLE_EQ(w.push(9.0), 5.0);  // {6, 0, 9}
  EXPECT_DOUBLE_EQ(w.push(0.0), 3.0);  // {0, 9, 0}
  w.reset();
  EXPECT_DOUBLE_EQ(w.push(1.0), 1.0);
}

TEST(EpisodeScore, MaxOfWindowAndEarlyVariant) {
  const std::vector<double> u = {1, 5, 1, 1, 1, 1, 9};
  const auto windowed = windowed_scores(u, 2);  // 1, 3, 3, 1, 1, 1, 5
  EXPECT_DOUBLE_EQ(episode_score(windowed), 5.0);
  // Queries every 10 control steps; max_steps 100 -> early limit 70: steps 0..60.
  const std::vector<int> steps = {0, 10, 20, 30, 40, 60, 70};
  EXPECT_DOUBLE_EQ(early_episode_score(windowed, steps, 100), 3.0);
  EXPECT_EQ(episode_score({}), -std::numeric_limits<double>::infinity());
}

TEST(EarlyCut, ExactlySeventyPercentOfMaxSteps) {
  EXPECT_EQ(early_step_limit(220), 154);
  EXPECT_EQ(early_step_limit(280), 196);
  EXPECT_EQ(early_step_limit(300), 210);
  EXPECT_EQ(early_step_limit(520), 364);
  EXPECT_EQ(early_step_limit(10), 7);
  // Step 153 of a 220-step suite is inside the cut, step 154 is not.
  const std::vector<double> windowed = {1.0, 2.0};
  EXPECT_DOUBLE_EQ(early_episode_score(windowed, std::vector<int>{0, 153}, 220), 2.0);
  EXPECT_DOUBLE_EQ(early_episode_score(windowed, std::vector<int>{0, 154}, 220), 1.0);
}

// The monitor calls the same functions on the same values in the same order as the batch
// path: bit-equal by construction.
TEST(EpisodeMonitor, StreamingEqualsBatchOnRandomEpisodes) {
  std::mt19937_64 rng(42);
  std::uniform_real_distribution<float> value(-1.f, 1.f);
  std::uniform_int_distribution<int> length(1, 120);
  const ChunkShape shape{5, 8, 7};
  for (int episode = 0; episode < 50; ++episode) {
    const int max_steps = 300;
    EpisodeMonitor monitor({5, max_steps, 0.7, std::nullopt});
    std::vector<double> u;
    std::vector<int> steps;
    const int queries = length(rng);
    for (int q = 0; q < queries; ++q) {
      std::vector<float> chunks(shape.size());
      const float spread = 0.01f * float(q % 7 + 1);
      for (auto& x : chunks) x = spread * value(rng);
      u.push_back(chunk_disagreement(chunks, shape));
      steps.push_back(4 * q);
      const MonitorUpdate update = monitor.push(4 * q, chunks, shape);
      EXPECT_EQ(update.chunk, u.back());
    }
    const auto windowed = windowed_scores(u, 5);
    EXPECT_EQ(monitor.last().window, windowed.back());
    EXPECT_EQ(monitor.last().running_max, episode_score(windowed));
    EXPECT_EQ(monitor.last().running_max_early, early_episode_score(windowed, steps, max_steps));
  }
}

TEST(EpisodeMonitor, AlertsOnceAtFirstStrictCrossing) {
  EpisodeMonitor monitor({1, 100, 0.7, 2.0});
  EXPECT_FALSE(monitor.push(0, 1.0).alert);
  EXPECT_FALSE(monitor.push(4, 2.0).alert);  // equal is not above
  const auto crossing = monitor.push(8, 2.5);
  EXPECT_TRUE(crossing.alert);
  EXPECT_TRUE(crossing.first_alert);
  const auto after = monitor.push(12, 3.0);
  EXPECT_TRUE(after.alert);
  EXPECT_FALSE(after.first_alert);
  EXPECT_EQ(monitor.first_alert_step(), 8);
}

TEST(EpisodeMonitor, NoThresholdNeverAlerts) {
  EpisodeMonitor monitor({5, 100, 0.7, std::nullopt});
  for (int i = 0; i < 20; ++i) EXPECT_FALSE(monitor.push(i, 1e9).alert);
  EXPECT_EQ(monitor.first_alert_step(), -1);
}

double brute_force_auc(const std::vector<double>& s, const std::vector<std::uint8_t>& f) {
  double wins = 0, pairs = 0;
  for (std::size_t i = 0; i < s.size(); ++i) {
    for (std::size_t j = 0; j < s.size(); ++j) {
      if (!f[i] || f[j]) continue;
      pairs += 1;
      wins += s[i] > s[j] ? 1.0 : (s[i] == s[j] ? 0.5 : 0.0);
    }
  }
  return wins / pairs;
}

// Both sides count wins in halves (exact in double) and divide by the same pair count:
// equal to the last bit (measured 0 in all 200 trials); 1e-12 is a few ulps.
TEST(Auc, EqualsBruteForcePairCountWithTies) {
  std::mt19937_64 rng(7);
  for (int trial = 0; trial < 200; ++trial) {
    const int n = 2 + int(rng() % 60);
    std::vector<double> scores(n);
    std::vector<std::uint8_t> failure(n);
    for (int i = 0; i < n; ++i) {
      scores[i] = double(rng() % 6);  // few distinct values: many ties
      failure[i] = std::uint8_t(rng() % 2);
    }
    failure[0] = 1;
    failure[1] = 0;
    EXPECT_NEAR(auc(scores, failure), brute_force_auc(scores, failure), 1e-12);
  }
}

// Exact: 4/4, 0/4 and 2/4 pairs.
TEST(Auc, PerfectInvertedChanceAndDegenerate) {
  const std::vector<std::uint8_t> f = {1, 1, 0, 0};
  EXPECT_DOUBLE_EQ(auc(std::vector<double>{3, 4, 1, 2}, f), 1.0);
  EXPECT_DOUBLE_EQ(auc(std::vector<double>{1, 2, 3, 4}, f), 0.0);
  EXPECT_DOUBLE_EQ(auc(std::vector<double>{1, 1, 1, 1}, f), 0.5);
  EXPECT_TRUE(std::isnan(auc(std::vector<double>{1, 2}, std::vector<std::uint8_t>{1, 1})));
}

TEST(RocCurve, TrapezoidAreaEqualsAuc) {
  std::mt19937_64 rng(3);
  std::normal_distribution<double> noise(0.0, 1.0);
  std::vector<double> scores;
  std::vector<std::uint8_t> failure;
  for (int i = 0; i < 300; ++i) {
    const bool fail = i % 3 == 0;
    failure.push_back(fail);
    scores.push_back(std::round(4 * (noise(rng) + (fail ? 1.0 : 0.0))) / 4);  // ties
  }
  const auto curve = roc_curve(scores, failure);
  ASSERT_GE(curve.size(), 2u);
  // The ends are 0 / n and n / n: exact.
  EXPECT_EQ(curve.front().fpr, 0.0);
  EXPECT_EQ(curve.back().tpr, 1.0);
  EXPECT_EQ(curve.back().fpr, 1.0);
  // A trapezoid sum of up to 300 terms in double, ~1e-16 each (measured 2.2e-16 off the
  // AUC); 1e-12 leaves 4000×.
  double area = 0;
  for (std::size_t i = 1; i < curve.size(); ++i) {
    area += (curve[i].fpr - curve[i - 1].fpr) * (curve[i].tpr + curve[i - 1].tpr) / 2;
  }
  EXPECT_NEAR(area, auc(scores, failure), 1e-12);
}

TEST(BootstrapAuc, IntervalContainsPointEstimateAndIsSeeded) {
  std::mt19937_64 rng(11);
  std::normal_distribution<double> noise(0.0, 1.0);
  std::vector<double> scores;
  std::vector<std::uint8_t> failure;
  for (int i = 0; i < 200; ++i) {
    failure.push_back(i % 2);
    scores.push_back(noise(rng) + (i % 2 ? 0.8 : 0.0));
  }
  const double point = auc(scores, failure);
  const Interval ci = bootstrap_auc_ci(scores, failure, 1000, 0.95, 5);
  // A sampling outcome (fixed seeds): measured 0.594 < 0.669 < 0.743, width 0.148 against
  // 0.3, as expected for 100 + 100 samples (AUC standard error ≈ 0.038).
  EXPECT_LT(ci.low, point);
  EXPECT_GT(ci.high, point);
  EXPECT_LT(ci.high - ci.low, 0.3);
  // Same seed: the same integer resampling and the same arithmetic, so bit-equal.
  const Interval again = bootstrap_auc_ci(scores, failure, 1000, 0.95, 5);
  EXPECT_EQ(ci.low, again.low);
  EXPECT_EQ(ci.high, again.high);
}

TEST(PairedAuc, DetectsTheBetterDetector) {
  std::mt19937_64 rng(13);
  std::normal_distribution<double> noise(0.0, 1.0);
  std::vector<double> good, weak;
  std::vector<std::uint8_t> failure;
  for (int i = 0; i < 400; ++i) {
    const bool fail = i % 2;
    failure.push_back(fail);
    const double shared = noise(rng);
    good.push_back(shared + noise(rng) * 0.3 + (fail ? 1.5 : 0.0));
    weak.push_back(shared + noise(rng) * 0.3 + (fail ? 0.3 : 0.0));
  }
  const auto cmp = compare_auc_paired(good, weak, failure, 1000, 0.95, 1);
  // A sampling outcome (fixed seeds). The population AUCs are 0.845 and 0.580 (difference
  // 0.265); measured difference 0.267 with bootstrap standard error ≈ 0.016, so 0.2 is 4 SE
  // below; CI low 0.235 > 0; no resample with the weak detector ahead (p = 0 < 0.01).
  EXPECT_GT(cmp.difference, 0.2);
  EXPECT_GT(cmp.difference_ci.low, 0.0);
  EXPECT_LT(cmp.p_a_not_better, 0.01);
  EXPECT_DOUBLE_EQ(cmp.difference, cmp.auc_a - cmp.auc_b);  // the same subtraction
}

TEST(Conformal, RankAndTooFewSamples) {
  const std::vector<double> s = {5, 1, 4, 2, 3, 9, 8, 7, 6, 10};  // N = 10
  // alpha = 0.2: rank ceil(11 * 0.8) = ceil(8.8) = 9 -> the 9th smallest = 9 (a copy: exact).
  const auto t = conformal_threshold(s, 0.2);
  EXPECT_EQ(t.rank, 9);
  EXPECT_DOUBLE_EQ(t.delta, 9.0);
  EXPECT_TRUE(t.finite);
  // alpha = 0.05 needs N >= 19: rank ceil(11 * 0.95) = 11 > 10 -> +inf, with a note.
  const auto none = conformal_threshold(s, 0.05);
  EXPECT_FALSE(none.finite);
  EXPECT_TRUE(std::isinf(none.delta));
  EXPECT_NE(none.note.find("19"), std::string::npos);
  // Exactly enough: N = 19, alpha = 0.05 -> rank 19 (the maximum).
  std::vector<double> nineteen(19);
  for (int i = 0; i < 19; ++i) nineteen[i] = i;
  EXPECT_EQ(conformal_threshold(nineteen, 0.05).rank, 19);
  EXPECT_THROW(conformal_threshold(s, 0.0), std::invalid_argument);
}

TEST(Conformal, FalseAlarmRateWithinAlphaOverManySeededDraws) {
  // Calibrate on N successes, test on fresh successes from the same distribution; over
  // 10 000 draws the false-alarm rate must not exceed alpha by more than 3 standard errors.
  // Each draw alarms with probability exactly 1 − ceil((N+1)(1−alpha)) / (N+1) (0.039, 0.098,
  // 0.196), so the rate is binomial. Measured (fixed seed) 0.0434, 0.1014, 0.1993: 6.0, 2.5
  // and 3.2 SE inside the upper bound, and ≥ 7 SE above the lower one.
  std::mt19937_64 rng(2024);
  std::lognormal_distribution<double> score(0.0, 0.7);
  for (double alpha : {0.05, 0.1, 0.2}) {
    const int draws = 10000, n = 50;
    int alarms = 0;
    std::vector<double> calibration(n);
    for (int d = 0; d < draws; ++d) {
      for (auto& v : calibration) v = score(rng);
      const auto t = conformal_threshold(calibration, alpha);
      if (score(rng) > t.delta) ++alarms;
    }
    const double rate = double(alarms) / draws;
    const double se = std::sqrt(alpha * (1 - alpha) / draws);
    EXPECT_LE(rate, alpha + 3 * se) << "alpha " << alpha;
    // Split conformal is also nearly tight: coverage is at most alpha - 1/(N+1) off.
    EXPECT_GE(rate, alpha - 1.0 / (n + 1) - 3 * se) << "alpha " << alpha;
  }
}

TEST(DetectionMetrics, CountsAndDetectionTime) {
  const std::vector<AlertedEpisode> episodes = {
      {true, 50, 100},  // detected at half the episode
      {true, 10, 100},  // detected at 0.1
      {true, -1, 200},  // missed
      {false, -1, 80},  // quiet success
      {false, 40, 80},  // false alarm
      {false, -1, 90},  // quiet success
  };
  const auto m = detection_metrics(episodes);
  // Counts and ratios of counts are exact; the detection times' median and mean of 0.5 and
  // 0.1 are within an ulp of 0.3 (measured 1 ulp and 0), inside DOUBLE_EQ's 4.
  EXPECT_EQ(m.true_positives, 2);
  EXPECT_EQ(m.false_negatives, 1);
  EXPECT_EQ(m.true_negatives, 2);
  EXPECT_EQ(m.false_positives, 1);
  EXPECT_DOUBLE_EQ(m.tpr, 2.0 / 3.0);
  EXPECT_DOUBLE_EQ(m.tnr, 2.0 / 3.0);
  EXPECT_DOUBLE_EQ(m.balanced_accuracy, 2.0 / 3.0);
  EXPECT_DOUBLE_EQ(m.median_detection_time, 0.3);
  EXPECT_DOUBLE_EQ(m.mean_detection_time, 0.3);
}

// ---- Fusion (uq/fusion.hpp) ----

TEST(ConformalPValue, CountsReferencesAtOrAbove) {
  const std::vector<double> ref{1, 2, 3, 4};  // n = 4
  EXPECT_DOUBLE_EQ(conformal_p_value(ref, 0.5), 5.0 / 5.0);
  EXPECT_DOUBLE_EQ(conformal_p_value(ref, 2.0), 4.0 / 5.0);  // 2, 3, 4 are >= 2
  EXPECT_DOUBLE_EQ(conformal_p_value(ref, 4.5), 1.0 / 5.0);
  EXPECT_DOUBLE_EQ(conformal_p_value(ref, -std::numeric_limits<double>::infinity()), 1.0);
  EXPECT_DOUBLE_EQ(conformal_p_value({}, 3.0), 1.0);
}

TEST(Fusion, BonferroniAndFisherStatistics) {
  const Fusion bonferroni({{"a", {4, 1, 3, 2}}, {"b", {10, 20, 30, 40}}});
  // p_a(3.5) = 2/5, p_b(45) = 1/5: min 1/5, times M = 2 -> 2/5.
  const std::vector<double> running{3.5, 45};
  EXPECT_NEAR(bonferroni.statistic(running), -std::log(2.0 / 5.0), 1e-12);
  const Fusion fisher({{"a", {1, 2, 3, 4}}, {"b", {10, 20, 30, 40}}}, FusionRule::fisher);
  EXPECT_NEAR(fisher.statistic(running), -2 * (std::log(0.4) + std::log(0.2)), 1e-12);
  // Nothing observed yet: every p-value is 1, f = 0 (Bonferroni caps M * p at 1).
  const std::vector<double> none(2, -std::numeric_limits<double>::infinity());
  EXPECT_DOUBLE_EQ(bonferroni.statistic(none), 0.0);
  EXPECT_DOUBLE_EQ(fisher.statistic(none), 0.0);
  EXPECT_THROW(bonferroni.statistic(std::vector<double>{1.0}), std::invalid_argument);
}

TEST(Fusion, TraceUsesRunningMaxSoItNeverFalls) {
  const Fusion fusion({{"a", {1, 2, 3, 4}}, {"b", {1, 2, 3, 4}}});
  const std::vector<double> a{0.5, 3.5, 0.1, 0.2}, b{0.5, 0.5, 4.5, 0.0};
  const auto f = fusion.trace({a, b});
  ASSERT_EQ(f.size(), 4u);
  for (std::size_t t = 1; t < f.size(); ++t) EXPECT_GE(f[t], f[t - 1]);
  EXPECT_NEAR(f[3], -std::log(2 * 0.2), 1e-12);  // b's running max 4.5 -> p 1/5
}

TEST(Fusion, RefusesMembersWithoutUsableReferences) {
  using Members = std::vector<FusionMember>;
  EXPECT_THROW(Fusion(Members{}), std::invalid_argument);
  EXPECT_THROW(Fusion(Members{{"a", {}}}), std::invalid_argument);
  EXPECT_THROW(Fusion(Members{{"a", {1.0, std::nan("")}}}), std::invalid_argument);
  EXPECT_THROW(parse_fusion_rule("mean"), std::invalid_argument);
  EXPECT_EQ(parse_fusion_rule("fisher"), FusionRule::fisher);
}

// The guarantee the Bonferroni rule is chosen for: with successes exchangeable with the
// references, the alert rate at -ln(alpha) is at most alpha, even when the members are
// strongly dependent. 4000 simulated successes with two correlated members; the bound is
// alpha plus three binomial standard deviations (sqrt(0.1 * 0.9 / 4000) = 0.0047).
TEST(Fusion, BonferroniFalseAlarmRateStaysBelowAlphaUnderDependence) {
  std::mt19937_64 rng(7);
  std::normal_distribution<double> normal;
  auto draw = [&] {
    const double shared = normal(rng);
    return std::pair{shared + 0.3 * normal(rng), std::exp(shared + 0.3 * normal(rng))};
  };
  std::vector<double> ref_a, ref_b;
  for (int i = 0; i < 300; ++i) {
    const auto [a, b] = draw();
    ref_a.push_back(a);
    ref_b.push_back(b);
  }
  const Fusion fusion({{"a", ref_a}, {"b", ref_b}});
  const double alpha = 0.1;
  const auto threshold = fusion_threshold(fusion, alpha);
  ASSERT_TRUE(threshold.finite);
  EXPECT_NEAR(threshold.delta, -std::log(alpha), 1e-12);
  int alarms = 0;
  const int trials = 4000;
  for (int i = 0; i < trials; ++i) {
    const auto [a, b] = draw();
    alarms += fusion.statistic(std::vector<double>{a, b}) > threshold.delta;
  }
  EXPECT_LE(double(alarms) / trials, alpha + 3 * std::sqrt(alpha * (1 - alpha) / trials));
  // And it is not vacuous: two dependent members alert more than one at alpha / 2 alone.
  EXPECT_GT(double(alarms) / trials, alpha / 2 - 3 * std::sqrt(alpha * (1 - alpha) / trials));
}

TEST(Fusion, ThresholdNeedsEnoughReferencesAndFisherAHeldBackSet) {
  const Fusion small({{"a", {1, 2, 3}}, {"b", {1, 2, 3}}});  // n + 1 = 4 <= M / alpha = 20
  EXPECT_FALSE(fusion_threshold(small, 0.1).finite);
  const Fusion fisher({{"a", {1, 2, 3}}}, FusionRule::fisher);
  EXPECT_FALSE(fusion_threshold(fisher, 0.1).finite);
  std::vector<std::vector<double>> held_back;
  for (int i = 0; i < 30; ++i) held_back.push_back({0.1 * i});
  const auto t = fusion_threshold(fisher, 0.1, held_back);
  EXPECT_TRUE(t.finite);
  EXPECT_EQ(t.n, 30);
}

}  // namespace
}  // namespace qualm::uq
