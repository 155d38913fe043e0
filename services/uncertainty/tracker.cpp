#include "services/uncertainty/tracker.hpp"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>

namespace qualm::uncertainty {
namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();
// uq::kMethods, by index.
constexpr int kPerturbation = 0, kSampling = 1, kConsistency = 2, kFused = 3;
constexpr const char* const* kMethodNames = uq::kMethods;

topics::MethodScore& score_of(topics::Uncertainty& u, int method) {
  switch (method) {
    case kPerturbation:
      return u.perturbation();
    case kSampling:
      return u.sampling();
    case kConsistency:
      return u.consistency();
    default:
      return u.fused();
  }
}

std::string settings_of(const topics::PolicyOutput& o, int window) {
  return "K=" + std::to_string(o.samples()) + " sigma=" + fmt::format("{:g}", o.sigma()) +
         " T_w=" + std::to_string(window) + " model=" + o.model_id();
}

topics::MethodScore to_message(const uq::MonitorUpdate& u, bool valid, double threshold) {
  topics::MethodScore m;
  m.valid(valid);
  m.chunk(valid ? u.chunk : 0.0);
  m.window(valid ? u.window : 0.0);
  m.running_max(valid ? u.running_max : 0.0);
  m.threshold(threshold);
  m.alert(valid && u.alert);
  return m;
}

}  // namespace

int consistency_window(const TrackerConfig& config) {
  if (config.consistency_window) return *config.consistency_window;
  if (config.calibration) {
    for (const auto& r : config.calibration->references)
      if (r.method == "consistency") return r.window;
    for (const auto& t : config.calibration->thresholds)
      if (t.method == "consistency") return t.window;
  }
  return 1;
}

UncertaintyTracker::UncertaintyTracker(TrackerConfig config) : config_(std::move(config)) {
  config_.consistency_window = consistency_window(config_);
  if (!has_thresholds()) {
    spdlog::info("uncertainty: no calibration file or threshold given: scores only, no alerts");
  }
}

bool UncertaintyTracker::has_thresholds() const {
  return config_.calibration || config_.perturbation_threshold || config_.sampling_threshold;
}

void UncertaintyTracker::count_drop(const std::string& robot, DropReason reason,
                                    const std::string& detail) {
  drops_.count(reason, robot, detail);
}

std::vector<TrackerOutput> UncertaintyTracker::on_episode_event(
    const topics::EpisodeEvent& e, std::optional<DropReason>* dropped) {
  ++received_;
  std::vector<TrackerOutput> replayed;
  auto refuse = [&](DropReason reason, const std::string& detail) {
    count_drop(e.robot_id(), reason, detail);
    if (dropped) *dropped = reason;
    return replayed;
  };
  if (auto invalid = dds::validate(e)) return refuse(invalid->reason, invalid->detail);
  auto& ended = ended_[e.robot_id()];
  const auto now = std::chrono::steady_clock::now();
  if (e.phase() == topics::EPISODE_START) {
    if (auto it = episodes_.find(e.episode_id()); it != episodes_.end() && !it->second.ended_at) {
      return replayed;  // a redelivered start of a running episode
    }
    // A start for an id that already ended begins that episode afresh (tools such as
    // `qualm feed` reuse ids across runs).
    std::erase(ended, e.episode_id());
    // A robot runs one episode at a time: an older one that never sent its end is over.
    for (auto& [id, other] : episodes_) {
      if (other.robot_id == e.robot_id() && !other.ended_at) other.ended_at = now;
    }
    Episode episode;
    episode.robot_id = e.robot_id();
    episode.episode_id = e.episode_id();
    episode.max_steps = int(e.max_steps());  // validated: 1..Limits::kMaxSteps
    episodes_[e.episode_id()] = std::move(episode);
    // Score what arrived before the start, in step order; other episodes' early outputs
    // stay held until they expire.
    auto& held = held_[e.robot_id()];
    std::stable_sort(held.begin(), held.end(), [](const Held& a, const Held& b) {
      return a.output.step() < b.output.step();
    });
    for (auto it = held.begin(); it != held.end();) {
      if (it->output.episode_id() == e.episode_id()) {
        replayed.push_back(on_policy_output(it->output));
        --received_;  // counted once, when it first arrived
        it = held.erase(it);
      } else {
        ++it;
      }
    }
  } else {
    // Kept a little longer: the last outputs may still be on their way (other writer).
    if (auto it = episodes_.find(e.episode_id()); it != episodes_.end() && !it->second.ended_at) {
      it->second.ended_at = now;
    }
    ended.push_back(e.episode_id());
    if (ended.size() > 16) ended.pop_front();
    auto& held = held_[e.robot_id()];
    for (auto h = held.begin(); h != held.end();) {
      if (h->output.episode_id() == e.episode_id()) {
        count_drop(e.robot_id(), DropReason::kUnknownEpisode,
                   "episode '" + e.episode_id() + "' ended before it started");
        h = held.erase(h);
      } else {
        ++h;
      }
    }
  }
  return replayed;
}

