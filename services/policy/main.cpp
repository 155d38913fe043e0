// qualm-policy: serves a trained VLA to robots over DDS, with uncertainty samples.
#include "services/policy/policy_service.hpp"

#include "model/layers.hpp"

#include "base/cli.hpp"
#include "install/paths.hpp"
#include "install/version.hpp"
#include "services/common/dispatcher.hpp"
#include "services/common/peer_watch.hpp"
#include "services/common/service_flags.hpp"

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>

#include <cstdio>
#include <filesystem>

int main(int argc, char** argv) {
  // First, before any thread exists, so every thread inherits the blocked signals.
  qualm::dds::StopOnSignals signals;

  CLI::App app{
      "qualm-policy: answers each Observation with a PolicyOutput: the nominal action chunk,\n"
      "K chunks under per-episode activation perturbations and K sampled chunks."};
  app.set_version_flag("--version", qualm::install::version_line("qualm-policy"));
  std::string model_path = qualm::install::deployed_model_file(), model_id, head, robot_config;
  std::vector<std::string> robots;
  qualm::dds::ServiceFlags flags;
  int threads = 1;
  double status_seconds = 10;
  qualm::policy::PolicyConfig config;
  auto& q = config.defaults.query;
  app.add_option("--model", model_path, "weights file")->capture_default_str();
  app.add_option("--model-id", model_id, "id in PolicyOutput (default: the file's stem)");
  app.add_option("--head", head, "flow | l1 (default: flow when the model has it)");
  app.add_option("--K", q.K, "perturbed (and sampled) chunks per query")
      ->capture_default_str()
      ->check(CLI::Range(1, 64));
  app.add_option("--sigma", q.sigma, "std of the activation noise at the perturbation sites")
      ->capture_default_str();
  app.add_option("--site-begin", q.site_begin, "first perturbed backbone layer")
      ->capture_default_str();
  app.add_option("--site-end", q.site_end,
                 "one past the last perturbed layer (-1: through the last)")
      ->capture_default_str();
  app.add_flag("!--no-sampling", q.sampling, "skip the K sampled chunks (flow head)");
  q.start_noise_scale = qualm::model::kDeployedStartNoise;
  app.add_option("--start-noise", q.start_noise_scale,
                 "flow head: std of the executed chunk's start noise (1: as trained, 0: "
                 "deterministic); sampled chunks keep 1")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 4.0));
  app.add_option("--robots", robots, "comma-separated robot ids to serve (default: every robot)")
      ->delimiter(',');
  app.add_option("--robot-config", robot_config,
                 "per-robot settings JSON (see deploy/robot-config.json)")
      ->check(CLI::ExistingFile);
  app.add_option("--threads", threads,
                 "model threads per query (2 or more: the query runs in two halves side by "
                 "side, ~1.7x faster on two free cores; outputs differ from 1 thread's in the "
                 "last bits, so replay with the same count)")
      ->capture_default_str()
      ->check(CLI::Range(1, 64));
  int batch_wait_ms = int(config.batch_wait.count());
  app.add_option("--max-batch", config.max_batch,
                 "observations answered by one forward pass, at most: those of robots that "
                 "arrive together (a lock-step fleet) share it; 1 answers each alone")
      ->capture_default_str()
      ->check(CLI::Range(1, 256));
  app.add_option("--batch-wait-ms", batch_wait_ms,
                 "longest a ready observation waits for other served robots' to join its batch "
                 "(none when no other robot is expected)")
      ->capture_default_str()
      ->check(CLI::Range(0, 1000));
  app.add_option("--service-id", config.service_id,
                 "id in ServiceStatus (default: policy/<robots>, or policy when serving every "
                 "robot)");
  app.add_option("--status-period", status_seconds,
                 "seconds between ServiceStatus messages (one also at start) and counter log lines")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  flags.add_to(app);
  app.footer(qualm::base::exit_codes_help() +
             " 75: restart me (a peer stalled half-joined in a secure domain).");
  if (auto code = qualm::base::parse(app, argc, argv, "qualm-policy")) return *code;
  qualm::base::set_log_pattern("qualm-policy", true);

  try {
    // First: it sets the log level everything after it logs at.
    const qualm::dds::ParticipantOptions options =
        flags.apply("qualm-policy", "policy", qualm::dds::robot_set(robots));
    qualm::model::set_threads(threads);
    const auto weights = qualm::model::Weights::load(model_path);
    q.head =
        qualm::model::parse_head(head.empty() ? (weights.config.flow_head ? "flow" : "l1") : head);
    if (q.head == qualm::model::Head::l1) q.sampling = false;
    config.model_id =
        model_id.empty() ? std::filesystem::path(model_path).stem().string() : model_id;
    if (!robot_config.empty()) qualm::policy::load_robot_config(robot_config, config);
    config.robots = qualm::dds::robot_set(robots);
    config.status_period = std::chrono::milliseconds(std::int64_t(status_seconds * 1000));
    config.batch_wait = std::chrono::milliseconds(batch_wait_ms);
    qualm::dds::Participant participant(options);
    qualm::policy::PolicyService s(participant, weights, config);
    auto stopping = signals.stop_with([&] { s.stop(); });
    // DDS Security: a peer left half-joined ends the service for its supervisor to restart.
    qualm::dds::StalledPeerWatch rejoin(participant, [&] { s.stop(); });
    spdlog::info(
        "{}: {} ({} head, K={}, sigma={}, start noise {}, batches of up to {}) on domain {}",
        s.service_id(), config.model_id, qualm::model::head_name(q.head), q.K, q.sigma,
        q.start_noise_scale, config.max_batch, options.domain_id);
    s.run();
    spdlog::info("stopped after {} queries", s.answered());
    if (rejoin.tripped()) return qualm::dds::kExitRejoin;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "qualm-policy: %s\n", e.what());
    return 1;
  }
  return 0;
}
