// qualm: the one command-line tool. Verbs register themselves (see verbs.hpp).
#include "install/version.hpp"
#include "tools/qualm/verbs.hpp"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <cstdio>
#include <exception>

namespace qualm::tools {
std::vector<Verb>& verbs() {
  static std::vector<Verb> all;
  return all;
}
}  // namespace qualm::tools

int main(int argc, char** argv) {
  CLI::App app{
      "qualm: run-time failure detection for Vision-Language-Action policies.\n"
      "Perturbation-based epistemic uncertainty, as services, simulator and tools."};
  app.require_subcommand(1);
  app.set_version_flag("--version", qualm::install::version_line("qualm"));
  app.get_formatter()->column_width(34);

  auto& all = qualm::tools::verbs();
  std::sort(all.begin(), all.end(), [](const auto& a, const auto& b) { return a.name < b.name; });
  for (auto& verb : all) {
    CLI::App* sub = app.add_subcommand(verb.name, verb.description);
    verb.configure(*sub);
  }

  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  } catch (const qualm::tools::UsageError& e) {
    std::fprintf(stderr, "qualm: %s\n", e.what());
    return 2;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "qualm: error: %s\n", e.what());
    return 1;
  }
  return 0;
}
