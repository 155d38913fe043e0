// qualm-dashboard: the fleet dashboard (HTTP + JSON API + live updates + web pages).
#include "base/cli.hpp"
#include "install/version.hpp"
#include "services/common/dispatcher.hpp"
#include "services/common/service_flags.hpp"
#include "services/dashboard/server.hpp"
#include "storage/database.hpp"

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>

#include <cstdio>
#include <filesystem>

int main(int argc, char** argv) {
  // First, before any thread exists, so every thread inherits the blocked signals.
  qualm::dds::StopOnSignals signals;

  CLI::App app{
      "qualm-dashboard: the fleet dashboard. Serves the web pages (web/), a JSON API over the\n"
      "episode database (read-only; see docs/api.md) and live updates by server-sent events\n"
      "from DDS (EpisodeEvent, Uncertainty, FailureAlert)."};
  app.set_version_flag("--version", qualm::install::version_line("qualm-dashboard"));
  qualm::dashboard::DashboardConfig config;
  qualm::dds::ServiceFlags flags;  // --domain, --discovery-server, --qos-file, --log-level
  bool no_dds = false;
  config.db_path = qualm::storage::default_database_path();
  app.add_option("--db", config.db_path,
                 "episode database (SQLite, opened read-only; it may appear later, written by "
                 "qualm-storage; default: $QUALM_DB, else data/qualm.db)")
      ->capture_default_str();
  app.add_option("--host", config.host,
                 "address to listen on; 127.0.0.1 keeps the dashboard local, 0.0.0.0 shares it")
      ->capture_default_str();
  app.add_option("--port", config.port, "TCP port (0: any free port, printed at start)")
      ->capture_default_str()
      ->check(CLI::Range(0, 65535));
  app.add_option(
         "--web-root", config.web_root,
         "folder of the static pages (default: " + qualm::dashboard::default_web_root() + ")")
      ->check(CLI::ExistingDirectory);
  flags.add_to(app);
  app.add_flag("--no-dds", no_dds, "serve the database only, without live updates");
  app.add_option("--max-sse-clients", config.max_sse_clients,
                 "live (server-sent events) clients at once; more get 503")
      ->capture_default_str()
      ->check(CLI::Range(0, 1024));
  app.add_option("--api-threads", config.api_threads,
                 "worker threads for API and page requests (live clients have their own)")
      ->capture_default_str()
      ->check(CLI::Range(1, 256));
  app.add_option("--allowed-host", config.allowed_hosts,
                 "a name browsers may reach the dashboard by, besides localhost (loopback) or "
                 "this machine's name and addresses (0.0.0.0); repeatable. Requests with "
                 "another Host header get 421 (DNS rebinding)");
  app.footer(qualm::base::exit_codes_help());
  if (auto code = qualm::base::parse(app, argc, argv, "qualm-dashboard")) return *code;
  qualm::base::set_log_pattern("qualm-dashboard", true);

  try {
    const qualm::dds::ParticipantOptions dds =
        flags.apply("qualm-dashboard", "dashboard");  // and log level
    config.domain = dds.domain_id;
    config.qos_file = dds.qos_file;
    config.discovery_server = dds.discovery_server;
    config.security_dir = dds.security_dir;
    config.live = !no_dds;
    if (!std::filesystem::exists(config.db_path)) {
      spdlog::warn("{} does not exist yet; the API answers 503 until it does", config.db_path);
    }
    qualm::dashboard::DashboardServer s(config);
    auto stopping = signals.stop_with([&] { s.stop(); });
    spdlog::info("http://{}:{}/ (database {}, live updates {})", config.host, s.port(),
                 config.db_path, config.live ? "on" : "off");
    std::fflush(stdout);
    s.run();
    s.stop();
    spdlog::info("stopped");
  } catch (const std::exception& e) {
    std::fprintf(stderr, "qualm-dashboard: %s\n", e.what());
    return 1;
  }
  return 0;
}
