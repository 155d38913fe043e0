#include "eval/report.hpp"

#include "base/table.hpp"
#include "uq/uncertainty.hpp"

#include <algorithm>
#include <cmath>
#include <fstream>
#include <limits>
#include <map>
#include <optional>
#include <set>
#include <stdexcept>
#include <tuple>

namespace qualm::eval {
namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

const MethodEpisodeScore* find_score(const EpisodeOutcome& e, const std::string& method, int K,
                                     float sigma) {
  for (const auto& s : e.scores) {
    // Perturbation and fused have a sigma; consistency (K = 0) is found whatever K is
    // asked: it has one score per episode.
    if (s.method == method && (method == "consistency" || s.K == K) &&
        ((method != "perturbation" && method != "fused") || std::abs(s.sigma - sigma) < 1e-6f)) {
      return &s;
    }
  }
  return nullptr;
}

// Scores and failure labels of episodes that have this (method, K, sigma).
void collect(const std::vector<EpisodeOutcome>& episodes, const std::string& method, int K,
             float sigma, bool early, std::vector<double>& scores,
             std::vector<std::uint8_t>& failure) {
  scores.clear();
  failure.clear();
  for (const auto& e : episodes) {
    if (const auto* s = find_score(e, method, K, sigma)) {
      scores.push_back(early ? s->early : s->full);
      failure.push_back(!e.success);
    }
  }
}

AucSummary summarise(const std::vector<double>& scores, const std::vector<std::uint8_t>& failure,
                     const ReportConfig& c) {
  return {uq::auc(scores, failure),
          uq::bootstrap_auc_ci(scores, failure, c.bootstrap, 0.95, c.seed)};
}

nlohmann::json num(double v) { return std::isfinite(v) ? nlohmann::json(v) : nlohmann::json(); }
nlohmann::json interval(const uq::Interval& i) { return {num(i.low), num(i.high)}; }

// The U_t series an outcome keeps for a method: K_max at the main sigma, consistency's,
// or fused's f(t).
const std::vector<double>& stored_windows(const EpisodeOutcome& e, const std::string& method) {
  if (method == "perturbation") return e.window_perturbation;
  if (method == "sampling") return e.window_sampling;
  if (method == "fused") return e.window_fused;
  return e.window_consistency;
}

double max_of(const std::vector<double>& windows) {
  return windows.empty() ? -std::numeric_limits<double>::infinity()
                         : *std::max_element(windows.begin(), windows.end());
}

std::string shift_of(const std::string& suite) {
  const auto dash = suite.find('-');
  return dash == std::string::npos ? "" : suite.substr(dash + 1);
}

}  // namespace

double method_auc(const std::vector<EpisodeOutcome>& episodes, const std::string& method, int K,
                  float sigma, bool early) {
  std::vector<double> scores;
  std::vector<std::uint8_t> failure;
  collect(episodes, method, K, sigma, early, scores, failure);
  return scores.empty() ? kNaN : uq::auc(scores, failure);
}

