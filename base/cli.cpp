#include "base/cli.hpp"

#include <spdlog/pattern_formatter.h>
#include <spdlog/sinks/stdout_color_sinks.h>
#include <spdlog/spdlog.h>

#include <algorithm>
#include <cstdio>

namespace qualm::base {

std::string exit_codes_help() {
  return "Exit status: 0 success, 1 runtime error, 2 usage error, 3 a requested check "
         "(--gate) failed.";
}

namespace {

void print_usage_error(const std::string& program, const std::string& what) {
  std::fprintf(stderr, "%s: %s\n%s: run with --help for the flags\n", program.c_str(), what.c_str(),
               program.c_str());
}

// "%*": "warning: " / "error: " before a warning's or error's text, nothing before info.
class LevelWord : public spdlog::custom_flag_formatter {
 public:
  void format(const spdlog::details::log_msg& msg, const std::tm&,
              spdlog::memory_buf_t& dest) override {
    std::string_view word;
    switch (msg.level) {
      case spdlog::level::warn:
        word = "warning: ";
        break;
      case spdlog::level::err:
        word = "error: ";
        break;
      case spdlog::level::critical:
        word = "critical: ";
        break;
      case spdlog::level::debug:
        word = "debug: ";
        break;
      case spdlog::level::trace:
        word = "trace: ";
        break;
      default:
        break;
    }
    dest.append(word.data(), word.data() + word.size());
  }
  std::unique_ptr<custom_flag_formatter> clone() const override {
    return std::make_unique<LevelWord>();
  }
};

}  // namespace

int run_main(const std::string& program, const std::function<int()>& body) {
  try {
    return body();
  } catch (const CLI::ParseError& e) {
    print_usage_error(program, e.what());
    return kExitUsage;
  } catch (const UsageError& e) {
    std::fprintf(stderr, "%s: %s\n", program.c_str(), e.what());
    return kExitUsage;
  } catch (const ExitWith& e) {
    if (*e.what()) std::fprintf(stderr, "%s: %s\n", program.c_str(), e.what());
    return e.code;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "%s: error: %s\n", program.c_str(), e.what());
    return kExitRuntime;
  }
}

std::optional<int> parse(CLI::App& app, int argc, char** argv, const std::string& program) {
  std::optional<int> stop;
  // Subcommand callbacks run inside app.parse, so their errors are mapped here as well.
  const int code = run_main(program, [&] {
    try {
      app.parse(argc, argv);
    } catch (const CLI::Success& e) {  // --help, --help-all, --version: printed, status 0
      stop = app.exit(e);
    }
    return kExitOk;
  });
  if (stop) return stop;
  if (code != kExitOk) return code;
  return std::nullopt;
}

void set_log_pattern(const std::string& program, bool with_time) {
  // Messages on stderr: stdout carries a command's data (tables, JSON) and nothing else.
  const auto level =
      spdlog::default_logger() ? spdlog::default_logger()->level() : spdlog::level::info;
  spdlog::drop(program);  // a second call replaces the logger rather than throwing
  auto logger = spdlog::stderr_color_mt(program);
  logger->set_level(level);
  spdlog::set_default_logger(std::move(logger));
  auto formatter = std::make_unique<spdlog::pattern_formatter>();
  formatter->add_flag<LevelWord>('*');
  formatter->set_pattern(with_time ? "[%Y-%m-%d %H:%M:%S.%e] " + program + ": %*%v"
                                   : program + ": %*%v");
  spdlog::set_formatter(std::move(formatter));
}

void require_known(const std::string& what, const std::string& value,
                   const std::vector<std::string>& known, const std::string& where) {
  if (std::find(known.begin(), known.end(), value) != known.end()) return;
  std::string list;
  for (const auto& k : known) list += (list.empty() ? "" : ", ") + k;
  throw UsageError("no " + what + " '" + value + "' in " + where +
                   "; known: " + (list.empty() ? "none yet" : list));
}

}  // namespace qualm::base