void UncertaintyTracker::expire_held() {
  const auto now = std::chrono::steady_clock::now();
  std::erase_if(episodes_, [&](const auto& item) {
    return item.second.ended_at && now - *item.second.ended_at > config_.keep_ended;
  });
  for (auto& [robot, held] : held_) {
    while (!held.empty() && now - held.front().since > config_.hold_unknown) {
      count_drop(robot, DropReason::kUnknownEpisode,
                 "episode '" + held.front().output.episode_id() + "' has no start event");
      held.pop_front();
    }
  }
}

int UncertaintyTracker::window_for(const std::string& robot) const {
  auto it = config_.window_per_robot.find(robot);
  return it == config_.window_per_robot.end() ? config_.window : it->second;
}

bool UncertaintyTracker::wants_alerts(const std::string& method) const {
  const auto& asked = config_.alert_methods;
  return std::find(asked.begin(), asked.end(), method) != asked.end();
}

Health UncertaintyTracker::take_health() {
  Health h;
  std::string fallback;
  if (!fallback_.empty()) {
    fallback = "the fused detector is unavailable for:";
    for (const auto& key : fallback_) fallback += " [" + key + "]";
    fallback += "; those episodes alert on perturbation instead";
  }
  if (!uncovered_.empty()) {
    h.state = "error";
    h.detail = "no alert threshold at alpha " + fmt::format("{:g}", config_.alpha) + " for:";
    for (const auto& key : uncovered_) h.detail += " [" + key + "]";
    h.detail +=
        "; these episodes are scored but cannot alert (calibrate these settings, or "
        "serve calibrated ones)";
    if (!fallback.empty()) h.detail += "; " + fallback;
    h.robots = uncovered_robots_;
    h.robots.insert(fallback_robots_.begin(), fallback_robots_.end());
  } else if (!fallback.empty()) {
    h.state = "degraded";
    h.detail = fallback;
    h.robots = fallback_robots_;
  } else if (!has_thresholds()) {
    h.state = "degraded";
    h.detail = "no calibration file or threshold: scores only, no alerts";
  }
  uncovered_.clear();
  uncovered_robots_.clear();
  fallback_.clear();
  fallback_robots_.clear();
  return h;
}

std::optional<double> UncertaintyTracker::threshold_for(const std::string& method,
                                                        const topics::PolicyOutput& o, int window,
                                                        bool warn) {
  if (method == "perturbation" && config_.perturbation_threshold)
    return config_.perturbation_threshold;
  if (method == "sampling" && config_.sampling_threshold) return config_.sampling_threshold;
  if (!config_.calibration) return std::nullopt;
  if (auto entry = config_.calibration->find(method, o.samples(), o.sigma(), config_.alpha,
                                             o.model_id(), window)) {
    return entry->delta;
  }
  // Only an alert method's missing threshold costs alerts; the others just show no
  // crossing.
  if (!warn) return std::nullopt;
  const std::string key = method + " " + settings_of(o, window);
  // The key's parts come from the sender; a bounded set keeps a peer sending ever new
  // sigmas or model ids from growing it (past it a new combination is not logged; its
  // outputs still get no alert).
  constexpr std::size_t kMaxWarned = 256;
  if (warned_uncalibrated_.size() < kMaxWarned && warned_uncalibrated_.insert(key).second) {
    spdlog::warn(
        "uncertainty: calibration ({}) has no threshold for {} at alpha={}: no alerts "
        "for it (ServiceStatus reports state error while such outputs arrive)",
        config_.calibration->model_id.empty() ? "any model" : config_.calibration->model_id, key,
        config_.alpha);
  }
  return std::nullopt;
}

