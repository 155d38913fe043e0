// Failure-detection metrics: ROC and exact AUC, bootstrap confidence intervals,
// split-conformal thresholds, and alert metrics (TPR, TNR, balanced accuracy,
// detection time). Failure is the positive class throughout; labels are used only
// here, to evaluate, never to detect. Pure computation, no I/O.
#pragma once

#include <cstdint>
#include <span>
#include <string>
#include <vector>

namespace qualm::uq {

/// One operating point: episodes with score >= threshold are flagged as failures.
struct RocPoint {
  double threshold = 0.0;
  double fpr = 0.0;  // successes flagged / successes
  double tpr = 0.0;  // failures flagged / failures
};

/// The ROC curve from (+inf: nothing flagged) to the lowest score (everything flagged),
/// one point per distinct score. `failure[i]` is true when episode i failed.
/// Throws std::invalid_argument if the spans differ in length.
std::vector<RocPoint> roc_curve(std::span<const double> scores,
                                std::span<const std::uint8_t> failure);

/// Exact AUC (Mann-Whitney U / (n_fail * n_success)): the probability that a random
/// failure scores above a random success, ties counting one half. NaN when either
/// class is empty. O(n log n).
double auc(std::span<const double> scores, std::span<const std::uint8_t> failure);

struct Interval {
  double low = 0.0;
  double high = 0.0;
};

/// Percentile bootstrap CI of the AUC: `resamples` resamples with replacement, seeded,
/// stratified by class so each resample has both classes. NaN bounds when a class is empty.
Interval bootstrap_auc_ci(std::span<const double> scores, std::span<const std::uint8_t> failure,
                          int resamples = 2000, double level = 0.95, std::uint64_t seed = 1);

/// Paired comparison of two detectors scored on the same episodes.
struct PairedAucComparison {
  double auc_a = 0.0;
  double auc_b = 0.0;
  double difference = 0.0;      // auc_a - auc_b on the full sample
  Interval difference_ci;       // percentile bootstrap of the difference
  double p_a_not_better = 0.0;  // fraction of resamples with difference <= 0
};

/// Bootstraps the AUC difference by resampling episodes (the same resample for both
/// detectors, stratified by class).
PairedAucComparison compare_auc_paired(std::span<const double> scores_a,
                                       std::span<const double> scores_b,
                                       std::span<const std::uint8_t> failure, int resamples = 2000,
                                       double level = 0.95, std::uint64_t seed = 1);

/// A split-conformal alert threshold from the scores of N successful calibration episodes.
struct ConformalThreshold {
  double delta = 0.0;  // alert when U_t > delta; +inf when N is too small
  int rank = 0;        // ceil((N+1)(1-alpha)), 1-based into the sorted scores
  int n = 0;
  bool finite = false;
  std::string note;  // why delta is +inf, when it is
};

/// delta = the ceil((N+1)(1-alpha))-th smallest success score. If that rank exceeds N
/// (fewer than 1/alpha - 1 successes), delta is +inf and `note` says how many are needed.
/// With exchangeable episodes, a new success scores above delta with probability <= alpha.
/// Throws std::invalid_argument unless 0 < alpha < 1.
ConformalThreshold conformal_threshold(std::span<const double> success_scores, double alpha);

/// One evaluated episode for alert metrics.
struct AlertedEpisode {
  bool failure = false;
  int first_alert_step = -1;  // -1: never alerted
  int length = 0;             // control steps executed
};

struct DetectionMetrics {
  int true_positives = 0, false_negatives = 0, true_negatives = 0, false_positives = 0;
  double tpr = 0.0;  // alerted failures / failures (NaN without failures)
  double tnr = 0.0;  // quiet successes / successes (NaN without successes)
  double balanced_accuracy = 0.0;
  /// First alert step / episode length, over alerted failures (NaN when none).
  double median_detection_time = 0.0;
  double mean_detection_time = 0.0;
};

DetectionMetrics detection_metrics(std::span<const AlertedEpisode> episodes);

}  // namespace qualm::uq
