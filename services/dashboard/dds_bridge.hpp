// Subscribes the topics the dashboard shows live (EpisodeEvent, Uncertainty,
// FailureAlert, ServiceStatus) and feeds them, as JSON, to a FleetState and a LiveHub. Runs a
// Dispatcher on its own thread. A sample its topic's validator refuses
// (services/common/validate.hpp) is counted and logged, and never shown. The JSON forms are in
// docs/api.md ("Live events").
//
// Ownership: owns its Participant. Thread-safety: construct and destroy on one thread;
// the hub and the fleet state are called from the bridge's thread.
#pragma once

#include "services/common/topics.hpp"
#include "services/dashboard/live.hpp"

#include <memory>
#include <optional>
#include <string>

namespace qualm::dashboard {

struct BridgeOptions {
  std::optional<int> domain;     // nullopt: $QUALM_DOMAIN, else 0
  std::string qos_file;          // empty: the source tree's QoS profiles
  std::string discovery_server;  // empty: $QUALM_DISCOVERY_SERVER, else multicast
  std::string security_dir;      // empty: $QUALM_SECURITY, else no DDS Security
};

/// A sample as the JSON the bridge gives the fleet state and the browsers (docs/api.md,
/// "Live events"). Only for samples their topic's validator accepted.
nlohmann::json to_json(const topics::EpisodeEvent& e);
nlohmann::json to_json(const topics::Uncertainty& u);
nlohmann::json to_json(const topics::FailureAlert& a);
nlohmann::json to_json(const topics::ServiceStatus& s);

class DdsBridge {
 public:
  /// Joins the domain and starts listening; throws std::runtime_error if DDS fails.
  DdsBridge(const BridgeOptions& options, LiveHub& hub, FleetState& fleet);
  ~DdsBridge();
  DdsBridge(const DdsBridge&) = delete;
  DdsBridge& operator=(const DdsBridge&) = delete;

  int domain_id() const;
  /// Samples received per topic so far.
  std::uint64_t received() const;
  /// Samples refused by their topic's validator so far.
  std::uint64_t dropped() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace qualm::dashboard
