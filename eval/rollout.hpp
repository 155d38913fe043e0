// Closed-loop evaluation rollouts. A rollout runs a model on one (suite, task, seed)
// episode: at every query the robot executes the nominal chunk (open loop for
// `open_loop` steps), and BOTH detectors are computed on that same rollout, so the
// comparison is paired: K_max perturbed chunks at the main sigma and K_max sampled
// chunks (flow head only) from one InferenceState, whose nominal chunk is executed; for
// the sigma sweep, extra InferenceStates (one per extra sigma, perturbation only) score
// the same observations without acting.
//
// For every K <= K_max the per-query disagreement uses the first K of the K_max chunks.
// K = 1 has no spread of its own, so it is measured against the nominal chunk
// (variance over {nominal, chunk 1}); see docs/results.md.
//
// A third detector, `consistency`, needs no extra chunk: at every query after the first it
// compares the executed (nominal) chunk with the previous query's nominal chunk on the
// steps both plan (uq::overlap_disagreement), for both heads; docs/results.md.
//
// Thread-safety: run_rollout() is reentrant; the Weights and SceneLibrary are shared
// read-only, everything else is per call.
#pragma once

#include "model/vla.hpp"
#include "sim/episode.hpp"
#include "sim/scene.hpp"

#include <nlohmann/json.hpp>

#include <cstdint>
#include <string>
#include <vector>

namespace qualm::eval {

struct EpisodeSpec {
  std::string suite;  // e.g. "goal-env"
  int task = 0;
  std::uint64_t seed = 0;
  std::string key() const;  // "suite/task/seed": unique within a run
};

/// Seeds of evaluation episodes and calibration episodes never overlap each other or
/// the demonstration seeds of `qualm dataset` (which are below 1 000 000).
inline constexpr std::uint64_t kTestSeedBase = 1'000'000;
inline constexpr std::uint64_t kCalibrationSeedBase = 2'000'000;

/// `episodes` specs for a suite: tasks cycled evenly, seeds base + i.
std::vector<EpisodeSpec> spread_episodes(const sim::SceneLibrary& library, const std::string& suite,
                                         int episodes, std::uint64_t seed_base);

struct RolloutConfig {
  model::Head head = model::Head::flow;
  int K = 5;                        // K_max
  float sigma = 0.25f;              // main perturbation scale
  std::vector<float> extra_sigmas;  // also scored on the same rollout (Figure 3)
  int site_begin = 0, site_end = -1;
  int open_loop = 4;                       // actions executed per query (of H)
  float start_noise_scale = 1.0f;          // flow head: see model::QueryConfig
  float sampled_start_noise_scale = 1.0f;  // the same; does not change the rollout
  int window = 5;                          // T_w of perturbation and sampling (the paper's)
  // T_w of consistency. 1, chosen on calibration seeds (docs/results.md): a plan change
  // is a one-query event, and a longer window averages it away.
  int consistency_window = 1;
  double early_fraction = 0.7;
  int image_size = 64;
};

/// Scores of one (method, K, sigma) on one episode.
struct MethodEpisodeScore {
  std::string method;  // "perturbation" | "sampling" | "consistency" | "fused"
  int K = 0;           // 0 for consistency: it draws no chunks; fused: K_max
  float sigma = 0;     // 0 for sampling and consistency
  double full = 0;     // Eq. 7 over the episode
  double early = 0;    // Eq. 7 within the early cut
};

struct EpisodeOutcome {
  EpisodeSpec spec;
  bool success = false;
  int length = 0;  // control steps executed
  int max_steps = 0;
  int K = 0;                                // K_max of the rollout
  float sigma = 0;                          // its main sigma
  int window = 5, consistency_window = 5;   // the T_w of the windows below
  std::vector<int> query_steps;             // control step of each query
  std::vector<double> window_perturbation;  // U_t at K_max, main sigma
  std::vector<double> window_sampling;      // U_t at K_max (empty for L1)
  std::vector<double> window_consistency;   // U_t of consistency, 0 at the first query
                                            // (empty for open_loop = H, or an old run)
  // The per-query u_t (Eq. 5) behind the three windows above, so another window or
  // episode score can be computed offline from a run (empty in runs made before them).
  std::vector<double> chunk_perturbation, chunk_sampling, chunk_consistency;
  // The fused detector's f(t) (uq/fusion.hpp), when eval::add_fused gave the outcome one:
  // it depends on the calibration successes, so it is computed by the report, not stored.
  std::vector<double> window_fused;
  std::vector<MethodEpisodeScore> scores;
  double seconds = 0;  // wall time of the rollout
};

/// The model's view of a simulator observation (pointers into `o`, which must outlive it).
model::Observation to_model(const sim::Observation& o, int image_size);

EpisodeOutcome run_rollout(const model::Weights& weights, const sim::SceneLibrary& library,
                           const EpisodeSpec& spec, const RolloutConfig& config);

/// JSON round trip of an outcome (one line of a run's episodes.jsonl). A line written
/// before the consistency detector has no "window_consistency", and one written before
/// the per-query traces no "chunk_*": they load as empty.
nlohmann::json to_json(const EpisodeOutcome& outcome);
EpisodeOutcome outcome_from_json(const nlohmann::json& j);

}  // namespace qualm::eval