std::vector<SuiteRow> table1(const std::vector<EpisodeOutcome>& unordered, const ReportConfig& c) {
  // The bootstrap resamples by position, so the episodes go in one canonical order: a run's
  // episodes.jsonl is in the order its threads finished, and the CIs must not depend on it.
  std::vector<EpisodeOutcome> episodes = unordered;
  std::stable_sort(episodes.begin(), episodes.end(), [](const auto& a, const auto& b) {
    return std::tie(a.spec.suite, a.spec.task, a.spec.seed) <
           std::tie(b.spec.suite, b.spec.task, b.spec.seed);
  });
  std::vector<std::string> suites;
  for (const auto& e : unordered) {
    if (std::find(suites.begin(), suites.end(), e.spec.suite) == suites.end())
      suites.push_back(e.spec.suite);
  }
  auto row_of = [&](const std::string& name, const std::vector<EpisodeOutcome>& mine) {
    SuiteRow row;
    row.suite = name;
    row.episodes = int(mine.size());
    for (const auto& e : mine) row.successes += e.success;
    row.success_rate = row.episodes ? double(row.successes) / row.episodes : kNaN;
    std::vector<double> sp, ss, sp_early, ss_early;
    std::vector<std::uint8_t> fp, fs;
    collect(mine, "perturbation", c.K, c.sigma, false, sp, fp);
    collect(mine, "perturbation", c.K, c.sigma, true, sp_early, fp);
    collect(mine, "sampling", c.K, 0, false, ss, fs);
    collect(mine, "sampling", c.K, 0, true, ss_early, fs);
    row.perturbation = {summarise(sp, fp, c), summarise(sp_early, fp, c)};
    const MethodSummary none{{kNaN, {kNaN, kNaN}}, {kNaN, {kNaN, kNaN}}};
    std::vector<double> sc, sc_early;
    std::vector<std::uint8_t> fc;
    collect(mine, "consistency", 0, 0, false, sc, fc);
    collect(mine, "consistency", 0, 0, true, sc_early, fc);
    // Every episode has a perturbation score; consistency is shown only when every episode
    // has one too (not for runs made before it, or with open_loop = H), so it is paired.
    if (!sc.empty() && sc.size() == sp.size()) {
      row.consistency = {summarise(sc, fc, c), summarise(sc_early, fc, c)};
      row.consistency_full = uq::compare_auc_paired(sc, sp, fc, c.bootstrap, 0.95, c.seed);
      row.consistency_early =
          uq::compare_auc_paired(sc_early, sp_early, fc, c.bootstrap, 0.95, c.seed);
    } else {
      row.consistency = none;
      row.consistency_full.difference = row.consistency_early.difference = kNaN;
    }
    if (!ss.empty()) {
      row.sampling = {summarise(ss, fs, c), summarise(ss_early, fs, c)};
      row.paired_full = uq::compare_auc_paired(sp, ss, fp, c.bootstrap, 0.95, c.seed);
      row.paired_early = uq::compare_auc_paired(sp_early, ss_early, fp, c.bootstrap, 0.95, c.seed);
    } else {
      row.sampling = none;
      row.paired_full.difference = row.paired_early.difference = kNaN;
    }
    std::vector<double> sf, sf_early;
    std::vector<std::uint8_t> ff;
    collect(mine, "fused", c.K, c.sigma, false, sf, ff);
    collect(mine, "fused", c.K, c.sigma, true, sf_early, ff);
    if (!sf.empty() && sf.size() == sp.size()) {
      row.fused = {summarise(sf, ff, c), summarise(sf_early, ff, c)};
      // Sampling is the baseline only when it is strictly ahead (and paired: it exists).
      const bool versus_sampling =
          ss.size() == sp.size() && row.sampling.full.auc > row.perturbation.full.auc;
      row.fused_versus = versus_sampling ? "sampling" : "perturbation";
      row.fused_full =
          uq::compare_auc_paired(sf, versus_sampling ? ss : sp, ff, c.bootstrap, 0.95, c.seed);
      row.fused_early = uq::compare_auc_paired(sf_early, versus_sampling ? ss_early : sp_early, ff,
                                               c.bootstrap, 0.95, c.seed);
    } else {
      row.fused = none;
      row.fused_full.difference = row.fused_early.difference = kNaN;
    }
    return row;
  };
  std::vector<SuiteRow> rows;
  for (const auto& suite : suites) {
    std::vector<EpisodeOutcome> mine;
    for (const auto& e : episodes) {
      if (e.spec.suite == suite) mine.push_back(e);
    }
    rows.push_back(row_of(suite, mine));
  }
  // All suites together: scores are comparable across suites (one model, one threshold
  // in deployment), and pooling gives both classes when single suites lack one.
  if (suites.size() > 1) rows.push_back(row_of("pooled", episodes));
  return rows;
}