std::optional<dds::Invalid> UncertaintyTracker::validate(const topics::PolicyOutput& o,
                                                         const Episode* episode) const {
  if (auto invalid = dds::validate(o)) return invalid;
  // Validated steps are < Limits::kMaxSteps, so int holds them.
  if (episode && episode->episode_id == o.episode_id() && int(o.step()) <= episode->last_step) {
    return dds::Invalid{
        DropReason::kStepNotIncreasing,
        "step " + std::to_string(o.step()) + " after step " + std::to_string(episode->last_step)};
  }
  return std::nullopt;
}

TrackerOutput UncertaintyTracker::on_policy_output(const topics::PolicyOutput& o) {
  ++received_;
  TrackerOutput out;
  auto it = episodes_.find(o.episode_id());
  Episode* episode =
      it == episodes_.end() || it->second.robot_id != o.robot_id() ? nullptr : &it->second;
  if (auto invalid = validate(o, episode)) {
    count_drop(o.robot_id(), invalid->reason, invalid->detail);
    out.dropped = invalid->reason;
    return out;
  }
  if (!episode) {
    const auto& ended = ended_[o.robot_id()];
    if (std::find(ended.begin(), ended.end(), o.episode_id()) != ended.end()) {
      count_drop(o.robot_id(), DropReason::kUnknownEpisode,
                 "episode '" + o.episode_id() + "' already ended");
      out.dropped = DropReason::kUnknownEpisode;
      return out;
    }
    auto& held = held_[o.robot_id()];
    if (held.size() >= config_.max_held) {
      count_drop(o.robot_id(), DropReason::kUnknownEpisode,
                 "episode '" + held.front().output.episode_id() + "' has no start event");
      held.pop_front();
    }
    held.push_back({o, std::chrono::steady_clock::now()});
    out.held = true;
    return out;
  }
  return score(o, *episode);
}

void UncertaintyTracker::start_methods(const topics::PolicyOutput& o, Episode& episode) {
  uq::MonitorConfig base;
  base.window = window_for(o.robot_id());
  base.max_steps = episode.max_steps;
  base.early_fraction = config_.early_fraction;
  episode.settings = settings_of(o, base.window);
  const bool sampled = !o.sampled().empty();

  // The fused detector at these settings, or why not.
  Fused& fused = episode.fused;
  std::optional<double> fused_threshold;
  std::string missing;
  const uq::Calibration* c = config_.calibration ? &*config_.calibration : nullptr;
  if (!c) {
    missing = "no calibration file";
  } else if (!c->model_id.empty() && c->model_id != o.model_id()) {
    missing = "the calibration is for model '" + c->model_id + "'";
  } else if (c->references.empty()) {
    missing =
        "the calibration has no references (a version 1 file: regenerate it with `qualm eval "
        "calibrate`)";
  } else {
    std::vector<std::string> available{"perturbation", "consistency"};
    if (sampled) available.push_back("sampling");
    const auto entry =
        c->find("fused", o.samples(), o.sigma(), config_.alpha, o.model_id(), base.window);
    try {
      fused.fusion = c->fusion_for(available, o.samples(), o.sigma(), base.window, o.model_id(),
                                   config_.consistency_window);
    } catch (const std::invalid_argument& e) {
      fused.fusion.reset();
      missing = std::string("its references are unusable (") + e.what() + ")";
    }
    if (!missing.empty()) {
      // said above
    } else if (!fused.fusion) {
      missing =
          "the calibration has no fused detector for these settings and chunks (no "
          "perturbation reference, or a member it was calibrated with, such as sampling, is "
          "missing from the outputs)";
    } else if (!entry) {
      missing = "the calibration has no fused threshold at alpha " +
                fmt::format("{:g}", config_.alpha) + " for these settings";
    } else if (!std::isfinite(entry->delta)) {
      missing = "its fused threshold at alpha " + fmt::format("{:g}", config_.alpha) +
                " is +inf (too few calibration successes)";
    } else {
      fused_threshold = entry->delta;
    }
  }
  if (!fused_threshold) fused.fusion.reset();
  if (fused.fusion) {
    for (const auto& member : fused.fusion->members()) {
      for (int m = 0; m < kFused; ++m) {
        if (member.method == kMethodNames[m]) fused.members.push_back(m);
      }
    }
  }

  // Which methods publish alerts for this episode: fused falls back to perturbation.
  std::array<bool, kMethodCount> alerts{};
  for (int m = 0; m < kMethodCount; ++m) alerts[m] = wants_alerts(kMethodNames[m]);
  if (alerts[kFused] && !fused.fusion) {
    alerts[kFused] = false;
    alerts[kPerturbation] = true;
    episode.fallback = missing;
    const std::string key = o.robot_id() + " " + episode.settings;
    constexpr std::size_t kMaxWarned = 256;  // as warned_uncalibrated_: the key is the sender's
    if (has_thresholds() && warned_fallback_.size() < kMaxWarned &&
        warned_fallback_.insert(key).second) {
      spdlog::warn(
          "uncertainty: no fused detector for {} ({}): its episodes alert on perturbation "
          "instead (ServiceStatus reports state degraded while such outputs arrive)",
          key, missing);
    }
  }

  std::array<Method, kMethodCount> methods;
  for (int m = 0; m < kMethodCount; ++m) {
    uq::MonitorConfig mc = base;
    if (m == kConsistency) mc.window = *config_.consistency_window;
    mc.threshold =
        m == kFused ? fused_threshold : threshold_for(kMethodNames[m], o, mc.window, alerts[m]);
    methods[m] = Method{uq::EpisodeMonitor(mc), false, mc.threshold.value_or(kInf), alerts[m]};
  }
  episode.methods = methods;
}

