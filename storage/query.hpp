// Read-only access to an episode database, for `qualm query`, replay and the dashboard.
// Every filter value is bound as an SQL parameter, never pasted into SQL text; sort
// columns come from a fixed list. The connection is opened read-only, so nothing here
// can change the database (`sql()` included).
//
// Thread-safety: one EpisodeReader per thread (each owns its connection).
#pragma once

#include "storage/database.hpp"
#include "storage/status.hpp"

#include <nlohmann/json.hpp>

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

namespace qualm::storage {

struct EpisodeFilter {
  std::optional<std::string> robot, suite, shift, model, outcome;
  std::optional<int> task;
  std::string score_method = "perturbation";  // which score min/max_score apply to (uq::kMethods)
  std::optional<double> min_score, max_score;
  std::optional<bool> alerted;
  std::optional<std::uint64_t> since_ns, until_ns;  // on started_ns
  std::string sort = "started_ns";                  // one of sortable_columns()
  bool descending = true;
  int limit = 100;  // 1..10000
  int offset = 0;
};

/// The columns episodes may be sorted by.
const std::vector<std::string>& sortable_columns();

struct EpisodeRow {
  std::string episode_id, robot_id, suite, shift, instruction, model_id, outcome, reason;
  int task = 0, max_steps = 0, length = 0, queries = 0, missing_queries = 0;
  int missing_chunks = 0, missing_observations = 0;  // steps without their stream samples
  std::uint64_t seed = 0, started_ns = 0, ended_ns = 0;
  double score_perturbation = 0, score_sampling = 0, early_perturbation = 0, early_sampling = 0;
  // NaN where the episode has no valid score of that detector (NULL: e.g. recorded before
  // it existed, or fused without a calibration reference).
  double score_consistency = 0, early_consistency = 0, score_fused = 0, early_fused = 0;
  bool alerted = false;
  int first_alert_step = -1;
};

struct StepRow {
  int step = 0, query = 0;
  std::uint64_t stamp_ns = 0;
  double u_perturbation = 0, window_perturbation = 0, max_perturbation = 0;
  double threshold_perturbation = 0;  // NaN when uncalibrated
  bool alert_perturbation = false, sampling_valid = false;
  double u_sampling = 0, window_sampling = 0, max_sampling = 0, threshold_sampling = 0;
  bool alert_sampling = false;
  // Consistency and fused: valid false where the service did not score them (a gap in
  // steps, no fused reference, a row recorded before schema 4); their values are NaN then.
  bool consistency_valid = false;
  double u_consistency = 0, window_consistency = 0, max_consistency = 0;
  double threshold_consistency = 0;
  bool alert_consistency = false, fused_valid = false;
  double u_fused = 0, window_fused = 0, max_fused = 0, threshold_fused = 0;
  bool alert_fused = false;
  std::vector<float> nominal;  // the executed chunk [H,d], if stored
  int horizon = 0, action_dim = 0;
  double inference_ms = 0;
};

struct AlertRow {
  std::string episode_id, robot_id, method;
  int step = 0;
  double score = 0, threshold = 0, alpha = 0;
  std::uint64_t stamp_ns = 0;
};

/// Which alerts `alerts()` returns, newest first; every value bound as a parameter.
struct AlertFilter {
  std::optional<std::string> robot, method, episode;
  std::optional<std::uint64_t> since_ns, until_ns;  // on the alert's stamp_ns
  int limit = 100;                                  // 1..10000
  int offset = 0;
};

struct EpisodeDetail {
  EpisodeRow episode;
  std::vector<StepRow> steps;
  std::vector<AlertRow> alerts;
  std::vector<int> frame_steps;      // steps with stored frames
  std::vector<std::string> cameras;  // cameras with stored frames
};

struct DatabaseStats {
  std::int64_t robots = 0, episodes = 0, running = 0, successes = 0, failures = 0, aborted = 0;
  std::int64_t steps = 0, chunks = 0, frames = 0, alerts = 0;
  std::int64_t file_bytes = 0;  // database + WAL
  double bytes_per_episode = 0;
  std::int64_t frame_bytes = 0;                           // PNG payload
  std::uint64_t first_started_ns = 0, last_ended_ns = 0;  // 0: no episode (yet)
  std::vector<std::pair<std::string, std::int64_t>> episodes_by_robot;
  std::vector<std::pair<std::string, std::int64_t>> counters;  // ingest_counters
};

/// Column names and rows (JSON values) of an arbitrary read-only query.
struct Table {
  std::vector<std::string> columns;
  nlohmann::json rows = nlohmann::json::array();  // array of arrays
};

class EpisodeReader {
 public:
  static Result<std::unique_ptr<EpisodeReader>> open(const std::string& path);

  Result<std::vector<EpisodeRow>> episodes(const EpisodeFilter& filter);
  Result<std::int64_t> count_episodes(const EpisodeFilter& filter);
  /// One episode with its steps and alerts; an error Status if the id is unknown.
  Result<EpisodeDetail> episode(const std::string& episode_id);
  Result<std::vector<AlertRow>> alerts(const AlertFilter& filter);
  Result<std::vector<AlertRow>> alerts(int limit = 100, int offset = 0,
                                       std::optional<std::uint64_t> since_ns = std::nullopt);
  Result<DatabaseStats> stats();
  /// A stored frame's PNG bytes; an error Status if there is none.
  Result<std::vector<std::uint8_t>> frame(const std::string& episode_id, int step,
                                          const std::string& camera);
  /// Any single SELECT (or other read-only statement), on the read-only connection.
  Result<Table> sql(const std::string& text, int max_rows = 100000);

  Database& database() { return *db_; }

 private:
  explicit EpisodeReader(std::unique_ptr<Database> db) : db_(std::move(db)) {}
  std::unique_ptr<Database> db_;
};

/// True when `id` has the form the episode rows use (validation before lookups in tools).
bool is_known_outcome(const std::string& outcome);

/// JSON forms, shared by `qualm query --format json` and the dashboard API.
nlohmann::json to_json(const EpisodeRow& row);
nlohmann::json to_json(const AlertRow& row);
nlohmann::json to_json(const EpisodeDetail& detail);
nlohmann::json to_json(const DatabaseStats& stats);

}  // namespace qualm::storage