std::vector<int> ks_of(const std::vector<EpisodeOutcome>& episodes) {
  std::set<int> ks;
  for (const auto& e : episodes) {
    for (const auto& s : e.scores) {
      if (s.method != "consistency" && s.method != "fused") ks.insert(s.K);
    }
  }
  return {ks.begin(), ks.end()};
}

std::vector<float> sigmas_of(const std::vector<EpisodeOutcome>& episodes) {
  std::set<float> sigmas;
  for (const auto& e : episodes) {
    for (const auto& s : e.scores) {
      if (s.method == "perturbation") sigmas.insert(s.sigma);
    }
  }
  return {sigmas.begin(), sigmas.end()};
}

int first_alert_step(const std::vector<double>& windows, const std::vector<int>& steps,
                     double delta) {
  for (std::size_t i = 0; i < windows.size() && i < steps.size(); ++i) {
    if (windows[i] > delta) return steps[i];
  }
  return -1;
}

std::vector<std::string> fusion_members(const std::vector<EpisodeOutcome>& episodes) {
  std::vector<std::string> members{"perturbation"};
  for (const std::string method : {"sampling", "consistency"}) {
    const bool everywhere =
        !episodes.empty() && std::all_of(episodes.begin(), episodes.end(), [&](const auto& e) {
          return !stored_windows(e, method).empty();
        });
    if (everywhere) members.push_back(method);
  }
  return members;
}

uq::Fusion make_fusion(const std::vector<EpisodeOutcome>& calibration,
                       const std::vector<std::string>& members, uq::FusionRule rule,
                       const std::function<bool(const EpisodeOutcome&)>& take) {
  std::vector<uq::FusionMember> list;
  for (const auto& method : members) {
    uq::FusionMember m{method, {}};
    for (const auto& e : calibration) {
      if (!e.success || (take && !take(e))) continue;
      const auto& w = stored_windows(e, method);
      if (!w.empty()) m.reference.push_back(max_of(w));
    }
    if (m.reference.empty()) {
      throw std::invalid_argument("the calibration run has no success with " + method +
                                  " scores to fuse against");
    }
    list.push_back(std::move(m));
  }
  return uq::Fusion(std::move(list), rule);
}

namespace {

std::vector<double> fused_trace(const EpisodeOutcome& e, const uq::Fusion& fusion) {
  std::vector<std::span<const double>> windows;
  for (const auto& m : fusion.members()) windows.emplace_back(stored_windows(e, m.method));
  return fusion.trace(windows);
}

}  // namespace

std::function<bool(const EpisodeOutcome&)> deployed_references(uq::FusionRule rule) {
  if (rule == uq::FusionRule::bonferroni) return {};
  return [](const EpisodeOutcome& e) { return e.spec.seed % 2 == 0; };
}

void add_fused(std::vector<EpisodeOutcome>& episodes, const uq::Fusion& fusion,
               double early_fraction) {
  for (auto& e : episodes) {
    e.window_fused = fused_trace(e, fusion);
    std::erase_if(e.scores, [&](const auto& s) {
      return s.method == "fused" && s.K == e.K && std::abs(s.sigma - e.sigma) < 1e-6f;
    });
    e.scores.push_back(
        {"fused", e.K, e.sigma, uq::episode_score(e.window_fused),
         uq::early_episode_score(e.window_fused, e.query_steps, e.max_steps, early_fraction)});
  }
}

