// qualm-uncertainty as a class: subscribes PolicyOutput and EpisodeEvent, publishes
// Uncertainty for every policy query, a FailureAlert at the first threshold crossing
// of an episode (per method), and a periodic ServiceStatus with its drop counters and its
// health: "error" while outputs arrive that no threshold covers (see UncertaintyTracker).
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
  bool said_degraded_ = false;
};

}  // namespace qualm::uncertainty
