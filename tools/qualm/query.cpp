// `qualm query`: read-only questions to the episode database. Results go to stdout as a
// table, CSV or JSON (base/table.hpp, so they fit pipes); messages go to stderr. Times
// print as ISO 8601, UTC unless --local.
#include "storage/query.hpp"
#include "base/table.hpp"
#include "base/time.hpp"
#include "tools/qualm/episode_filter.hpp"
#include "tools/qualm/verbs.hpp"

#include <cmath>
#include <cstdio>
#include <iostream>

namespace qualm::tools {
namespace {

struct QueryOptions {
  std::string db = storage::default_database_path();
  std::string format = "table";
  EpisodeFilterFlags filter;
  bool ascending = false;
  std::string episode_id;
  std::string sql;
  // alerts
  std::string robot, method, since, until;
  int limit = 100;

  base::Format output() const { return base::parse_format(format); }
  std::string time(std::uint64_t ns) const {
    return base::format_time(std::int64_t(ns), filter.local);
  }
};

std::unique_ptr<storage::EpisodeReader> open_reader(const std::string& path) {
  auto reader = storage::EpisodeReader::open(path);
  if (!reader.ok()) throw UsageError(reader.status().message());
  return std::move(reader).value();
}

template <typename T>
T need(storage::Result<T> r) {
  if (!r.ok()) throw UsageError(r.status().message());
  return std::move(r).value();
}

// A range that ends before it starts matches nothing: say so instead of printing nothing.
void check_range(const std::optional<std::uint64_t>& since,
                 const std::optional<std::uint64_t>& until, const QueryOptions& o) {
  if (since && until && *since > *until)
    throw UsageError("--since (" + o.time(*since) + ") is after --until (" + o.time(*until) +
                     "): the range holds nothing");
}

std::string mib(std::int64_t bytes) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.1f MiB", double(bytes) / (1024.0 * 1024.0));
  return buf;
}

void add_common(CLI::App& sub, QueryOptions& o) {
  sub.add_option("--db", o.db, "episode database (default: $QUALM_DB, else data/qualm.db)")
      ->capture_default_str();
  sub.add_option("--format", o.format, "table | csv | json")
      ->capture_default_str()
      ->check(CLI::IsMember({"table", "csv", "json"}));
}

void episodes(QueryOptions& o) {
  auto reader = open_reader(o.db);
  storage::EpisodeFilter filter = o.filter.resolved();
  filter.descending = !o.ascending;
  check_range(filter.since_ns, filter.until_ns, o);
  check_filter_names(*reader, filter, o.db);
  const auto rows = need(reader->episodes(filter));
  const auto total = need(reader->count_episodes(filter));
  nlohmann::json objects = nlohmann::json::array();
  for (const auto& r : rows) {
    auto j = storage::to_json(r);
    j["started"] = o.time(r.started_ns);
    j["ended"] = o.time(r.ended_ns);
    objects.push_back(std::move(j));
  }
  base::write_objects(std::cout,
                      {"episode_id", "started", "robot_id", "suite", "task", "seed", "outcome",
                       "length", "score_perturbation", "score_fused", "score_sampling",
                       "score_consistency", "alerted", "first_alert_step", "model_id"},
                      objects, o.output());
  std::cout.flush();
  std::fprintf(stderr, "qualm: %zu of %lld matching episodes%s\n", rows.size(), (long long)total,
               std::int64_t(rows.size()) < total ? " (--limit / --offset to page)" : "");
}

void episode(QueryOptions& o) {
  auto reader = open_reader(o.db);
  auto detail = reader->episode(o.episode_id);
  if (!detail.ok()) {
    storage::EpisodeFilter recent;
    recent.limit = 5;
    std::string hint;
    for (const auto& r : need(reader->episodes(recent)))
      hint += (hint.empty() ? "" : ", ") + r.episode_id;
    throw UsageError("no episode '" + o.episode_id + "' in " + o.db +
                     (hint.empty() ? "" : "; the newest: " + hint) +
                     " (qualm query episodes lists them)");
  }
  const auto& d = detail.value();
  const auto j = storage::to_json(d);
  const base::Format format = o.output();
  if (format == base::Format::json) {
    std::cout << j.dump(2) << "\n";
    return;
  }
  const bool table = format == base::Format::table;
  if (table) {
    const auto& e = d.episode;
    std::printf("episode      %s\nrobot        %s\nmodel        %s\n", e.episode_id.c_str(),
                e.robot_id.c_str(), e.model_id.c_str());
    std::printf("suite        %s%s%s  task %d  seed %llu\n", e.suite.c_str(),
                e.shift.empty() ? "" : "  shift ", e.shift.c_str(), e.task,
                (unsigned long long)e.seed);
    std::printf("instruction  %s\n", e.instruction.c_str());
    std::printf("started      %s\nended        %s\n", o.time(e.started_ns).c_str(),
                e.ended_ns ? o.time(e.ended_ns).c_str() : "(running)");
    std::printf("outcome      %s%s%s  length %d steps, %d queries\n", e.outcome.c_str(),
                e.reason.empty() ? "" : ": ", e.reason.c_str(), e.length, e.queries);
    for (const auto& a : d.alerts)
      std::printf("alert        %s at step %d, U = %s > delta = %s (alpha %s) at %s\n",
                  a.method.c_str(), a.step, base::cell_text(a.score).c_str(),
                  base::cell_text(a.threshold).c_str(), base::cell_text(a.alpha).c_str(),
                  o.time(a.stamp_ns).c_str());
    if (d.alerts.empty()) std::printf("alert        none\n");
    std::printf("\n");
  }
  // The text table packs the executed chunk's first action into one cell for the eye;
  // CSV gives each of its dimensions a column.
  const int dims = d.steps.empty() ? 0 : std::min(d.steps.front().action_dim, 16);
  // u, U, delta and alert of each detector; a method not scored at a step (sampling of
  // an L1 head, consistency at a gap, fused without a reference) is empty there.
  const std::pair<const char*, const char*> methods[] = {
      {"perturbation", "pert"}, {"sampling", "samp"}, {"consistency", "cons"}, {"fused", "fused"}};
  std::vector<std::string> columns = {"step", "time"};
  for (const auto& [method, tag] : methods) {
    for (const char* what : {"u_", "U_", "delta_", "alert_"})
      columns.push_back(what + std::string(tag));
  }
  if (table)
    columns.push_back("action[0]");
  else
    for (int i = 0; i < dims; ++i) columns.push_back("a" + std::to_string(i));
  nlohmann::json rows = nlohmann::json::array();
  for (const auto& s : j["steps"]) {
    nlohmann::json row = {s["step"], o.time(s["stamp_ns"].get<std::uint64_t>())};
    for (const auto& [method, tag] : methods) {
      const auto& m = s[method];
      for (const char* key : {"u", "U", "threshold", "alert"})
        row.push_back(m.is_null() ? nlohmann::json() : m[key]);
    }
    const auto& nominal = s["nominal"];
    if (table) {
      std::string action;
      for (int i = 0; i < dims && i < int(nominal.size()); ++i) {
        char buf[16];
        std::snprintf(buf, sizeof buf, "%s%.2f", i ? " " : "", nominal[i].get<double>());
        action += buf;
      }
      row.push_back(action);
    } else {
      for (int i = 0; i < dims; ++i)
        row.push_back(i < int(nominal.size()) ? nominal[i] : nlohmann::json());
    }
    rows.push_back(std::move(row));
  }
  base::write_rows(std::cout, columns, rows, format);
}

void alerts(QueryOptions& o) {
  auto reader = open_reader(o.db);
  storage::AlertFilter f;
  f.limit = o.limit;
  const std::int64_t now = base::now_ns();
  if (!o.since.empty())
    f.since_ns =
        std::uint64_t(std::max<std::int64_t>(0, base::parse_time(o.since, now, o.filter.local)));
  if (!o.until.empty())
    f.until_ns =
        std::uint64_t(std::max<std::int64_t>(0, base::parse_time(o.until, now, o.filter.local)));
  check_range(f.since_ns, f.until_ns, o);
  if (!o.robot.empty()) {
    base::require_known("robot", o.robot, known_values(*reader, "robot_id"), o.db);
    f.robot = o.robot;
  }
  if (!o.method.empty()) f.method = o.method;
  nlohmann::json objects = nlohmann::json::array();
  for (const auto& a : need(reader->alerts(f))) {
    auto j = storage::to_json(a);
    j["time"] = o.time(a.stamp_ns);
    objects.push_back(std::move(j));
  }
  base::write_objects(
      std::cout,
      {"time", "robot_id", "episode_id", "method", "step", "score", "threshold", "alpha"}, objects,
      o.output());
}

// Like `ros2 bag info`: what the file spans and holds, at a glance.
void stats(QueryOptions& o) {
  auto reader = open_reader(o.db);
  const auto s = need(reader->stats());
  auto j = storage::to_json(s);
  const base::Format format = o.output();
  const double span_s = s.first_started_ns && s.last_ended_ns > s.first_started_ns
                            ? double(s.last_ended_ns - s.first_started_ns) * 1e-9
                            : 0.0;
  if (format == base::Format::json) {
    j["path"] = o.db;
    j["start"] = o.time(s.first_started_ns);
    j["end"] = o.time(s.last_ended_ns);
    j["duration_s"] = span_s;
    std::cout << j.dump(2) << "\n";
    return;
  }
  std::string robots;
  for (const auto& [robot, n] : s.episodes_by_robot)
    robots += (robots.empty() ? "" : ", ") + robot + " (" + std::to_string(n) + ")";
  nlohmann::json rows = nlohmann::json::array({
      {"path", o.db},
      {"size", mib(s.file_bytes)},
      {"duration", s.first_started_ns ? base::format_duration(span_s) : "no episode yet"},
      {"start", o.time(s.first_started_ns)},
      {"end", o.time(s.last_ended_ns)},
      {"robots", std::to_string(s.robots) + (robots.empty() ? "" : ": " + robots)},
      {"episodes", std::to_string(s.episodes) + ": " + std::to_string(s.successes) + " success, " +
                       std::to_string(s.failures) + " failure, " + std::to_string(s.aborted) +
                       " aborted, " + std::to_string(s.running) + " running"},
      {"steps", s.steps},
      {"chunks", s.chunks},
      {"frames", std::to_string(s.frames) + " (" + mib(s.frame_bytes) + ")"},
      {"alerts", s.alerts},
      {"per episode", mib(std::int64_t(s.bytes_per_episode))},
  });
  for (const auto& [name, value] : s.counters) rows.push_back({"ingest." + name, value});
  if (format == base::Format::table) {
    // Key-value lines, no header: the shape of `ros2 bag info`.
    std::size_t width = 0;
    for (const auto& r : rows) width = std::max(width, r[0].get<std::string>().size() + 2);
    for (const auto& r : rows)
      std::printf("%-*s%s\n", int(width), (r[0].get<std::string>() + ":").c_str(),
                  base::cell_text(r[1]).c_str());
    return;
  }
  base::write_rows(std::cout, {"stat", "value"}, rows, format);
}

void sql(QueryOptions& o) {
  auto reader = open_reader(o.db);
  const auto t = need(reader->sql(o.sql));
  base::write_rows(std::cout, t.columns, t.rows, o.output());
}

void add_query(CLI::App& verb) {
  auto o = std::make_shared<QueryOptions>();
  verb.require_subcommand(1);

  auto* ep = verb.add_subcommand("episodes", "List episodes matching filters");
  add_common(*ep, *o);
  add_episode_filter_flags(*ep, o->filter);
  ep->add_option("--sort", o->filter.filter.sort, "column to sort by")
      ->capture_default_str()
      ->check(CLI::IsMember(storage::sortable_columns()));
  ep->add_flag("--ascending", o->ascending, "sort ascending (default descending)");
  ep->callback([o] { episodes(*o); });

  auto* one = verb.add_subcommand(
      "episode",
      "One episode: summary, per-step u_t, U_t, delta and alert of the four detectors, actions");
  add_common(*one, *o);
  one->add_option("id", o->episode_id, "episode id")->required();
  one->add_flag("--local", o->filter.local, "times in local time (default UTC)");
  one->callback([o] { episode(*o); });

  auto* al = verb.add_subcommand("alerts", "Failure alerts, newest first");
  add_common(*al, *o);
  al->add_option("--robot", o->robot, "robot id");
  al->add_option("--method", o->method, "perturbation | sampling | consistency | fused")
      ->check(CLI::IsMember({"perturbation", "sampling", "consistency", "fused"}));
  al->add_option("--since", o->since, "raised at or after: 30m, 2h, 7d or ISO 8601")
      ->check(time_validator());
  al->add_option("--until", o->until, "raised at or before (same forms)")->check(time_validator());
  al->add_flag("--local", o->filter.local, "local time (in and out; default UTC)");
  al->add_option("--limit", o->limit, "rows")->capture_default_str()->check(CLI::Range(1, 10000));
  al->callback([o] { alerts(*o); });

  auto* st = verb.add_subcommand(
      "stats", "What the database spans and holds: duration, robots, outcomes, sizes");
  add_common(*st, *o);
  st->add_flag("--local", o->filter.local, "local time (default UTC)");
  st->callback([o] { stats(*o); });

  auto* sq =
      verb.add_subcommand("sql", "Run one read-only SQL statement (schema: docs/storage.md)");
  add_common(*sq, *o);
  sq->add_option("statement", o->sql,
                 "e.g. \"SELECT suite, avg(outcome='success') FROM episodes GROUP BY suite\"")
      ->required();
  sq->callback([o] { sql(*o); });
}

VerbRegistrar registrar{
    "query", "Query the episode database (read-only): episodes, episode, alerts, stats, sql",
    add_query};

}  // namespace
}  // namespace qualm::tools