void add_fused_at_other_settings(std::vector<EpisodeOutcome>& episodes,
                                 const std::vector<EpisodeOutcome>& calibration,
                                 const std::vector<std::string>& members, uq::FusionRule rule,
                                 const std::function<bool(const EpisodeOutcome&)>& take) {
  // (K, sigma) of every perturbation score but the main one (add_fused has that).
  std::set<std::pair<int, float>> settings;
  for (const auto& e : episodes)
    for (const auto& s : e.scores)
      if (s.method == "perturbation" && !(s.K == e.K && std::abs(s.sigma - e.sigma) < 1e-6f))
        settings.insert({s.K, s.sigma});
  auto member_score = [](const EpisodeOutcome& e, const std::string& method, int K, float sigma,
                         bool early) -> std::optional<double> {
    const MethodEpisodeScore* s = find_score(e, method, K, sigma);
    if (!s) return std::nullopt;
    return early ? s->early : s->full;
  };
  for (const auto& [K, sigma] : settings) {
    std::vector<uq::FusionMember> list;
    for (const auto& method : members) {
      uq::FusionMember m{method, {}};
      for (const auto& e : calibration) {
        if (!e.success || (take && !take(e))) continue;
        if (auto v = member_score(e, method, K, sigma, false); v && std::isfinite(*v))
          m.reference.push_back(*v);
      }
      if (m.reference.empty()) break;
      list.push_back(std::move(m));
    }
    if (list.size() != members.size()) continue;  // the calibration run lacks this setting
    const uq::Fusion fusion(std::move(list), rule);
    for (auto& e : episodes) {
      std::vector<double> full, early;
      for (const auto& method : members) {
        const auto f = member_score(e, method, K, sigma, false);
        const auto x = member_score(e, method, K, sigma, true);
        if (!f || !x) break;
        full.push_back(*f);
        early.push_back(*x);
      }
      if (full.size() != members.size()) continue;
      e.scores.push_back({"fused", K, sigma, fusion.statistic(full), fusion.statistic(early)});
    }
  }
}

void rewindow(std::vector<EpisodeOutcome>& episodes, int window, int consistency_window,
              double early_fraction) {
  for (auto& e : episodes) {
    if (e.chunk_perturbation.empty()) {
      throw std::invalid_argument("episode " + e.spec.key() +
                                  " has no per-query traces to re-window (a run made before "
                                  "they were kept)");
    }
    std::vector<MethodEpisodeScore> kept;
    for (auto [method, chunks, windows] :
         {std::tuple{"perturbation", &e.chunk_perturbation, &e.window_perturbation},
          std::tuple{"sampling", &e.chunk_sampling, &e.window_sampling},
          std::tuple{"consistency", &e.chunk_consistency, &e.window_consistency}}) {
      if (chunks->empty()) continue;
      // Consistency keeps its own T_w unless one is given: re-windowing at the same T_w
      // reproduces the stored windows.
      const bool consistency = std::string(method) == "consistency";
      if (!consistency) e.window = window;
      if (consistency && consistency_window > 0) e.consistency_window = consistency_window;
      *windows = uq::windowed_scores(*chunks, consistency ? e.consistency_window : e.window);
      // The score of the stored window: K_max at the main sigma (find_score's matching).
      if (auto* s = const_cast<MethodEpisodeScore*>(find_score(e, method, e.K, e.sigma))) {
        s->full = uq::episode_score(*windows);
        s->early = uq::early_episode_score(*windows, e.query_steps, e.max_steps, early_fraction);
        kept.push_back(*s);
      }
    }
    e.scores = std::move(kept);
    e.window_fused.clear();
  }
}

