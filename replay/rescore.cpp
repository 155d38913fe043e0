#include "replay/rescore.hpp"

#include "services/common/topics.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <span>
#include <stdexcept>

namespace qualm::replay {
namespace {

constexpr const char* kReplayRobot = "replay-offline";

// The PolicyOutput qualm-policy sends for a query result (services/policy).
topics::PolicyOutput policy_output(const std::string& episode_id, int step,
                                   const std::string& model_id, const model::QueryConfig& q,
                                   const model::QueryResult& r) {
  topics::PolicyOutput out;
  out.robot_id(kReplayRobot);
  out.version(topics::TOPIC_VERSION);
  out.episode_id(episode_id);
  out.step(std::uint32_t(step));
  out.model_id(model_id);
  out.head(model::head_name(q.head));
  out.horizon(std::uint16_t(r.H));
  out.action_dim(std::uint16_t(r.d));
  out.samples(std::uint16_t(r.K));
  out.sigma(q.sigma);
  out.nominal(r.nominal);
  out.perturbed(r.perturbed);
  out.sampled(r.sampled);
  return out;
}

topics::EpisodeEvent start_event(const RecordedEpisode& recorded) {
  topics::EpisodeEvent e;
  e.robot_id(kReplayRobot);
  e.version(topics::TOPIC_VERSION);
  e.episode_id(recorded.row.episode_id);
  e.phase(topics::EPISODE_START);
  e.max_steps(std::uint32_t(std::max(1, recorded.row.max_steps)));
  e.seed(recorded.row.seed);
  return e;
}

// The tracker publishes no FailureAlert here (no alert methods): every method's first
// crossing is read from its alert flag (CandidateEpisode::summarise).
void take(const uncertainty::TrackerOutput& t, CandidateEpisode& out) {
  if (!t.uncertainty) return;
  const auto& u = *t.uncertainty;
  CandidateQuery q;
  q.step = int(u.step());
  const topics::MethodScore* m[kMethodCount] = {&u.perturbation(), &u.sampling(), &u.consistency(),
                                                &u.fused()};
  for (int i = 0; i < kMethodCount; ++i) {
    q.valid[i] = m[i]->valid();
    q.chunk[i] = m[i]->chunk();
    q.window[i] = m[i]->window();
    q.alert[i] = m[i]->valid() && m[i]->alert();
  }
  out.queries.push_back(std::move(q));
}

// The fused detector at the candidate's settings from `references`, or none.
std::optional<uq::Fusion> fusion_at(const uq::Calibration* references, bool sampled, int K,
                                    double sigma, int window, int consistency_window,
                                    const std::string& model_id) {
  if (!references) return std::nullopt;
  std::vector<std::string> available{"perturbation", "consistency"};
  if (sampled) available.push_back("sampling");
  try {
    // sigma travels as a float (PolicyOutput.sigma), as the tracker compares it.
    return references->fusion_for(available, K, double(float(sigma)), window, model_id,
                                  consistency_window);
  } catch (const std::invalid_argument&) {
    return std::nullopt;
  }
}

std::string settings(const std::string& model_id, int K, double sigma) {
  char buf[64];
  std::snprintf(buf, sizeof buf, " K=%d sigma=%g", K, sigma);
  return model_id + buf;
}

std::string fmt_g(double v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%g", v);
  return buf;
}

}  // namespace

const uq::Calibration* fusion_references(const ThresholdChoice& choice) {
  return choice.calibration ? choice.calibration : choice.model_calibration;
}

std::array<AlertThreshold, kMethodCount> choose_thresholds(const ThresholdChoice& choice,
                                                           const RecordedEpisode& recorded,
                                                           const std::string& model_id, int K,
                                                           double sigma) {
  std::array<AlertThreshold, kMethodCount> out;
  const char* names[kMethodCount] = {method_name(0), method_name(1), method_name(2),
                                     method_name(3)};
  const std::string candidate = settings(model_id, K, sigma);
  const std::string made_for = settings(recorded.model_id, recorded.K, recorded.sigma);
  // The sampling baseline does not depend on sigma, consistency on neither K nor sigma,
  // and the tracker ignores them there.
  auto same_settings = [&](int m) {
    return recorded.model_id == model_id &&
           (m == kConsistency ||
            (recorded.K == K && (m == kSampling || std::abs(recorded.sigma - sigma) < 1e-6)));
  };
  auto entry_of = [&](const uq::Calibration& c, int m) {
    // sigma travels as a float (PolicyOutput.sigma), as the tracker compares it.
    return c.find(names[m], K, double(float(sigma)), choice.alpha, model_id,
                  m == kConsistency ? choice.consistency_window : choice.window);
  };
  for (int m = 0; m < kMethodCount; ++m) {
    AlertThreshold& t = out[m];
    if (choice.flag[m]) {
      t.source = "flag";
      t.delta = *choice.flag[m];
      continue;
    }
    if (choice.calibration) {
      t.source = "calibration";
      t.file = choice.calibration_file;
      if (auto e = entry_of(*choice.calibration, m)) {
        t.delta = e->delta;
      } else {
        t.note = "--calibration " + choice.calibration_file + " has no " + names[m] +
                 " threshold for the candidate's " + candidate + " at alpha " +
                 fmt_g(choice.alpha) + ": the candidate does not alert";
      }
      continue;
    }
    if (!choice.recorded || !std::isfinite(recorded.threshold[m])) continue;
    if (same_settings(m)) {
      t.source = "recorded";
      t.delta = recorded.threshold[m];
      continue;
    }
    const std::string mismatch = std::string(names[m]) + " thresholds recorded for " + made_for +
                                 " do not fit the candidate's " + candidate;
    if (choice.model_calibration) {
      if (auto e = entry_of(*choice.model_calibration, m)) {
        t.source = "calibration";
        t.file = choice.model_calibration_file;
        t.delta = e->delta;
        t.note = mismatch + ": the candidate alerts at " + choice.model_calibration_file +
                 "'s threshold for its settings instead";
        continue;
      }
    }
    t.note = mismatch + ", and no calibration has one for " + candidate +
             " (--calibration FILE): alerts are not compared";
  }
  // Without references there is no fused score to hold against any delta.
  AlertThreshold& fused = out[kFused];
  if (!fusion_at(fusion_references(choice), true, K, sigma, choice.window,
                 choice.consistency_window, model_id)) {
    const uq::Calibration* refs = fusion_references(choice);
    const std::string file =
        choice.calibration ? choice.calibration_file : choice.model_calibration_file;
    fused = AlertThreshold{};
    fused.note = refs ? file + " has no fused detector's references for the candidate's " +
                            candidate + ": the candidate has no fused score"
                      : "no calibration with the fused detector's references (--calibration "
                        "FILE, or the model's own): the candidate has no fused score";
  }
  return out;
}

CandidateEpisode rescore_offline(const model::Weights& weights, const RecordedEpisode& recorded,
                                 const OfflineConfig& config) {
  const auto& row = recorded.row;
  uncertainty::TrackerConfig tc = config.tracker;
  ThresholdChoice choice;
  choice.flag = {tc.perturbation_threshold, tc.sampling_threshold};
  if (config.tracker.calibration) choice.calibration = &*config.tracker.calibration;
  choice.calibration_file = config.calibration_file;
  choice.recorded = config.recorded_thresholds;
  choice.model_calibration = config.model_calibration;
  choice.model_calibration_file = config.model_calibration_file;
  choice.alpha = tc.alpha;
  choice.window = tc.window;
  // Decided before the calibration is replaced below: the recording's
  // service took it from the same file (or the candidate model's own, when that is the one
  // with the references).
  uncertainty::TrackerConfig window_source = config.tracker;
  if (!window_source.calibration && config.model_calibration)
    window_source.calibration = *config.model_calibration;
  tc.consistency_window = uncertainty::consistency_window(window_source);
  choice.consistency_window = *tc.consistency_window;
  const auto thresholds =
      choose_thresholds(choice, recorded, config.model_id, config.query.K, config.query.sigma);
  // The tracker alerts at exactly what was chosen (the calibration lookups are the same):
  // perturbation and sampling through its flags, consistency and fused through a
  // calibration holding just the chosen deltas and the fused detector's references.
  const uq::Calibration* references = fusion_references(choice);
  // None is +inf (never alerts), which also keeps the tracker from logging "scores only"
  // once per episode.
  constexpr double kNever = std::numeric_limits<double>::infinity();
  auto delta = [&](int m) {
    return std::isnan(thresholds[m].delta) ? kNever : thresholds[m].delta;
  };
  tc.perturbation_threshold = delta(kPerturbation);
  tc.sampling_threshold = delta(kSampling);
  uq::Calibration chosen;
  if (references) {
    chosen.fusion = references->fusion;
    chosen.references = references->references;
  }
  const double sigma = double(float(config.query.sigma));
  chosen.thresholds = {
      {"consistency", 0, 0.0, *tc.consistency_window, tc.alpha, delta(kConsistency), 0},
      {"fused", config.query.K, sigma, tc.window, tc.alpha, delta(kFused), 0}};
  tc.calibration = std::move(chosen);
  // Publishes no FailureAlert (and so never falls back or warns): every method's first
  // crossing comes from its alert flag.
  tc.alert_methods.clear();
  uncertainty::UncertaintyTracker tracker(tc);
  tracker.on_episode_event(start_event(recorded));

  // The policy service's per-episode state: noise drawn from the episode's seed.
  model::InferenceState state(weights, config.query, row.seed);
  CandidateEpisode out;
  out.episode_id = row.episode_id;
  out.model_id = config.model_id;
  out.head = model::head_name(config.query.head);
  out.K = config.query.K;
  out.sigma = config.query.sigma;
  out.threshold = thresholds;
  const int size = weights.config.image_size;
  model::QueryResult result;
  for (std::size_t i = std::size_t(std::max(0, config.start_offset)); i < recorded.queries.size();
       ++i) {
    const RecordedQuery& rq = recorded.queries[i];
    const std::string where = "episode '" + row.episode_id + "' step " + std::to_string(rq.step);
    if (rq.agentview.empty() || rq.wrist.empty()) {
      throw std::runtime_error(where +
                               " has no stored frames (recorded with qualm-storage --frame-every "
                               "> 1?): it cannot be re-scored");
    }
    if (rq.image_size != size) {
      throw std::runtime_error(where + ": frames are " + std::to_string(rq.image_size) + "x" +
                               std::to_string(rq.image_size) + " but the model takes " +
                               std::to_string(size) + "x" + std::to_string(size));
    }
    model::Observation input;
    input.agentview = rq.agentview.data();
    input.wrist = rq.wrist.data();
    input.image_size = size;
    input.proprio = rq.proprio;
    input.instruction = row.instruction;
    model::query(weights, state, input, result);
    const auto scored = tracker.on_policy_output(
        policy_output(row.episode_id, rq.step, config.model_id, config.query, result));
    if (!scored.uncertainty) {
      out.notes.push_back(
          where + ": the uncertainty tracker dropped the query (" +
          (scored.dropped ? uncertainty::drop_reason_name(*scored.dropped) : "held") + ")");
      continue;
    }
    take(scored, out);
    out.queries.back().nominal = result.nominal;
  }
  out.summarise(row.max_steps, tc.early_fraction);
  return out;
}

CandidateEpisode resimulate(const model::Weights& weights, const sim::SceneLibrary& library,
                            const RecordedEpisode& recorded, const ResimConfig& config) {
  const auto& row = recorded.row;
  const eval::EpisodeSpec spec{row.suite, row.task, row.seed};
  eval::EpisodeOutcome rollout;
  try {
    rollout = eval::run_rollout(weights, library, spec, config.rollout);
  } catch (const std::invalid_argument& e) {
    throw std::runtime_error("episode '" + row.episode_id + "' (" + spec.key() +
                             ") cannot be re-simulated: " + e.what());
  }
  CandidateEpisode out;
  out.episode_id = row.episode_id;
  out.model_id = config.model_id;
  out.head = model::head_name(config.rollout.head);
  out.K = config.rollout.K;
  out.sigma = config.rollout.sigma;
  out.outcome = rollout.success ? "success" : "failure";
  out.length = rollout.length;
  ThresholdChoice choice = config.thresholds;
  choice.window = config.rollout.window;
  choice.consistency_window = config.rollout.consistency_window;
  out.threshold = choose_thresholds(choice, recorded, config.model_id, out.K, out.sigma);
  std::optional<double> threshold[kMethodCount];
  for (int m = 0; m < kMethodCount; ++m) {
    if (!std::isnan(out.threshold[m].delta)) threshold[m] = out.threshold[m].delta;
  }
  // The fused trace: f(t) from the running maxima of the members' windows, as the tracker.
  std::vector<double> fused;
  if (const auto fusion =
          fusion_at(fusion_references(choice), !rollout.window_sampling.empty(), out.K, out.sigma,
                    config.rollout.window, config.rollout.consistency_window, config.model_id)) {
    const std::vector<double>* member_windows[kFused] = {
        &rollout.window_perturbation, &rollout.window_sampling, &rollout.window_consistency};
    std::vector<std::span<const double>> members;
    for (const auto& member : fusion->members()) {
      members.emplace_back(*member_windows[method_index(member.method)]);
    }
    // Every member has a window per query (consistency: 0 at the first), else no trace.
    if (std::all_of(members.begin(), members.end(), [&](std::span<const double> w) {
          return w.size() == rollout.query_steps.size();
        })) {
      fused = fusion->trace(members);
    }
  }
  const std::vector<double>* windows[kMethodCount] = {
      &rollout.window_perturbation, &rollout.window_sampling, &rollout.window_consistency, &fused};
  for (std::size_t i = 0; i < rollout.query_steps.size(); ++i) {
    CandidateQuery q;
    q.step = rollout.query_steps[i];
    for (int m = 0; m < kMethodCount; ++m) {
      q.valid[m] = i < windows[m]->size();
      if (!q.valid[m]) continue;
      q.window[m] = (*windows[m])[i];
      // The tracker's alert rule: the first U_t (fused: f) above delta.
      q.alert[m] = threshold[m] && (out.alerted[m] || q.window[m] > *threshold[m]);
      if (q.alert[m] && !out.alerted[m]) {
        out.alerted[m] = true;
        out.first_alert_step[m] = q.step;
      }
    }
    out.queries.push_back(q);
  }
  out.summarise(row.max_steps, config.rollout.early_fraction);
  return out;
}

}  // namespace qualm::replay
