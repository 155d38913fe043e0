// qualm-storage: records every Qualm topic of a domain into the SQLite episode database.
#include "services/storage/storage_service.hpp"
#include "storage/database.hpp"

#include "base/cli.hpp"
#include "install/version.hpp"
#include "services/common/peer_watch.hpp"
#include "services/common/service_flags.hpp"

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>

#include <cstdio>
#include <cstdlib>

int main(int argc, char** argv) {
  // First, before any thread exists, so every thread inherits the blocked signals.
  qualm::dds::StopOnSignals signals;

  CLI::App app{
      "qualm-storage: subscribes every Qualm topic and writes the SQLite episode database\n"
      "(episodes, steps with u_t/U_t per method, chunks, alerts, frames as PNG)."};
  app.set_version_flag("--version", qualm::install::version_line("qualm-storage"));
  qualm::storage_service::StorageConfig config;
  config.db_path = qualm::storage::default_database_path();
  qualm::dds::ServiceFlags flags;
  double status_seconds = 10.0;
  int batch_ms = 100;
  app.add_option("--db", config.db_path, "database file (default: $QUALM_DB, else data/qualm.db)")
      ->capture_default_str();
  app.add_option("--frame-every", config.frame_every,
                 "store camera frames of every n-th observation of an episode (thinning)")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_flag("!--no-chunks", config.store_chunks,
               "do not store the K perturbed/sampled chunks (replay re-scoring needs them)");
  app.add_option("--batch-ms", batch_ms, "longest a sample waits before its transaction commits")
      ->capture_default_str()
      ->check(CLI::Range(1, 10000));
  app.add_option("--status-period", status_seconds, "seconds between counter log lines")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  flags.add_to(app);
  app.footer(qualm::base::exit_codes_help() +
             " 75: restart me (a peer stalled half-joined in a secure domain).");
  if (auto code = qualm::base::parse(app, argc, argv, "qualm-storage")) return *code;
  qualm::base::set_log_pattern("qualm-storage", true);

  try {
    // First: it sets the log level everything after it logs at.
    qualm::dds::ParticipantOptions options = flags.apply("qualm-storage", "storage");
    config.writer.max_delay = std::chrono::milliseconds(batch_ms);
    config.status_period = std::chrono::milliseconds(int64_t(status_seconds * 1000));
    qualm::dds::Participant participant(options);
    qualm::storage_service::StorageService s(participant, config);
    auto stopping = signals.stop_with([&] { s.stop(); });
    // DDS Security: a peer left half-joined ends the service for its supervisor to restart.
    qualm::dds::StalledPeerWatch rejoin(participant, [&] { s.stop(); });
    spdlog::info("recording domain {} into {} (Ctrl-C to stop)", options.domain_id, config.db_path);
    s.run();
    spdlog::info("stopped; database consistent");
    if (rejoin.tripped()) return qualm::dds::kExitRejoin;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "qualm-storage: %s\n", e.what());
    return 1;
  }
  return 0;
}