namespace {

// The fused rows of the conformal table: references (and Fisher's threshold) from the
// calibration half of `nominal` only, false alarms on its held-out half.
void append_fused_rows(const std::vector<EpisodeOutcome>& nominal,
                       const std::vector<EpisodeOutcome>& shifted,
                       const std::vector<double>& alphas, uq::FusionRule rule,
                       std::vector<ConformalRow>& rows) {
  std::vector<EpisodeOutcome> both = nominal;
  both.insert(both.end(), shifted.begin(), shifted.end());
  if (nominal.empty() || shifted.empty()) return;
  const auto members = fusion_members(both);
  const bool fisher = rule == uq::FusionRule::fisher;
  // Fisher needs a second calibration set for its threshold: the even seeds split in two.
  auto reference = [&](const EpisodeOutcome& e) {
    return fisher ? e.spec.seed % 4 == 0 : e.spec.seed % 2 == 0;
  };
  std::optional<uq::Fusion> fusion;
  try {
    fusion = make_fusion(nominal, members, rule, reference);
  } catch (const std::invalid_argument&) {
    return;  // no calibration success to fuse against
  }
  std::vector<std::vector<double>> held_back;
  std::vector<double> heldout_scores;
  for (const auto& e : nominal) {
    if (!e.success) continue;
    if (e.spec.seed % 2 == 1) {
      heldout_scores.push_back(max_of(fused_trace(e, *fusion)));
    } else if (fisher && e.spec.seed % 4 == 2) {
      std::vector<double> scores;
      for (const auto& m : members) scores.push_back(max_of(stored_windows(e, m)));
      held_back.push_back(scores);
    }
  }
  std::vector<std::pair<const EpisodeOutcome*, std::vector<double>>> traces;
  for (const auto& e : shifted) traces.emplace_back(&e, fused_trace(e, *fusion));
  for (double alpha : alphas) {
    ConformalRow row;
    row.method = "fused";
    row.alpha = alpha;
    row.threshold = uq::fusion_threshold(*fusion, alpha, held_back);
    int alarms = 0;
    for (double v : heldout_scores) alarms += v > row.threshold.delta;
    row.heldout_n = int(heldout_scores.size());
    row.heldout_false_alarm =
        heldout_scores.empty() ? kNaN : double(alarms) / double(heldout_scores.size());
    std::map<std::string, std::vector<uq::AlertedEpisode>> by_suite;
    std::vector<uq::AlertedEpisode> pooled;
    for (const auto& [e, trace] : traces) {
      const uq::AlertedEpisode a{
          !e->success, first_alert_step(trace, e->query_steps, row.threshold.delta), e->length};
      by_suite[e->spec.suite].push_back(a);
      pooled.push_back(a);
    }
    for (const auto& [suite, list] : by_suite) row.by_suite[suite] = uq::detection_metrics(list);
    row.pooled = uq::detection_metrics(pooled);
    rows.push_back(row);
  }
}

}  // namespace

std::vector<ConformalRow> conformal(const std::vector<EpisodeOutcome>& nominal,
                                    const std::vector<EpisodeOutcome>& shifted,
                                    const std::vector<double>& alphas, uq::FusionRule rule) {
  std::vector<ConformalRow> rows;
  for (const std::string method : {"perturbation", "sampling", "consistency"}) {
    auto windows = [&](const EpisodeOutcome& e) -> const std::vector<double>& {
      return stored_windows(e, method);
    };
    auto episode_max = [&](const EpisodeOutcome& e) {
      const auto& w = windows(e);
      return w.empty() ? -std::numeric_limits<double>::infinity()
                       : *std::max_element(w.begin(), w.end());
    };
    std::vector<double> calibration;
    std::vector<const EpisodeOutcome*> heldout;
    bool have = false;
    for (const auto& e : nominal) {
      if (!e.success || windows(e).empty()) continue;
      have = true;
      if (e.spec.seed % 2 == 0) {
        calibration.push_back(episode_max(e));
      } else {
        heldout.push_back(&e);
      }
    }
    if (!have) continue;
    for (double alpha : alphas) {
      ConformalRow row;
      row.method = method;
      row.alpha = alpha;
      row.threshold = uq::conformal_threshold(calibration, alpha);
      int alarms = 0;
      for (const auto* e : heldout) alarms += episode_max(*e) > row.threshold.delta;
      row.heldout_n = int(heldout.size());
      row.heldout_false_alarm = heldout.empty() ? kNaN : double(alarms) / double(heldout.size());
      std::map<std::string, std::vector<uq::AlertedEpisode>> by_suite;
      std::vector<uq::AlertedEpisode> pooled;
      for (const auto& e : shifted) {
        if (windows(e).empty()) continue;
        const uq::AlertedEpisode a{
            !e.success, first_alert_step(windows(e), e.query_steps, row.threshold.delta), e.length};
        by_suite[e.spec.suite].push_back(a);
        pooled.push_back(a);
      }
      for (const auto& [suite, list] : by_suite) row.by_suite[suite] = uq::detection_metrics(list);
      row.pooled = uq::detection_metrics(pooled);
      rows.push_back(row);
    }
  }
  append_fused_rows(nominal, shifted, alphas, rule, rows);
  return rows;
}

