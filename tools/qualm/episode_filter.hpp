// The episode filter flags shared by the verbs that select episodes from a database
// (`qualm query episodes`, `qualm replay`): one spelling and one meaning for each.
#pragma once

#include "storage/query.hpp"

#include <CLI/CLI.hpp>

#include <cstdint>
#include <string>

namespace qualm::tools {

struct EpisodeFilterFlags {
  storage::EpisodeFilter filter;
  std::string alerted;  // "", "yes", "no"

  /// The filter with the flags that need translating applied.
  storage::EpisodeFilter resolved() const {
    storage::EpisodeFilter f = filter;
    if (alerted == "yes") f.alerted = true;
    if (alerted == "no") f.alerted = false;
    return f;
  }
};

/// Adds --robot, --suite, --shift, --task, --outcome, --model, --score-method,
/// --min-score, --max-score, --alerted, --since-ns, --until-ns, --limit and --offset.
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
                 "perturbation | sampling: what --min/--max-score use")
      ->capture_default_str()
      ->check(CLI::IsMember({"perturbation", "sampling"}));
  app.add_option("--min-score", f.min_score, "episode score (Eq. 7) at least");
  app.add_option("--max-score", f.max_score, "episode score at most");
  app.add_option("--alerted", flags.alerted, "yes | no")->check(CLI::IsMember({"yes", "no"}));
  // The database stores times as int64: a larger value would wrap to a negative one.
  const auto ns = CLI::Range(std::uint64_t(0), std::uint64_t(INT64_MAX));
  app.add_option("--since-ns", f.since_ns, "started at or after (ns since the epoch)")->check(ns);
  app.add_option("--until-ns", f.until_ns, "started at or before (ns since the epoch)")->check(ns);
  app.add_option("--limit", f.limit, "episodes at most (1..10000)")
      ->capture_default_str()
      ->check(CLI::Range(1, 10000));
  app.add_option("--offset", f.offset, "matching episodes to skip")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
}

}  // namespace qualm::tools
