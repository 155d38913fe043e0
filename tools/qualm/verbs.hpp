// The `qualm` command's verb registry. Each verb lives in its own file in tools/qualm/
// and registers itself at static-initialisation time:
//
//   static qualm::tools::VerbRegistrar reg{"sim", "Run one simulated episode", add_sim};
//
// where `add_sim(CLI::App& verb)` adds the verb's flags and its callback. The files are
// compiled straight into the executable (not a static library), so no registration is
// dropped by the linker.
#pragma once

#include "base/cli.hpp"

#include <CLI/CLI.hpp>

#include <functional>
#include <string>
#include <vector>

namespace qualm::tools {

struct Verb {
  std::string name;
  std::string description;
  std::function<void(CLI::App&)> configure;  // adds flags and sets the callback
};

/// All verbs registered so far, in registration order.
std::vector<Verb>& verbs();

struct VerbRegistrar {
  VerbRegistrar(std::string name, std::string description,
                std::function<void(CLI::App&)> configure) {
    verbs().push_back({std::move(name), std::move(description), std::move(configure)});
  }
};

/// Thrown by a verb's callback for a user error (bad file, bad flag value): `qualm`
/// prints the message and exits with status 2, without a stack of noise.
using base::UsageError;
/// Ends `qualm` with a given status (e.g. base::kExitCheckFailed for a failed gate).
using base::ExitWith;

}  // namespace qualm::tools
