// qualm: the one command-line tool. Verbs register themselves (see verbs.hpp); the exit
// status and message conventions are base/cli.hpp's.
#include "base/cli.hpp"
#include "install/version.hpp"
#include "tools/qualm/verbs.hpp"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <cstdio>
#include <iostream>
#include <string>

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
  app.footer(qualm::base::exit_codes_help() +
             "\nTimes (--since, --until) take a duration ago (30m, 2h, 7d) or ISO 8601 "
             "(2026-12-20T08:00Z); tables print UTC, or local time with --local.\n"
             "Shell completion: source <(qualm completion bash)");
  qualm::base::set_log_pattern("qualm", false);

  auto& all = qualm::tools::verbs();
  std::sort(all.begin(), all.end(), [](const auto& a, const auto& b) { return a.name < b.name; });
  for (auto& verb : all) {
    CLI::App* sub = app.add_subcommand(verb.name, verb.description);
    verb.configure(*sub);
  }
  // CLI11 would call a misspelt verb "A subcommand is required": name it and the verbs.
  const auto is_verb = [&](const std::string& word) {
    return std::any_of(all.begin(), all.end(), [&](const auto& v) { return v.name == word; });
  };
  std::string names;
  for (const auto& verb : all) names += (names.empty() ? "" : ", ") + verb.name;
  if (argc == 1) {
    std::fprintf(stderr, "qualm: give a verb: %s (qualm --help says more)\n", names.c_str());
    return qualm::base::kExitUsage;
  }
  if (argv[1][0] != '-' && !is_verb(argv[1])) {
    std::fprintf(stderr, "qualm: unknown verb '%s'; the verbs: %s\n", argv[1], names.c_str());
    return qualm::base::kExitUsage;
  }
  // The verbs run as CLI11 callbacks inside parse, so parse maps their errors too.
  if (auto code = qualm::base::parse(app, argc, argv, "qualm")) return *code;
  // Data that never reached stdout (a full disk, a closed pipe) is an error, not success.
  std::cout.flush();
  if (!std::cout || std::fflush(stdout) != 0 || std::ferror(stdout)) {
    std::fprintf(stderr, "qualm: error: could not write the output to stdout\n");
    return qualm::base::kExitRuntime;
  }
  return qualm::base::kExitOk;
}
