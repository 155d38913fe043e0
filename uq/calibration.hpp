// Alert calibration without failure labels, as written by `qualm eval calibrate` and read
// by the uncertainty service and `qualm replay`: split-conformal thresholds per detector
// (uq/metrics.hpp) and the calibration successes' episode scores the fused detector
// compares with (uq/fusion.hpp). File format (JSON):
//
//   { "format": "qualm-calibration", "version": 2, "model_id": "flow-kp3",
//     "fusion": "fisher",
//     "thresholds": [ { "method": "perturbation", "K": 5, "sigma": 0.25, "window": 5,
//                       "alpha": 0.1, "delta": 0.0123, "N": 120 }, ... ],
//     "references": [ { "method": "perturbation", "K": 5, "sigma": 0.25, "window": 5,
//                       "scores": [0.0011, 0.0013, ...] }, ... ] }
//
// Methods: perturbation, sampling (sigma not compared), consistency (K and sigma not
// compared; written as 0), fused (its K and sigma are its perturbation member's).
// "delta": null means +inf (too few calibration successes for that alpha). Version 1
// files (no "fusion", no "references", no consistency or fused entries) still load.
#pragma once

#include "uq/fusion.hpp"

#include <optional>
#include <string>
#include <vector>

namespace qualm::uq {

/// The detector names the file and the Uncertainty topic use, in the fused detector's
/// member order (fused last: it is made from the others).
inline constexpr const char* kMethods[] = {"perturbation", "sampling", "consistency", "fused"};
bool is_method(const std::string& name);

struct ThresholdEntry {
  std::string method;  // one of kMethods
  int samples = 0;     // K (0 for consistency)
  double sigma = 0.0;  // perturbation scale (ignored when matching sampling, consistency)
  int window = 5;      // T_w the scores were computed with
  double alpha = 0.1;  // target false-alarm rate
  double delta = 0.0;  // alert when U_t > delta (+inf: never)
  int n = 0;           // calibration successes
};

/// The Eq. 7 episode scores of the calibration successes for one (method, K, sigma,
/// window), sorted ascending: a fused member's reference.
struct ReferenceEntry {
  std::string method;  // perturbation | sampling | consistency
  int samples = 0;
  double sigma = 0.0;
  int window = 5;
  std::vector<double> scores;
};

struct Calibration {
  std::string model_id;  // empty: applies to any model
  FusionRule fusion = FusionRule::fisher;
  std::vector<ThresholdEntry> thresholds;
  std::vector<ReferenceEntry> references;

  /// The entry for (method, K, sigma, alpha[, window]), if any. sigma is compared to 1e-6
  /// only for perturbation and fused, K not for consistency; a non-empty model_id must
  /// equal this file's; a threshold is only valid for the window T_w its scores were
  /// computed with, so a given `window` must match too.
  std::optional<ThresholdEntry> find(const std::string& method, int samples, double sigma,
                                     double alpha, const std::string& model_id,
                                     std::optional<int> window = std::nullopt) const;
  /// The reference for (method, K, sigma, window) under the same matching rules.
  const ReferenceEntry* find_reference(const std::string& method, int samples, double sigma,
                                       int window) const;
  /// The fused detector at these settings: a member for each method that has a reference
  /// here (in kMethods order). Empty when perturbation has none (the fused detector is
  /// defined around it), when the model differs, or when a method with a reference here
  /// is not in `available` (its fused threshold was calibrated with that member). Consistency has a
  /// T_w of its own: its reference is the one at `consistency_window`, or without one the file's
  /// (it holds one consistency reference).
  std::optional<Fusion> fusion_for(const std::vector<std::string>& available, int samples,
                                   double sigma, int window, const std::string& model_id = "",
                                   std::optional<int> consistency_window = std::nullopt) const;
  /// Whether any threshold is for `method`.
  bool has_method(const std::string& method) const;
};

/// Parses a calibration file. Throws std::runtime_error naming the file, the field and
/// what is wrong with it.
Calibration load_calibration(const std::string& path);
/// Writes `calibration` (version 2) to `path` atomically (temporary file, then rename).
void save_calibration(const Calibration& calibration, const std::string& path);

}  // namespace qualm::uq
