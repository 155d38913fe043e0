// The replay regression report: a recorded episode (the baseline) against what a replay
// produced for it (the candidate), per episode and summarised; as the JSON that
// `replay_reports.report` holds (shape: docs/api.md, "The shape of replay_reports.report")
// and as a text table.
//
// Thread-safety: pure functions, reentrant.
#pragma once

#include "replay/recording.hpp"

#include <nlohmann/json.hpp>

#include <array>
#include <limits>
#include <optional>
#include <string>
#include <vector>

namespace qualm::replay {

// The detectors, in uq::kMethods order (the index of every per-method array below).
constexpr int kPerturbation = 0, kSampling = 1, kConsistency = 2, kFused = 3;
constexpr int kMethodCount = 4;
constexpr double kNoScore = -std::numeric_limits<double>::infinity();  // Eq. 7 of no query

/// uq::kMethods[method]; method_index is -1 for a name that is not a detector's.
const char* method_name(int method);
int method_index(const std::string& name);

/// One replayed query: the scores the uncertainty code gave it and the new nominal chunk.
struct CandidateQuery {
  int step = 0;
  // Per method: sampling is invalid for the L1 head, consistency at a gap in steps, fused
  // without the calibration's references for the candidate's settings.
  std::array<bool, kMethodCount> valid{};
  std::array<double, kMethodCount> chunk{}, window{};  // u_t, U_t (fused: f(t) for both)
  std::array<bool, kMethodCount> alert{};              // U_t has crossed delta by this query
  std::vector<float> nominal;                          // [H, d]; empty if no PolicyOutput came
};

/// The alert threshold delta a candidate ran with for one method, where it came from,
/// and, when it has none or the recorded one did not fit, why (a sentence for stderr).
struct AlertThreshold {
  std::string source;           // "flag" | "calibration" | "recorded" | "service"; "" none
  std::string file;             // the calibration file (source "calibration")
  double delta = kNoThreshold;  // NaN: none, the candidate cannot alert
  std::string note;             // empty when the candidate alerts at the recorded delta
};

/// What a replay produced for one recorded episode.
struct CandidateEpisode {
  std::string episode_id;  // as replayed (suffixed over DDS; the recorded id offline)
  std::string model_id, head;
  int K = 0;
  double sigma = 0;
  std::vector<CandidateQuery> queries;
  std::array<double, kMethodCount> score{kNoScore, kNoScore, kNoScore, kNoScore};  // Eq. 7
  std::array<double, kMethodCount> early{kNoScore, kNoScore, kNoScore, kNoScore};
  std::array<bool, kMethodCount> alerted{};
  std::array<int, kMethodCount> first_alert_step{-1, -1, -1, -1};
  std::array<AlertThreshold, kMethodCount> threshold;  // per method
  std::optional<std::string> outcome;                  // closed-loop re-simulation only
  int length = 0;                                      // control steps (re-simulation)
  std::vector<std::string> notes;                      // what went wrong (timeouts, skipped steps)

