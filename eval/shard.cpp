#include "eval/shard.hpp"

#include <charconv>
#include <set>
#include <stdexcept>

namespace qualm::eval {

namespace {

// A non-negative decimal integer, the whole of `s`.
std::optional<int> parse_count(std::string_view s) {
  int v = 0;
  const auto [end, ec] = std::from_chars(s.data(), s.data() + s.size(), v);
  if (s.empty() || ec != std::errc() || end != s.data() + s.size() || v < 0) return std::nullopt;
  return v;
}

void difference_at(const nlohmann::json& a, const nlohmann::json& b, const std::string& path,
                   std::optional<JsonDifference>& out) {
  if (a == b) return;
  if (a.is_object() && b.is_object()) {
    std::set<std::string> keys;
    for (const auto& [k, v] : a.items()) keys.insert(k);
    for (const auto& [k, v] : b.items()) keys.insert(k);
    for (const auto& k : keys) {
      const std::string at = path.empty() ? k : path + "." + k;
      if (!a.contains(k) || !b.contains(k)) {
        out = JsonDifference{at, a.contains(k) ? a[k].dump() : "absent",
                             b.contains(k) ? b[k].dump() : "absent"};
        return;
      }
      difference_at(a[k], b[k], at, out);
      if (out) return;
    }
    return;
  }
  out = JsonDifference{path, a.dump(), b.dump()};
}

}  // namespace

std::string Shard::text() const { return std::to_string(index) + "/" + std::to_string(count); }

Shard parse_shard(const std::string& text) {
  const auto slash = text.find('/');
  if (slash == std::string::npos)
    throw std::invalid_argument("expected I/N, the 0-based shard index and the shard count");
  const auto index = parse_count(std::string_view(text).substr(0, slash));
  const auto count = parse_count(std::string_view(text).substr(slash + 1));
  if (!index || !count)
    throw std::invalid_argument("expected I/N with non-negative integers I and N");
  if (*count < 1) throw std::invalid_argument("the shard count N must be at least 1");
  if (*index >= *count)
    throw std::invalid_argument("the shard index is 0-based: I must be 0.." +
                                std::to_string(*count - 1));
  return {*index, *count};
}

std::vector<EpisodeSpec> shard_specs(const std::vector<EpisodeSpec>& specs, const Shard& shard) {
  std::vector<EpisodeSpec> out;
  for (std::size_t i = std::size_t(shard.index); i < specs.size(); i += std::size_t(shard.count))
    out.push_back(specs[i]);
  return out;
}

std::optional<JsonDifference> first_difference(const nlohmann::json& a, const nlohmann::json& b) {
  std::optional<JsonDifference> out;
  difference_at(a, b, "", out);
  return out;
}

}  // namespace qualm::eval
