// qualm-uncertainty: the per-robot (or per-fleet) uncertainty service.
#include "services/uncertainty/service.hpp"

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>

#include <cstdio>
#include <sstream>

int main(int argc, char** argv) {
  // First, before any thread exists, so every thread inherits the blocked signals.
  qualm::dds::StopOnSignals signals;

  CLI::App app{
      "qualm-uncertainty: scores every PolicyOutput with perturbation- and sampling-based\n"
      "uncertainty (chunk disagreement, windowed, running max) and alerts at the first\n"
      "threshold crossing of an episode."};
  std::optional<int> domain;
  std::string qos_file, calibration_file, log_level = "info";
  qualm::uncertainty::ServiceConfig config;
  double status_seconds = 10.0;
  app.add_option("--domain", domain, "DDS domain id (default: $QUALM_DOMAIN, else 0)");
  std::string discovery_server;
  app.add_option("--discovery-server", discovery_server,
                 "Fast DDS discovery server(s) host:port[,...] to use instead of multicast "
                 "(default: $QUALM_DISCOVERY_SERVER)");
  app.add_option("--qos-file", qos_file,
                 "QoS profile XML (default: $QUALM_QOS_FILE, else services/qos/qualm.xml)");
  app.add_option("--calibration", calibration_file,
                 "calibration JSON from `qualm eval calibrate` (thresholds per method, K, sigma, "
                 "alpha); without it or a --threshold-*, scores only and no alerts")
      ->check(CLI::ExistingFile);
  app.add_option("--alpha", config.tracker.alpha,
                 "target false-alarm rate: which calibrated threshold to use")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1.0));
  app.add_option("--threshold-perturbation", config.tracker.perturbation_threshold,
                 "alert threshold delta for perturbation U_t (overrides the calibration)");
  app.add_option("--threshold-sampling", config.tracker.sampling_threshold,
                 "alert threshold delta for sampling U_t (overrides the calibration)");
  app.add_option("--window", config.tracker.window, "sliding window T_w in queries (Eq. 6)")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--early-fraction", config.tracker.early_fraction,
                 "early cut as a fraction of the episode's max steps")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1.0));
  std::string robots;
  app.add_option("--robots", robots, "comma-separated robot ids to serve (default: every robot)");
  app.add_option("--service-id", config.service_id, "id in ServiceStatus and logs")
      ->capture_default_str();
  app.add_option("--status-period", status_seconds,
                 "seconds between ServiceStatus messages and counter log lines")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--log-level", log_level, "trace|debug|info|warn|error")->capture_default_str();
  CLI11_PARSE(app, argc, argv);

  try {
    spdlog::set_level(spdlog::level::from_str(log_level));
    if (!calibration_file.empty()) {
      config.tracker.calibration = qualm::uncertainty::load_calibration(calibration_file);
    }
    config.status_period = std::chrono::milliseconds(int64_t(status_seconds * 1000));
    std::stringstream list(robots);
    for (std::string r; std::getline(list, r, ',');) {
      if (!r.empty()) config.robots.insert(r);
    }
    qualm::dds::ParticipantOptions options;
    options.domain_id = qualm::dds::resolve_domain_id(domain);
    options.qos_file = qos_file;
    options.discovery_server = discovery_server;
    options.name = config.service_id;
    qualm::dds::Participant participant(options);
    qualm::uncertainty::UncertaintyService s(participant, config);
    auto stopping = signals.stop_with([&] { s.stop(); });
    spdlog::info("qualm-uncertainty: serving on domain {} (Ctrl-C to stop)", options.domain_id);
    s.run();
    spdlog::info("qualm-uncertainty: stopped");
  } catch (const std::exception& e) {
    std::fprintf(stderr, "qualm-uncertainty: %s\n", e.what());
    return 1;
  }
  return 0;
}
