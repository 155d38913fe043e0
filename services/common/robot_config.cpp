#include "services/common/robot_config.hpp"

#include "services/common/json_file.hpp"

#include <climits>
#include <cmath>
#include <stdexcept>

namespace qualm::dds {
namespace {

[[noreturn]] void fail(const std::string& path, const std::string& where, const std::string& why) {
  throw std::runtime_error(path + ": " + where + ": " + why);
}

template <typename T>
T get(const nlohmann::json& j, const std::string& key, const std::string& path,
      const std::string& where) {
  // nlohmann casts a float to int, undefined beyond int's range: take integral values only.
  if constexpr (std::is_same_v<T, int>) {
    const auto& x = j.at(key);
    const double value = x.is_number() ? x.get<double>() : NAN;
    if (x.is_number() && !(value == std::trunc(value) && value >= INT_MIN && value <= INT_MAX))
      fail(path, where + "." + key, "must be an integer, not " + x.dump());
  }
  try {
    return j.at(key).get<T>();
  } catch (const nlohmann::json::exception&) {
    fail(path, where + "." + key,
         std::string("has the wrong type (") + j.at(key).type_name() + ")");
  }
}

// Overlays the fields `j` sets on `s`, checking each.
void overlay(const nlohmann::json& j, RobotSettings& s, const std::string& path,
             const std::string& where) {
  if (!j.is_object()) fail(path, where, "must be an object");
  for (const auto& [key, value] : j.items()) {
    if (key == "head") {
      s.head = get<std::string>(j, key, path, where);
      if (*s.head != "flow" && *s.head != "l1") fail(path, where + ".head", "must be flow or l1");
    } else if (key == "K") {
      s.samples = get<int>(j, key, path, where);
      if (*s.samples < 1 || *s.samples > 64) fail(path, where + ".K", "must be in 1..64");
    } else if (key == "sigma") {
      s.sigma = get<float>(j, key, path, where);
      if (!std::isfinite(*s.sigma) || *s.sigma < 0) fail(path, where + ".sigma", "must be >= 0");
    } else if (key == "site_begin") {
      s.site_begin = get<int>(j, key, path, where);
    } else if (key == "site_end") {
      s.site_end = get<int>(j, key, path, where);
    } else if (key == "sampling") {
      s.sampling = get<bool>(j, key, path, where);
    } else if (key == "start_noise") {
      s.start_noise = get<float>(j, key, path, where);
      if (!std::isfinite(*s.start_noise) || *s.start_noise < 0 || *s.start_noise > 4) {
        fail(path, where + ".start_noise", "must be in [0, 4]");
      }
    } else if (key == "window") {
      s.window = get<int>(j, key, path, where);
      if (*s.window < 1 || *s.window > 10000) fail(path, where + ".window", "must be in 1..10000");
    } else {
      // A misspelt key would otherwise leave a robot on settings nobody intended.
      fail(path, where + "." + key,
           "unknown field (known: head, K, sigma, site_begin, site_end, sampling, start_noise, "
           "window)");
    }
  }
}

}  // namespace

const RobotSettings& RobotConfigFile::settings_for(const std::string& robot) const {
  auto it = robots.find(robot);
  return it == robots.end() ? defaults : it->second;
}

RobotConfigFile read_robot_config(const std::string& path) {
  const nlohmann::json j = read_json_file(path);
  if (!j.is_object()) fail(path, "file", "must be a JSON object");
  RobotConfigFile config;
  for (const auto& [key, value] : j.items()) {
    if (key != "defaults" && key != "robots") {
      fail(path, key, "unknown field (known: defaults, robots)");
    }
  }
  if (j.contains("defaults")) overlay(j.at("defaults"), config.defaults, path, "defaults");
  if (j.contains("robots")) {
    if (!j.at("robots").is_object()) fail(path, "robots", "must be an object");
    for (const auto& [robot, value] : j.at("robots").items()) {
      if (robot.empty()) fail(path, "robots", "a robot id is empty");
      RobotSettings s = config.defaults;
      overlay(value, s, path, "robots." + robot);
      config.robots[robot] = s;
    }
  }
  return config;
}

}  // namespace qualm::dds
