// Shards of one evaluation run, so several machines share it: `qualm eval run --shard I/N`
// rolls out the specs whose index in the run's spec list is I modulo N (interleaved, so
// each shard gets its share of every suite), and `qualm eval merge` joins the N run
// directories into the one an unsharded run would have written (docs/scaling.md).
#pragma once

#include "eval/rollout.hpp"

#include <nlohmann/json.hpp>

#include <optional>
#include <string>
#include <vector>

namespace qualm::eval {

struct Shard {
  int index = 0;  // 0-based, below count
  int count = 1;
  std::string text() const;  // "I/N"
};

/// Parses "I/N" (integers, 0 <= I < N). Throws std::invalid_argument saying what is wrong.
Shard parse_shard(const std::string& text);

/// The specs of `shard`: those whose index i in `specs` has i % count == index, in order.
std::vector<EpisodeSpec> shard_specs(const std::vector<EpisodeSpec>& specs, const Shard& shard);

/// Where two JSON values first differ (object keys in order, one level per key).
struct JsonDifference {
  std::string path;  // dotted: "K", "scenes.goal-pos"
  std::string a, b;  // the values there, as JSON text ("absent" for a missing key)
};
/// nullopt when `a == b`.
std::optional<JsonDifference> first_difference(const nlohmann::json& a, const nlohmann::json& b);

}  // namespace qualm::eval
