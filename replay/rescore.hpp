// Replay without DDS, through the same library code the services run:
//
//  - rescore_offline(): the policy service's query (model::InferenceState seeded with the
//    episode's seed, model::query on the recorded frames and proprio, in step order) and
//    the uncertainty service's scoring (uncertainty::UncertaintyTracker fed with the
//    PolicyOutput the policy service would have sent). The same model and settings as the
//    recording reproduce the stored u_t, U_t and episode scores bit for bit.
//  - resimulate(): the episode's (suite, task, seed) run again in closed loop with a
//    model (eval::run_rollout), so the outcome can change too.
//
// Thread-safety: reentrant; Weights and SceneLibrary are shared read-only.
#pragma once

#include "eval/rollout.hpp"
#include "model/vla.hpp"
#include "replay/compare.hpp"
#include "replay/recording.hpp"
#include "services/uncertainty/tracker.hpp"

#include <optional>
#include <string>

namespace qualm::replay {

struct OfflineConfig {
  std::string model_id = "model";      // written into the PolicyOutputs (calibration lookup)
  model::QueryConfig query;            // head, K, sigma, site range, sampling
  uncertainty::TrackerConfig tracker;  // window, early cut, thresholds / calibration
  /// With no threshold or calibration in `tracker`, alert at the recording's thresholds
  /// (so "alerts gained / lost" compares like with like).
  bool recorded_thresholds = true;
  int start_offset = 0;  // skip the first N query steps
};

/// Re-scores one recorded episode. Throws std::runtime_error naming the episode and
/// step when a query has no frames or frames of the wrong size, and std::invalid_argument
/// for a QueryConfig the weights cannot run.
CandidateEpisode rescore_offline(const model::Weights& weights, const RecordedEpisode& recorded,
                                 const OfflineConfig& config);

struct ResimConfig {
  std::string model_id = "model";
  eval::RolloutConfig rollout;  // head, K, sigma, site range, open loop, window, early cut
  /// Alert threshold on U_t (perturbation, sampling); none: the recording's, if any.
  std::optional<double> threshold_perturbation, threshold_sampling;
};

/// Runs the recorded episode's (suite, task, seed) again in the simulator with `weights`.
/// Throws std::runtime_error when the suite or task is not in `library`.
CandidateEpisode resimulate(const model::Weights& weights, const sim::SceneLibrary& library,
                            const RecordedEpisode& recorded, const ResimConfig& config);

}  // namespace qualm::replay
