// The `qualm` command's exit statuses, the same for every verb:
//
//   0  success
//   1  runtime error (an exception main() does not know more about)
//   2  usage error (a bad flag, file or value: UsageError, verbs.hpp)
//   3  `qualm replay --gate`: the replay ran and a gate failed
//
// A verb that must end with a status other than 0, 1 or 2 throws ExitWith from its
// callback; main() prints the message (when not empty) and returns the code.
#pragma once

#include <exception>
#include <string>
#include <utility>

namespace qualm::tools {

constexpr int kExitOk = 0;
constexpr int kExitRuntime = 1;
constexpr int kExitUsage = 2;
constexpr int kExitGateFailed = 3;

/// Ends `qualm` with `code` after printing `message` ("qualm: <message>") on stderr.
struct ExitWith : std::exception {
  ExitWith(int code, std::string message) : code(code), message(std::move(message)) {}
  const char* what() const noexcept override { return message.c_str(); }

  int code;
  std::string message;
};

}  // namespace qualm::tools
