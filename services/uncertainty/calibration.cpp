#include "services/uncertainty/calibration.hpp"

#include <nlohmann/json.hpp>

#include <climits>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <limits>
#include <stdexcept>

namespace qualm::uncertainty {
using nlohmann::json;

std::optional<ThresholdEntry> Calibration::find(const std::string& method, int samples,
                                                double sigma, double alpha,
                                                const std::string& for_model,
                                                std::optional<int> window) const {
  if (!model_id.empty() && !for_model.empty() && model_id != for_model) return std::nullopt;
  for (const auto& t : thresholds) {
    if (t.method != method || t.samples != samples) continue;
    if (window && t.window != *window) continue;
    if (method != "sampling" && std::abs(t.sigma - sigma) > 1e-6) continue;
    if (std::abs(t.alpha - alpha) > 1e-9) continue;
    return t;
  }
  return std::nullopt;
}

bool Calibration::has_method(const std::string& method) const {
  for (const auto& t : thresholds) {
    if (t.method == method) return true;
  }
  return false;
}

namespace {

[[noreturn]] void fail(const std::string& path, const std::string& field, const std::string& why) {
  throw std::runtime_error(path + ": " + field + ": " + why);
}

template <typename T>
T field_of(const json& j, const std::string& key, const std::string& path,
           const std::string& where) {
  if (!j.contains(key)) fail(path, where + key, "missing");
  // nlohmann casts a float to int, undefined beyond int's range: take integral values only.
  if constexpr (std::is_same_v<T, int>) {
    const json& x = j.at(key);
    const double value = x.is_number() ? x.get<double>() : NAN;
    if (x.is_number() && !(value == std::trunc(value) && value >= INT_MIN && value <= INT_MAX))
      fail(path, where + key, "must be an integer, not " + x.dump());
  }
  try {
    return j.at(key).get<T>();
  } catch (const json::exception&) {
    fail(path, where + key, "has the wrong type (" + std::string(j.at(key).type_name()) + ")");
  }
}

}  // namespace

Calibration load_calibration(const std::string& path) {
  std::ifstream in(path);
  if (!in) fail(path, "file", "cannot be opened");
  json j;
  try {
    j = json::parse(in);
  } catch (const json::parse_error& e) {
    fail(path, "file", std::string("is not valid JSON (") + e.what() + ")");
  }
  if (!j.is_object()) fail(path, "file", "must be a JSON object");
  if (field_of<std::string>(j, "format", path, "") != "qualm-calibration") {
    fail(path, "format", "must be \"qualm-calibration\"");
  }
  if (const int v = field_of<int>(j, "version", path, ""); v != 1) {
    fail(path, "version", "is " + std::to_string(v) + ", this build reads version 1");
  }
  Calibration c;
  if (j.contains("model_id")) c.model_id = field_of<std::string>(j, "model_id", path, "");
  const json& list = j.contains("thresholds") ? j.at("thresholds") : json();
  if (!list.is_array()) fail(path, "thresholds", "must be an array");
  for (std::size_t i = 0; i < list.size(); ++i) {
    const json& e = list[i];
    const std::string where = "thresholds[" + std::to_string(i) + "].";
    if (!e.is_object()) fail(path, where, "must be an object");
    ThresholdEntry t;
    t.method = field_of<std::string>(e, "method", path, where);
    if (t.method != "perturbation" && t.method != "sampling") {
      fail(path, where + "method",
           "must be \"perturbation\" or \"sampling\", not \"" + t.method + "\"");
    }
    t.samples = field_of<int>(e, "K", path, where);
    if (t.samples < 1) fail(path, where + "K", "must be >= 1");
    t.sigma = e.contains("sigma") ? field_of<double>(e, "sigma", path, where) : 0.0;
    t.window = e.contains("window") ? field_of<int>(e, "window", path, where) : 5;
    if (t.window < 1) fail(path, where + "window", "must be >= 1");
    t.alpha = field_of<double>(e, "alpha", path, where);
    if (!(t.alpha > 0 && t.alpha < 1)) fail(path, where + "alpha", "must be in (0, 1)");
    if (!e.contains("delta")) fail(path, where + "delta", "missing");
    t.delta = e.at("delta").is_null() ? std::numeric_limits<double>::infinity()
                                      : field_of<double>(e, "delta", path, where);
    if (std::isnan(t.delta)) fail(path, where + "delta", "is NaN");
    t.n = e.contains("N") ? field_of<int>(e, "N", path, where) : 0;
    c.thresholds.push_back(t);
  }
  return c;
}

void save_calibration(const Calibration& c, const std::string& path) {
  json list = json::array();
  for (const auto& t : c.thresholds) {
    list.push_back({{"method", t.method},
                    {"K", t.samples},
                    {"sigma", t.sigma},
                    {"window", t.window},
                    {"alpha", t.alpha},
                    {"delta", std::isfinite(t.delta) ? json(t.delta) : json(nullptr)},
                    {"N", t.n}});
  }
  const json j = {{"format", "qualm-calibration"},
                  {"version", 1},
                  {"model_id", c.model_id},
                  {"thresholds", list}};
  const std::string tmp = path + ".tmp";
  {
    std::ofstream out(tmp);
    if (!out) throw std::runtime_error(path + ": cannot be written");
    out << j.dump(2) << "\n";
    if (!out) throw std::runtime_error(path + ": write failed");
  }
  std::filesystem::rename(tmp, path);
}

}  // namespace qualm::uncertainty
