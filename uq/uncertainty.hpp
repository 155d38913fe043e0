// Perturbation-based epistemic uncertainty: the per-query score, its window and the
// episode score of the paper (Eq. 5-7), and a streaming monitor for one episode.
// Pure computation, no I/O; every function is deterministic and thread-compatible.
#pragma once

#include <cstdint>
#include <deque>
#include <limits>
#include <optional>
#include <span>
#include <vector>

namespace qualm::uq {

/// Shape of a set of K action chunks, stored row-major as [K, H, d].
struct ChunkShape {
  int samples = 0;     // K
  int horizon = 8;     // H
  int action_dim = 7;  // d
  std::size_t size() const { return std::size_t(samples) * horizon * action_dim; }
};

/// Eq. 5: u_t = (1 / (H d)) * sum_h sum_i Var_k[a[k, h, i]], the population variance
/// (divide by K) over the K chunks. `chunks` is F32 [K, H, d]. K = 1 gives 0.
/// Throws std::invalid_argument if chunks.size() != shape.size() or K < 1.
double chunk_disagreement(std::span<const float> chunks, const ChunkShape& shape);

/// Temporal consistency of the executed policy (Sentinel's STAC idea, no extra model
/// call): after the robot executed `shift` actions of the `previous` query's chunk, that
/// chunk's steps [shift, H) and the `current` chunk's steps [0, H - shift) plan the same
/// future steps. Returns the mean over those (H - shift) * d entries of the population
/// variance of the two values, (a - b)^2 / 4: Eq. 5 with K = 2 over the overlap, so
/// Eq. 6-7, the early cut and the conformal thresholds apply unchanged. Symmetric in
/// the two chunks; identical chunks give 0. Both chunks are F32 [H, d], row-major.
/// Throws std::invalid_argument if H or d < 1, a chunk's size is not H*d, or shift is
/// not in 1..H-1 (shift >= H leaves no overlap; the robot executes at least one action).
double overlap_disagreement(std::span<const float> previous, std::span<const float> current,
                            int shift, int horizon, int action_dim);

/// Eq. 6, streaming: the mean of the last `window` values pushed (fewer at the start
/// of an episode: the mean is over the values that exist).
class WindowedScore {
 public:
  explicit WindowedScore(int window = 5);
  /// Adds u_t and returns U_t.
  double push(double u);
  void reset();
  int window() const { return window_; }

 private:
  int window_;
  std::deque<double> last_;
};

/// Eq. 6 over a whole episode: U for every query, same semantics as WindowedScore.
std::vector<double> windowed_scores(std::span<const double> u, int window = 5);

/// Number of control steps inside the early cut: a query at control step t counts
/// toward the early score iff t < early_step_limit(max_steps, fraction). For the
/// default fraction 0.7 and max_steps 220 this is 154 (steps 0..153).
int early_step_limit(int max_steps, double fraction = 0.7);

/// Eq. 7: s = max_t U_t over all queries; -inf for an empty episode.
double episode_score(std::span<const double> windowed);

/// Eq. 7 restricted to the early cut: the max of U_t over queries whose control step
/// is < early_step_limit(max_steps, fraction); -inf when none is.
double early_episode_score(std::span<const double> windowed, std::span<const int> steps,
                           int max_steps, double fraction = 0.7);

struct MonitorConfig {
  int window = 5;     // T_w
  int max_steps = 0;  // the suite's max episode length (for the early cut)
  double early_fraction = 0.7;
  /// Alert threshold delta; no value means "score only, never alert".
  std::optional<double> threshold;
};

/// What the monitor knows after one query.
struct MonitorUpdate {
  double chunk = 0.0;                                                   // u_t
  double window = 0.0;                                                  // U_t
  double running_max = -std::numeric_limits<double>::infinity();        // max U so far
  double running_max_early = -std::numeric_limits<double>::infinity();  // within the early cut
  bool alert = false;        // U crossed delta at this query or earlier
  bool first_alert = false;  // this query is the first crossing
};

/// Consumes one policy query at a time for one episode and one method, and keeps the
/// window, the running episode scores and the alert state. An alert fires the first
/// time U_t > delta. Not thread-safe; one monitor per (robot, episode, method).
class EpisodeMonitor {
 public:
  explicit EpisodeMonitor(MonitorConfig config = {});

  /// Adds the query at control step `step` with disagreement u (Eq. 5).
  MonitorUpdate push(int step, double u);
  /// Convenience: computes Eq. 5 from F32 [K, H, d] chunks, then push(step, u).
  MonitorUpdate push(int step, std::span<const float> chunks, const ChunkShape& shape);

  const MonitorConfig& config() const { return config_; }
  const MonitorUpdate& last() const { return last_; }
  int queries() const { return queries_; }
  /// Control step of the first alert, or -1 if none fired.
  int first_alert_step() const { return first_alert_step_; }

 private:
  MonitorConfig config_;
  WindowedScore window_;
  int early_limit_;
  MonitorUpdate last_;
  int queries_ = 0;
  int first_alert_step_ = -1;
};

}  // namespace qualm::uq
