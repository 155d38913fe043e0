// qualm-robot: a simulated robot that asks the policy service for actions over DDS.
#include "services/common/dispatcher.hpp"
#include "services/robot/robot_service.hpp"

#include "base/cli.hpp"
#include "install/version.hpp"
#include "services/common/service_flags.hpp"

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>

#include <algorithm>
#include <cstdio>
#include <sstream>

int main(int argc, char** argv) {
  // First, before any thread exists, so every thread inherits the blocked signals.
  qualm::dds::StopOnSignals signals;

  CLI::App app{
      "qualm-robot: drives a simulated robot through a schedule of (suite, shift, task, seed)\n"
      "episodes, publishing EpisodeEvents and Observations and executing the policy's chunks."};
  app.set_version_flag("--version", qualm::install::version_line("qualm-robot"));
  qualm::robot::RobotConfig config;
  std::vector<std::string> suites{"goal"};
  std::string schedule_file, scenes;
  int episodes = 3, timeout_ms = 5000;
  double wait_services_s = 30;
  std::uint64_t first_seed = 3'000'000;
  qualm::dds::ServiceFlags flags;
  app.add_option("--robot-id", config.robot_id, "this robot's id (the DDS key)")
      ->capture_default_str();
  app.add_option("--suites", suites, "comma-separated suites, e.g. goal,goal-env")
      ->delimiter(',')
      ->capture_default_str();
  app.add_option("--episodes", episodes, "episodes per suite (tasks cycled)")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--first-seed", first_seed, "seed of the first episode of each suite")
      ->capture_default_str();
  app.add_option("--schedule", schedule_file,
                 "JSON list of {suite, task, seed} (instead of --suites)")
      ->check(CLI::ExistingFile);
  app.add_flag("--loop", config.loop, "repeat the schedule until stopped");
  app.add_option("--open-loop", config.open_loop, "actions executed per policy answer (of H = 8)")
      ->capture_default_str()
      ->check(CLI::Range(1, 64));
  app.add_flag("--realtime", config.realtime, "control at 20 Hz instead of lock-step");
  app.add_option("--answer-timeout-ms,--timeout-ms", timeout_ms,
                 "answer deadline: abort the episode (the reason names the deadline) when the "
                 "policy does not answer an observation within it; raise it for an overloaded "
                 "machine")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--wait-services", wait_services_s,
                 "before the first episode, wait up to this many seconds for a ServiceStatus "
                 "from a qualm-policy and a qualm-uncertainty serving this robot and for a "
                 "policy matched on the topics; then go on without the statuses (a policy or "
                 "uncertainty service that publishes none, not Qualm's, works this way), or "
                 "exit 1 when no policy is matched. 0: do not wait for statuses, only for the "
                 "match (up to 20 s)")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  app.add_option("--image-size", config.image_size, "camera image side, pixels")
      ->capture_default_str();
  app.add_option("--model-id", config.model_id, "model id recorded in episode events");
  app.add_option("--scenes", scenes,
                 "scene directory (default: " + qualm::sim::default_scene_directory() + ")");
  flags.add_to(app);
  app.footer(qualm::base::exit_codes_help());
  if (auto code = qualm::base::parse(app, argc, argv, "qualm-robot")) return *code;
  qualm::base::set_log_pattern("qualm-robot", true);

  try {
    // First: it sets the log level everything after it logs at.
    const qualm::dds::ParticipantOptions options =
        flags.apply("qualm-robot/" + config.robot_id, "robot", {config.robot_id});
    config.answer_timeout = std::chrono::milliseconds(timeout_ms);
    config.wait_services = std::chrono::milliseconds(std::int64_t(wait_services_s * 1000));
    qualm::sim::SceneLibrary library(scenes.empty() ? qualm::sim::default_scene_directory()
                                                    : scenes);
    if (!schedule_file.empty()) {
      config.schedule = qualm::robot::load_schedule(schedule_file);
    } else {
      config.schedule = qualm::robot::make_schedule(library, suites, episodes, first_seed);
    }
    // With DDS Security, a start-up that sees its services matched on nothing joins again
    // with a new participant (RobotConfig::rejoin_after), within the same wait_services.
    const bool secure = !options.security_dir.empty();
    const auto rejoin_after = std::chrono::milliseconds(10000);
    std::vector<qualm::robot::EpisodeSummary> done;
    for (auto waited = std::chrono::milliseconds(0);;) {
      qualm::robot::RobotConfig attempt = config;
      // (wait_services 0: no wait for the statuses, so nothing to rejoin for.)
      if (config.wait_services.count() > 0) {
        attempt.wait_services =
            std::max(std::chrono::milliseconds(1), config.wait_services - waited);
        if (secure && attempt.wait_services > rejoin_after) attempt.rejoin_after = rejoin_after;
      }
      qualm::dds::Participant participant(options);
      qualm::robot::RobotService s(participant, library, attempt);
      auto stopping = signals.stop_with([&] { s.stop(); });
      spdlog::info("{}: {} episodes{} on domain {}, policy answer deadline {} ms", config.robot_id,
                   config.schedule.size(), config.loop ? " (looping)" : "", options.domain_id,
                   timeout_ms);
      try {
        done = s.run();
        break;
      } catch (const qualm::robot::NotReadyRejoin& e) {
        waited += rejoin_after;
        spdlog::warn("{}; joining the secure domain again with a new participant", e.what());
      }
    }
    int ok = 0;
    for (const auto& e : done) ok += e.outcome == qualm::topics::OUTCOME_SUCCESS;
    spdlog::info("{}: {} of {} episodes succeeded", config.robot_id, ok, done.size());
  } catch (const std::exception& e) {
    std::fprintf(stderr, "qualm-robot: %s\n", e.what());
    return 1;
  }
  return 0;
}
