#include "uq/calibration.hpp"

#include <nlohmann/json.hpp>

#include <algorithm>

#include <climits>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <limits>
#include <stdexcept>

namespace qualm::uq {
using nlohmann::json;

bool is_method(const std::string& name) {
  return std::find(std::begin(kMethods), std::end(kMethods), name) != std::end(kMethods);
}

namespace {

// Which settings identify a method's scores: sampling has no sigma, consistency neither
// K nor sigma.
bool same_settings(const std::string& method, int samples_a, double sigma_a, int samples_b,
                   double sigma_b) {
  if (method != "consistency" && samples_a != samples_b) return false;
  if ((method == "perturbation" || method == "fused") && std::abs(sigma_a - sigma_b) > 1e-6)
    return false;
  return true;
}

}  // namespace

std::optional<ThresholdEntry> Calibration::find(const std::string& method, int samples,
                                                double sigma, double alpha,
                                                const std::string& for_model,
                                                std::optional<int> window) const {
  if (!model_id.empty() && !for_model.empty() && model_id != for_model) return std::nullopt;
  for (const auto& t : thresholds) {
    if (t.method != method || !same_settings(method, t.samples, t.sigma, samples, sigma)) continue;
    if (window && t.window != *window) continue;
    if (std::abs(t.alpha - alpha) > 1e-9) continue;
    return t;
  }
  return std::nullopt;
}

const ReferenceEntry* Calibration::find_reference(const std::string& method, int samples,
                                                  double sigma, int window) const {
  for (const auto& r : references) {
    if (r.method == method && r.window == window &&
        same_settings(method, r.samples, r.sigma, samples, sigma))
      return &r;
  }
  return nullptr;
}

std::optional<Fusion> Calibration::fusion_for(const std::vector<std::string>& available,
                                              int samples, double sigma, int window,
                                              const std::string& for_model,
                                              std::optional<int> consistency_window) const {
  if (!model_id.empty() && !for_model.empty() && model_id != for_model) return std::nullopt;
  if (!find_reference("perturbation", samples, sigma, window)) return std::nullopt;
  std::vector<FusionMember> members;
  for (const char* method : kMethods) {
    if (std::string(method) == "fused") continue;
    const bool have = std::find(available.begin(), available.end(), method) != available.end();
    const ReferenceEntry* r = nullptr;
    if (std::string(method) != "consistency") {
      r = find_reference(method, samples, sigma, window);
    } else if (consistency_window) {
      r = find_reference(method, 0, 0.0, *consistency_window);
    } else {
      for (const auto& entry : references)
        if (entry.method == "consistency" && !r) r = &entry;
    }
    // The fused threshold was calibrated on every member the file has here: without one
    // of them (sampling off, an L1 head) f is on another scale and the threshold would
    // not hold, so there is no fused detector rather than a wrong one.
    if (r && !have) return std::nullopt;
    if (r) members.push_back({method, r->scores});
  }
  return Fusion(std::move(members), fusion);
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

// The entry's method, one of `allowed` (empty: any of kMethods).
std::string method_of(const json& e, const std::string& path, const std::string& where,
                      const std::vector<std::string>& allowed) {
  const auto method = field_of<std::string>(e, "method", path, where);
  const bool ok = allowed.empty()
                      ? is_method(method)
                      : std::find(allowed.begin(), allowed.end(), method) != allowed.end();
  if (!ok) {
    std::string names;
    for (const auto& m : allowed.empty()
                             ? std::vector<std::string>(std::begin(kMethods), std::end(kMethods))
                             : allowed)
      names += (names.empty() ? "" : ", ") + m;
    fail(path, where + "method", "must be one of " + names + ", not \"" + method + "\"");
  }
  return method;
}

// K: 1..64 for the chunk-drawing methods, 0 for consistency (it draws none).
int samples_of(const json& e, const std::string& method, const std::string& path,
               const std::string& where) {
  const int K = field_of<int>(e, "K", path, where);
  if (method == "consistency" && K != 0) fail(path, where + "K", "must be 0 for consistency");
  if (method != "consistency" && (K < 1 || K > 64)) fail(path, where + "K", "must be 1..64");
  return K;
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
  const int version = field_of<int>(j, "version", path, "");
  if (version != 1 && version != 2) {
    fail(path, "version", "is " + std::to_string(version) + ", this build reads versions 1 and 2");
  }
  Calibration c;
  if (j.contains("model_id")) c.model_id = field_of<std::string>(j, "model_id", path, "");
  if (j.contains("fusion")) {
    try {
      c.fusion = parse_fusion_rule(field_of<std::string>(j, "fusion", path, ""));
    } catch (const std::invalid_argument& e) {
      fail(path, "fusion", e.what());
    }
  }
  const json& list = j.contains("thresholds") ? j.at("thresholds") : json();
  if (!list.is_array()) fail(path, "thresholds", "must be an array");
  for (std::size_t i = 0; i < list.size(); ++i) {
    const json& e = list[i];
    const std::string where = "thresholds[" + std::to_string(i) + "].";
    if (!e.is_object()) fail(path, where, "must be an object");
    ThresholdEntry t;
    const bool v1 = version == 1;
    t.method = method_of(
        e, path, where,
        v1 ? std::vector<std::string>{"perturbation", "sampling"} : std::vector<std::string>{});
    t.samples = samples_of(e, t.method, path, where);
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
  const json& refs = j.contains("references") ? j.at("references") : json::array();
  if (!refs.is_array()) fail(path, "references", "must be an array");
  for (std::size_t i = 0; i < refs.size(); ++i) {
    const json& e = refs[i];
    const std::string where = "references[" + std::to_string(i) + "].";
    if (!e.is_object()) fail(path, where, "must be an object");
    ReferenceEntry r;
    r.method = method_of(e, path, where, {"perturbation", "sampling", "consistency"});
    r.samples = samples_of(e, r.method, path, where);
    r.sigma = e.contains("sigma") ? field_of<double>(e, "sigma", path, where) : 0.0;
    r.window = field_of<int>(e, "window", path, where);
    if (r.window < 1) fail(path, where + "window", "must be >= 1");
    r.scores = field_of<std::vector<double>>(e, "scores", path, where);
    if (r.scores.empty()) fail(path, where + "scores", "is empty");
    for (double v : r.scores)
      if (!std::isfinite(v)) fail(path, where + "scores", "holds a non-finite value");
    std::sort(r.scores.begin(), r.scores.end());
    c.references.push_back(std::move(r));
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
  json refs = json::array();
  for (const auto& r : c.references) {
    refs.push_back({{"method", r.method},
                    {"K", r.samples},
                    {"sigma", r.sigma},
                    {"window", r.window},
                    {"scores", r.scores}});
  }
  const json j = {{"format", "qualm-calibration"}, {"version", 2},       {"model_id", c.model_id},
                  {"fusion", to_string(c.fusion)}, {"thresholds", list}, {"references", refs}};
  const std::string tmp = path + ".tmp";
  {
    std::ofstream out(tmp);
    if (!out) throw std::runtime_error(path + ": cannot be written");
    out << j.dump(2) << "\n";
    if (!out) throw std::runtime_error(path + ": write failed");
  }
  std::filesystem::rename(tmp, path);
}

}  // namespace qualm::uq
