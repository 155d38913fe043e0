// The fused detector: one label-free score from several detectors' running episode scores,
// by way of conformal p-values against the episode scores of successful calibration
// episodes. Shared by the offline evaluation (eval/) and the uncertainty service, so the
// two compute the same number. Pure computation, no I/O.
//
// For a member detector m with reference scores r_1..r_n (Eq. 7 on n calibration
// successes) and the running max S_m(t) of its U_t in the current episode, the conformal
// p-value is p_m(t) = (1 + #{i : r_i >= S_m(t)}) / (n + 1). S_m only grows, so p_m(t) only
// falls, and p_m at the end of an episode is the episode's p-value: for a new success
// exchangeable with the calibration ones, P(p_m <= a) <= a for every a.
//
// Rules, as the fused statistic f(t) (grows with t like a running max):
//  - bonferroni: f = -ln(min(1, M * min_m p_m)). Alerting when f > -ln(alpha) means some
//    member's p-value fell below alpha / M, so by the union bound a new success alerts
//    with probability <= alpha, whatever the dependence between the members. No extra
//    calibration: the threshold is -ln(alpha).
//  - fisher: f = -2 * sum_m ln p_m. Its null distribution depends on how the members
//    correlate, so its threshold is itself calibrated (fisher_threshold) and its
//    false-alarm rate must be checked on held-out successes.
#pragma once

#include "uq/metrics.hpp"

#include <span>
#include <string>
#include <vector>

namespace qualm::uq {

enum class FusionRule { bonferroni, fisher };

/// "bonferroni" | "fisher"; parse_fusion_rule throws std::invalid_argument otherwise.
std::string to_string(FusionRule rule);
FusionRule parse_fusion_rule(const std::string& name);

/// One member detector: its name (for messages) and the Eq. 7 episode scores of the
/// calibration successes, any order (sorted on construction of a Fusion).
struct FusionMember {
  std::string method;
  std::vector<double> reference;
};

/// (1 + #{r in sorted_reference : r >= score}) / (n + 1); 1 for an empty reference and for
/// a score of -inf (nothing observed yet). `sorted_reference` must be ascending.
double conformal_p_value(std::span<const double> sorted_reference, double score);

class Fusion {
 public:
  /// Throws std::invalid_argument without members, or for a member with an empty or
  /// non-finite reference (a NaN would make every p-value meaningless).
  Fusion(std::vector<FusionMember> members, FusionRule rule = FusionRule::bonferroni);

  /// f from the members' running scores (same order as the members; -inf: none yet).
  /// Throws std::invalid_argument if the count differs.
  double statistic(std::span<const double> running_scores) const;
  /// Each member's p-value for these running scores.
  std::vector<double> p_values(std::span<const double> running_scores) const;
  /// f over an episode, query by query: member m's windowed trace U_m(t) is windows[m];
  /// all traces have the same length. f(t) uses the running max of each up to t.
  std::vector<double> trace(const std::vector<std::span<const double>>& windows) const;

  const std::vector<FusionMember>& members() const { return members_; }
  FusionRule rule() const { return rule_; }

 private:
  std::vector<FusionMember> members_;  // references sorted ascending
  FusionRule rule_;
};

/// The alert threshold on f for target false-alarm rate alpha. Bonferroni: -ln(alpha),
/// exact (see above), with n the smallest reference. Fisher: the split-conformal threshold
/// (conformal_threshold) of f over `held_back`, the members' episode scores of successes
/// NOT in the references (held_back[i][m]: episode i, member m); without them Fisher has
/// no threshold (finite = false).
ConformalThreshold fusion_threshold(const Fusion& fusion, double alpha,
                                    const std::vector<std::vector<double>>& held_back = {});

}  // namespace qualm::uq
