#include "services/dashboard/api.hpp"

#include "base/table.hpp"
#include "base/time.hpp"

#include "sim/scene.hpp"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstdio>
#include <ctime>
#include <filesystem>

namespace qualm::dashboard {
namespace {

using nlohmann::json;
using storage::EpisodeReader;

json number_or_null(double v) { return std::isfinite(v) ? json(v) : json(); }

// The four detectors, in the order the pages list them.
const std::vector<std::string>& methods() {
  static const std::vector<std::string> list = {"perturbation", "sampling", "consistency", "fused"};
  return list;
}

void check_method(const std::string& name, const std::string& value) {
  if (std::find(methods().begin(), methods().end(), value) == methods().end()) {
    throw ApiError(400, "parameter '" + name +
                            "' must be perturbation, sampling, consistency or fused, not '" +
                            value + "'");
  }
}

// A parameter's value; nullopt when absent or empty (a form's blank field means "any").
std::optional<std::string> get(const Params& params, const std::string& name) {
  const auto n = params.count(name);
  if (n == 0) return std::nullopt;
  if (n > 1) throw ApiError(400, "parameter '" + name + "' is given more than once");
  const std::string& v = params.find(name)->second;
  if (v.empty()) return std::nullopt;
  return v;
}

template <typename Int>
Int parse_int(const std::string& name, const std::string& text, Int lo, Int hi) {
  Int value{};
  const auto [end, ec] = std::from_chars(text.data(), text.data() + text.size(), value);
  if (ec != std::errc() || end != text.data() + text.size() || value < lo || value > hi) {
    throw ApiError(400, "parameter '" + name + "' must be an integer in " + std::to_string(lo) +
                            ".." + std::to_string(hi) + ", not '" + text + "'");
  }
  return value;
}

double parse_double(const std::string& name, const std::string& text) {
  double value = 0;
  const auto [end, ec] = std::from_chars(text.data(), text.data() + text.size(), value);
  if (ec != std::errc() || end != text.data() + text.size() || !std::isfinite(value)) {
    throw ApiError(400, "parameter '" + name + "' must be a finite number, not '" + text + "'");
  }
  return value;
}

bool parse_bool(const std::string& name, const std::string& text) {
  if (text == "true" || text == "1" || text == "yes") return true;
  if (text == "false" || text == "0" || text == "no") return false;
  throw ApiError(400, "parameter '" + name + "' must be true or false, not '" + text + "'");
}

// Rounds float32 actions for JSON: 1e-5 is far below anything a plot shows, and
// float-to-double conversion would otherwise print 17 digits per value.
json rounded(const json& values) {
  json out = json::array();
  for (const auto& v : values) {
    out.push_back(v.is_number() ? json(std::round(v.get<double>() * 1e5) / 1e5) : v);
  }
  return out;
}

std::string url_encode(const std::string& s) {
  static const char* hex = "0123456789ABCDEF";
  std::string out;
  for (unsigned char c : s) {
    if (std::isalnum(c) || c == '-' || c == '_' || c == '.' || c == '~') {
      out += char(c);
    } else {
      out += '%';
      out += hex[c >> 4];
      out += hex[c & 15];
    }
  }
  return out;
}

json parse_json_column(const storage::Statement& st, int column) {
  if (st.is_null(column)) return json();
  json j = json::parse(st.text(column), nullptr, /*allow_exceptions=*/false);
  return j.is_discarded() ? json() : j;
}

bool exists(EpisodeReader& db, const char* sql, const std::string& id) {
  auto st = db.database().prepare(sql);
  st.bind(1, id);
  return st.step();
}

void check_camera(const std::string& camera) {
  const bool ok = !camera.empty() && camera.size() <= 32 &&
                  std::all_of(camera.begin(), camera.end(), [](unsigned char c) {
                    return std::isalnum(c) || c == '_' || c == '-';
                  });
  if (!ok) throw ApiError(400, "camera must be 1..32 letters, digits, '_' or '-'");
}

// `since` and `until` (ns since the epoch, inclusive); `until` before `since` is refused.
std::pair<std::optional<std::uint64_t>, std::optional<std::uint64_t>> time_range(
    const Params& params) {
  constexpr std::uint64_t kMaxNs = std::uint64_t(INT64_MAX);
  std::optional<std::uint64_t> since, until;
  if (auto v = get(params, "since")) since = parse_int<std::uint64_t>("since", *v, 0, kMaxNs);
  if (auto v = get(params, "until")) until = parse_int<std::uint64_t>("until", *v, 0, kMaxNs);
  if (since && until && *since > *until) {
    throw ApiError(400, "'since' (" + std::to_string(*since) + ") is after 'until' (" +
                            std::to_string(*until) + ")");
  }
  return {since, until};
}

// The filters list_episodes and episodes_csv share.
storage::EpisodeFilter episode_filter(const Params& params) {
  storage::EpisodeFilter f;
  f.robot = get(params, "robot");
  f.suite = get(params, "suite");
  f.shift = get(params, "shift");
  f.model = get(params, "model");
  f.outcome = get(params, "outcome");
  if (f.outcome && !storage::is_known_outcome(*f.outcome)) {
    throw ApiError(400, "parameter 'outcome' must be running, success, failure or aborted, not '" +
                            *f.outcome + "'");
  }
  if (auto v = get(params, "task")) f.task = parse_int<int>("task", *v, 0, 1'000'000);
  if (auto v = get(params, "score_method")) {
    check_method("score_method", *v);
    f.score_method = *v;
  }
  if (auto v = get(params, "min_score")) f.min_score = parse_double("min_score", *v);
  if (auto v = get(params, "max_score")) f.max_score = parse_double("max_score", *v);
  if (f.min_score && f.max_score && *f.min_score > *f.max_score) {
    throw ApiError(400, "min_score is greater than max_score");
  }
  if (auto v = get(params, "alerted")) f.alerted = parse_bool("alerted", *v);
  std::tie(f.since_ns, f.until_ns) = time_range(params);
  if (auto v = get(params, "sort")) {
    const auto& columns = storage::sortable_columns();
    if (std::find(columns.begin(), columns.end(), *v) == columns.end()) {
      std::string list;
      for (const auto& c : columns) list += (list.empty() ? "" : ", ") + c;
      throw ApiError(400, "cannot sort by '" + *v + "' (sortable: " + list + ")");
    }
    f.sort = *v;
  }
  if (auto v = get(params, "order")) {
    if (*v != "asc" && *v != "desc") {
      throw ApiError(400, "parameter 'order' must be asc or desc, not '" + *v + "'");
    }
    f.descending = *v == "desc";
  }
  return f;
}

// Each alerted episode's alerts, first first: [{method, step, score, threshold, alpha,
// stamp_ns}], for the rows of a page (one query per alerted row, on the primary key).
json alerts_of(EpisodeReader& db, const std::string& episode_id,
               const std::optional<std::string>& method = std::nullopt) {
  auto st = db.database().prepare(
      "SELECT method, step, score, threshold, alpha, stamp_ns FROM alerts WHERE episode_id = ?1 "
      "AND (?2 IS NULL OR method = ?2) ORDER BY stamp_ns, method");
  st.bind(1, episode_id);
  method ? void(st.bind(2, *method)) : void(st.bind_null(2));
  json out = json::array();
  while (st.step()) {
    out.push_back({{"method", st.text(0)},
                   {"step", st.int64(1)},
                   {"score", number_or_null(st.real(2))},
                   {"threshold", number_or_null(st.real(3))},
                   {"alpha", number_or_null(st.real(4))},
                   {"stamp_ns", st.int64(5)}});
  }
  return out;
}

// Task names per base suite from the simulator's scene files ({} if they are missing),
// read once.
const json& task_names() {
  static const json names = [] {
    json out = json::object();
    try {
      const sim::SceneLibrary lib(sim::default_scene_directory());
      for (const auto& suite : lib.suites()) {
        json list = json::array();
        for (int t = 0; t < lib.num_tasks(suite); ++t)
          list.push_back(lib.scene(suite, t).task_name);
        out[suite] = std::move(list);
      }
    } catch (const std::exception&) {
      // No scenes here: the pages show task indices.
    }
    return out;
  }();
  return names;
}

// "goal-env", 2 -> "put_bowl_on_plate" (or "" when the scenes do not say).
std::string task_name(const std::string& suite, int task) {
  const auto it = task_names().find(suite.substr(0, suite.find('-')));
  if (it == task_names().end() || task < 0 || task >= int(it->size())) return "";
  return (*it)[std::size_t(task)].get<std::string>();
}

std::pair<int, int> paging(const Params& params, int default_limit, int max_limit) {
  const auto limit = get(params, "limit");
  const auto offset = get(params, "offset");
  return {limit ? parse_int<int>("limit", *limit, 1, max_limit) : default_limit,
          offset ? parse_int<int>("offset", *offset, 0, 10'000'000) : 0};
}

}  // namespace

std::shared_ptr<EpisodeReader> ReaderPool::acquire() {
  std::unique_ptr<EpisodeReader> reader;
  {
    std::lock_guard lock(mutex_);
    // A reader opened immutable (the writer had closed the database, see
    // Database::open) would not see the writer that has since started: drop them all.
    const auto immutable = [](const auto& r) { return r->database().immutable(); };
    if (std::any_of(idle_.begin(), idle_.end(), immutable) &&
        std::filesystem::exists(path_ + "-wal")) {
      std::erase_if(idle_, immutable);
    }
    if (!idle_.empty()) {
      reader = std::move(idle_.back());
      idle_.pop_back();
    }
  }
  if (!reader) {
    auto opened = EpisodeReader::open(path_);
    if (!opened.ok()) throw ApiError(503, "database unavailable: " + opened.status().message());
    reader = std::move(opened).value();
  }
  return std::shared_ptr<EpisodeReader>(reader.release(), [this](EpisodeReader* r) {
    std::lock_guard lock(mutex_);
    idle_.emplace_back(r);
  });
}

void check_params(const Params& params, const std::vector<std::string>& known) {
  if (params.size() > kMaxParams) {
    throw ApiError(400, "too many parameters (at most " + std::to_string(kMaxParams) + ")");
  }
  for (const auto& [name, value] : params) {
    if (std::find(known.begin(), known.end(), name) == known.end()) {
      std::string list;
      for (const auto& k : known) list += (list.empty() ? "" : ", ") + k;
      throw ApiError(
          400, "unknown parameter '" + name.substr(0, 64) + "'" +
                   (known.empty() ? " (this endpoint takes none)" : " (known: " + list + ")"));
    }
    if (value.size() > kMaxParamLength) {
      throw ApiError(400, "parameter '" + name + "' is longer than " +
                              std::to_string(kMaxParamLength) + " characters");
    }
  }
}

void check_id(const std::string& id, const char* what) {
  const bool ok = !id.empty() && id.size() <= 200 &&
                  std::all_of(id.begin(), id.end(), [](unsigned char c) { return c >= 0x20; });
  if (!ok) throw ApiError(400, std::string(what) + " must be 1..200 printable characters");
}

json list_episodes(EpisodeReader& db, const Params& params) {
  check_params(params,
               {"robot", "suite", "shift", "task", "outcome", "model", "score_method", "min_score",
                "max_score", "alerted", "since", "until", "sort", "order", "limit", "offset"});
  storage::EpisodeFilter f = episode_filter(params);
  std::tie(f.limit, f.offset) = paging(params, 50, 500);

  auto total = db.count_episodes(f);
  if (!total.ok()) throw ApiError(500, total.status().message());
  auto rows = db.episodes(f);
  if (!rows.ok()) throw ApiError(500, rows.status().message());
  json episodes = json::array();
  for (const auto& r : rows.value()) {
    json e = storage::to_json(r);
    e.erase("seed");
    e["alerts"] = r.alerted ? alerts_of(db, r.episode_id) : json::array();
    e["task_name"] = task_name(r.suite, r.task);
    episodes.push_back(std::move(e));
  }
  return {{"total", total.value()},
          {"limit", f.limit},
          {"offset", f.offset},
          {"sort", f.sort},
          {"order", f.descending ? "desc" : "asc"},
          {"episodes", std::move(episodes)}};
}

json episode_detail(EpisodeReader& db, const std::string& id) {
  check_id(id, "episode id");
  if (!exists(db, "SELECT 1 FROM episodes WHERE episode_id = ?1", id)) {
    throw ApiError(404, "no episode '" + id + "'");
  }
  auto detail = db.episode(id);
  if (!detail.ok()) throw ApiError(500, detail.status().message());
  json j = storage::to_json(detail.value());
  for (auto& step : j["steps"]) step["nominal"] = rounded(step["nominal"]);
  j["episode"]["task_name"] = task_name(detail.value().episode.suite, detail.value().episode.task);
  j["frames"] = {{"cameras", j["cameras"]},
                 {"steps", j["frame_steps"]},
                 {"url", "/api/episodes/" + url_encode(id) + "/frames/{step}/{camera}"}};
  j.erase("cameras");
  j.erase("frame_steps");
  // The model's chunk geometry, from the models table (null if unknown).
  auto st = db.database().prepare(
      "SELECT head, horizon, action_dim, samples, sigma FROM models WHERE model_id = ?1");
  st.bind(1, detail.value().episode.model_id);
  j["model"] = st.step() ? json{{"model_id", detail.value().episode.model_id},
                                {"head", st.text(0)},
                                {"horizon", st.int64(1)},
                                {"action_dim", st.int64(2)},
                                {"samples", st.int64(3)},
                                {"sigma", number_or_null(st.real(4))}}
                         : json();
  return j;
}

std::vector<std::uint8_t> episode_frame(EpisodeReader& db, const std::string& id,
                                        const std::string& step_text, const std::string& camera) {
  check_id(id, "episode id");
  const int step = parse_int<int>("step", step_text, 0, 100'000'000);
  std::string cam = camera;
  if (cam.size() > 4 && cam.ends_with(".png")) cam.resize(cam.size() - 4);
  check_camera(cam);
  auto png = db.frame(id, step, cam);
  if (!png.ok()) throw ApiError(404, png.status().message());
  return std::move(png).value();
}

json list_alerts(EpisodeReader& db, const Params& params) {
  check_params(params, {"robot", "method", "since", "until", "limit", "offset"});
  const auto robot = get(params, "robot");
  const auto method = get(params, "method");
  if (method) check_method("method", *method);
  // Not a structured binding: clang before 16 cannot capture one in the lambdas below.
  std::optional<std::uint64_t> since, until;
  std::tie(since, until) = time_range(params);
  const auto [limit, offset] = paging(params, 100, 500);
  // One row per alerted episode (both methods may alert in one episode), placed at its
  // first alert inside the range.
  const std::string where =
      " WHERE a.stamp_ns >= ?1 AND a.stamp_ns <= ?2 AND (?3 IS NULL OR a.robot_id = ?3) AND "
      "(?4 IS NULL OR a.method = ?4)";
  auto bind = [&](storage::Statement& st) {
    st.bind(1, std::int64_t(since.value_or(0)));
    st.bind(2, std::int64_t(until.value_or(std::uint64_t(INT64_MAX))));
    robot ? void(st.bind(3, *robot)) : void(st.bind_null(3));
    method ? void(st.bind(4, *method)) : void(st.bind_null(4));
  };
  auto count = db.database().prepare("SELECT count(DISTINCT a.episode_id) FROM alerts a" + where);
  bind(count);
  const std::int64_t total = count.step() ? count.int64(0) : 0;
  auto st = db.database().prepare(
      "SELECT a.episode_id, min(a.stamp_ns) AS first, max(a.robot_id), e.suite, e.shift, e.task, "
      "e.outcome, e.max_steps, e.length, e.instruction FROM alerts a LEFT JOIN episodes e ON "
      "e.episode_id = a.episode_id" +
      where + " GROUP BY a.episode_id ORDER BY first DESC, a.episode_id LIMIT ?5 OFFSET ?6");
  bind(st);
  st.bind(5, limit).bind(6, offset);
  json alerts = json::array();
  while (st.step()) {
    json row = {{"episode_id", st.text(0)}, {"robot_id", st.text(2)}, {"suite", st.text(3)},
                {"shift", st.text(4)},      {"task", st.int64(5)},    {"outcome", st.text(6)},
                {"max_steps", st.int64(7)}, {"length", st.int64(8)},  {"instruction", st.text(9)}};
    json methods = alerts_of(db, st.text(0), method);
    if (!methods.empty()) {
      // The first alert's fields at the top level, as a single FailureAlert has them.
      for (const char* key : {"method", "step", "score", "threshold", "alpha", "stamp_ns"}) {
        row[key] = methods[0][key];
      }
    }
    row["methods"] = std::move(methods);
    alerts.push_back(std::move(row));
  }
  return {{"total", total}, {"limit", limit}, {"offset", offset}, {"alerts", std::move(alerts)}};
}

json list_robots(EpisodeReader* db, const std::map<std::string, json>& live, const Params& params) {
  check_params(params, {"since", "until"});
  // Not a structured binding: clang before 16 cannot capture one in the lambdas below.
  std::optional<std::uint64_t> since, until;
  std::tie(since, until) = time_range(params);
  std::map<std::string, json> robots;
  if (db) {
    auto& d = db->database();
    auto st = d.prepare("SELECT robot_id, first_seen_ns, last_seen_ns FROM robots");
    while (st.step()) {
      robots[st.text(0)] = {
          {"robot_id", st.text(0)}, {"first_seen_ns", st.int64(1)}, {"last_seen_ns", st.int64(2)}};
    }
    auto counts = d.prepare(
        "SELECT robot_id, count(*), sum(outcome = 'success'), sum(outcome = 'failure'), "
        "sum(outcome = 'aborted'), sum(outcome = 'running'), sum(alerted) FROM episodes "
        "WHERE started_ns >= ?1 AND started_ns <= ?2 GROUP BY robot_id");
    counts.bind(1, std::int64_t(since.value_or(0)));
    counts.bind(2, std::int64_t(until.value_or(std::uint64_t(INT64_MAX))));
    for (auto& [id, r] : robots) {
      r["counts"] = {{"episodes", 0}, {"success", 0}, {"failure", 0},
                     {"aborted", 0},  {"running", 0}, {"alerted", 0}};
    }
    while (counts.step()) {
      json& r = robots[counts.text(0)];
      r["robot_id"] = counts.text(0);
      r["counts"] = {{"episodes", counts.int64(1)}, {"success", counts.int64(2)},
                     {"failure", counts.int64(3)},  {"aborted", counts.int64(4)},
                     {"running", counts.int64(5)},  {"alerted", counts.int64(6)}};
    }
    auto recent = d.prepare(
        "SELECT episode_id, suite, shift, task, outcome, score_perturbation, alerted, started_ns, "
        "length, max_steps, instruction, model_id, score_consistency, score_fused FROM episodes "
        "WHERE robot_id = ?1 ORDER BY started_ns DESC, episode_id DESC LIMIT 12");
    // [step, U_pert, U_samp, delta_pert, delta_samp, U_cons, U_fused, delta_cons,
    // delta_fused]: the first five as before schema 4, the newer methods after them.
    auto curve = d.prepare(
        "SELECT step, window_perturbation, window_sampling, threshold_perturbation, "
        "threshold_sampling, CASE WHEN consistency_valid THEN window_consistency END, "
        "CASE WHEN fused_valid THEN window_fused END, "
        "CASE WHEN consistency_valid THEN threshold_consistency END, "
        "CASE WHEN fused_valid THEN threshold_fused END FROM steps WHERE episode_id = ?1 "
        "ORDER BY step");
    for (auto& [id, r] : robots) {
      recent.reset();
      recent.bind(1, id);
      json list = json::array();
      while (recent.step()) {
        list.push_back({{"episode_id", recent.text(0)},
                        {"suite", recent.text(1)},
                        {"shift", recent.text(2)},
                        {"task", recent.int64(3)},
                        {"outcome", recent.text(4)},
                        {"score_perturbation", number_or_null(recent.real(5))},
                        {"alerted", recent.int64(6) != 0},
                        {"started_ns", recent.int64(7)},
                        {"length", recent.int64(8)},
                        {"max_steps", recent.int64(9)},
                        {"instruction", recent.text(10)},
                        {"model_id", recent.text(11)},
                        {"score_consistency", number_or_null(recent.real(12))},
                        {"score_fused", number_or_null(recent.real(13))}});
      }
      r["recent"] = list;
      if (!list.empty()) {
        curve.reset();
        curve.bind(1, list[0]["episode_id"].get<std::string>());
        json history = json::array();
        while (curve.step()) {
          json point = json::array({curve.int64(0)});
          for (int c = 1; c <= 8; ++c) point.push_back(number_or_null(curve.real(c)));
          history.push_back(std::move(point));
        }
        r["latest_history"] = std::move(history);
      }
    }
  }
  for (const auto& [id, l] : live) {
    json& r = robots[id];
    r["robot_id"] = id;
    r["live"] = l;
  }
  json out = json::array();
  for (auto& [id, r] : robots) {
    for (const char* key : {"counts", "live", "latest_history"}) {
      if (!r.contains(key)) r[key] = nullptr;
    }
    if (!r.contains("recent")) r["recent"] = json::array();
    out.push_back(std::move(r));
  }
  json window = {{"since_ns", since ? json(*since) : json()},
                 {"until_ns", until ? json(*until) : json()}};
  return {{"robots", std::move(out)}, {"window", std::move(window)}};
}

json facets(EpisodeReader& db) {
  auto column = [&](const char* sql) {
    json values = json::array();
    auto st = db.database().prepare(sql);
    while (st.step()) {
      if (st.column_type(0) == 1) {
        values.push_back(st.int64(0));
      } else {
        values.push_back(st.text(0));
      }
    }
    return values;
  };
  return {{"robots", column("SELECT DISTINCT robot_id FROM episodes ORDER BY 1")},
          {"suites", column("SELECT DISTINCT suite FROM episodes ORDER BY 1")},
          {"shifts", column("SELECT DISTINCT shift FROM episodes ORDER BY 1")},
          {"tasks", column("SELECT DISTINCT task FROM episodes WHERE task IS NOT NULL ORDER BY 1")},
          {"models", column("SELECT DISTINCT model_id FROM episodes WHERE model_id IS NOT NULL "
                            "ORDER BY 1")},
          {"outcomes", {"running", "success", "failure", "aborted"}},
          {"task_names", task_names()},
          {"sortable", storage::sortable_columns()}};
}

json database_stats(EpisodeReader& db) {
  auto stats = db.stats();
  if (!stats.ok()) throw ApiError(500, stats.status().message());
  return storage::to_json(stats.value());
}

json list_eval_runs(EpisodeReader& db, const Params& params) {
  check_params(params, {"limit", "offset"});
  const auto [limit, offset] = paging(params, 100, 500);
  auto st = db.database().prepare(
      "SELECT r.run_id, r.created_ns, r.command, r.config, "
      "(SELECT count(DISTINCT episode_id) FROM eval_episodes e WHERE e.run_id = r.run_id) "
      "FROM eval_runs r ORDER BY r.created_ns DESC, r.run_id LIMIT ?1 OFFSET ?2");
  st.bind(1, limit).bind(2, offset);
  json runs = json::array();
  while (st.step()) {
    runs.push_back({{"run_id", st.text(0)},
                    {"created_ns", st.int64(1)},
                    {"command", st.text(2)},
                    {"config", parse_json_column(st, 3)},
                    {"episodes", st.int64(4)}});
  }
  return {{"runs", std::move(runs)}};
}

json eval_run(EpisodeReader& db, const std::string& id) {
  check_id(id, "run id");
  auto st = db.database().prepare(
      "SELECT run_id, created_ns, command, config, results FROM eval_runs WHERE run_id = ?1");
  st.bind(1, id);
  if (!st.step()) throw ApiError(404, "no eval run '" + id + "'");
  json run = {{"run_id", st.text(0)},
              {"created_ns", st.int64(1)},
              {"command", st.text(2)},
              {"config", parse_json_column(st, 3)},
              {"results", parse_json_column(st, 4)}};
  if (run["results"].is_null() && !st.is_null(4)) {
    run["results_error"] = "the results column is not valid JSON";
  }
  auto n = db.database().prepare(
      "SELECT count(DISTINCT episode_id) FROM eval_episodes WHERE run_id = ?1");
  n.bind(1, id);
  run["episodes"] = n.step() ? n.int64(0) : 0;
  return run;
}

json list_replay_reports(EpisodeReader& db, const Params& params) {
  check_params(params, {"limit", "offset"});
  const auto [limit, offset] = paging(params, 100, 500);
  auto st = db.database().prepare(
      "SELECT report_id, created_ns, config FROM replay_reports ORDER BY created_ns DESC, "
      "report_id LIMIT ?1 OFFSET ?2");
  st.bind(1, limit).bind(2, offset);
  json reports = json::array();
  while (st.step()) {
    reports.push_back({{"report_id", st.text(0)},
                       {"created_ns", st.int64(1)},
                       {"config", parse_json_column(st, 2)}});
  }
  return {{"reports", std::move(reports)}};
}

json replay_report(EpisodeReader& db, const std::string& id) {
  check_id(id, "report id");
  auto st = db.database().prepare(
      "SELECT report_id, created_ns, config, report FROM replay_reports WHERE report_id = ?1");
  st.bind(1, id);
  if (!st.step()) throw ApiError(404, "no replay report '" + id + "'");
  json r = {{"report_id", st.text(0)},
            {"created_ns", st.int64(1)},
            {"config", parse_json_column(st, 2)},
            {"report", parse_json_column(st, 3)}};
  if (r["report"].is_null() && !st.is_null(3))
    r["report_error"] = "the report column is not valid JSON";
  return r;
}

std::string episodes_csv(EpisodeReader& db, const Params& params) {
  check_params(params, {"robot", "suite", "shift", "task", "outcome", "model", "score_method",
                        "min_score", "max_score", "alerted", "since", "until", "sort", "order"});
  storage::EpisodeFilter f = episode_filter(params);
  auto total = db.count_episodes(f);
  if (!total.ok()) throw ApiError(500, total.status().message());
  if (total.value() > kMaxCsvRows) {
    throw ApiError(400,
                   std::to_string(total.value()) + " episodes match; a CSV export takes at most " +
                       std::to_string(kMaxCsvRows) + " (narrow the filters or the time range)");
  }
  auto number = [](double v) {
    if (!std::isfinite(v)) return std::string();
    char text[32];
    std::snprintf(text, sizeof text, "%.6g", v);
    return std::string(text);
  };
  std::string out =
      "episode_id,robot_id,started_utc,ended_utc,suite,shift,task,task_name,instruction,model_id,"
      "outcome,"
      "reason,length,max_steps,score_perturbation,score_sampling,early_perturbation,"
      "early_sampling,alerted,first_alert_step,alert_methods,score_consistency,score_fused,"
      "early_consistency,early_fused\r\n";
  f.limit = 1000;
  for (f.offset = 0;; f.offset += f.limit) {
    auto rows = db.episodes(f);
    if (!rows.ok()) throw ApiError(500, rows.status().message());
    for (const auto& r : rows.value()) {
      std::string methods;
      if (r.alerted) {
        for (const auto& a : alerts_of(db, r.episode_id)) {
          methods += (methods.empty() ? "" : " ") + a["method"].get<std::string>();
        }
      }
      std::vector<std::string> fields = {
          r.episode_id,
          r.robot_id,
          base::format_time(std::int64_t(r.started_ns)),
          base::format_time(std::int64_t(r.ended_ns)),
          r.suite,
          r.shift,
          std::to_string(r.task),
          task_name(r.suite, r.task),
          r.instruction,
          r.model_id,
          r.outcome,
          r.reason,
          std::to_string(r.length),
          std::to_string(r.max_steps),
          number(r.score_perturbation),
          number(r.score_sampling),
          number(r.early_perturbation),
          number(r.early_sampling),
          r.alerted ? "true" : "false",
          r.first_alert_step >= 0 ? std::to_string(r.first_alert_step) : "",
          methods};
      for (double v : {r.score_consistency, r.score_fused, r.early_consistency, r.early_fused})
        fields.push_back(number(v));
      for (std::size_t i = 0; i < fields.size(); ++i) {
        out += (i ? "," : "") + base::csv_field(fields[i]);
      }
      out += "\r\n";
    }
    if (int(rows.value().size()) < f.limit) break;
  }
  return out;
}

json thresholds(EpisodeReader& db) {
  // The thresholds the uncertainty services scored the latest episodes with, as the steps
  // recorded them, per model and method; alpha from the alerts they raised. Perturbation
  // is scored at every step; the other methods only where their `valid` column says so
  // (sampling_valid is 0 for a deterministic head, the newer methods' is 0 in older rows).
  auto alpha = db.database().prepare(
      "SELECT a.alpha, count(*) FROM alerts a JOIN episodes e ON e.episode_id = a.episode_id "
      "WHERE e.model_id = ?1 AND a.method = ?2 AND abs(a.threshold - ?3) <= 1e-12 + 1e-9 * "
      "abs(?3) GROUP BY 1 ORDER BY 2 DESC LIMIT 1");
  auto model = db.database().prepare("SELECT head, samples, sigma FROM models WHERE model_id = ?1");
  json rows = json::array();
  for (const std::string& method : methods()) {
    // Column names from the fixed list above, never from a request.
    const std::string valid = method == "perturbation" ? "1" : "s." + method + "_valid";
    auto st = db.database().prepare(
        "WITH recent AS (SELECT episode_id, model_id, started_ns FROM episodes "
        "ORDER BY started_ns DESC LIMIT 200) "
        "SELECT r.model_id, s.threshold_" +
        method +
        ", count(DISTINCT r.episode_id), max(r.started_ns) FROM steps s JOIN recent r "
        "ON r.episode_id = s.episode_id WHERE " +
        valid + " GROUP BY 1, 2 ORDER BY 4 DESC");
    while (st.step()) {
      const std::string model_id = st.text(0);
      json m = json::object();
      model.reset();
      model.bind(1, model_id);
      if (model.step()) {
        m = {{"head", model.text(0)},
             {"K", model.int64(1)},
             {"sigma", number_or_null(model.real(2))}};
      }
      const double delta = st.real(1);
      json a;
      if (std::isfinite(delta)) {
        alpha.reset();
        alpha.bind(1, model_id).bind(2, method).bind(3, delta);
        if (alpha.step()) a = number_or_null(alpha.real(0));
      }
      rows.push_back({{"model_id", model_id},
                      {"method", method},
                      {"delta", number_or_null(delta)},
                      {"alpha", a},
                      {"model", m},
                      {"episodes", st.int64(2)},
                      {"last_started_ns", st.int64(3)}});
    }
  }
  // Newest use first; a model's methods in the order above when used as recently.
  std::stable_sort(rows.begin(), rows.end(), [](const json& x, const json& y) {
    return x["last_started_ns"].get<std::int64_t>() > y["last_started_ns"].get<std::int64_t>();
  });
  return {{"recorded", std::move(rows)}, {"recent_episodes", 200}};
}

}  // namespace qualm::dashboard
