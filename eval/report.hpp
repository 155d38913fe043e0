// From evaluated episodes to the paper's tables and the deployment's alert metrics:
// Table I (per shifted suite: success, full/early AUC of the three methods with bootstrap
// CIs and paired comparisons), Table II (AUC against K), the sigma sweep (Figure 3), ROC
// points, split-conformal thresholds from nominal successes and their TPR/TNR/balanced
// accuracy/detection time on shifted suites. Also the per-episode CSV export and the
// results JSON the dashboard reads (docs/api.md). Pure computation apart from write_csv.
#pragma once

#include "eval/rollout.hpp"
#include "services/uncertainty/calibration.hpp"
#include "uq/metrics.hpp"

#include <nlohmann/json.hpp>

#include <map>
#include <string>
#include <vector>

namespace qualm::eval {

struct AucSummary {
  double auc = 0;
  uq::Interval ci;
};

struct MethodSummary {
  AucSummary full, early;
};

struct SuiteRow {
  std::string suite;
  int episodes = 0, successes = 0;
  double success_rate = 0;
  MethodSummary sampling, perturbation;                         // at K_max, main sigma
  MethodSummary consistency;                                    // NaN when the run has none
  uq::PairedAucComparison paired_full, paired_early;            // perturbation - sampling
  uq::PairedAucComparison consistency_full, consistency_early;  // consistency - perturbation
};

struct ReportConfig {
  int K = 5;
  float sigma = 0.25f;
  int bootstrap = 2000;
  std::uint64_t seed = 1;
};

/// One row per suite present in `episodes`, in order of first appearance, then (with
/// more than one suite) a "pooled" row over all of them.
std::vector<SuiteRow> table1(const std::vector<EpisodeOutcome>& episodes, const ReportConfig& c);

/// AUC (full) of one (method, K, sigma) over `episodes` (NaN when a class is missing).
double method_auc(const std::vector<EpisodeOutcome>& episodes, const std::string& method, int K,
                  float sigma, bool early = false);

/// Ks of the chunk-drawing methods (perturbation, sampling) present in the episodes'
/// scores, sorted (consistency's K = 0 is not one); sigmas likewise (perturbation only).
std::vector<int> ks_of(const std::vector<EpisodeOutcome>& episodes);
std::vector<float> sigmas_of(const std::vector<EpisodeOutcome>& episodes);

struct ConformalRow {
  std::string method;
  double alpha = 0;
  uq::ConformalThreshold threshold;
  double heldout_false_alarm = 0;  // on held-out nominal successes
  int heldout_n = 0;
  std::map<std::string, uq::DetectionMetrics> by_suite;  // shifted suites
  uq::DetectionMetrics pooled;
};

/// Thresholds from the calibration half of `nominal` (even seeds' successes), the
/// false-alarm rate on the held-out half (odd seeds' successes), and detection metrics
/// on `shifted`, at K_max and the main sigma (the windows stored in each outcome), for
/// perturbation, sampling and consistency (each when its windows are there).
std::vector<ConformalRow> conformal(const std::vector<EpisodeOutcome>& nominal,
                                    const std::vector<EpisodeOutcome>& shifted,
                                    const std::vector<double>& alphas);

/// First query step whose window exceeds delta, or -1.
int first_alert_step(const std::vector<double>& windows, const std::vector<int>& steps,
                     double delta);

/// episode_id,suite,shift,task,seed,success,length,max_steps,method,K,sigma,score_full,
/// score_early,first_alert_step — one row per episode, method, K, sigma. first_alert_step
/// is filled for (K_max, main sigma) and for consistency when `thresholds` has that
/// method, else empty.
void write_csv(const std::string& path, const std::vector<EpisodeOutcome>& episodes,
               const std::map<std::string, double>& thresholds = {});

/// Alert thresholds for the uncertainty service from a nominal run's successes (all of
/// them): one entry per (method, K, sigma, alpha) the run scored — every K <= K_max,
/// the main sigma and each swept one (sampling: sigma 0) — sorted by method, K, sigma.
/// Not consistency: the uncertainty service's loader accepts only "perturbation" and
/// "sampling" with K >= 1 and would refuse the whole file.
uncertainty::Calibration make_calibration(const std::vector<EpisodeOutcome>& nominal,
                                          const std::vector<double>& alphas, int window,
                                          const std::string& model_id);

/// The results JSON of a run (table1, table2, sigma_sweep, roc, conformal) as documented
/// in docs/api.md.
nlohmann::json results_json(const std::vector<EpisodeOutcome>& episodes, const ReportConfig& c,
                            const std::vector<ConformalRow>& conformal_rows = {});

}  // namespace qualm::eval