TrackerOutput UncertaintyTracker::score(const topics::PolicyOutput& o, Episode& episode) {
  TrackerOutput out;
  if (!episode.methods) start_methods(o, episode);
  auto& methods = *episode.methods;

  topics::Uncertainty u;
  u.robot_id(o.robot_id());
  u.version(topics::TOPIC_VERSION);
  u.episode_id(o.episode_id());
  u.step(o.step());
  u.stamp_ns(dds::now_ns());
  u.query(episode.queries);
  std::array<uq::MonitorUpdate, kMethodCount> updates{};

  // Eq. 5 over the K perturbed / sampled chunks.
  const uq::ChunkShape shape{int(o.samples()), int(o.horizon()), int(o.action_dim())};
  const std::vector<float>* chunks[2] = {&o.perturbed(), &o.sampled()};
  for (int m : {kPerturbation, kSampling}) {
    methods[m].valid = !chunks[m]->empty();
    if (methods[m].valid) updates[m] = methods[m].monitor.push(int(o.step()), *chunks[m], shape);
  }

  // Consistency: this nominal chunk against the previous query's on the steps both plan.
  // The episode's first query scores 0, as eval/rollout.cpp does; a shift outside 1..H-1
  // (a gap in the queries, or a horizon that changed) has no overlap to compare.
  {
    Method& c = methods[kConsistency];
    const int H = int(o.horizon()), d = int(o.action_dim());
    const int shift = int(o.step()) - episode.previous_step;
    if (episode.previous_nominal.empty()) {
      c.valid = true;
      updates[kConsistency] = c.monitor.push(int(o.step()), 0.0);
    } else if (shift >= 1 && shift < H && H == episode.previous_horizon &&
               d == episode.previous_action_dim) {
      c.valid = true;
      updates[kConsistency] = c.monitor.push(
          int(o.step()),
          uq::overlap_disagreement(episode.previous_nominal, o.nominal(), shift, H, d));
    } else {
      c.valid = false;
    }
    episode.previous_nominal = o.nominal();
    episode.previous_step = int(o.step());
    episode.previous_horizon = H;
    episode.previous_action_dim = d;
  }

  // Fused: the members' running maxima, after their monitors took this query (a member
  // not scored at this query keeps its running max so far).
  {
    Method& f = methods[kFused];
    f.valid = episode.fused.fusion.has_value();
    if (f.valid) {
      std::vector<double> running;
      running.reserve(episode.fused.members.size());
      for (int m : episode.fused.members) running.push_back(methods[m].monitor.last().running_max);
      const double statistic = episode.fused.fusion->statistic(running);
      uq::MonitorUpdate& update = updates[kFused];
      update.chunk = update.window = update.running_max = statistic;
      update.first_alert = !episode.fused.alerted && statistic > f.threshold;
      episode.fused.alerted = episode.fused.alerted || update.first_alert;
      update.alert = episode.fused.alerted;
    }
  }

  for (int m = 0; m < kMethodCount; ++m) {
    Method& method = methods[m];
    const uq::MonitorUpdate& update = updates[m];
    // Bounded: a peer sending ever new robot ids or settings must not grow the report.
    if (method.valid && method.alerts && !std::isfinite(method.threshold) && has_thresholds() &&
        uncovered_.size() < 16) {
      uncovered_.insert(o.robot_id() + " " + kMethodNames[m] + " " + episode.settings);
      uncovered_robots_.insert(o.robot_id());
    }
    score_of(u, m) = to_message(update, method.valid, method.threshold);
    if (update.first_alert && method.alerts) {
      topics::FailureAlert a;
      a.robot_id(o.robot_id());
      a.version(topics::TOPIC_VERSION);
      a.episode_id(o.episode_id());
      a.step(o.step());
      a.stamp_ns(u.stamp_ns());
      a.method(kMethodNames[m]);
      a.score(update.window);
      a.threshold(method.threshold);
      a.alpha(config_.alpha);
      a.max_steps(std::uint32_t(episode.max_steps));
      out.alerts.push_back(std::move(a));
    }
  }
  if (!episode.fallback.empty() && has_thresholds() && fallback_.size() < 16) {
    fallback_.insert(o.robot_id() + " " + episode.settings + ": " + episode.fallback);
    fallback_robots_.insert(o.robot_id());
  }
  u.dropped(dropped_total());
  episode.last_step = int(o.step());
  ++episode.queries;
  published_ += 1 + out.alerts.size();
  out.uncertainty = std::move(u);
  return out;
}

