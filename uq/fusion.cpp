#include "uq/fusion.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>

namespace qualm::uq {

std::string to_string(FusionRule rule) {
  return rule == FusionRule::fisher ? "fisher" : "bonferroni";
}

FusionRule parse_fusion_rule(const std::string& name) {
  if (name == "bonferroni") return FusionRule::bonferroni;
  if (name == "fisher") return FusionRule::fisher;
  throw std::invalid_argument("fusion rule '" + name + "': use bonferroni or fisher");
}

double conformal_p_value(std::span<const double> sorted_reference, double score) {
  if (std::isnan(score)) return 1.0;
  // #{r >= score} = n - (index of the first r >= score).
  const auto first = std::lower_bound(sorted_reference.begin(), sorted_reference.end(), score);
  const double at_least = double(sorted_reference.end() - first);
  return (1.0 + at_least) / (double(sorted_reference.size()) + 1.0);
}

Fusion::Fusion(std::vector<FusionMember> members, FusionRule rule)
    : members_(std::move(members)), rule_(rule) {
  if (members_.empty()) throw std::invalid_argument("fusion: needs at least one member");
  for (auto& m : members_) {
    if (m.reference.empty()) {
      throw std::invalid_argument("fusion: member '" + m.method +
                                  "' has no calibration successes to compare with");
    }
    for (double r : m.reference) {
      if (!std::isfinite(r)) {
        throw std::invalid_argument("fusion: member '" + m.method +
                                    "' has a non-finite reference score");
      }
    }
    std::sort(m.reference.begin(), m.reference.end());
  }
}

std::vector<double> Fusion::p_values(std::span<const double> running_scores) const {
  if (running_scores.size() != members_.size()) {
    throw std::invalid_argument("fusion: got " + std::to_string(running_scores.size()) +
                                " scores for " + std::to_string(members_.size()) + " members");
  }
  std::vector<double> p(members_.size());
  for (std::size_t m = 0; m < members_.size(); ++m) {
    p[m] = conformal_p_value(members_[m].reference, running_scores[m]);
  }
  return p;
}

double Fusion::statistic(std::span<const double> running_scores) const {
  const std::vector<double> p = p_values(running_scores);
  if (rule_ == FusionRule::bonferroni) {
    const double smallest = *std::min_element(p.begin(), p.end());
    return -std::log(std::min(1.0, double(p.size()) * smallest));
  }
  double sum = 0.0;
  for (double v : p) sum += -2.0 * std::log(v);
  return sum;
}

std::vector<double> Fusion::trace(const std::vector<std::span<const double>>& windows) const {
  if (windows.size() != members_.size()) {
    throw std::invalid_argument("fusion: got " + std::to_string(windows.size()) + " traces for " +
                                std::to_string(members_.size()) + " members");
  }
  const std::size_t length = windows.front().size();
  for (const auto& w : windows) {
    if (w.size() != length) throw std::invalid_argument("fusion: traces differ in length");
  }
  std::vector<double> running(members_.size(), -std::numeric_limits<double>::infinity());
  std::vector<double> out;
  out.reserve(length);
  for (std::size_t t = 0; t < length; ++t) {
    for (std::size_t m = 0; m < members_.size(); ++m) {
      running[m] = std::max(running[m], windows[m][t]);
    }
    out.push_back(statistic(running));
  }
  return out;
}

ConformalThreshold fusion_threshold(const Fusion& fusion, double alpha,
                                    const std::vector<std::vector<double>>& held_back) {
  if (!(alpha > 0.0 && alpha < 1.0)) {
    throw std::invalid_argument("fusion_threshold: alpha must be in (0, 1)");
  }
  if (fusion.rule() == FusionRule::bonferroni) {
    ConformalThreshold t;
    t.delta = -std::log(alpha);
    t.finite = true;
    t.n = int(fusion.members().front().reference.size());
    for (const auto& m : fusion.members()) t.n = std::min(t.n, int(m.reference.size()));
    // The smallest p-value a member can reach is 1 / (n + 1); below alpha / M needs
    // n + 1 > M / alpha, or the fused detector can never alert.
    const double members = double(fusion.members().size());
    if (double(t.n) + 1.0 <= members / alpha) {
      t.delta = std::numeric_limits<double>::infinity();
      t.finite = false;
      t.note = "needs more than " + std::to_string(int(std::ceil(members / alpha)) - 1) +
               " calibration successes per member at this alpha";
    }
    return t;
  }
  if (held_back.empty()) {
    ConformalThreshold t;
    t.delta = std::numeric_limits<double>::infinity();
    t.note = "fisher needs held-back calibration successes";
    return t;
  }
  std::vector<double> statistics;
  statistics.reserve(held_back.size());
  for (const auto& scores : held_back) statistics.push_back(fusion.statistic(scores));
  return conformal_threshold(statistics, alpha);
}

}  // namespace qualm::uq