void write_csv(const std::string& path, const std::vector<EpisodeOutcome>& episodes,
               const std::map<std::string, double>& thresholds) {
  std::ofstream out(path);
  if (!out) throw std::runtime_error("cannot write " + path);
  base::write_csv_record(
      out, {"episode_id", "suite", "shift", "task", "seed", "success", "length", "max_steps",
            "method", "K", "sigma", "score_full", "score_early", "first_alert_step"});
  auto number = [](const char* format, double v) {
    char buf[64];
    std::snprintf(buf, sizeof buf, format, v);
    return std::string(buf);
  };
  for (const auto& e : episodes) {
    for (const auto& s : e.scores) {
      // The stored windows are those of K_max at the main sigma (and consistency's, which
      // has neither): alerts only for those.
      std::string alert;
      const bool stored = s.method == "consistency" ||
                          (s.K == e.K && (s.method == "sampling" || s.sigma == e.sigma));
      if (auto t = thresholds.find(s.method); t != thresholds.end() && stored) {
        alert =
            std::to_string(first_alert_step(stored_windows(e, s.method), e.query_steps, t->second));
      }
      base::write_csv_record(
          out,
          {e.spec.key(), e.spec.suite.substr(0, e.spec.suite.find('-')), shift_of(e.spec.suite),
           std::to_string(e.spec.task), std::to_string(e.spec.seed), std::to_string(int(e.success)),
           std::to_string(e.length), std::to_string(e.max_steps), s.method, std::to_string(s.K),
           number("%g", double(s.sigma)), number("%.9g", s.full), number("%.9g", s.early), alert});
    }
  }
}

