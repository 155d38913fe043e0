// The command-line flags every Qualm service shares: DDS domain, discovery server, QoS
// file, DDS Security directory and log level, plus the `--robots` list the per-robot
// services take. One place, so the services spell them, default them and document them
// alike (docs/deploy.md).
// Header-only, like CLI11 itself, so qualm::dds does not link CLI11 for the services' mains.
#pragma once

#include "install/paths.hpp"
#include "services/common/dds.hpp"

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>

#include <optional>
#include <set>
#include <string>
#include <vector>

namespace qualm::dds {

struct ServiceFlags {
  std::optional<int> domain;
  std::string discovery_server;
  std::string qos_file;
  std::string security_dir;
  std::string log_level = "info";

  void add_to(CLI::App& app) {
    app.add_option("--domain", domain, "DDS domain id (default: $QUALM_DOMAIN, else 0)");
    app.add_option("--discovery-server", discovery_server,
                   "Fast DDS discovery server(s) host:port[,...] to use instead of multicast "
                   "(default: $QUALM_DISCOVERY_SERVER)");
    app.add_option("--qos-file", qos_file,
                   "QoS profile XML (default: " + install::qos_file() +
                       ": $QUALM_QOS_FILE if set, else the shipped file)");
    app.add_option("--security", security_dir,
                   "DDS Security: the directory scripts/make-certs made (default: "
                   "$QUALM_SECURITY; unset: no security)");
    app.add_option("--log-level", log_level, "log verbosity")
        ->capture_default_str()
        ->check(CLI::IsMember({"trace", "debug", "info", "warn", "error"}));
  }

  /// Sets the log level and returns the participant options for a participant called
  /// `name` (the domain resolved from $QUALM_DOMAIN when --domain is absent; throws on
  /// an invalid one). With security on, the participant is `service`'s identity for
  /// `robots` (security_identity) and speaks in those robots' partitions.
  ParticipantOptions apply(const std::string& name, const std::string& service,
                           const std::set<std::string>& robots = {}) const {
    spdlog::set_level(spdlog::level::from_str(log_level));
    ParticipantOptions options;
    options.domain_id = resolve_domain_id(domain);
    options.qos_file = qos_file;
    options.discovery_server = discovery_server;
    options.name = name;
    options.security_dir = resolve_security_dir(security_dir);
    options.identity = security_identity(service, robots);
    options.robots = robots;
    return options;
  }
};

/// The robots a `--robots a,b` list names (CLI11 splits it at the commas); empty items
/// are skipped and repeats merged, so no list is the empty set (serve every robot).
inline std::set<std::string> robot_set(const std::vector<std::string>& list) {
  std::set<std::string> robots;
  for (const auto& r : list)
    if (!r.empty()) robots.insert(r);
  return robots;
}

}  // namespace qualm::dds
