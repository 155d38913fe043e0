// `qualm query`: read-only questions to the episode database. Results go to stdout as a
// table, CSV or JSON (so they fit pipes); messages go to stderr.
#include "storage/query.hpp"
#include "tools/qualm/episode_filter.hpp"
#include "tools/qualm/verbs.hpp"

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <sstream>

namespace qualm::tools {
namespace {

struct QueryOptions {
  std::string db = storage::default_database_path();
  std::string format = "table";
  EpisodeFilterFlags filter;
  bool ascending = false;
  std::string episode_id;
  std::string sql;
  int limit = 100;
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

std::string cell(const nlohmann::json& v) {
  if (v.is_null()) return "";
  if (v.is_string()) return v.get<std::string>();
  if (v.is_number_float()) {
    char buf[32];
    std::snprintf(buf, sizeof buf, "%.6g", v.get<double>());
    return buf;
  }
  return v.dump();
}

std::string csv_escape(const std::string& s) {
  if (s.find_first_of(",\"\n") == std::string::npos) return s;
  std::string out = "\"";
  for (char c : s) out += c == '"' ? std::string("\"\"") : std::string(1, c);
  return out + "\"";
}

// Prints rows (arrays of JSON values) under `columns` in the chosen format.
void print_table(const std::vector<std::string>& columns, const nlohmann::json& rows,
                 const std::string& format) {
  if (format == "json") {
    nlohmann::json out = nlohmann::json::array();
    for (const auto& row : rows) {
      nlohmann::json obj = nlohmann::json::object();
      for (std::size_t c = 0; c < columns.size(); ++c) obj[columns[c]] = row[c];
      out.push_back(obj);
    }
    std::cout << out.dump(2) << "\n";
    return;
  }
  if (format == "csv") {
    for (std::size_t c = 0; c < columns.size(); ++c)
      std::cout << (c ? "," : "") << csv_escape(columns[c]);
    std::cout << "\n";
    for (const auto& row : rows) {
      for (std::size_t c = 0; c < columns.size(); ++c)
        std::cout << (c ? "," : "") << csv_escape(cell(row[c]));
      std::cout << "\n";
    }
    return;
  }
  std::vector<std::size_t> width(columns.size());
  for (std::size_t c = 0; c < columns.size(); ++c) width[c] = columns[c].size();
  for (const auto& row : rows) {
    for (std::size_t c = 0; c < columns.size(); ++c)
      width[c] = std::max(width[c], std::min<std::size_t>(48, cell(row[c]).size()));
  }
  auto line = [&](auto get) {
    std::string s;
    for (std::size_t c = 0; c < columns.size(); ++c) {
      std::string v = get(c);
      if (v.size() > 48) v = v.substr(0, 45) + "...";
      s += v + std::string(width[c] - std::min(width[c], v.size()) + 2, ' ');
    }
    while (!s.empty() && s.back() == ' ') s.pop_back();
    std::cout << s << "\n";
  };
  line([&](std::size_t c) { return columns[c]; });
  for (const auto& row : rows) line([&](std::size_t c) { return cell(row[c]); });
}

void print_objects(const nlohmann::json& objects, const std::vector<std::string>& columns,
                   const std::string& format) {
  nlohmann::json rows = nlohmann::json::array();
  for (const auto& o : objects) {
    nlohmann::json row = nlohmann::json::array();
    for (const auto& c : columns) row.push_back(o.contains(c) ? o[c] : nlohmann::json());
    rows.push_back(row);
  }
  print_table(columns, rows, format);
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
  const auto rows = need(reader->episodes(filter));
  const auto total = need(reader->count_episodes(filter));
  nlohmann::json objects = nlohmann::json::array();
  for (const auto& r : rows) objects.push_back(storage::to_json(r));
  print_objects(
      objects,
      {"episode_id", "robot_id", "suite", "task", "seed", "outcome", "length", "score_perturbation",
       "score_sampling", "early_perturbation", "alerted", "first_alert_step", "model_id"},
      o.format);
  std::cout.flush();
  std::fprintf(stderr, "%zu of %lld matching episodes (--limit/--offset to page)\n", rows.size(),
               (long long)total);
}

void episode(QueryOptions& o) {
  auto reader = open_reader(o.db);
  const auto d = need(reader->episode(o.episode_id));
  const auto j = storage::to_json(d);
  if (o.format == "json") {
    std::cout << j.dump(2) << "\n";
    return;
  }
  const auto& e = j["episode"];
  std::fprintf(stderr, "episode %s  robot %s  %s%s%s task %d seed %s  outcome %s  length %d\n",
               d.episode.episode_id.c_str(), d.episode.robot_id.c_str(), d.episode.suite.c_str(),
               d.episode.shift.empty() ? "" : " shift ", d.episode.shift.c_str(), d.episode.task,
               cell(e["seed"]).c_str(), d.episode.outcome.c_str(), d.episode.length);
  std::fprintf(stderr, "instruction: %s\n", d.episode.instruction.c_str());
  nlohmann::json rows = nlohmann::json::array();
  for (const auto& s : j["steps"]) {
    std::string action;
    for (std::size_t i = 0; i < 7 && i < s["nominal"].size(); ++i) {
      char buf[16];
      std::snprintf(buf, sizeof buf, "%s%.2f", i ? " " : "", s["nominal"][i].get<double>());
      action += buf;
    }
    const auto& p = s["perturbation"];
    const auto& q = s["sampling"];
    rows.push_back({s["step"], p["u"], p["U"], p["max"], p["alert"],
                    q.is_null() ? nlohmann::json() : q["u"],
                    q.is_null() ? nlohmann::json() : q["U"], action});
  }
  print_table({"step", "u_pert", "U_pert", "max_pert", "alert", "u_samp", "U_samp", "action[0]"},
              rows, o.format);
  for (const auto& a : d.alerts) {
    std::fprintf(stderr, "alert: %s at step %d, U = %.6g > delta = %.6g\n", a.method.c_str(),
                 a.step, a.score, a.threshold);
  }
}

void alerts(QueryOptions& o) {
  auto reader = open_reader(o.db);
  nlohmann::json objects = nlohmann::json::array();
  for (const auto& a : need(reader->alerts(o.limit))) objects.push_back(storage::to_json(a));
  print_objects(
      objects,
      {"stamp_ns", "robot_id", "episode_id", "method", "step", "score", "threshold", "alpha"},
      o.format);
}

void stats(QueryOptions& o) {
  auto reader = open_reader(o.db);
  const auto s = need(reader->stats());
  const auto j = storage::to_json(s);
  if (o.format == "json") {
    std::cout << j.dump(2) << "\n";
    return;
  }
  nlohmann::json rows = nlohmann::json::array();
  for (const auto& [k, v] : j.items()) {
    if (k == "counters") continue;
    rows.push_back({k, v});
  }
  for (const auto& [k, v] : j["counters"].items()) rows.push_back({"counter." + k, v});
  print_table({"stat", "value"}, rows, o.format);
}

void sql(QueryOptions& o) {
  auto reader = open_reader(o.db);
  const auto t = need(reader->sql(o.sql));
  print_table(t.columns, t.rows, o.format);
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

  auto* one = verb.add_subcommand("episode", "One episode: per-step u_t, U_t, alerts, actions");
  add_common(*one, *o);
  one->add_option("id", o->episode_id, "episode id")->required();
  one->callback([o] { episode(*o); });

  auto* al = verb.add_subcommand("alerts", "Failure alerts, newest first");
  add_common(*al, *o);
  al->add_option("--limit", o->limit, "rows")->capture_default_str()->check(CLI::Range(1, 10000));
  al->callback([o] { alerts(*o); });

  auto* st = verb.add_subcommand("stats", "Counts, file size and bytes per episode");
  add_common(*st, *o);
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
