// Alert thresholds calibrated without failure labels (split conformal, see
// uq/metrics.hpp), as written by `qualm eval calibrate` and loaded by the uncertainty
// service. File format (JSON):
//
//   { "format": "qualm-calibration", "version": 1, "model_id": "flow-v1",
//     "thresholds": [ { "method": "perturbation", "K": 5, "sigma": 0.25, "window": 5,
//                       "alpha": 0.1, "delta": 0.0123, "N": 120 } ] }
//
// "delta": null means +inf (too few calibration successes for that alpha).
#pragma once

#include <optional>
#include <string>
#include <vector>

namespace qualm::uncertainty {

struct ThresholdEntry {
  std::string method;  // "perturbation" | "sampling"
  int samples = 0;     // K
  double sigma = 0.0;  // perturbation scale (ignored when matching "sampling")
  int window = 5;      // T_w the scores were computed with
  double alpha = 0.1;  // target false-alarm rate
  double delta = 0.0;  // alert when U_t > delta (+inf: never)
  int n = 0;           // calibration successes
};

struct Calibration {
  std::string model_id;  // empty: applies to any model
  std::vector<ThresholdEntry> thresholds;

  /// The entry for (method, K, sigma, alpha[, window]), if any. sigma is compared to 1e-6
  /// and not at all for "sampling"; a non-empty model_id must equal this file's; a
  /// threshold is only valid for the window T_w its scores were computed with, so a
  /// given `window` must match too.
  std::optional<ThresholdEntry> find(const std::string& method, int samples, double sigma,
                                     double alpha, const std::string& model_id,
                                     std::optional<int> window = std::nullopt) const;
  /// Whether any entry is for `method`.
  bool has_method(const std::string& method) const;
};

/// Parses a calibration file. Throws std::runtime_error naming the file, the field and
/// what is wrong with it.
Calibration load_calibration(const std::string& path);
/// Writes `calibration` to `path` atomically (temporary file, then rename).
void save_calibration(const Calibration& calibration, const std::string& path);

}  // namespace qualm::uncertainty
