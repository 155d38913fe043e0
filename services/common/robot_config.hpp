// The per-robot settings file (deploy/robot-config.json) that the policy and the
// uncertainty service of a deployment both read, so they agree on what each robot runs:
//
//   { "defaults": { "head": "flow", "K": 5, "sigma": 0.25, "window": 5 },
//     "robots":   { "robot-1": { "K": 2 } } }
//
// Each object may set "head", "K", "sigma", "site_begin", "site_end", "sampling",
// "start_noise" (the policy's query) and "window" (the uncertainty service's T_w). A
// robot's settings are the defaults overlaid with its own entry; a field set nowhere
// stays unset, and each reader falls back to its own flag or default for it.
#pragma once

#include <map>
#include <optional>
#include <string>

namespace qualm::dds {

struct RobotSettings {
  std::optional<std::string> head;  // "flow" | "l1"
  std::optional<int> samples;       // K
  std::optional<float> sigma;
  std::optional<int> site_begin, site_end;
  std::optional<bool> sampling;
  std::optional<float> start_noise;
  std::optional<int> window;  // T_w, in queries
};

struct RobotConfigFile {
  RobotSettings defaults;
  std::map<std::string, RobotSettings> robots;  // each already overlaid on the defaults

  /// The settings of `robot`: its entry, else the defaults.
  const RobotSettings& settings_for(const std::string& robot) const;
};

/// Parses and checks a robot config file. Throws std::runtime_error naming the file, the
/// field and what is wrong (unknown field, wrong type, K < 1, sigma < 0, window < 1, ...).
RobotConfigFile read_robot_config(const std::string& path);

}  // namespace qualm::dds
