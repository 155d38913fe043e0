#include "storage/query.hpp"

#include <sqlite3.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <set>
#include <variant>

namespace qualm::storage {
namespace {

constexpr const char* kEpisodeColumns =
    "episode_id, robot_id, suite, shift, task, seed, instruction, max_steps, model_id, "
    "started_ns, ended_ns, outcome, length, reason, queries, missing_queries, "
    "score_perturbation, score_sampling, early_perturbation, early_sampling, alerted, "
    "first_alert_step, missing_chunks, missing_observations, score_consistency, "
    "early_consistency, score_fused, early_fused";

EpisodeRow read_episode(const Statement& st) {
  EpisodeRow r;
  r.episode_id = st.text(0);
  r.robot_id = st.text(1);
  r.suite = st.text(2);
  r.shift = st.text(3);
  r.task = int(st.int64(4));
  r.seed = std::uint64_t(st.int64(5));
  r.instruction = st.text(6);
  r.max_steps = int(st.int64(7));
  r.model_id = st.text(8);
  r.started_ns = std::uint64_t(st.int64(9));
  r.ended_ns = std::uint64_t(st.int64(10));
  r.outcome = st.text(11);
  r.length = int(st.int64(12));
  r.reason = st.text(13);
  r.queries = int(st.int64(14));
  r.missing_queries = int(st.int64(15));
  r.score_perturbation = st.real(16);
  r.score_sampling = st.real(17);
  r.early_perturbation = st.real(18);
  r.early_sampling = st.real(19);
  r.alerted = st.int64(20) != 0;
  r.first_alert_step = st.is_null(21) ? -1 : int(st.int64(21));
  r.missing_chunks = int(st.int64(22));
  r.missing_observations = int(st.int64(23));
  r.score_consistency = st.real(24);
  r.early_consistency = st.real(25);
  r.score_fused = st.real(26);
  r.early_fused = st.real(27);
  return r;
}

AlertRow read_alert(const Statement& st) {
  AlertRow a;
  a.episode_id = st.text(0);
  a.robot_id = st.text(1);
  a.method = st.text(2);
  a.step = int(st.int64(3));
  a.score = st.real(4);
  a.threshold = st.real(5);
  a.alpha = st.real(6);
  a.stamp_ns = std::uint64_t(st.int64(7));
  return a;
}

// WHERE clause and its bound values for a filter. Only placeholders go into the text.
struct Where {
  std::string sql;
  std::vector<std::variant<std::int64_t, double, std::string>> values;
  void add(const std::string& clause) { sql += (sql.empty() ? " WHERE " : " AND ") + clause; }
  void bind(Statement& st) const {
    for (std::size_t i = 0; i < values.size(); ++i) {
      std::visit([&](const auto& v) { st.bind(int(i + 1), v); }, values[i]);
    }
  }
};

Result<Where> where_of(const EpisodeFilter& f) {
  Where w;
  auto text = [&](const std::optional<std::string>& v, const char* column) {
    if (!v) return;
    w.add(std::string(column) + " = ?" + std::to_string(w.values.size() + 1));
    w.values.emplace_back(*v);
  };
  text(f.robot, "robot_id");
  text(f.suite, "suite");
  text(f.shift, "shift");
  text(f.model, "model_id");
  if (f.outcome) {
    if (!is_known_outcome(*f.outcome)) {
      return Status::Error("outcome must be running, success, failure or aborted, not '" +
                           *f.outcome + "'");
    }
    text(f.outcome, "outcome");
  }
  if (f.task) {
    w.add("task = ?" + std::to_string(w.values.size() + 1));
    w.values.emplace_back(std::int64_t(*f.task));
  }
  // The detector names of uq::kMethods (storage does not depend on uq/); the column name
  // is made from them only.
  const std::string& m = f.score_method;
  if (m != "perturbation" && m != "sampling" && m != "consistency" && m != "fused") {
    return Status::Error(
        "score method must be perturbation, sampling, consistency or fused, not '" + m + "'");
  }
  const std::string score = "score_" + f.score_method;
  if (f.min_score) {
    w.add(score + " >= ?" + std::to_string(w.values.size() + 1));
    w.values.emplace_back(*f.min_score);
  }
  if (f.max_score) {
    w.add(score + " <= ?" + std::to_string(w.values.size() + 1));
    w.values.emplace_back(*f.max_score);
  }
  if (f.alerted) w.add(*f.alerted ? "alerted = 1" : "alerted = 0");
  if (f.since_ns) {
    w.add("started_ns >= ?" + std::to_string(w.values.size() + 1));
    w.values.emplace_back(std::int64_t(*f.since_ns));
  }
  if (f.until_ns) {
    w.add("started_ns <= ?" + std::to_string(w.values.size() + 1));
    w.values.emplace_back(std::int64_t(*f.until_ns));
  }
  return w;
}

nlohmann::json number_or_null(double v) {
  return std::isfinite(v) ? nlohmann::json(v) : nlohmann::json();
}

}  // namespace

const std::vector<std::string>& sortable_columns() {
  static const std::vector<std::string> columns = {"started_ns",
                                                   "ended_ns",
                                                   "robot_id",
                                                   "suite",
                                                   "shift",
                                                   "task",
                                                   "outcome",
                                                   "length",
                                                   "score_perturbation",
                                                   "score_sampling",
                                                   "early_perturbation",
                                                   "early_sampling",
                                                   "score_consistency",
                                                   "early_consistency",
                                                   "score_fused",
                                                   "early_fused",
                                                   "episode_id",
                                                   "first_alert_step"};
  return columns;
}

bool is_known_outcome(const std::string& o) {
  return o == "running" || o == "success" || o == "failure" || o == "aborted";
}

Result<std::unique_ptr<EpisodeReader>> EpisodeReader::open(const std::string& path) {
  auto db = Database::open(path, OpenMode::kReadOnly);
  if (!db.ok()) return db.status();
  return std::unique_ptr<EpisodeReader>(new EpisodeReader(std::move(db).value()));
}

Result<std::vector<EpisodeRow>> EpisodeReader::episodes(const EpisodeFilter& f) {
  const auto& sortable = sortable_columns();
  if (std::find(sortable.begin(), sortable.end(), f.sort) == sortable.end()) {
    return Status::Error("cannot sort by '" + f.sort + "'");
  }
  if (f.limit < 1 || f.limit > 10000) return Status::Error("limit must be in 1..10000");
  if (f.offset < 0) return Status::Error("offset must be >= 0");
  auto where = where_of(f);
  if (!where.ok()) return where.status();
  try {
    const std::string sql = std::string("SELECT ") + kEpisodeColumns + " FROM episodes" +
                            where->sql + " ORDER BY " + f.sort + (f.descending ? " DESC" : " ASC") +
                            ", episode_id LIMIT " + std::to_string(f.limit) + " OFFSET " +
                            std::to_string(f.offset);
    auto st = db_->prepare(sql);
    where->bind(st);
    std::vector<EpisodeRow> rows;
    while (st.step()) rows.push_back(read_episode(st));
    return rows;
  } catch (const std::exception& e) {
    return Status::Error(e.what());
  }
}

Result<std::int64_t> EpisodeReader::count_episodes(const EpisodeFilter& f) {
  auto where = where_of(f);
  if (!where.ok()) return where.status();
  try {
    auto st = db_->prepare("SELECT count(*) FROM episodes" + where->sql);
    where->bind(st);
    return st.step() ? st.int64(0) : std::int64_t{0};
  } catch (const std::exception& e) {
    return Status::Error(e.what());
  }
}

Result<EpisodeDetail> EpisodeReader::episode(const std::string& id) {
  try {
    EpisodeDetail d;
    {
      auto st = db_->prepare(std::string("SELECT ") + kEpisodeColumns +
                             " FROM episodes WHERE episode_id = ?1");
      st.bind(1, id);
      if (!st.step()) return Status::Error("no episode '" + id + "'");
      d.episode = read_episode(st);
    }
    {
      auto st = db_->prepare(
          "SELECT s.step, s.query, s.stamp_ns, s.u_perturbation, s.window_perturbation, "
          "s.max_perturbation, s.threshold_perturbation, s.alert_perturbation, s.sampling_valid, "
          "s.u_sampling, s.window_sampling, s.max_sampling, s.threshold_sampling, "
          "s.alert_sampling, c.nominal, c.horizon, c.action_dim, c.inference_ms, "
          "s.consistency_valid, s.u_consistency, s.window_consistency, s.max_consistency, "
          "s.threshold_consistency, s.alert_consistency, s.fused_valid, s.u_fused, "
          "s.window_fused, s.max_fused, s.threshold_fused, s.alert_fused "
          "FROM steps s LEFT JOIN chunks c ON c.episode_id = s.episode_id AND c.step = s.step "
          "WHERE s.episode_id = ?1 ORDER BY s.step");
      st.bind(1, id);
      while (st.step()) {
        StepRow s;
        s.step = int(st.int64(0));
        s.query = int(st.int64(1));
        s.stamp_ns = std::uint64_t(st.int64(2));
        s.u_perturbation = st.real(3);
        s.window_perturbation = st.real(4);
        s.max_perturbation = st.real(5);
        s.threshold_perturbation = st.real(6);
        s.alert_perturbation = st.int64(7) != 0;
        s.sampling_valid = st.int64(8) != 0;
        s.u_sampling = st.real(9);
        s.window_sampling = st.real(10);
        s.max_sampling = st.real(11);
        s.threshold_sampling = st.real(12);
        s.alert_sampling = st.int64(13) != 0;
        s.nominal = st.floats(14);
        s.horizon = int(st.int64(15));
        s.action_dim = int(st.int64(16));
        s.inference_ms = st.real(17);
        s.consistency_valid = st.int64(18) != 0;
        s.u_consistency = st.real(19);
        s.window_consistency = st.real(20);
        s.max_consistency = st.real(21);
        s.threshold_consistency = st.real(22);
        s.alert_consistency = st.int64(23) != 0;
        s.fused_valid = st.int64(24) != 0;
        s.u_fused = st.real(25);
        s.window_fused = st.real(26);
        s.max_fused = st.real(27);
        s.threshold_fused = st.real(28);
        s.alert_fused = st.int64(29) != 0;
        d.steps.push_back(std::move(s));
      }
    }
    {
      auto st = db_->prepare(
          "SELECT episode_id, robot_id, method, step, score, threshold, alpha, stamp_ns "
          "FROM alerts WHERE episode_id = ?1 ORDER BY step");
      st.bind(1, id);
      while (st.step()) d.alerts.push_back(read_alert(st));
    }
    {
      auto st =
          db_->prepare("SELECT DISTINCT step FROM frames WHERE episode_id = ?1 ORDER BY step");
      st.bind(1, id);
      while (st.step()) d.frame_steps.push_back(int(st.int64(0)));
      auto cams =
          db_->prepare("SELECT DISTINCT camera FROM frames WHERE episode_id = ?1 ORDER BY camera");
      cams.bind(1, id);
      while (cams.step()) d.cameras.push_back(cams.text(0));
    }
    return d;
  } catch (const std::exception& e) {
    return Status::Error(e.what());
  }
}

Result<std::vector<AlertRow>> EpisodeReader::alerts(const AlertFilter& f) {
  if (f.limit < 1 || f.limit > 10000) return Status::Error("limit must be in 1..10000");
  if (f.offset < 0) return Status::Error("offset must be 0 or more");
  try {
    // A NULL parameter switches its condition off, so one statement serves every filter.
    auto st = db_->prepare(
        "SELECT episode_id, robot_id, method, step, score, threshold, alpha, stamp_ns "
        "FROM alerts WHERE stamp_ns >= ?1 AND (?2 IS NULL OR stamp_ns <= ?2) "
        "AND (?3 IS NULL OR robot_id = ?3) AND (?4 IS NULL OR method = ?4) "
        "AND (?5 IS NULL OR episode_id = ?5) "
        "ORDER BY stamp_ns DESC, episode_id LIMIT ?6 OFFSET ?7");
    st.bind(1, std::int64_t(f.since_ns.value_or(0)));
    if (f.until_ns) st.bind(2, std::int64_t(*f.until_ns));
    if (f.robot) st.bind(3, *f.robot);
    if (f.method) st.bind(4, *f.method);
    if (f.episode) st.bind(5, *f.episode);
    st.bind(6, f.limit).bind(7, f.offset);
    std::vector<AlertRow> rows;
    while (st.step()) rows.push_back(read_alert(st));
    return rows;
  } catch (const std::exception& e) {
    return Status::Error(e.what());
  }
}

Result<std::vector<AlertRow>> EpisodeReader::alerts(int limit, int offset,
                                                    std::optional<std::uint64_t> since_ns) {
  AlertFilter f;
  f.limit = limit;
  f.offset = offset;
  f.since_ns = since_ns;
  return alerts(f);
}

Result<DatabaseStats> EpisodeReader::stats() {
  try {
    DatabaseStats s;
    auto count = [&](const std::string& sql) {
      auto st = db_->prepare(sql);
      return st.step() ? st.int64(0) : std::int64_t{0};
    };
    s.robots = count("SELECT count(*) FROM robots");
    s.episodes = count("SELECT count(*) FROM episodes");
    s.running = count("SELECT count(*) FROM episodes WHERE outcome = 'running'");
    s.successes = count("SELECT count(*) FROM episodes WHERE outcome = 'success'");
    s.failures = count("SELECT count(*) FROM episodes WHERE outcome = 'failure'");
    s.aborted = count("SELECT count(*) FROM episodes WHERE outcome = 'aborted'");
    s.steps = count("SELECT count(*) FROM steps");
    s.chunks = count("SELECT count(*) FROM chunks");
    s.frames = count("SELECT count(*) FROM frames");
    s.alerts = count("SELECT count(*) FROM alerts");
    s.frame_bytes = count("SELECT coalesce(sum(length(png)), 0) FROM frames");
    std::error_code ec;
    for (const char* suffix : {"", "-wal"}) {
      const auto size = std::filesystem::file_size(db_->path() + suffix, ec);
      if (!ec) s.file_bytes += std::int64_t(size);
    }
    s.bytes_per_episode = s.episodes ? double(s.file_bytes) / double(s.episodes) : 0.0;
    s.first_started_ns = std::uint64_t(count("SELECT coalesce(min(started_ns), 0) FROM episodes"));
    s.last_ended_ns = std::uint64_t(
        count("SELECT coalesce(max(max(coalesce(ended_ns, 0), started_ns)), 0) FROM episodes"));
    auto by_robot =
        db_->prepare("SELECT robot_id, count(*) FROM episodes GROUP BY robot_id ORDER BY robot_id");
    while (by_robot.step()) s.episodes_by_robot.emplace_back(by_robot.text(0), by_robot.int64(1));
    auto st = db_->prepare("SELECT name, value FROM ingest_counters ORDER BY name");
    while (st.step()) s.counters.emplace_back(st.text(0), st.int64(1));
    return s;
  } catch (const std::exception& e) {
    return Status::Error(e.what());
  }
}

Result<std::vector<std::uint8_t>> EpisodeReader::frame(const std::string& episode_id, int step,
                                                       const std::string& camera) {
  try {
    auto st =
        db_->prepare("SELECT png FROM frames WHERE episode_id = ?1 AND step = ?2 AND camera = ?3");
    st.bind(1, episode_id).bind(2, step).bind(3, camera);
    if (!st.step()) {
      return Status::Error("no frame for episode '" + episode_id + "' step " +
                           std::to_string(step) + " camera '" + camera + "'");
    }
    return st.blob(0);
  } catch (const std::exception& e) {
    return Status::Error(e.what());
  }
}

Result<Table> EpisodeReader::sql(const std::string& text, int max_rows) {
  auto prepared = db_->try_prepare(text);
  if (!prepared.ok()) return prepared.status();
  Statement& st = prepared.value();
  Table t;
  try {
    for (int c = 0; c < st.columns(); ++c) t.columns.push_back(st.column_name(c));
    int n = 0;
    while (st.step()) {
      if (++n > max_rows)
        return Status::Error("more than " + std::to_string(max_rows) + " rows; add a LIMIT");
      nlohmann::json row = nlohmann::json::array();
      for (int c = 0; c < st.columns(); ++c) {
        switch (st.column_type(c)) {
          case SQLITE_INTEGER:
            row.push_back(st.int64(c));
            break;
          case SQLITE_FLOAT:
            row.push_back(number_or_null(st.real(c)));
            break;
          case SQLITE_TEXT:
            row.push_back(st.text(c));
            break;
          case SQLITE_BLOB:
            row.push_back("<blob " + std::to_string(st.blob(c).size()) + " bytes>");
            break;
          default:
            row.push_back(nullptr);
        }
      }
      t.rows.push_back(std::move(row));
    }
  } catch (const std::exception& e) {
    return Status::Error(e.what());
  }
  return t;
}

nlohmann::json to_json(const EpisodeRow& r) {
  return {{"episode_id", r.episode_id},
          {"robot_id", r.robot_id},
          {"suite", r.suite},
          {"shift", r.shift},
          {"task", r.task},
          {"seed", r.seed},
          {"instruction", r.instruction},
          {"max_steps", r.max_steps},
          {"model_id", r.model_id},
          {"started_ns", r.started_ns},
          {"ended_ns", r.ended_ns},
          {"outcome", r.outcome},
          {"length", r.length},
          {"reason", r.reason},
          {"queries", r.queries},
          {"missing_queries", r.missing_queries},
          {"missing_chunks", r.missing_chunks},
          {"missing_observations", r.missing_observations},
          {"score_perturbation", number_or_null(r.score_perturbation)},
          {"score_sampling", number_or_null(r.score_sampling)},
          {"early_perturbation", number_or_null(r.early_perturbation)},
          {"early_sampling", number_or_null(r.early_sampling)},
          {"score_consistency", number_or_null(r.score_consistency)},
          {"early_consistency", number_or_null(r.early_consistency)},
          {"score_fused", number_or_null(r.score_fused)},
          {"early_fused", number_or_null(r.early_fused)},
          {"alerted", r.alerted},
          {"first_alert_step",
           r.first_alert_step >= 0 ? nlohmann::json(r.first_alert_step) : nlohmann::json()}};
}

nlohmann::json to_json(const AlertRow& a) {
  return {{"episode_id", a.episode_id},
          {"robot_id", a.robot_id},
          {"method", a.method},
          {"step", a.step},
          {"score", number_or_null(a.score)},
          {"threshold", number_or_null(a.threshold)},
          {"alpha", number_or_null(a.alpha)},
          {"stamp_ns", a.stamp_ns}};
}

nlohmann::json to_json(const EpisodeDetail& d) {
  nlohmann::json steps = nlohmann::json::array();
  for (const auto& s : d.steps) {
    steps.push_back(
        {{"step", s.step},
         {"query", s.query},
         {"stamp_ns", s.stamp_ns},
         {"perturbation",
          {{"u", number_or_null(s.u_perturbation)},
           {"U", number_or_null(s.window_perturbation)},
           {"max", number_or_null(s.max_perturbation)},
           {"threshold", number_or_null(s.threshold_perturbation)},
           {"alert", s.alert_perturbation}}},
         {"sampling", s.sampling_valid
                          ? nlohmann::json{{"u", number_or_null(s.u_sampling)},
                                           {"U", number_or_null(s.window_sampling)},
                                           {"max", number_or_null(s.max_sampling)},
                                           {"threshold", number_or_null(s.threshold_sampling)},
                                           {"alert", s.alert_sampling}}
                          : nlohmann::json()},
         {"consistency",
          s.consistency_valid
              ? nlohmann::json{{"u", number_or_null(s.u_consistency)},
                               {"U", number_or_null(s.window_consistency)},
                               {"max", number_or_null(s.max_consistency)},
                               {"threshold", number_or_null(s.threshold_consistency)},
                               {"alert", s.alert_consistency}}
              : nlohmann::json()},
         {"fused", s.fused_valid ? nlohmann::json{{"u", number_or_null(s.u_fused)},
                                                  {"U", number_or_null(s.window_fused)},
                                                  {"max", number_or_null(s.max_fused)},
                                                  {"threshold", number_or_null(s.threshold_fused)},
                                                  {"alert", s.alert_fused}}
                                 : nlohmann::json()},
         {"nominal", s.nominal},
         {"horizon", s.horizon},
         {"action_dim", s.action_dim},
         {"inference_ms", number_or_null(s.inference_ms)}});
  }
  nlohmann::json alerts = nlohmann::json::array();
  for (const auto& a : d.alerts) alerts.push_back(to_json(a));
  return {{"episode", to_json(d.episode)},
          {"steps", steps},
          {"alerts", alerts},
          {"frame_steps", d.frame_steps},
          {"cameras", d.cameras}};
}

nlohmann::json to_json(const DatabaseStats& s) {
  nlohmann::json counters = nlohmann::json::object();
  for (const auto& [name, value] : s.counters) counters[name] = value;
  nlohmann::json by_robot = nlohmann::json::object();
  for (const auto& [robot, n] : s.episodes_by_robot) by_robot[robot] = n;
  return {{"robots", s.robots},
          {"first_started_ns", s.first_started_ns},
          {"last_ended_ns", s.last_ended_ns},
          {"episodes_by_robot", by_robot},
          {"episodes", s.episodes},
          {"running", s.running},
          {"successes", s.successes},
          {"failures", s.failures},
          {"aborted", s.aborted},
          {"steps", s.steps},
          {"chunks", s.chunks},
          {"frames", s.frames},
          {"alerts", s.alerts},
          {"file_bytes", s.file_bytes},
          {"bytes_per_episode", s.bytes_per_episode},
          {"frame_bytes", s.frame_bytes},
          {"counters", counters}};
}

}  // namespace qualm::storage