uq::Calibration make_calibration(const std::vector<EpisodeOutcome>& nominal,
                                 const std::vector<double>& alphas, int window,
                                 const std::string& model_id, uq::FusionRule rule) {
  uq::Calibration c;
  c.model_id = model_id;
  c.fusion = rule;
  // Every (method, K, sigma) the run scored on the same rollouts: a deployment may run
  // any K <= K_max or a swept sigma, and each needs its own threshold. The executed
  // chunk does not depend on them, so the successes are the same episodes for all.
  // Each list is keyed by the episode's index in `nominal`: Fisher's threshold needs a
  // split by seed, and the members' scores of the same episode.
  using Key = std::tuple<std::string, int, float>;
  using Scores = std::map<std::size_t, double>;
  std::map<Key, Scores> scores;
  for (std::size_t i = 0; i < nominal.size(); ++i) {
    const auto& e = nominal[i];
    if (!e.success) continue;
    for (const auto& s : e.scores) {
      if (s.method == "fused" || !std::isfinite(s.full)) continue;
      const float sigma = s.method == "perturbation" ? s.sigma : 0.f;
      scores[{s.method, s.K, sigma}][i] = s.full;
    }
  }
  auto values = [&](const Scores& list, int parity) {
    std::vector<double> v;
    for (const auto& [i, score] : list)
      if (parity < 0 || int(nominal[i].spec.seed % 2) == parity) v.push_back(score);
    return v;
  };
  // Consistency has a T_w of its own (eval::RolloutConfig::consistency_window).
  const int consistency_window = nominal.empty() ? window : nominal.front().consistency_window;
  const bool fisher = rule == uq::FusionRule::fisher;
  for (const auto& [key, list] : scores) {
    const auto& [method, K, sigma] = key;
    const int w = method == "consistency" ? consistency_window : window;
    const auto all = values(list, -1);
    for (double alpha : alphas) {
      const auto t = uq::conformal_threshold(all, alpha);
      c.thresholds.push_back({method, K, double(sigma), w, alpha, t.delta, t.n});
    }
    // The fused detector's references: the successes its threshold is not calibrated on.
    std::vector<double> sorted = values(list, fisher ? 0 : -1);
    std::sort(sorted.begin(), sorted.end());
    if (!sorted.empty()) c.references.push_back({method, K, double(sigma), w, sorted});
  }
  // The fused detector at each perturbation setting, with the members the run has there:
  // sampling at the same K, consistency. Bonferroni needs nothing more; Fisher takes its
  // references from the even seeds and its threshold from the odd ones.
  for (const auto& [key, list] : scores) {
    const auto& [method, K, sigma] = key;
    if (method != "perturbation") continue;
    std::vector<const Scores*> lists{&list};
    std::vector<std::string> names{"perturbation"};
    for (const Key other : {Key{"sampling", K, 0.f}, Key{"consistency", 0, 0.f}}) {
      if (auto it = scores.find(other); it != scores.end()) {
        lists.push_back(&it->second);
        names.push_back(std::get<0>(other));
      }
    }
    std::vector<uq::FusionMember> members;
    for (std::size_t m = 0; m < lists.size(); ++m)
      members.push_back({names[m], values(*lists[m], fisher ? 0 : -1)});
    std::vector<std::vector<double>> held_back;
    if (fisher) {
      for (const auto& [i, score] : list) {
        if (nominal[i].spec.seed % 2 != 1) continue;
        std::vector<double> row;
        for (const auto* l : lists) {
          const auto it = l->find(i);
          row.push_back(it == l->end() ? -std::numeric_limits<double>::infinity() : it->second);
        }
        held_back.push_back(row);
      }
    }
    try {
      const uq::Fusion fusion(members, rule);
      for (double alpha : alphas) {
        const auto t = uq::fusion_threshold(fusion, alpha, held_back);
        c.thresholds.push_back({"fused", K, double(sigma), window, alpha, t.delta, t.n});
      }
    } catch (const std::invalid_argument&) {
      // A member without successes on its half: no fused threshold at this setting.
    }
  }
  return c;
}

