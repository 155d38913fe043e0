#include "uq/metrics.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>
#include <random>
#include <stdexcept>

namespace qualm::uq {
namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

void check_same_size(std::size_t a, std::size_t b, const char* what) {
  if (a != b)
    throw std::invalid_argument(std::string(what) + ": scores and labels differ in length");
}

// Mann-Whitney AUC from separate failure and success score lists (sorted in place).
double auc_from_groups(std::vector<double>& fail, std::vector<double>& ok) {
  if (fail.empty() || ok.empty()) return kNaN;
  std::sort(fail.begin(), fail.end());
  std::sort(ok.begin(), ok.end());
  // For each failure score f: successes strictly below count 1, equal count 1/2.
  double u = 0.0;
  std::size_t below = 0, not_above = 0;
  for (double f : fail) {
    while (below < ok.size() && ok[below] < f) ++below;
    if (not_above < below) not_above = below;
    while (not_above < ok.size() && ok[not_above] <= f) ++not_above;
    u += double(below) + 0.5 * double(not_above - below);
  }
  return u / (double(fail.size()) * double(ok.size()));
}

void split_by_label(std::span<const double> scores, std::span<const std::uint8_t> failure,
                    std::vector<double>& fail, std::vector<double>& ok) {
  fail.clear();
  ok.clear();
  for (std::size_t i = 0; i < scores.size(); ++i) (failure[i] ? fail : ok).push_back(scores[i]);
}

double percentile(std::vector<double> v, double q) {
  if (v.empty()) return kNaN;
  std::sort(v.begin(), v.end());
  // Linear interpolation between closest ranks (numpy's default).
  const double pos = q * double(v.size() - 1);
  const std::size_t lo = std::size_t(std::floor(pos));
  const std::size_t hi = std::min(lo + 1, v.size() - 1);
  return v[lo] + (pos - double(lo)) * (v[hi] - v[lo]);
}

double median(std::vector<double> v) { return percentile(std::move(v), 0.5); }

// Indices of failures and successes, for stratified resampling.
struct Strata {
  std::vector<std::size_t> fail, ok;
};

Strata strata_of(std::span<const std::uint8_t> failure) {
  Strata s;
  for (std::size_t i = 0; i < failure.size(); ++i) (failure[i] ? s.fail : s.ok).push_back(i);
  return s;
}

void resample(const std::vector<std::size_t>& from, std::mt19937_64& rng,
              std::vector<std::size_t>& out) {
  std::uniform_int_distribution<std::size_t> pick(0, from.size() - 1);
  out.resize(from.size());
  for (auto& i : out) i = from[pick(rng)];
}

}  // namespace

std::vector<RocPoint> roc_curve(std::span<const double> scores,
                                std::span<const std::uint8_t> failure) {
  check_same_size(scores.size(), failure.size(), "roc_curve");
  std::vector<std::size_t> order(scores.size());
  std::iota(order.begin(), order.end(), 0);
  std::sort(order.begin(), order.end(), [&](auto a, auto b) { return scores[a] > scores[b]; });
  const double n_fail = double(std::count(failure.begin(), failure.end(), 1));
  const double n_ok = double(scores.size()) - n_fail;
  std::vector<RocPoint> curve{{std::numeric_limits<double>::infinity(), 0.0, 0.0}};
  double tp = 0, fp = 0;
  for (std::size_t i = 0; i < order.size();) {
    const double threshold = scores[order[i]];
    // All episodes tied at this score cross together.
    for (; i < order.size() && scores[order[i]] == threshold; ++i)
      (failure[order[i]] ? tp : fp) += 1;
    curve.push_back({threshold, n_ok > 0 ? fp / n_ok : kNaN, n_fail > 0 ? tp / n_fail : kNaN});
  }
  return curve;
}

double auc(std::span<const double> scores, std::span<const std::uint8_t> failure) {
  check_same_size(scores.size(), failure.size(), "auc");
  std::vector<double> fail, ok;
  split_by_label(scores, failure, fail, ok);
  return auc_from_groups(fail, ok);
}

Interval bootstrap_auc_ci(std::span<const double> scores, std::span<const std::uint8_t> failure,
                          int resamples, double level, std::uint64_t seed) {
  check_same_size(scores.size(), failure.size(), "bootstrap_auc_ci");
  const Strata strata = strata_of(failure);
  if (strata.fail.empty() || strata.ok.empty()) return {kNaN, kNaN};
  std::mt19937_64 rng(seed);
  std::vector<double> aucs;
  aucs.reserve(resamples);
  std::vector<std::size_t> fi, oi;
  std::vector<double> fail, ok;
  for (int r = 0; r < resamples; ++r) {
    resample(strata.fail, rng, fi);
    resample(strata.ok, rng, oi);
    fail.clear();
    ok.clear();
    for (auto i : fi) fail.push_back(scores[i]);
    for (auto i : oi) ok.push_back(scores[i]);
    aucs.push_back(auc_from_groups(fail, ok));
  }
  const double tail = (1.0 - level) / 2.0;
  return {percentile(aucs, tail), percentile(aucs, 1.0 - tail)};
}

