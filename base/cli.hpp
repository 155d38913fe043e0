// The conventions every Qualm binary keeps on its command line:
//
//   exit 0  success (also --help, --version)
//   exit 1  runtime error (a file that cannot be read, a peer that never came)
//   exit 2  usage error (an unknown flag, a bad value, a filter naming nothing known)
//   exit 3  a check the user asked for failed (`qualm replay --gate`)
//   exit 75 a service asks its supervisor to restart it (dds::kExitRejoin)
//
// and every message on stderr starts with the program's name ("qualm: ", "qualm-policy: ").
// A main reads:
//
//   CLI::App app{...};
//   ... options ...
//   if (auto code = base::parse(app, argc, argv, "qualm-policy")) return *code;
//   return base::run_main("qualm-policy", [&] { ...; return 0; });
//
// Thread-safety: call from main before other threads log.
#pragma once

#include <CLI/CLI.hpp>

#include <functional>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

namespace qualm::base {

constexpr int kExitOk = 0, kExitRuntime = 1, kExitUsage = 2, kExitCheckFailed = 3;

/// The table above, for --help footers.
std::string exit_codes_help();

/// A user error (bad file, bad flag value, unknown filter value): the program prints its
/// message after its name and exits with kExitUsage.
struct UsageError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

/// Ends the program with `code` after printing `message` (if any) after its name.
struct ExitWith : std::runtime_error {
  ExitWith(int code, const std::string& message) : std::runtime_error(message), code(code) {}
  int code;
};

/// Parses; returns the exit code when the program should stop now: 0 after --help or
/// --version (printed on stdout), kExitUsage after a parse or validation error (printed
/// as "<program>: <what>" and a hint to --help on stderr). nullopt: go on.
std::optional<int> parse(CLI::App& app, int argc, char** argv, const std::string& program);

/// Runs `body` and maps what it throws to the conventions: UsageError -> 2, ExitWith ->
/// its code, CLI::ParseError (thrown by a subcommand's callback) -> 2, any other
/// exception -> 1; each message printed once after the program's name.
int run_main(const std::string& program, const std::function<int()>& body);

/// Log lines go to stderr and start with the program's name: "qualm: warning: ...".
/// Services keep their timestamps (`with_time`): log files are read by time. Call once.
void set_log_pattern(const std::string& program, bool with_time);

/// Throws UsageError "<no such what> '<value>' in <where>; known: a, b, c" unless `value`
/// is one of `known` (an empty `known` is said as "none yet").
void require_known(const std::string& what, const std::string& value,
                   const std::vector<std::string>& known, const std::string& where);

}  // namespace qualm::base
