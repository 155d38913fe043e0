// qualm-uncertainty as a class: subscribes PolicyOutput and EpisodeEvent, publishes
// Uncertainty for every policy query (four detectors), a FailureAlert at the first
// threshold crossing of an episode (per alert method, fused by default), and a periodic
// ServiceStatus with its drop counters and its health: "error" while outputs arrive whose
// alert method has no threshold, "degraded" while the fused detector falls back to
// perturbation (see UncertaintyTracker).
// Owns no participant: the caller's Participant must outlive it.
// Thread-safety: run() on one thread; stop() from any thread.
#pragma once

#include "services/common/dispatcher.hpp"
#include "services/uncertainty/tracker.hpp"

#include <chrono>
#include <set>
#include <string>

namespace qualm::uncertainty {

struct ServiceConfig {
  TrackerConfig tracker;
  std::string service_id = "uncertainty";
  std::chrono::milliseconds status_period{10000};  // ServiceStatus + one log line
  std::set<std::string> robots;                    // serve only these robots (empty: every robot)
};

class UncertaintyService {
 public:
  UncertaintyService(dds::Participant& participant, ServiceConfig config);

  /// Serves until stop(); returns after publishing a last ServiceStatus.
  void run();
  void stop() { dispatcher_.stop(); }

 private:
  void publish(const TrackerOutput& out);
  void publish_status();

  ServiceConfig config_;
  UncertaintyTracker tracker_;
  dds::Reader<topics::PolicyOutput> outputs_;
  dds::Reader<topics::EpisodeEvent> events_;
  dds::Writer<topics::Uncertainty> uncertainty_;
  dds::Writer<topics::FailureAlert> alerts_;
  dds::Writer<topics::ServiceStatus> status_;
  dds::Dispatcher dispatcher_;
  std::uint64_t write_failures_ = 0;
  std::string said_degraded_;  // the last degraded detail logged
};

}  // namespace qualm::uncertainty
