// From evaluated episodes to the paper's tables and the deployment's alert metrics:
// Table I (per shifted suite: success, full/early AUC of every method with bootstrap
// CIs and paired comparisons; the fused detector when the report has calibration
// successes to fuse against), Table II (AUC against K), the sigma sweep (Figure 3), ROC
// points, split-conformal thresholds from nominal successes and their TPR/TNR/balanced
// accuracy/detection time on shifted suites. Also the per-episode CSV export and the
// results JSON the dashboard reads (docs/api.md). Pure computation apart from write_csv.
#pragma once

#include "eval/rollout.hpp"
#include "uq/calibration.hpp"
#include "uq/fusion.hpp"
#include "uq/metrics.hpp"

#include <nlohmann/json.hpp>

#include <functional>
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
  MethodSummary fused;                                          // NaN without add_fused
  uq::PairedAucComparison paired_full, paired_early;            // perturbation - sampling
  uq::PairedAucComparison consistency_full, consistency_early;  // consistency - perturbation
  // fused - the better paper method of this row (higher full AUC; perturbation on a tie),
  // which is named in fused_versus. The choice favours the baseline: it is made on the
  // very episodes compared.
  uq::PairedAucComparison fused_full, fused_early;
  std::string fused_versus;
};

struct ReportConfig {
  int K = 5;
  float sigma = 0.25f;
  int bootstrap = 2000;
  std::uint64_t seed = 1;
  uq::FusionRule fusion = uq::FusionRule::fisher;
};

/// The fused detector's members in `episodes`: perturbation, then sampling and consistency
/// when every episode has their windows (the L1 head has no sampling; runs made before
/// consistency have none).
std::vector<std::string> fusion_members(const std::vector<EpisodeOutcome>& episodes);

/// A Fusion whose member references are the Eq. 7 scores (the max of the stored windows)
/// of the successful episodes of `calibration` accepted by `take` (all by default).
/// Throws std::invalid_argument when a member has no such success.
uq::Fusion make_fusion(const std::vector<EpisodeOutcome>& calibration,
                       const std::vector<std::string>& members, uq::FusionRule rule,
                       const std::function<bool(const EpisodeOutcome&)>& take = {});

/// Which calibration successes the deployed fused detector takes as references (what
/// make_calibration writes): all for Bonferroni, the even seeds for Fisher (the odd ones
/// calibrate its threshold).
std::function<bool(const EpisodeOutcome&)> deployed_references(uq::FusionRule rule);

/// Gives every episode the fused detector of `fusion`: window_fused = f(t) from the
/// members' stored windows, and a "fused" score (K_max, main sigma; full = f at the end,
/// early = f at the last query inside the early cut).
void add_fused(std::vector<EpisodeOutcome>& episodes, const uq::Fusion& fusion,
               double early_fraction = 0.7);

/// Fused scores at every other (K, sigma) the episodes' perturbation scores have (Table II,
/// the sigma sweep): f depends on the members' running maxima only, so its episode score
/// is f of the members' episode scores (full; early of the early ones). Members at K:
/// perturbation at (K, sigma), sampling at K, consistency; references from the successes
/// of `calibration` accepted by `take`. Settings the calibration run did not score are
/// skipped.
void add_fused_at_other_settings(std::vector<EpisodeOutcome>& episodes,
                                 const std::vector<EpisodeOutcome>& calibration,
                                 const std::vector<std::string>& members, uq::FusionRule rule,
                                 const std::function<bool(const EpisodeOutcome&)>& take = {});

/// Recomputes the stored windows from the per-query traces: perturbation and sampling (at
/// K_max and the main sigma) with T_w = `window`, consistency with `consistency_window`
/// (0: leave that one as it is), with their scores; the other (K, sigma) scores have no
/// trace and are dropped. Throws std::invalid_argument when an episode has no traces (a
/// run made before they were kept).
void rewindow(std::vector<EpisodeOutcome>& episodes, int window, int consistency_window,
              double early_fraction = 0.7);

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
/// perturbation, sampling and consistency (each when its windows are there), then fused:
/// its references are the calibration half too (Fisher: seeds = 0 mod 4, its threshold
/// from seeds = 2 mod 4), so the held-out half never informs a threshold.
std::vector<ConformalRow> conformal(const std::vector<EpisodeOutcome>& nominal,
                                    const std::vector<EpisodeOutcome>& shifted,
                                    const std::vector<double>& alphas,
                                    uq::FusionRule rule = uq::FusionRule::fisher);

/// First query step whose window exceeds delta, or -1.
int first_alert_step(const std::vector<double>& windows, const std::vector<int>& steps,
                     double delta);

/// episode_id,suite,shift,task,seed,success,length,max_steps,method,K,sigma,score_full,
/// score_early,first_alert_step — one row per episode, method, K, sigma. first_alert_step
/// is filled for (K_max, main sigma) and for consistency when `thresholds` has that
/// method, else empty.
void write_csv(const std::string& path, const std::vector<EpisodeOutcome>& episodes,
               const std::map<std::string, double>& thresholds = {});

/// The calibration file for the uncertainty service from a nominal run's successes (all
/// of them): a threshold per (method, K, sigma, alpha) the run scored — every K <= K_max,
/// the main sigma and each swept one (sampling: sigma 0; consistency: K 0) — each
/// method's sorted success scores as the fused detector's references, and a fused
/// threshold per perturbation setting (members: perturbation, sampling at the same K,
/// consistency, where the run has them).
uq::Calibration make_calibration(const std::vector<EpisodeOutcome>& nominal,
                                 const std::vector<double>& alphas, int window,
                                 const std::string& model_id,
                                 uq::FusionRule rule = uq::FusionRule::fisher);

/// The results JSON of a run (table1, table2, sigma_sweep, roc, conformal) as documented
/// in docs/api.md.
nlohmann::json results_json(const std::vector<EpisodeOutcome>& episodes, const ReportConfig& c,
                            const std::vector<ConformalRow>& conformal_rows = {});

}  // namespace qualm::eval