std::vector<std::string> check_deployment(const TrackerConfig& config,
                                          const std::string& served_model,
                                          const dds::RobotConfigFile* robots,
                                          const std::set<std::string>& served_robots) {
  std::vector<std::string> unchecked;
  if (!config.calibration) return unchecked;
  const uq::Calibration& c = *config.calibration;
  if (!served_model.empty() && !c.model_id.empty() && c.model_id != served_model) {
    throw std::runtime_error("the calibration is for model '" + c.model_id +
                             "', but this service is told to serve '" + served_model +
                             "': no threshold would ever apply (use that model's "
                             "<model>.calibration.json)");
  }
  if (config.perturbation_threshold || !robots) return unchecked;
  std::vector<std::pair<std::string, dds::RobotSettings>> check;
  if (served_robots.empty()) {
    check.emplace_back("defaults", robots->defaults);
    for (const auto& [robot, s] : robots->robots) check.emplace_back(robot, s);
  } else {
    for (const auto& robot : served_robots) check.emplace_back(robot, robots->settings_for(robot));
  }
  const bool fused = std::find(config.alert_methods.begin(), config.alert_methods.end(), "fused") !=
                     config.alert_methods.end();
  std::string missing;
  for (const auto& [robot, s] : check) {
    if (!s.samples || !s.sigma) {
      unchecked.push_back(robot +
                          ": K or sigma not set in the robot config, so its threshold "
                          "cannot be checked before its first output");
      continue;
    }
    const int window = s.window.value_or(config.window);
    if (fused) {
      // Covered by the fused detector: a perturbation reference (fusion_for's condition)
      // and a finite fused threshold. Else the episodes fall back to perturbation.
      const auto entry = c.find("fused", *s.samples, *s.sigma, config.alpha, served_model, window);
      bool has_fusion = false;
      try {
        has_fusion = c.fusion_for({"perturbation", "sampling", "consistency"}, *s.samples, *s.sigma,
                                  window, served_model, consistency_window(config))
                         .has_value();
      } catch (const std::invalid_argument&) {
      }
      if (has_fusion && entry && std::isfinite(entry->delta)) continue;
    }
    if (!c.find("perturbation", *s.samples, *s.sigma, config.alpha, served_model, window)) {
      missing += fmt::format("{}{} (K={} sigma={:g} T_w={})", missing.empty() ? "" : ", ", robot,
                             *s.samples, *s.sigma, window);
    }
  }
  if (!missing.empty()) {
    throw std::runtime_error(
        std::string("the calibration has ") + (fused ? "neither a fused detector nor a " : "no ") +
        "perturbation threshold at alpha " + fmt::format("{:g}", config.alpha) + " for " + missing +
        ": those robots could never alert (calibrate these settings with "
        "`qualm eval calibrate`, or configure calibrated ones)");
  }
  return unchecked;
}

}  // namespace qualm::uncertainty
