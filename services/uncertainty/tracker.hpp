// The uncertainty service's logic, free of DDS entities so it can be tested directly:
// one EpisodeMonitor per (robot, episode, method), fed by PolicyOutput samples and
// bracketed by EpisodeEvent start/end. Four detectors (uq::kMethods):
//  - perturbation, sampling: Eq. 5 over the output's K perturbed / sampled chunks;
//  - consistency: uq::overlap_disagreement of this query's nominal chunk with the previous
//    query's, shifted by the steps executed between them (0 at an episode's first query,
//    as eval/rollout.cpp scores it; invalid and not pushed when the shift leaves no
//    overlap, e.g. a gap of H steps or more), windowed over its own T_w
//    (consistency_window());
//  - fused: uq::Fusion of the other detectors' running maxima (Eq. 7 so far), with the
//    calibration's references at the output's K, sigma, T_w and model; it never falls, and
//    its chunk, window and running max are all f(t).
// Every method with a threshold gets its alert flag; FailureAlerts are published only for
// TrackerConfig::alert_methods. An episode whose settings have no fused detector (no
// calibration, a version 1 file, no references or fused threshold for them) alerts on
// perturbation instead, and the health says so ("degraded").
//
// Outputs may overtake their episode's start event (different writers, and a reader that
// matched late receives the start only at the writer's next heartbeat): an output of an
// episode not yet started is held, up to `hold_unknown` and `max_held` per robot, and
// scored when the start arrives; it is dropped as unknown_episode only when it expires,
// or at once if its episode already ended.
//
// Bad input changes nothing else: a sample the topic's validator refuses (wrong topic
// version, empty or oversize ids, K/H/d or steps out of range, chunk sizes that disagree
// with K*H*d, NaN/Inf values), a step that does not increase, or an unknown episode is
// counted by reason, logged once per (robot, reason), and dropped.
// Not thread-safe: the service calls it from its one dispatcher thread.
#pragma once

#include "services/common/robot_config.hpp"
#include "services/common/topics.hpp"
#include "services/common/validate.hpp"
#include "uq/calibration.hpp"
#include "uq/uncertainty.hpp"

#include <algorithm>
#include <array>
#include <chrono>
#include <cstdint>
#include <deque>
#include <limits>
#include <map>
#include <optional>
#include <set>
#include <string>
#include <utility>
#include <vector>

namespace qualm::uncertainty {

// The reasons are the topics library's (services/common/validate.hpp), so the tracker,
// the storage service and the dashboard report a drop under the same name.
using DropReason = dds::DropReason;
inline constexpr int kDropReasonCount = dds::kDropReasonCount;
using dds::drop_reason_name;

struct TrackerConfig {
  int window = 5;  // T_w (Eq. 6) of perturbation and sampling
  // T_w of consistency; unset: the calibration's (see consistency_window()).
  std::optional<int> consistency_window;
  std::map<std::string, int> window_per_robot;  // overrides of T_w (robot config file)
  double early_fraction = 0.7;                  // early cut of the episode score
  double alpha = 0.1;                           // which calibrated threshold to use
  std::optional<uq::Calibration> calibration;
  // Explicit thresholds (from flags) win over the calibration file.
  std::optional<double> perturbation_threshold;
  std::optional<double> sampling_threshold;
  std::chrono::milliseconds hold_unknown{2000};  // how long an early output waits for its start
  std::size_t max_held = 64;                     // per robot
  std::chrono::milliseconds keep_ended{5000};    // late outputs of an ended episode still count
  // The methods whose first crossing is published as a FailureAlert (uq::kMethods names).
  // "fused" falls back to "perturbation" for an episode whose settings have no fused
  // detector.
  std::vector<std::string> alert_methods{"fused"};
};

/// A service's health for ServiceStatus: "ok", "degraded" (scores only: nothing to
/// alert with; or alerting on perturbation because the fused detector is unavailable for
/// some outputs' settings) or "error" (outputs arrived whose alert method has no
/// threshold, so alerts that the deployment expects cannot fire), with a sentence for the
/// operator.
struct Health {
  std::string state = "ok";
  std::string detail;
  std::set<std::string> robots;  // the robots it concerns (empty: the whole service)
};

/// What one PolicyOutput produced.
struct TrackerOutput {
  std::optional<topics::Uncertainty> uncertainty;  // empty when dropped or held
  std::vector<topics::FailureAlert> alerts;        // at most one per alert method per episode
  std::optional<DropReason> dropped;
  bool held = false;  // waiting for its episode's start event
};

class UncertaintyTracker {
 public:
  explicit UncertaintyTracker(TrackerConfig config);

  /// Start: begins a new episode for the robot (replacing any unfinished one) and scores
  /// the outputs held for it, returned in step order. End: forgets it. `dropped` is set
  /// if the event itself was refused.
  std::vector<TrackerOutput> on_episode_event(const topics::EpisodeEvent& event,
                                              std::optional<DropReason>* dropped = nullptr);
  TrackerOutput on_policy_output(const topics::PolicyOutput& output);
  /// Drops held outputs older than hold_unknown and forgets episodes ended longer than
  /// keep_ended ago (call periodically).
  void expire_held();

