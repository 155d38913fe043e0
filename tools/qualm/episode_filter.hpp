// The episode filter flags shared by the verbs that select episodes from a database
// (`qualm query episodes`, `qualm replay`): one spelling and one meaning for each.
#pragma once

#include "base/cli.hpp"
#include "base/time.hpp"
#include "storage/query.hpp"

#include <CLI/CLI.hpp>

#include <cstdint>
#include <string>
#include <vector>

namespace qualm::tools {

struct EpisodeFilterFlags {
  storage::EpisodeFilter filter;
  std::string alerted;       // "", "yes", "no"
  std::string since, until;  // base::parse_time forms; "" unset
  bool local = false;        // --local: zone-less times (in and out) are local time

  /// The filter with the flags that need translating applied (--since / --until against
  /// the clock now; they override --since-ns / --until-ns).
  storage::EpisodeFilter resolved() const {
    storage::EpisodeFilter f = filter;
    if (alerted == "yes") f.alerted = true;
    if (alerted == "no") f.alerted = false;
    const std::int64_t now = base::now_ns();
    auto at = [&](const std::string& text) {
      const std::int64_t ns = base::parse_time(text, now, local);
      return std::uint64_t(ns < 0 ? 0 : ns);
    };
    if (!since.empty()) f.since_ns = at(since);
    if (!until.empty()) f.until_ns = at(until);
    return f;
  }
};

/// A CLI11 check that a value is a time base::parse_time reads.
inline CLI::Validator time_validator() {
  return CLI::Validator(
      [](std::string& value) -> std::string {
        try {
          base::parse_time(value, base::now_ns());
          return "";
        } catch (const std::exception& e) {
          return e.what();
        }
      },
      "TIME");
}

/// The distinct values of an episodes column ("robot_id", "suite", ...), sorted.
inline std::vector<std::string> known_values(storage::EpisodeReader& reader,
                                             const std::string& column) {
  std::vector<std::string> out;
  auto table = reader.sql("SELECT DISTINCT " + column + " FROM episodes WHERE " + column +
                          " IS NOT NULL ORDER BY 1");
  if (!table.ok()) return out;
  for (const auto& row : table.value().rows)
    if (row[0].is_string()) out.push_back(row[0].get<std::string>());
  return out;
}

/// Refuses (base::UsageError) a --robot, --suite, --shift or --model that names nothing in
/// the database, with the values it holds: a misspelt "robot-9" would otherwise match no
/// episode and look like an empty answer.
inline void check_filter_names(storage::EpisodeReader& reader, const storage::EpisodeFilter& f,
                               const std::string& db_path) {
  const std::pair<const std::optional<std::string>*, const char*> named[] = {
      {&f.robot, "robot_id"}, {&f.suite, "suite"}, {&f.shift, "shift"}, {&f.model, "model_id"}};
  for (const auto& [value, column] : named) {
    if (!*value) continue;
    const std::string what = std::string(column) == "robot_id"   ? "robot"
                             : std::string(column) == "model_id" ? "model"
                                                                 : column;
    base::require_known(what, **value, known_values(reader, column), db_path);
  }
}

/// Adds --robot, --suite, --shift, --task, --outcome, --model, --score-method,
/// --min-score, --max-score, --alerted, --since, --until (and their raw --since-ns,
/// --until-ns), --local, --limit and --offset.
/// `model_flag` renames --model where a verb uses it for a weights file.
inline void add_episode_filter_flags(CLI::App& app, EpisodeFilterFlags& flags,
                                     const std::string& model_flag = "--model") {
  auto& f = flags.filter;
  app.add_option("--robot", f.robot, "robot id");
  app.add_option("--suite", f.suite, "suite, e.g. goal or goal-env");
  app.add_option("--shift", f.shift, "shift, e.g. env or pos+env");
  app.add_option("--task", f.task, "task index");
  app.add_option("--outcome", f.outcome, "running | success | failure | aborted")
      ->check(CLI::IsMember({"running", "success", "failure", "aborted"}));
  app.add_option(model_flag, f.model, "model id (as recorded)");
  app.add_option("--score-method", f.score_method,
                 "perturbation | sampling | consistency | fused: what --min/--max-score use")
      ->capture_default_str()
      ->check(CLI::IsMember({"perturbation", "sampling", "consistency", "fused"}));
  app.add_option("--min-score", f.min_score, "episode score (Eq. 7) at least");
  app.add_option("--max-score", f.max_score, "episode score at most");
  app.add_option("--alerted", flags.alerted, "yes | no")->check(CLI::IsMember({"yes", "no"}));
  // The database stores times as int64: a larger value would wrap to a negative one.
  const auto ns = CLI::Range(std::uint64_t(0), std::uint64_t(INT64_MAX));
  app.add_option("--since", flags.since,
                 "started at or after: a duration ago (30m, 2h, 7d) or ISO 8601 "
                 "(2026-12-20T08:00Z)")
      ->check(time_validator());
  app.add_option("--until", flags.until, "started at or before (same forms as --since)")
      ->check(time_validator());
  app.add_option("--since-ns", f.since_ns, "started at or after (ns since the epoch)")->check(ns);
  app.add_option("--until-ns", f.until_ns, "started at or before (ns since the epoch)")->check(ns);
  app.add_flag("--local", flags.local,
               "local time: for ISO times without a zone, and in the tables printed");
  app.add_option("--limit", f.limit, "episodes at most (1..10000)")
      ->capture_default_str()
      ->check(CLI::Range(1, 10000));
  app.add_option("--offset", f.offset, "matching episodes to skip")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
}

}  // namespace qualm::tools