nlohmann::json results_json(const std::vector<EpisodeOutcome>& episodes, const ReportConfig& c,
                            const std::vector<ConformalRow>& conformal_rows) {
  nlohmann::json t1 = nlohmann::json::array();
  auto paired = [](const uq::PairedAucComparison& full, const uq::PairedAucComparison& early) {
    return nlohmann::json{
        {"diff_full", num(full.difference)},         {"ci_full", interval(full.difference_ci)},
        {"p_full", num(full.p_a_not_better)},        {"diff_early", num(early.difference)},
        {"ci_early", interval(early.difference_ci)}, {"p_early", num(early.p_a_not_better)}};
  };
  for (const auto& r : table1(episodes, c)) {
    auto method = [&](const MethodSummary& m) {
      return nlohmann::json{{"auc_full", num(m.full.auc)},
                            {"ci_full", interval(m.full.ci)},
                            {"auc_early", num(m.early.auc)},
                            {"ci_early", interval(m.early.ci)}};
    };
    t1.push_back({{"suite", r.suite},
                  {"n", r.episodes},
                  {"successes", r.successes},
                  {"success_rate", num(r.success_rate)},
                  {"sampling", method(r.sampling)},
                  {"perturbation", method(r.perturbation)},
                  {"consistency", method(r.consistency)},
                  {"fused", method(r.fused)},
                  {"paired", paired(r.paired_full, r.paired_early)},
                  {"paired_consistency", paired(r.consistency_full, r.consistency_early)},
                  {"paired_fused", paired(r.fused_full, r.fused_early)},
                  {"fused_versus", r.fused_versus}});
  }
  // Table II and the sigma sweep over all episodes of the run, per suite.
  std::set<std::string> suites;
  for (const auto& e : episodes) suites.insert(e.spec.suite);
  nlohmann::json t2 = nlohmann::json::array(), sweep = nlohmann::json::array(),
                 roc = nlohmann::json::object();
  for (const auto& suite : suites) {
    std::vector<EpisodeOutcome> mine;
    for (const auto& e : episodes) {
      if (e.spec.suite == suite) mine.push_back(e);
    }
    for (int k : ks_of(mine)) {
      t2.push_back(
          {{"suite", suite},
           {"K", k},
           {"perturbation_auc", num(method_auc(mine, "perturbation", k, c.sigma))},
           {"sampling_auc", num(method_auc(mine, "sampling", k, 0))},
           {"perturbation_auc_early", num(method_auc(mine, "perturbation", k, c.sigma, true))},
           {"sampling_auc_early", num(method_auc(mine, "sampling", k, 0, true))},
           {"fused_auc", num(method_auc(mine, "fused", k, c.sigma))},
           {"fused_auc_early", num(method_auc(mine, "fused", k, c.sigma, true))}});
    }
    for (float s : sigmas_of(mine)) {
      sweep.push_back({{"suite", suite},
                       {"sigma", s},
                       {"K", c.K},
                       {"auc", num(method_auc(mine, "perturbation", c.K, s))},
                       {"auc_early", num(method_auc(mine, "perturbation", c.K, s, true))},
                       {"fused_auc", num(method_auc(mine, "fused", c.K, s))}});
    }
    nlohmann::json curves = nlohmann::json::object();
    for (const std::string method : {"perturbation", "sampling", "consistency", "fused"}) {
      std::vector<double> scores;
      std::vector<std::uint8_t> failure;
      collect(mine, method, c.K, c.sigma, false, scores, failure);
      if (scores.empty()) continue;
      nlohmann::json points = nlohmann::json::array();
      for (const auto& p : uq::roc_curve(scores, failure))
        points.push_back({num(p.fpr), num(p.tpr)});
      curves[method] = points;
    }
    roc[suite] = curves;
  }
  nlohmann::json conf = nlohmann::json::array();
  for (const auto& r : conformal_rows) {
    auto metrics = [](const uq::DetectionMetrics& m) {
      return nlohmann::json{{"tpr", num(m.tpr)},
                            {"tnr", num(m.tnr)},
                            {"balanced_accuracy", num(m.balanced_accuracy)},
                            {"median_detection_time", num(m.median_detection_time)},
                            {"tp", m.true_positives},
                            {"fn", m.false_negatives},
                            {"tn", m.true_negatives},
                            {"fp", m.false_positives}};
    };
    nlohmann::json suites_json = nlohmann::json::object();
    for (const auto& [suite, m] : r.by_suite) suites_json[suite] = metrics(m);
    conf.push_back({{"method", r.method},
                    {"alpha", r.alpha},
                    {"delta", num(r.threshold.delta)},
                    {"n_calibration", r.threshold.n},
                    {"note", r.threshold.note},
                    {"heldout_false_alarm", num(r.heldout_false_alarm)},
                    {"heldout_n", r.heldout_n},
                    {"pooled", metrics(r.pooled)},
                    {"by_suite", suites_json}});
  }
  return {{"K", c.K},     {"sigma", c.sigma}, {"fusion", uq::to_string(c.fusion)},
          {"table1", t1}, {"table2", t2},     {"sigma_sweep", sweep},
          {"roc", roc},   {"conformal", conf}};
}

}  // namespace qualm::eval
