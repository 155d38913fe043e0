// qualm-robot as a class: one simulated robot working through a schedule of (suite,
// task, seed) episodes. Per episode it publishes an EpisodeEvent start, then at every
// query step an Observation (both cameras as rgb8, proprio, instruction), waits for the
// PolicyOutput of that step and executes the first `open_loop` actions of its nominal
// chunk; at the end an EpisodeEvent with the outcome (success, failure, or aborted with
// the reason when no answer came within the timeout or the robot was stopped).
// Lock-step by default (as fast as the policy answers); real time (20 Hz) on request.
//
// Before the first episode the robot waits until it is ready (wait_services): it has
// seen a ServiceStatus from a policy and from an uncertainty service that serve it (see
// serves()), its Observation writer and EpisodeEvent writer are matched with readers and
// its PolicyOutput reader with a writer. Without that, the first episode's observations
// go to services not yet there and come back aborted or unscored. A policy or
// uncertainty service that publishes no ServiceStatus (not Qualm's) still works: after
// wait_services the robot says what it did not see and goes on, as long as a policy is
// matched; with nothing matched it throws.
// Thread-safety: run() on one thread; stop() from any thread.
#pragma once

#include "services/common/dds.hpp"
#include "services/common/validate.hpp"
#include "sim/episode.hpp"
#include "sim/scene.hpp"

#include <atomic>
#include <chrono>
#include <functional>
#include <stdexcept>
#include <string>
#include <vector>

namespace qualm::robot {

struct EpisodePlan {
  std::string suite;  // e.g. "goal-env"
  int task = 0;
  std::uint64_t seed = 0;
};

/// `episodes` plans per suite, tasks cycled, seeds from `first_seed` up.
std::vector<EpisodePlan> make_schedule(const sim::SceneLibrary& library,
                                       const std::vector<std::string>& suites, int episodes,
                                       std::uint64_t first_seed);
/// A schedule file: [{"suite": "goal-env", "task": 2, "seed": 7}, ...]. Throws
/// std::runtime_error naming the file, the entry and the field.
std::vector<EpisodePlan> load_schedule(const std::string& path);

/// Whether `status` says its service serves `robot`: its `robots` list names it; or the
/// list is empty (the whole service) and its service id names no robots ("policy",
/// "uncertainty") or names this one after the '/' ("uncertainty/robot-1",
/// "policy/robot-1,robot-2", the per-robot ids of the deploy units and `qualm demo`).
bool serves(const topics::ServiceStatus& status, const std::string& robot);
/// Whether a service id is a policy's ("policy...") or an uncertainty service's
/// ("uncertainty..."): the kind is the id's start, as the services' defaults spell it.
bool is_policy_service(const std::string& service_id);
bool is_uncertainty_service(const std::string& service_id);

struct RobotConfig {
  std::string robot_id = "robot-1";
  std::vector<EpisodePlan> schedule;
  bool loop = false;      // start the schedule over when it ends
  int open_loop = 4;      // actions executed per policy answer
  bool realtime = false;  // 20 Hz control instead of lock-step
  // Lock-step (and real time): how long to wait for the answer to one observation
  // before the episode is aborted, with this deadline in its reason.
  std::chrono::milliseconds answer_timeout{5000};
  // Start-up: how long to wait for the services' ServiceStatus and the topic matches
  // before going on without the statuses; 0: wait only for the matches, up to
  // discovery_timeout.
  std::chrono::milliseconds wait_services{30000};
  std::chrono::milliseconds discovery_timeout{20000};
  // Start-up with DDS Security: when the services are not all up after this long, run()
  // throws NotReadyRejoin so that the caller joins again with a new participant (0:
  // never). Fast DDS 2.9 left a robot and one of its services (the policy twice, the
  // uncertainty service once) matched on nothing, with no error on either side, in 3 of
  // 37 two-robot start-ups of `qualm demo --secure`; with a new participant, so a new
  // handshake, the robot was ready 2.5 s later.
  std::chrono::milliseconds rejoin_after{0};
  int image_size = 64;
  std::string model_id;  // recorded in EpisodeEvent (informational)
};

struct EpisodeSummary {
  std::string episode_id;
  EpisodePlan plan;
  topics::Outcome outcome = topics::OUTCOME_NONE;
  int length = 0;
  std::string reason;
};

/// Thrown by RobotService::run when the services were not up within rejoin_after.
struct NotReadyRejoin : std::runtime_error {
  using std::runtime_error::runtime_error;
};

class RobotService {
 public:
  RobotService(dds::Participant& participant, const sim::SceneLibrary& library, RobotConfig config);
  /// Runs the schedule (forever with `loop`) until done or stop(). Returns the episodes.
  std::vector<EpisodeSummary> run(const std::function<void(const EpisodeSummary&)>& on_end = {});
  void stop() { stopping_ = true; }

 private:
  EpisodeSummary run_episode(const EpisodePlan& plan, int index);
  bool wait_until_ready();
  void publish_event(const EpisodeSummary& s, const sim::Episode& ep, topics::EpisodePhase phase);

  const sim::SceneLibrary& library_;
  RobotConfig config_;
  dds::Writer<topics::EpisodeEvent> events_;
  dds::Writer<topics::Observation> observations_;
  dds::Reader<topics::PolicyOutput> outputs_;
  dds::DropCounts answer_drops_{"robot"};  // policy answers refused by dds::validate
  dds::Reader<topics::ServiceStatus> statuses_;
  std::atomic<bool> stopping_{false};
};

}  // namespace qualm::robot
