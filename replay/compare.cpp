#include "replay/compare.hpp"

#include "storage/database.hpp"
#include "uq/calibration.hpp"
#include "uq/metrics.hpp"
#include "uq/uncertainty.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <set>
#include <stdexcept>

namespace qualm::replay {
namespace {

nlohmann::json number(double v) { return std::isfinite(v) ? nlohmann::json(v) : nlohmann::json(); }

nlohmann::json threshold_json(const AlertThreshold& t) {
  nlohmann::json j = {{"source", t.source.empty() ? nlohmann::json() : nlohmann::json(t.source)},
                      {"delta", number(t.delta)}};
  if (!t.file.empty()) j["file"] = t.file;
  return j;
}

nlohmann::json step_or_null(int step) {
  return step >= 0 ? nlohmann::json(step) : nlohmann::json();
}

nlohmann::json side_json(const Side& s) {
  // sigma is a float on the wire: 0.1f shown as 0.1, not 0.10000000149011612.
  const double sigma = std::round(s.sigma * 1e7) / 1e7;
  nlohmann::json j = {{"label", s.label}, {"model_id", s.model_id}, {"K", s.K}, {"sigma", sigma}};
  if (!s.head.empty()) j["head"] = s.head;
  return j;
}

// AUC of `scores` against failure (the positive class) over episodes whose outcome is
// success or failure; NaN without both classes.
double auc_of(const std::vector<double>& scores, const std::vector<std::string>& outcomes) {
  std::vector<double> s;
  std::vector<std::uint8_t> failure;
  for (std::size_t i = 0; i < scores.size(); ++i) {
    if (outcomes[i] != "success" && outcomes[i] != "failure") continue;
    s.push_back(std::isfinite(scores[i]) ? scores[i] : -1e300);  // no score ranks lowest
    failure.push_back(outcomes[i] == "failure");
  }
  return s.empty() ? std::nan("") : uq::auc(s, failure);
}

std::string fmt(const nlohmann::json& v, const char* format = "%.5f") {
  if (v.is_null()) return "-";
  if (v.is_boolean()) return v.get<bool>() ? "yes" : "no";
  if (v.is_string()) return v.get<std::string>();
  char buf[32];
  if (v.is_number_integer()) {
    std::snprintf(buf, sizeof buf, "%lld", (long long)v.get<std::int64_t>());
  } else {
    std::snprintf(buf, sizeof buf, format, v.get<double>());
  }
  return buf;
}

}  // namespace

const char* method_name(int method) { return uq::kMethods[method]; }

int method_index(const std::string& name) {
  for (int m = 0; m < kMethodCount; ++m) {
    if (name == uq::kMethods[m]) return m;
  }
  return -1;
}

void CandidateEpisode::summarise(int max_steps, double early_fraction) {
  for (int m = 0; m < kMethodCount; ++m) {
    std::vector<double> windowed;
    std::vector<int> steps;
    for (const auto& q : queries) {
      if (!q.valid[m]) continue;
      windowed.push_back(q.window[m]);
      steps.push_back(q.step);
      if (q.alert[m] && !alerted[m]) {
        alerted[m] = true;
        first_alert_step[m] = q.step;
      }
    }
    score[m] = uq::episode_score(windowed);
    early[m] = uq::early_episode_score(windowed, steps, max_steps, early_fraction);
  }
}

BaselineScores baseline_scores(const RecordedEpisode& recorded, int start_offset, int window,
                               double early_fraction) {
  BaselineScores b;
  const auto& row = recorded.row;
  if (start_offset <= 0) {
    b.score = {row.score_perturbation, row.score_sampling, row.score_consistency, row.score_fused};
    b.early = {row.early_perturbation, row.early_sampling, row.early_consistency, row.early_fused};
    for (int m = 0; m < kMethodCount; ++m) {
      if (!std::isfinite(b.score[m])) b.score[m] = kNoScore;  // NULL: no (valid) steps
      if (!std::isfinite(b.early[m])) b.early[m] = kNoScore;
    }
    return b;
  }
  // f(t) is not a window of a per-query u: the fused baseline stays kNoScore.
  for (int m : {kPerturbation, kSampling, kConsistency}) {
    std::vector<double> u;
    std::vector<int> steps;
    for (std::size_t i = std::size_t(start_offset); i < recorded.queries.size(); ++i) {
      const auto& q = recorded.queries[i];
      if (!q.has_scores || (m == kSampling && !q.scores.sampling_valid) ||
          (m == kConsistency && !q.scores.consistency_valid))
        continue;
      u.push_back(m == kPerturbation ? q.scores.u_perturbation
                  : m == kSampling   ? q.scores.u_sampling
                                     : q.scores.u_consistency);
      steps.push_back(q.step);
    }
    const auto windowed = uq::windowed_scores(u, window);
    b.score[m] = uq::episode_score(windowed);
    b.early[m] = uq::early_episode_score(windowed, steps, row.max_steps, early_fraction);
  }
  return b;
}

ActionDeviation action_deviation(const RecordedEpisode& recorded,
                                 const CandidateEpisode& candidate) {
  ActionDeviation d;
  double sum = 0, worst = 0;
  std::size_t n = 0;
  std::size_t r = 0;
  for (const auto& c : candidate.queries) {
    while (r < recorded.queries.size() && recorded.queries[r].step < c.step) ++r;
    if (r == recorded.queries.size()) break;
    const auto& old = recorded.queries[r].scores.nominal;
    if (recorded.queries[r].step != c.step || c.nominal.empty() || old.size() != c.nominal.size()) {
      continue;
    }
    for (std::size_t i = 0; i < old.size(); ++i) {
      const double diff = std::abs(double(c.nominal[i]) - double(old[i]));
      sum += diff;
      worst = std::max(worst, diff);
    }
    n += old.size();
    ++d.steps;
  }
  if (n) {
    d.mean = sum / double(n);
    d.max = worst;
  }
  return d;
}

std::string alerts_not_comparable(const RecordedEpisode& recorded,
                                  const CandidateEpisode& candidate, int method) {
  const std::string name = method_name(method);
  if (!std::isfinite(recorded.threshold[method])) {
    return "the recording has no " + name + " threshold (recorded without " +
           (method == kFused ? "a calibration with the fused detector's references)"
                             : "a calibration)");
  }
  const AlertThreshold& t = candidate.threshold[method];
  if (t.source.empty() || std::isnan(t.delta)) {
    return t.note.empty() ? "the candidate has no " + name + " threshold" : t.note;
  }
  return "";
}

int compared_alert_method(const RecordedEpisode& recorded, const CandidateEpisode& candidate,
                          const std::string& alert_method) {
  const int m = method_index(alert_method);
  if (m < 0) throw std::invalid_argument("alert method '" + alert_method + "' is not a detector");
  if (m == kFused && !alerts_not_comparable(recorded, candidate, kFused).empty()) {
    return kPerturbation;
  }
  return m;
}

std::string simd_of(const std::string& build_isa) {
  const auto space = build_isa.rfind(' ');
  return space == std::string::npos ? build_isa : build_isa.substr(space + 1);
}

namespace {

// Whether the recorded and the replaying build compute the same floats, and how far the
// episode scores moved (see kCrossIsaScoreTolerance).
nlohmann::json reproduction_json(const ReportHeader& header,
                                 const std::vector<EpisodeComparison>& episodes) {
  std::set<std::string> recorded_isas, recorded_cpus;
  std::set<int> recorded_threads;
  double max_abs = 0, max_rel = 0;
  bool comparable = header.baseline.model_id == header.candidate.model_id &&
                    header.baseline.K == header.candidate.K &&
                    std::abs(header.baseline.sigma - header.candidate.sigma) < 1e-6;
  for (const auto& e : episodes) {
    recorded_isas.insert(e.recorded->build_isa);
    recorded_cpus.insert(e.recorded->cpu_model);
    recorded_threads.insert(e.recorded->model_threads);
    comparable = comparable && e.recorded->model_id == e.candidate.model_id &&
                 e.recorded->K == e.candidate.K;
    // The model's own numbers; the fused score also depends on which calibration's
    // references each side used, so it does not judge the reproduction.
    for (int m : {kPerturbation, kSampling, kConsistency}) {
      const double a = e.baseline.score[m], b = e.candidate.score[m];
      if (!std::isfinite(a) || !std::isfinite(b)) continue;
      const double diff = std::abs(a - b);
      max_abs = std::max(max_abs, diff);
      if (std::max(std::abs(a), std::abs(b)) > 0) {
        max_rel = std::max(max_rel, diff / std::max(std::abs(a), std::abs(b)));
      }
    }
  }
  const bool known = !recorded_isas.count("");
  const bool same_build = known && recorded_isas.size() == 1 && recorded_threads.size() == 1 &&
                          simd_of(*recorded_isas.begin()) == simd_of(header.replay_build.isa) &&
                          *recorded_threads.begin() == header.replay_build.threads;
  std::string verdict;
  if (!comparable) {
    verdict = "not comparable (other model or settings)";
  } else if (max_abs == 0) {
    verdict = "exact";
  } else if (!same_build && max_rel <= kCrossIsaScoreTolerance) {
    verdict = "within tolerance";
  } else {
    verdict = "beyond tolerance";
  }
  auto list = [](const auto& set) {
    nlohmann::json j = nlohmann::json::array();
    for (const auto& v : set) j.push_back(v);
    return j;
  };
  return {{"recorded",
           {{"build_isa", list(recorded_isas)},
            {"cpu_model", list(recorded_cpus)},
            {"model_threads", list(recorded_threads)}}},
          {"replay",
           {{"build_isa", header.replay_build.isa},
            {"cpu_model", header.replay_build.cpu},
            {"model_threads", header.replay_build.threads}}},
          {"same_build", same_build},
          {"build_known", known},
          {"max_score_difference", max_abs},
          {"max_relative_score_difference", max_rel},
          {"tolerance", same_build ? 0.0 : kCrossIsaScoreTolerance},
          {"verdict", verdict}};
}

}  // namespace

nlohmann::json report_json(const ReportHeader& header,
                           const std::vector<EpisodeComparison>& episodes) {
  nlohmann::json list = nlohmann::json::array();
  std::array<std::vector<double>, kMethodCount> base_full, cand_full;
  std::vector<double> base_early, cand_early;
  std::vector<std::string> base_outcomes, cand_outcomes;
  int agree = 0, gained = 0, lost = 0, outcome_changed = 0, compared = 0, detections_lost = 0;
  int base_successes = 0, cand_successes = 0, with_verdict = 0;
  nlohmann::json compared_on = nlohmann::json::object();
  nlohmann::json not_comparable_reasons = nlohmann::json::array();
  double dev_sum = 0, dev_max = 0;
  int dev_steps = 0;
  // A side's scores and alert of one detector.
  auto method_json = [](double score, double early, bool alerted, int first_alert_step) {
    return nlohmann::json{{"score", number(score)},
                          {"early", number(early)},
                          {"alerted", alerted},
                          {"first_alert_step", step_or_null(first_alert_step)}};
  };
  for (const auto& e : episodes) {
    const auto& row = e.recorded->row;
    const auto& c = e.candidate;
    const int am = compared_alert_method(*e.recorded, c, header.alert_method);
    const bool old_alert = e.recorded->alerted[am];
    const bool new_alert = c.alerted[am];
    const std::string why_not = alerts_not_comparable(*e.recorded, c, am);
    const std::string cand_outcome = c.outcome.value_or(row.outcome);
    if (why_not.empty()) {
      ++compared;
      compared_on[method_name(am)] = compared_on.value(method_name(am), 0) + 1;
      agree += old_alert == new_alert;
      gained += !old_alert && new_alert;
      lost += old_alert && !new_alert;
      // A failure (on both sides) the baseline detected and the candidate does not.
      detections_lost +=
          old_alert && !new_alert && row.outcome == "failure" && cand_outcome == "failure";
    } else if (std::find(not_comparable_reasons.begin(), not_comparable_reasons.end(), why_not) ==
               not_comparable_reasons.end()) {
      not_comparable_reasons.push_back(why_not);
    }
    outcome_changed += cand_outcome != row.outcome;
    // Success rate over the episodes the recording gave a verdict, on both sides.
    if (row.outcome == "success" || row.outcome == "failure") {
      ++with_verdict;
      base_successes += row.outcome == "success";
      cand_successes += cand_outcome == "success";
    }
    for (int m = 0; m < kMethodCount; ++m) {
      base_full[m].push_back(e.baseline.score[m]);
      cand_full[m].push_back(c.score[m]);
    }
    base_early.push_back(e.baseline.early[kPerturbation]);
    cand_early.push_back(c.early[kPerturbation]);
    base_outcomes.push_back(row.outcome);
    cand_outcomes.push_back(cand_outcome);
    if (e.deviation.steps) {
      dev_sum += e.deviation.mean * e.deviation.steps;
      dev_steps += e.deviation.steps;
      dev_max = std::max(dev_max, e.deviation.max);
    }
    nlohmann::json thresholds = nlohmann::json::object();
    for (int m = 0; m < kMethodCount; ++m)
      thresholds[method_name(m)] = threshold_json(c.threshold[m]);
    // score and early are perturbation's (as the AUCs); alerted, first_alert_step and
    // threshold are the compared alert method's.
    nlohmann::json candidate = {{"score", number(c.score[kPerturbation])},
                                {"early", number(c.early[kPerturbation])},
                                {"alerted", new_alert},
                                {"first_alert_step", step_or_null(c.first_alert_step[am])},
                                {"episode_id", c.episode_id},
                                {"queries", c.queries.size()},
                                {"threshold", threshold_json(c.threshold[am])},
                                {"thresholds", thresholds}};
    nlohmann::json baseline = {{"score", number(e.baseline.score[kPerturbation])},
                               {"early", number(e.baseline.early[kPerturbation])},
                               {"first_alert_step", step_or_null(e.recorded->first_alert_step[am])},
                               {"alerted", old_alert},
                               {"length", row.length}};
    for (int m = 0; m < kMethodCount; ++m) {
      candidate[method_name(m)] =
          method_json(c.score[m], c.early[m], c.alerted[m], c.first_alert_step[m]);
      baseline[method_name(m)] =
          method_json(e.baseline.score[m], e.baseline.early[m], e.recorded->alerted[m],
                      e.recorded->first_alert_step[m]);
    }
    if (c.outcome) {
      candidate["outcome"] = *c.outcome;
      candidate["length"] = c.length;
    }
    if (!c.notes.empty()) candidate["notes"] = c.notes;
    list.push_back({{"episode_id", row.episode_id},
                    {"suite", row.suite},
                    {"task", row.task},
                    {"seed", row.seed},
                    {"outcome", row.outcome},
                    {"alert_method", method_name(am)},
                    {"baseline", baseline},
                    {"candidate", candidate},
                    {"action_deviation",
                     {{"mean", number(e.deviation.mean)},
                      {"max", number(e.deviation.max)},
                      {"steps", e.deviation.steps}}},
                    {"alert_change", !why_not.empty()         ? nlohmann::json()
                                     : old_alert == new_alert ? ""
                                     : new_alert              ? "gained"
                                                              : "lost"}});
    if (!why_not.empty()) list.back()["alert_not_comparable"] = why_not;
  }
  const int n = int(episodes.size());
  auto auc_pair = [&](int m) {
    return nlohmann::json{{"baseline", number(auc_of(base_full[m], base_outcomes))},
                          {"candidate", number(auc_of(cand_full[m], cand_outcomes))}};
  };
  nlohmann::json summary = {
      {"episodes", n},
      {"auc", auc_pair(kPerturbation)},
      {"auc_early",
       {{"baseline", number(auc_of(base_early, base_outcomes))},
        {"candidate", number(auc_of(cand_early, cand_outcomes))}}},
      {"auc_sampling", auc_pair(kSampling)},
      {"auc_consistency", auc_pair(kConsistency)},
      {"auc_fused", auc_pair(kFused)},
      {"alert_method", header.alert_method},
      // Over the episodes whose alerts are comparable; null for none.
      {"alert_agreement", compared ? nlohmann::json(double(agree) / compared) : nlohmann::json()},
      {"alerts_gained", compared ? nlohmann::json(gained) : nlohmann::json()},
      {"alerts_lost", compared ? nlohmann::json(lost) : nlohmann::json()},
      {"detections_lost", compared ? nlohmann::json(detections_lost) : nlohmann::json()},
      {"alerts_compared", compared},
      {"alerts_compared_on", compared_on},
      {"alerts_not_comparable", {{"episodes", n - compared}, {"reasons", not_comparable_reasons}}},
      {"success_rate",
       {{"baseline",
         with_verdict ? nlohmann::json(double(base_successes) / with_verdict) : nlohmann::json()},
        {"candidate", with_verdict && header.mode == "resim"
                          ? nlohmann::json(double(cand_successes) / with_verdict)
                          : nlohmann::json()}}},
      {"action_deviation",
       {{"mean", number(dev_steps ? dev_sum / dev_steps : std::nan(""))},
        {"max", number(dev_steps ? dev_max : std::nan(""))}}}};
  if (header.mode == "resim") summary["outcomes_changed"] = outcome_changed;
  nlohmann::json report = {
      {"source", {{"database", header.database}, {"episodes", n}, {"filter", header.filter}}},
      {"mode", header.mode},
      {"baseline", side_json(header.baseline)},
      {"candidate", side_json(header.candidate)},
      {"summary", summary},
      {"episodes", list}};
  if (header.mode == "offline") report["reproduction"] = reproduction_json(header, episodes);
  return report;
}

std::string report_table(const nlohmann::json& r) {
  const bool resim = r.value("mode", "") == "resim";
  std::string out;
  char line[512];
  std::snprintf(line, sizeof line, "%-28s %-14s %-8s %9s %9s %9s %9s %9s %9s %9s %9s %9s %9s %-7s",
                "episode", "suite", "outcome", "old", "new", "old_early", "new_early", "old_samp",
                "new_samp", "old_fused", "new_fused", "dev_mean", "dev_max", "alert");
  out += line;
  if (resim) out += " new_outcome";
  out += "\n";
  for (const auto& e : r["episodes"]) {
    const auto& b = e["baseline"];
    const auto& c = e["candidate"];
    // The compared alert method's (fused, or its perturbation fallback: marked "p").
    std::string alert = b["alerted"].get<bool>() ? "yes" : "no";
    alert += c["alerted"].get<bool>() ? "->yes" : "->no";
    if (e["alert_change"].is_null()) alert += '*';  // not comparable (summary below)
    if (e.value("alert_method", "") != r["summary"].value("alert_method", "")) alert += " p";
    std::string id = e["episode_id"].get<std::string>();
    if (id.size() > 28) {  // keep the end, where ids differ
      id.erase(0, id.size() - 25);
      id.insert(0, 3, '.');
    }
    auto fused = [](const nlohmann::json& side) {
      return side.contains("fused") ? side["fused"]["score"] : nlohmann::json();
    };
    std::snprintf(line, sizeof line,
                  "%-28s %-14s %-8s %9s %9s %9s %9s %9s %9s %9s %9s %9s %9s %-7s", id.c_str(),
                  e["suite"].get<std::string>().c_str(), e["outcome"].get<std::string>().c_str(),
                  fmt(b["score"]).c_str(), fmt(c["score"]).c_str(), fmt(b["early"]).c_str(),
                  fmt(c["early"]).c_str(), fmt(b["sampling"]["score"]).c_str(),
                  fmt(c["sampling"]["score"]).c_str(), fmt(fused(b)).c_str(), fmt(fused(c)).c_str(),
                  fmt(e["action_deviation"]["mean"], "%.2e").c_str(),
                  fmt(e["action_deviation"]["max"], "%.2e").c_str(), alert.c_str());
    out += line;
    if (resim) {
      out += ' ';
      out += fmt(c.value("outcome", nlohmann::json()));
    }
    out += "\n";
  }
  const auto& s = r["summary"];
  const auto& b = r["baseline"];
  const auto& c = r["candidate"];
  std::snprintf(line, sizeof line,
                "\n%s: %s K=%s sigma=%s  ->  %s: %s K=%s sigma=%s  (%s, %s episodes)\n",
                fmt(b["label"]).c_str(), fmt(b["model_id"]).c_str(), fmt(b["K"]).c_str(),
                fmt(b["sigma"], "%g").c_str(), fmt(c["label"]).c_str(), fmt(c["model_id"]).c_str(),
                fmt(c["K"]).c_str(), fmt(c["sigma"], "%g").c_str(), fmt(r["mode"]).c_str(),
                fmt(s["episodes"]).c_str());
  out += line;
  std::snprintf(
      line, sizeof line, "AUC (perturbation, full) %s -> %s   early %s -> %s   sampling %s -> %s\n",
      fmt(s["auc"]["baseline"], "%.3f").c_str(), fmt(s["auc"]["candidate"], "%.3f").c_str(),
      fmt(s["auc_early"]["baseline"], "%.3f").c_str(),
      fmt(s["auc_early"]["candidate"], "%.3f").c_str(),
      fmt(s["auc_sampling"]["baseline"], "%.3f").c_str(),
      fmt(s["auc_sampling"]["candidate"], "%.3f").c_str());
  out += line;
  if (s.contains("auc_fused")) {
    std::snprintf(line, sizeof line, "AUC consistency %s -> %s   fused %s -> %s\n",
                  fmt(s["auc_consistency"]["baseline"], "%.3f").c_str(),
                  fmt(s["auc_consistency"]["candidate"], "%.3f").c_str(),
                  fmt(s["auc_fused"]["baseline"], "%.3f").c_str(),
                  fmt(s["auc_fused"]["candidate"], "%.3f").c_str());
    out += line;
  }
  const auto& nc = s["alerts_not_comparable"];
  const int not_compared = nc["episodes"].get<int>();
  std::string alerts;
  if (s["alerts_compared"].get<int>() == 0) {
    alerts = "alerts: not comparable";
  } else {
    std::string on;
    if (s.contains("alerts_compared_on")) {
      for (const auto& [method, count] : s["alerts_compared_on"].items())
        on += (on.empty() ? "" : ", ") + method + " " + fmt(count);
    }
    std::snprintf(line, sizeof line,
                  "alerts%s: agreement %.0f %%, gained %s, lost %s (%s on failures)",
                  on.empty() ? "" : (" (" + on + ")").c_str(),
                  100.0 * s["alert_agreement"].get<double>(), fmt(s["alerts_gained"]).c_str(),
                  fmt(s["alerts_lost"]).c_str(), fmt(s["detections_lost"]).c_str());
    alerts = line;
    if (not_compared > 0) alerts += " (of " + fmt(s["alerts_compared"]) + " episodes)";
  }
  std::snprintf(line, sizeof line, "%s   action deviation mean %s max %s", alerts.c_str(),
                fmt(s["action_deviation"]["mean"], "%.3e").c_str(),
                fmt(s["action_deviation"]["max"], "%.3e").c_str());
  out += line;
  if (s.contains("outcomes_changed")) {
    out += "   outcomes changed ";
    out += fmt(s["outcomes_changed"]);
    std::snprintf(line, sizeof line, "   success %s -> %s",
                  fmt(s["success_rate"]["baseline"], "%.3f").c_str(),
                  fmt(s["success_rate"]["candidate"], "%.3f").c_str());
    out += line;
  }
  out += "\n";
  if (not_compared > 0) {
    out += "* alerts not compared for " + std::to_string(not_compared) + " episode" +
           (not_compared == 1 ? "" : "s") + ":";
    for (const auto& why : nc["reasons"]) out += "\n    " + why.get<std::string>();
    out += "\n";
  }
  if (r.contains("reproduction")) {
    const auto& p = r["reproduction"];
    std::snprintf(line, sizeof line,
                  "reproduction: %s (largest score difference %.3g, relative %.3g; %s)\n",
                  p["verdict"].get<std::string>().c_str(), p["max_score_difference"].get<double>(),
                  p["max_relative_score_difference"].get<double>(),
                  p["same_build"].get<bool>()
                      ? "same instruction set and threads: must be exact"
                      : ("recorded on " + p["recorded"]["build_isa"].dump() + ", replayed on " +
                         p["replay"]["build_isa"].get<std::string>() + ": tolerance " +
                         fmt(p["tolerance"], "%g"))
                            .c_str());
    out += line;
  }
  return out;
}

storage::Status store_report(const std::string& db_path, const std::string& report_id,
                             const nlohmann::json& config, const nlohmann::json& report) {
  if (!std::filesystem::exists(db_path)) {
    return storage::Status::Error(db_path + ": no such database");
  }
  auto db = storage::Database::open(db_path, storage::OpenMode::kReadWrite);
  if (!db.ok()) return db.status();
  try {
    auto st = db.value()->prepare("INSERT INTO replay_reports VALUES (?1, ?2, ?3, ?4)");
    const auto now = std::chrono::system_clock::now().time_since_epoch();
    st.bind(1, report_id)
        .bind(2, std::int64_t(std::chrono::duration_cast<std::chrono::nanoseconds>(now).count()))
        .bind(3, config.dump())
        .bind(4, report.dump());
    st.run();
  } catch (const std::exception& e) {
    return storage::Status::Error(db_path + ": cannot store replay report '" + report_id +
                                  "': " + e.what());
  }
  return storage::Status::Ok();
}

}  // namespace qualm::replay
