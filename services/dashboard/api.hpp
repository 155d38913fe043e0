// The dashboard's JSON API as plain functions over an EpisodeReader: query parameters in,
// JSON out, no HTTP. server.cpp routes requests here; docs/api.md documents each one.
// Every value from a request is validated here (400 with a message) and reaches SQL
// only as a bound parameter.
//
// Thread-safety: functions are reentrant; each call uses the reader it is given, which
// must not be shared between threads (see ReaderPool).
#pragma once

#include "services/dashboard/live.hpp"
#include "storage/query.hpp"

#include <nlohmann/json.hpp>

#include <map>
#include <memory>
#include <mutex>
#include <stdexcept>
#include <string>
#include <vector>

namespace qualm::dashboard {

/// Query parameters, as the HTTP layer decoded them (same type as httplib::Params).
using Params = std::multimap<std::string, std::string>;

/// An error the client caused (400, 404) or that it can retry (503).
struct ApiError : std::runtime_error {
  ApiError(int status, const std::string& message) : std::runtime_error(message), status(status) {}
  int status;
};

/// Longest accepted parameter value, and most parameters in one request.
inline constexpr std::size_t kMaxParamLength = 256;
inline constexpr std::size_t kMaxParams = 32;

/// Read-only readers, one per concurrent request, opened on demand and reused.
class ReaderPool {
 public:
  explicit ReaderPool(std::string path) : path_(std::move(path)) {}
  /// A reader for this thread's request; returns itself to the pool when released.
  /// Throws ApiError(503) if the database cannot be opened (e.g. not written yet).
  std::shared_ptr<storage::EpisodeReader> acquire();
  const std::string& path() const { return path_; }

 private:
  std::string path_;
  std::mutex mutex_;
  std::vector<std::unique_ptr<storage::EpisodeReader>> idle_;
};

/// GET /api/episodes
nlohmann::json list_episodes(storage::EpisodeReader& db, const Params& params);
/// GET /api/episodes/{id}
nlohmann::json episode_detail(storage::EpisodeReader& db, const std::string& id);
/// GET /api/episodes/{id}/frames/{step}/{camera}: the PNG bytes.
std::vector<std::uint8_t> episode_frame(storage::EpisodeReader& db, const std::string& id,
                                        const std::string& step, const std::string& camera);
/// GET /api/alerts
nlohmann::json list_alerts(storage::EpisodeReader& db, const Params& params);
/// GET /api/robots: the database's robots merged with what DDS said about them; `counts`
/// over the episodes started in [since, until] when given.
nlohmann::json list_robots(storage::EpisodeReader* db,
                           const std::map<std::string, nlohmann::json>& live, const Params& params);
/// GET /api/episodes.csv: the episodes list_episodes filters, every row, as RFC 4180 CSV
/// (CRLF line ends, fields quoted by base::csv_field, times by base::format_time). Throws
/// ApiError(400) past kMaxCsvRows rows.
std::string episodes_csv(storage::EpisodeReader& db, const Params& params);
inline constexpr std::int64_t kMaxCsvRows = 100'000;
/// GET /api/thresholds: the alert thresholds recorded with the latest episodes.
nlohmann::json thresholds(storage::EpisodeReader& db);
/// GET /api/facets: distinct values for the episode filters.
nlohmann::json facets(storage::EpisodeReader& db);
/// GET /api/stats (part of /api/status)
nlohmann::json database_stats(storage::EpisodeReader& db);
/// GET /api/eval-runs and /api/eval-runs/{id}
nlohmann::json list_eval_runs(storage::EpisodeReader& db, const Params& params);
nlohmann::json eval_run(storage::EpisodeReader& db, const std::string& id);
/// GET /api/replay-reports and /api/replay-reports/{id}
nlohmann::json list_replay_reports(storage::EpisodeReader& db, const Params& params);
nlohmann::json replay_report(storage::EpisodeReader& db, const std::string& id);

/// Throws ApiError(400) if `params` has a name outside `known`, too many parameters, or
/// an over-long value.
void check_params(const Params& params, const std::vector<std::string>& known);
/// Throws ApiError(400) unless `id` is a plausible id (1..200 printable characters).
void check_id(const std::string& id, const char* what);

}  // namespace qualm::dashboard
