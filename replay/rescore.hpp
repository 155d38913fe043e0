// Replay without DDS, through the same library code the services run:
//
//  - rescore_offline(): the policy service's query (model::InferenceState seeded with the
//    episode's seed, model::query on the recorded frames and proprio, in step order) and
//    the uncertainty service's scoring (uncertainty::UncertaintyTracker fed with the
//    PolicyOutput the policy service would have sent), all four detectors: perturbation,
//    sampling, consistency and fused. The same model and settings as the recording
//    reproduce the stored u_t, U_t and episode scores bit for bit (fused too, given the
//    calibration the service ran with).
//  - resimulate(): the episode's (suite, task, seed) run again in closed loop with a
//    model (eval::run_rollout), so the outcome can change too; the fused score is
//    uq::Fusion::trace over the rollout's member windows.
//
// Thread-safety: reentrant; Weights and SceneLibrary are shared read-only.
#pragma once

#include "eval/rollout.hpp"
#include "model/vla.hpp"
#include "replay/compare.hpp"
#include "replay/recording.hpp"
#include "services/uncertainty/tracker.hpp"

#include <array>
#include <optional>
#include <string>

namespace qualm::replay {

/// How a candidate's alert threshold delta is chosen, per method, in this order:
///  1. `flag` (--threshold-perturbation / --threshold-sampling; none for consistency and
///     fused);
///  2. `calibration` (--calibration): its entry for the candidate's (model, K, sigma,
///     alpha, T_w), or none (no alerts) when it has no such entry;
///  3. the recording's delta, when the candidate runs the recorded model, K and sigma
///     (`recorded`);
///  4. `model_calibration` (the candidate model's own, <model>.calibration.json): its
///     entry for the candidate's settings;
///  5. none: the recorded delta was made for other settings and nothing has one for the
///     candidate's, so the candidate does not alert and its alerts are not compared.
/// The fused detector also needs the calibration successes' references at the candidate's
/// settings (fusion_references): without them it has no score and no delta, whatever the
/// order above found.
/// Whenever the recorded delta did not fit, AlertThreshold::note says so, naming both
/// settings.
struct ThresholdChoice {
  std::array<std::optional<double>, kMethodCount> flag;  // per method (consistency, fused: none)
  const uq::Calibration* calibration = nullptr;
  std::string calibration_file;
  bool recorded = true;
  const uq::Calibration* model_calibration = nullptr;
  std::string model_calibration_file;
  double alpha = 0.1;
  int window = 5;              // T_w, which a calibration entry must match
  int consistency_window = 1;  // consistency's T_w (uncertainty::consistency_window)
};

/// The candidate's threshold per method (kPerturbation .. kFused) for `recorded` run
/// with (model_id, K, sigma).
std::array<AlertThreshold, kMethodCount> choose_thresholds(const ThresholdChoice& choice,
                                                           const RecordedEpisode& recorded,
                                                           const std::string& model_id, int K,
                                                           double sigma);
/// The calibration whose references the candidate's fused detector compares with:
/// --calibration, else the candidate model's own; null when neither is given.
const uq::Calibration* fusion_references(const ThresholdChoice& choice);

struct OfflineConfig {
  std::string model_id = "model";  // written into the PolicyOutputs (calibration lookup)
  model::QueryConfig query;        // head, K, sigma, site range, sampling
  /// Window and early cut. Its thresholds and calibration are the flags and --calibration
  /// of choose_thresholds (the tracker then alerts at what it chose).
  uncertainty::TrackerConfig tracker;
  /// Fall back to the recording's thresholds when they were made for the candidate's
  /// settings (so "alerts gained / lost" compares like with like).
  bool recorded_thresholds = true;
  /// The candidate model's own calibration (used after the recorded thresholds).
  const uq::Calibration* model_calibration = nullptr;
  std::string model_calibration_file, calibration_file;
  int start_offset = 0;  // skip the first N query steps
};

/// Re-scores one recorded episode. Throws std::runtime_error naming the episode and
/// step when a query has no frames or frames of the wrong size, and std::invalid_argument
/// for a QueryConfig the weights cannot run.
CandidateEpisode rescore_offline(const model::Weights& weights, const RecordedEpisode& recorded,
                                 const OfflineConfig& config);

struct ResimConfig {
  std::string model_id = "model";
  eval::RolloutConfig rollout;  // head, K, sigma, site range, open loop, windows, early cut
  /// How the alert thresholds are chosen (`window` and `consistency_window` are taken from
  /// `rollout`).
  ThresholdChoice thresholds;
};

/// Runs the recorded episode's (suite, task, seed) again in the simulator with `weights`.
/// Throws std::runtime_error when the suite or task is not in `library`.
CandidateEpisode resimulate(const model::Weights& weights, const sim::SceneLibrary& library,
                            const RecordedEpisode& recorded, const ResimConfig& config);

}  // namespace qualm::replay