  /// Fills score/early of each method from the queries' U_t (uq::episode_score and
  /// uq::early_episode_score, as the storage writer summarises an episode), and
  /// alerted/first_alert_step of each method not yet set from the queries' alert flags.
  void summarise(int max_steps, double early_fraction = 0.7);
};

/// The baseline scores of a recording. With `start_offset` > 0 they are recomputed
/// from the recorded u_t of the steps a replay covered (queries from index start_offset
/// on, through uq::windowed_scores), so both sides score the same stretch; the fused
/// score is not (it needs the calibration's references) and is kNoScore then.
struct BaselineScores {
  std::array<double, kMethodCount> score{kNoScore, kNoScore, kNoScore, kNoScore};
  std::array<double, kMethodCount> early{kNoScore, kNoScore, kNoScore, kNoScore};
};
BaselineScores baseline_scores(const RecordedEpisode& recorded, int start_offset, int window = 5,
                               double early_fraction = 0.7);

/// Mean and max |new - recorded| over every element of the nominal chunks of the steps
/// that both have (`steps` = how many).
struct ActionDeviation {
  double mean = std::numeric_limits<double>::quiet_NaN();
  double max = std::numeric_limits<double>::quiet_NaN();
  int steps = 0;
};
ActionDeviation action_deviation(const RecordedEpisode& recorded,
                                 const CandidateEpisode& candidate);

/// Why the recorded and the candidate's alerts of `method` in one episode cannot be
/// compared, or "" when they can. They can when both sides had a threshold made for their
/// own settings: the recording's (the service matched it to the recorded model, K and
/// sigma) and the candidate's from a flag, a calibration entry for the candidate's
/// (model, K, sigma, alpha, T_w), the running service, or the recorded one when the
/// candidate runs the recorded model, K and sigma. A threshold calibrated at K = 5,
/// sigma = 0.25 says nothing about U_t at K = 2, sigma = 0.1, so "gained" and "lost"
/// against it would mean nothing.
std::string alerts_not_comparable(const RecordedEpisode& recorded,
                                  const CandidateEpisode& candidate, int method = kPerturbation);

/// The method whose alerts are compared for one episode, by the service's rule: the
/// requested alert method; for "fused", perturbation instead when the fused alerts are
/// not comparable (a side without a fused detector, e.g. recorded with a version 1
/// calibration).
int compared_alert_method(const RecordedEpisode& recorded, const CandidateEpisode& candidate,
                          const std::string& alert_method);

struct EpisodeComparison {
  const RecordedEpisode* recorded = nullptr;
  CandidateEpisode candidate;
  BaselineScores baseline;
  ActionDeviation deviation;
};

/// What names the two sides in the report ("baseline" / "candidate" objects).
struct Side {
  std::string label;
  std::string model_id;
  std::string head;
  int K = 0;
  double sigma = 0;
};

/// The build a replay ran on, to tell an exact reproduction from a near one.
struct BuildInfo {
  std::string isa, cpu;  // model::build_isa(), model::cpu_model()
  int threads = 0;       // model threads
};

struct ReportHeader {
  std::string database;  // file name shown on the page
  nlohmann::json filter = nlohmann::json::object();
  std::string mode;  // "open-loop" | "offline" | "resim"
  Side baseline, candidate;
  BuildInfo replay_build;  // offline and re-simulation: this process's; open loop: empty
  std::string alert_method = "fused";  // whose alerts are compared (compared_alert_method)
};

/// Largest relative difference of an episode score (Eq. 7) that still counts as the
/// same result when a recording is re-scored on another instruction set with the same
/// model and settings. Float32 kernels that round differently (another SIMD width, FMA
/// or not) move the chunks by ~1e-7 relative; the chunk variance of Eq. 5 is a small
/// difference of such numbers, so a small score moves more. Measured on 252 demo
/// episodes recorded at avx512f+fma and re-scored: x86-64-v3 median 2e-7, largest 1.2e-4
/// (a score of 1.1e-3); x86-64-v2 (no FMA) largest 2.2e-4, so 1e-3 leaves a margin of
/// 4.6 or more (docs/reproducibility.md). On the same instruction set and thread count
/// the scores must be equal, with no tolerance.
constexpr double kCrossIsaScoreTolerance = 1e-3;

/// The instruction-set part of a build_isa string ("native avx512f+fma" -> "avx512f+fma").
std::string simd_of(const std::string& build_isa);

/// The report as replay_reports.report (docs/api.md) plus per-episode deviations,
/// every detector's scores and alerts, alert changes (of the compared alert method),
/// (re-simulation) outcomes and, offline, a
/// "reproduction" object: the recorded and replaying builds, whether they are the same,
/// the largest score difference and the verdict ("exact", "within tolerance",
/// "beyond tolerance"; "not comparable" when model or settings differ).
nlohmann::json report_json(const ReportHeader& header,
                           const std::vector<EpisodeComparison>& episodes);
/// A text table of `report_json(...)` for stdout: one row per episode and a summary.
std::string report_table(const nlohmann::json& report);

/// Inserts the report into the database's replay_reports table (the only write a
/// replay makes; a read-write connection opened for it and closed again).
storage::Status store_report(const std::string& db_path, const std::string& report_id,
                             const nlohmann::json& config, const nlohmann::json& report);

}  // namespace qualm::replay