  std::uint64_t received() const { return received_; }
  std::uint64_t published() const { return published_; }
  std::uint64_t dropped_total() const { return drops_.total(); }
  std::uint64_t dropped(DropReason reason) const { return drops_[reason]; }
  /// The non-zero drop counters, for ServiceStatus.
  std::vector<topics::DropCount> drops_message() const { return drops_.to_message(); }
  /// Episodes started and not ended.
  std::size_t open_episodes() const {
    return std::size_t(std::count_if(episodes_.begin(), episodes_.end(),
                                     [](const auto& e) { return !e.second.ended_at; }));
  }
  /// Whether any threshold can ever fire (false: scores only, no alerts).
  bool has_thresholds() const;
  /// The health since the last call, and starts a new period: "error" if an output since
  /// then had an alert method (after the fused fallback) without a threshold, naming the
  /// robot and settings; else "degraded" if an output's episode fell back from fused to
  /// perturbation (naming the settings and what the calibration lacks for them), or
  /// without any threshold; else "ok". The service calls it once per status period, so
  /// an error is reported every period while such outputs keep arriving.
  Health take_health();
  /// T_w for `robot`.
  int window_for(const std::string& robot) const;

 private:
  static constexpr int kMethodCount = 4;  // uq::kMethods order
  struct Method {
    uq::EpisodeMonitor monitor;  // unused for fused (f(t) is not windowed)
    bool valid = false;
    double threshold = std::numeric_limits<double>::infinity();
    bool alerts = false;  // its first crossing is published as a FailureAlert
  };
  struct Fused {
    std::optional<uq::Fusion> fusion;  // none: unavailable at this episode's settings
    std::vector<int> members;          // method indices, in fusion->members() order
    bool alerted = false;
  };
  struct Episode {
    std::string robot_id;
    std::string episode_id;
    std::optional<std::chrono::steady_clock::time_point> ended_at;
    int max_steps = 0;
    int last_step = -1;
    std::uint32_t queries = 0;
    std::optional<std::array<Method, kMethodCount>> methods;  // created at the first output
    Fused fused;
    std::string fallback;  // why fused is unavailable, when it was asked for ("": it is not)
    std::string settings;  // "K=5 sigma=0.25 T_w=5 model=flow-kp3", for messages
    // The previous scored query's nominal chunk [H, d] and step (consistency).
    std::vector<float> previous_nominal;
    int previous_step = -1;
    int previous_horizon = 0, previous_action_dim = 0;
  };

  std::optional<double> threshold_for(const std::string& method, const topics::PolicyOutput& o,
                                      int window, bool warn);
  void start_methods(const topics::PolicyOutput& o, Episode& episode);
  bool wants_alerts(const std::string& method) const;
  std::optional<dds::Invalid> validate(const topics::PolicyOutput& o, const Episode* episode) const;
  void count_drop(const std::string& robot, DropReason reason, const std::string& detail);

  TrackerConfig config_;
  struct Held {
    topics::PolicyOutput output;
    std::chrono::steady_clock::time_point since;
  };
  TrackerOutput score(const topics::PolicyOutput& o, Episode& episode);

  std::map<std::string, Episode> episodes_;               // by episode id
  std::map<std::string, std::deque<Held>> held_;          // by robot
  std::map<std::string, std::deque<std::string>> ended_;  // recently ended, by robot
  dds::DropCounts drops_{"uncertainty"};
  std::set<std::string> warned_uncalibrated_;  // "method K sigma" already warned
  std::set<std::string> warned_fallback_;      // "robot settings" already warned
  std::set<std::string> uncovered_;            // since the last take_health()
  std::set<std::string> uncovered_robots_;
  std::set<std::string> fallback_;  // "robot settings: why", since the last take_health()
  std::set<std::string> fallback_robots_;
  std::uint64_t received_ = 0;
  std::uint64_t published_ = 0;
};

/// T_w of the consistency detector: config.consistency_window, else the calibration's
/// (the window of its consistency reference, else of its consistency threshold, so the
/// scores are comparable with them), else 1 (eval::RolloutConfig's, chosen on calibration
/// seeds: a plan change is a one-query event).
int consistency_window(const TrackerConfig& config);

/// Refuses, at start-up, a deployment that could never alert as configured. Throws
/// std::runtime_error when the calibration names another model than `served_model`
/// (when both are non-empty), or when a served robot's settings in `robots` (K, sigma,
/// window; every robot of the file and its defaults when `served_robots` is empty) are
/// covered neither by the fused detector (when config.alert_methods has "fused": a
/// perturbation reference and a finite fused threshold at config.alpha) nor by a
/// perturbation threshold at config.alpha (the fallback). Returns what it could not check
/// (a robot whose K or sigma the file leaves unset). Without a calibration there is
/// nothing to check; an explicit perturbation threshold covers every setting.
std::vector<std::string> check_deployment(const TrackerConfig& config,
                                          const std::string& served_model,
                                          const dds::RobotConfigFile* robots,
                                          const std::set<std::string>& served_robots);

}  // namespace qualm::uncertainty
