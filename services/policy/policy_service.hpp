// qualm-policy as a class: one loaded model (constant Weights) serving one or more robots,
// each with its own InferenceState (per-episode perturbation noise, drawn at the
// EpisodeEvent start from the episode's seed). Each Observation is answered with one
// PolicyOutput: the nominal chunk, K perturbed chunks and (flow head) K sampled chunks,
// and the inference time. A ServiceStatus (state "ok", `robots` = the robots it serves,
// empty for every robot, with its counters) goes out once at start and every status
// period, so a robot can tell the policy that serves it is up before its first episode.
//
// Observations that arrive together (a lock-step fleet) are answered together, as one
// forward pass (model::query_batch), up to max_batch: a ready observation waits while
// another served robot in a running episode has not sent its next one yet, at most
// batch_wait; with no such robot, or max_batch 1, it is answered at once.
//
// Bad input is counted and dropped (wrong topic version, an observation without a start
// event, images of the wrong size or encoding), logged once per robot and reason.
// Thread-safety: run() on one thread; stop() from any thread. Weights must outlive it.
#pragma once

#include "model/vla.hpp"
#include "services/common/dds.hpp"

#include <fastdds/dds/core/condition/GuardCondition.hpp>
#include <fastdds/dds/core/condition/StatusCondition.hpp>
#include <fastdds/dds/core/condition/WaitSet.hpp>

#include <atomic>
#include <chrono>
#include <functional>
#include <map>
#include <optional>
#include <set>
#include <string>
#include <vector>

namespace qualm::policy {

struct RobotPolicyConfig {
  model::QueryConfig query;  // head, K, sigma, site range, sampling, start noise
};

struct PolicyConfig {
  std::string model_id = "model";
  RobotPolicyConfig defaults;
  std::map<std::string, RobotPolicyConfig> per_robot;  // overrides by robot id
  std::set<std::string> robots;                        // serve only these (empty: every robot)
  std::string service_id;  // ServiceStatus id; empty: "policy/<robots>", "policy" for every robot
  std::chrono::milliseconds status_period{10000};  // ServiceStatus + one log line
  // Observations answered by one forward pass, at most (1: each alone, as query()).
  int max_batch = 8;
  // The longest a ready observation waits for other robots' to join its batch. A robot
  // of a lock-step fleet sends its next observation a few milliseconds (its simulator
  // step and render, 2-3 ms of CPU) after its answer, so the fleet's observations
  // arrive within this; it is under one query's model time (about 8 ms on one thread),
  // and a robot whose peers are idle or ended never waits.
  std::chrono::milliseconds batch_wait{5};
};

/// Applies a per-robot config file (services/common/robot_config.hpp) on top of `config`:
/// its defaults over config.defaults, each robot's entry over those. "window" is the
/// uncertainty service's and ignored here. Throws std::runtime_error naming the file,
/// field and reason.
void load_robot_config(const std::string& path, PolicyConfig& config);

class PolicyService {
 public:
  PolicyService(dds::Participant& participant, const model::Weights& weights, PolicyConfig config);
  ~PolicyService();
  /// Publishes a ServiceStatus, then serves until stop().
  void run();
  void stop();
  const std::string& service_id() const { return config_.service_id; }
  std::uint64_t answered() const { return answered_; }

 private:
  struct Robot {
    std::string episode_id;
    std::optional<model::InferenceState> state;
    // A robot sends an observation again when a policy service joins while it waits
    // (services/robot); the service that already answered that step does not again.
    std::int64_t last_answered_step = -1;
    std::chrono::steady_clock::time_point last_answered{};  // its peers wait for it a while
    bool pending = false;                                   // its observation waits in pending_
  };
  // A validated observation of a started episode, waiting for its batch.
  struct Pending {
    topics::Observation observation;
    std::size_t cams[2];  // the agentview's and the wrist's index in its images
    std::chrono::steady_clock::time_point since;
  };
  void on_event(const topics::EpisodeEvent& e);
  void on_observation(const topics::Observation& o);
  // Checks an observation of a started episode and queues it for the next batch.
  void answer(const topics::Observation& o);
  // Answers the queue if it is full, no other robot's observation is expected, or its
  // oldest entry has waited batch_wait.
  void answer_due();
  // Runs f; an exception ends only that call, counted and logged once per kind and message.
  void guarded(const char* what, const std::function<void()>& f);
  bool expecting_more() const;
  // Runs the model on every queued observation, batched where their queries allow, and
  // publishes the answers.
  void flush();
  void publish(const Pending& p, const model::QueryResult& r, double ms);
  void drop(const std::string& robot, const std::string& reason, const std::string& detail);
  const RobotPolicyConfig& config_for(const std::string& robot) const;
  void publish_status();

  const model::Weights& weights_;
  PolicyConfig config_;
  std::string build_isa_, cpu_model_;  // sent with every output (model/build_info.hpp)
  dds::Reader<topics::EpisodeEvent> events_;
  dds::Reader<topics::Observation> observations_;
  dds::Writer<topics::PolicyOutput> outputs_;
  dds::Writer<topics::ServiceStatus> status_;
  // The service's loop (run()) waits here for data, stop() or a batch's deadline. Not
  // dds::Dispatcher: its per-sample handlers cannot see where the samples that arrived
  // together end, which a batch needs, and its timed tasks step in whole milliseconds.
  eprosima::fastdds::dds::WaitSet wait_set_;
  eprosima::fastdds::dds::GuardCondition stop_condition_;
  std::atomic<bool> stopped_{false};
  std::uint64_t handler_errors_ = 0;
  std::set<std::pair<std::string, std::string>> logged_errors_;
  std::map<std::string, Robot> robots_;
  std::map<std::string, std::uint64_t> drops_;
  // Per robot, its latest observation of an episode whose start has not arrived: the two
  // come from different writers, which DDS does not order, and the robot waits for this
  // answer until its deadline. Answered when the start comes; counted unknown_episode
  // when another replaces it. At most kMaxHeld robots.
  std::map<std::string, topics::Observation> held_;
  static constexpr std::size_t kMaxHeld = 1024;
  std::set<std::pair<std::string, std::string>> logged_;
  std::uint64_t received_ = 0;  // observations for the robots it serves
  std::uint64_t answered_ = 0;
  std::vector<Pending> pending_;
  model::BatchWorkspace workspace_;
  std::vector<model::QueryResult> results_;
};

}  // namespace qualm::policy