PairedAucComparison compare_auc_paired(std::span<const double> scores_a,
                                       std::span<const double> scores_b,
                                       std::span<const std::uint8_t> failure, int resamples,
                                       double level, std::uint64_t seed) {
  check_same_size(scores_a.size(), failure.size(), "compare_auc_paired");
  check_same_size(scores_b.size(), failure.size(), "compare_auc_paired");
  PairedAucComparison out;
  out.auc_a = auc(scores_a, failure);
  out.auc_b = auc(scores_b, failure);
  out.difference = out.auc_a - out.auc_b;
  const Strata strata = strata_of(failure);
  if (strata.fail.empty() || strata.ok.empty()) {
    out.difference_ci = {kNaN, kNaN};
    out.p_a_not_better = kNaN;
    return out;
  }
  std::mt19937_64 rng(seed);
  std::vector<double> diffs;
  diffs.reserve(resamples);
  std::vector<std::size_t> fi, oi;
  std::vector<double> fa, oa, fb, ob;
  int not_better = 0;
  for (int r = 0; r < resamples; ++r) {
    resample(strata.fail, rng, fi);
    resample(strata.ok, rng, oi);
    fa.clear(), oa.clear(), fb.clear(), ob.clear();
    for (auto i : fi) fa.push_back(scores_a[i]), fb.push_back(scores_b[i]);
    for (auto i : oi) oa.push_back(scores_a[i]), ob.push_back(scores_b[i]);
    const double d = auc_from_groups(fa, oa) - auc_from_groups(fb, ob);
    diffs.push_back(d);
    if (d <= 0.0) ++not_better;
  }
  const double tail = (1.0 - level) / 2.0;
  out.difference_ci = {percentile(diffs, tail), percentile(diffs, 1.0 - tail)};
  out.p_a_not_better = double(not_better) / double(resamples);
  return out;
}

ConformalThreshold conformal_threshold(std::span<const double> success_scores, double alpha) {
  if (!(alpha > 0.0 && alpha < 1.0)) {
    throw std::invalid_argument("conformal_threshold: alpha must be in (0, 1)");
  }
  ConformalThreshold t;
  t.n = int(success_scores.size());
  // (N+1)(1-alpha) computed with a tiny tolerance so that e.g. N=19, alpha=0.05 gives
  // exactly rank 19 rather than 20 from floating-point noise.
  t.rank = int(std::ceil(double(t.n + 1) * (1.0 - alpha) - 1e-9));
  if (t.rank > t.n) {
    t.delta = std::numeric_limits<double>::infinity();
    t.finite = false;
    const int needed = int(std::ceil((1.0 - alpha) / alpha - 1e-9));
    t.note = "only " + std::to_string(t.n) +
             " calibration successes; alpha = " + std::to_string(alpha) + " needs at least " +
             std::to_string(needed) + ", so the threshold is +inf (no alerts)";
    return t;
  }
  std::vector<double> sorted(success_scores.begin(), success_scores.end());
  std::nth_element(sorted.begin(), sorted.begin() + (t.rank - 1), sorted.end());
  t.delta = sorted[t.rank - 1];
  t.finite = std::isfinite(t.delta);
  return t;
}

DetectionMetrics detection_metrics(std::span<const AlertedEpisode> episodes) {
  DetectionMetrics m;
  std::vector<double> times;
  for (const auto& e : episodes) {
    const bool alerted = e.first_alert_step >= 0;
    if (e.failure) {
      if (alerted) {
        ++m.true_positives;
        times.push_back(e.length > 0 ? double(e.first_alert_step) / double(e.length) : kNaN);
      } else {
        ++m.false_negatives;
      }
    } else {
      (alerted ? m.false_positives : m.true_negatives)++;
    }
  }
  const int failures = m.true_positives + m.false_negatives;
  const int successes = m.true_negatives + m.false_positives;
  m.tpr = failures ? double(m.true_positives) / failures : kNaN;
  m.tnr = successes ? double(m.true_negatives) / successes : kNaN;
  m.balanced_accuracy = 0.5 * (m.tpr + m.tnr);
  m.median_detection_time = median(times);
  m.mean_detection_time =
      times.empty() ? kNaN
                    : std::accumulate(times.begin(), times.end(), 0.0) / double(times.size());
  return m;
}

}  // namespace qualm::uq
