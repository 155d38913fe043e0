// qualm-dashboard-fixture: writes a synthetic episode database for the dashboard's
// tests, benchmark and screenshots (see fixture.hpp).
#include "base/cli.hpp"
#include "install/version.hpp"
#include "services/dashboard/fixture.hpp"

#include <CLI/CLI.hpp>

#include <chrono>
#include <cstdio>

int main(int argc, char** argv) {
  CLI::App app{
      "qualm-dashboard-fixture: writes a synthetic episode database (robots, episodes of\n"
      "every suite and shift, both methods' scores, frames, alerts, an eval run and a\n"
      "replay report) through the storage library."};
  app.set_version_flag("--version", qualm::install::version_line("qualm-dashboard-fixture"));
  std::string out;
  qualm::dashboard::FixtureOptions o;
  app.add_option("out", out, "database to create (must not exist)")->required();
  app.add_option("--robots", o.robots, "robots")->capture_default_str()->check(CLI::Range(1, 256));
  app.add_option("--episodes", o.episodes, "episodes in all")
      ->capture_default_str()
      ->check(CLI::Range(0, 1000000));
  app.add_option("--running", o.running, "episodes per robot left running")->capture_default_str();
  app.add_option("--frame-every", o.frame_every, "queries between stored frames (0: none)")
      ->capture_default_str();
  app.add_option("--frame-size", o.frame_size, "frame width and height")
      ->capture_default_str()
      ->check(CLI::Range(16, 512));
  app.add_option("--seed", o.seed, "random seed")->capture_default_str();
  bool no_eval = false;
  app.add_flag("--no-eval", no_eval, "without the eval run and replay report");
  app.footer(qualm::base::exit_codes_help());
  if (auto code = qualm::base::parse(app, argc, argv, "qualm-dashboard-fixture")) return *code;
  qualm::base::set_log_pattern("qualm-dashboard-fixture", false);
  o.eval_run = !no_eval;
  const auto t0 = std::chrono::steady_clock::now();
  const auto status = qualm::dashboard::write_fixture(out, o);
  if (!status.ok()) {
    std::fprintf(stderr, "qualm-dashboard-fixture: %s\n", status.message().c_str());
    return 1;
  }
  std::fprintf(stderr, "qualm-dashboard-fixture: %s: %d episodes of %d robots in %.1f s\n",
               out.c_str(), o.episodes, o.robots,
               std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  return 0;
}
