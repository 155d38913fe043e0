// qualm-uncertainty: the per-robot (or per-fleet) uncertainty service.
#include "services/uncertainty/service.hpp"

#include "base/cli.hpp"
#include "install/version.hpp"
#include "services/common/peer_watch.hpp"
#include "services/common/service_flags.hpp"

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>

#include <cstdio>

int main(int argc, char** argv) {
  // First, before any thread exists, so every thread inherits the blocked signals.
  qualm::dds::StopOnSignals signals;

  CLI::App app{
      "qualm-uncertainty: scores every PolicyOutput with four detectors (perturbation,\n"
      "sampling, consistency, fused; chunk disagreement, windowed, running max) and alerts\n"
      "at the first threshold crossing of an episode. The fused detector combines the\n"
      "others' running scores through their conformal p-values against the calibration's\n"
      "successful episodes, by the calibration file's rule (Bonferroni or Fisher)."};
  app.set_version_flag("--version", qualm::install::version_line("qualm-uncertainty"));
  qualm::dds::ServiceFlags flags;
  std::string calibration_file;
  qualm::uncertainty::ServiceConfig config;
  double status_seconds = 10.0;
  app.add_option("--calibration", calibration_file,
                 "calibration JSON from `qualm eval calibrate` (thresholds per method, K, sigma, "
                 "alpha; the fused detector's references); without it or a --threshold-*, "
                 "scores only and no alerts")
      ->check(CLI::ExistingFile);
  app.add_option("--alpha", config.tracker.alpha,
                 "target false-alarm rate: which calibrated threshold to use")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1.0));
  app.add_option("--threshold-perturbation", config.tracker.perturbation_threshold,
                 "alert threshold delta for perturbation U_t (overrides the calibration)");
  app.add_option("--threshold-sampling", config.tracker.sampling_threshold,
                 "alert threshold delta for sampling U_t (overrides the calibration)");
  app.add_option("--alert-method", config.tracker.alert_methods,
                 "comma-separated detectors whose first crossing is published as a "
                 "FailureAlert (every method's alert flag is still computed); fused falls "
                 "back to perturbation, with state degraded, where the calibration has no "
                 "fused detector for an output's settings (e.g. a version 1 file)")
      ->delimiter(',')
      ->capture_default_str()
      ->check(CLI::IsMember({"perturbation", "sampling", "consistency", "fused"}));
  app.add_option("--window", config.tracker.window, "sliding window T_w in queries (Eq. 6)")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--consistency-window", config.tracker.consistency_window,
                 "T_w of the consistency detector (default: the calibration's, else 1)")
      ->check(CLI::PositiveNumber);
  app.add_option("--early-fraction", config.tracker.early_fraction,
                 "early cut as a fraction of the episode's max steps")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1.0));
  std::string model_id, robot_config;
  std::vector<std::string> robots;
  app.add_option("--robots", robots, "comma-separated robot ids to serve (default: every robot)")
      ->delimiter(',');
  app.add_option("--model-id", model_id,
                 "the model the policy service serves (its --model-id, default the weights "
                 "file's stem); refuses to start when the calibration is another model's");
  app.add_option("--robot-config", robot_config,
                 "the per-robot settings JSON the policy service reads (deploy/robot-config.json): "
                 "per-robot window, and refuses to start when a served robot's K / sigma / window "
                 "has no threshold")
      ->check(CLI::ExistingFile);
  app.add_option("--service-id", config.service_id, "id in ServiceStatus and logs")
      ->capture_default_str();
  app.add_option("--status-period", status_seconds,
                 "seconds between ServiceStatus messages and counter log lines")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  flags.add_to(app);
  app.footer(qualm::base::exit_codes_help() +
             " 75: restart me (a peer stalled half-joined in a secure domain).");
  if (auto code = qualm::base::parse(app, argc, argv, "qualm-uncertainty")) return *code;
  qualm::base::set_log_pattern("qualm-uncertainty", true);

  try {
    // First: it sets the log level everything after it logs at.
    const qualm::dds::ParticipantOptions options =
        flags.apply(config.service_id, "uncertainty", qualm::dds::robot_set(robots));
    if (!calibration_file.empty()) {
      config.tracker.calibration = qualm::uq::load_calibration(calibration_file);
    }
    config.status_period = std::chrono::milliseconds(int64_t(status_seconds * 1000));
    config.robots = qualm::dds::robot_set(robots);
    std::optional<qualm::dds::RobotConfigFile> per_robot;
    if (!robot_config.empty()) {
      per_robot = qualm::dds::read_robot_config(robot_config);
      for (const auto& [robot, s] : per_robot->robots) {
        if (s.window) config.tracker.window_per_robot[robot] = *s.window;
      }
      if (per_robot->defaults.window) config.tracker.window = *per_robot->defaults.window;
    }
    // Before any DDS entity: a deployment that could never alert must not look healthy.
    for (const auto& why : qualm::uncertainty::check_deployment(
             config.tracker, model_id, per_robot ? &*per_robot : nullptr, config.robots)) {
      spdlog::warn("{}", why);
    }
    qualm::dds::Participant participant(options);
    qualm::uncertainty::UncertaintyService s(participant, config);
    auto stopping = signals.stop_with([&] { s.stop(); });
    // DDS Security: a peer left half-joined ends the service for its supervisor to restart.
    qualm::dds::StalledPeerWatch rejoin(participant, [&] { s.stop(); });
    spdlog::info("serving on domain {} (Ctrl-C to stop)", options.domain_id);
    s.run();
    spdlog::info("stopped");
    if (rejoin.tripped()) return qualm::dds::kExitRejoin;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "qualm-uncertainty: %s\n", e.what());
    return 1;
  }
  return 0;
}
