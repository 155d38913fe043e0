// Fuzz target: the episode filter of `qualm query episodes` and `qualm replay`
// (tools/qualm/episode_filter.hpp). The input is a command line, one argument per line,
// parsed by CLI11 with the same flags; a filter that parses runs, as `qualm query
// episodes` runs it (storage/query.hpp: episodes() and count_episodes()), against a
// fixture database written once per process. A parse error is the user's (exit 2).
#include "fuzz/fuzz_support.hpp"
#include "services/dashboard/fixture.hpp"
#include "tools/qualm/episode_filter.hpp"

#include <spdlog/spdlog.h>

#include <sstream>

namespace {

qualm::storage::EpisodeReader& reader() {
  static std::unique_ptr<qualm::storage::EpisodeReader> r = [] {
    const auto path = (qualm::fuzz::scratch_dir() / "query.db").string();
    qualm::dashboard::FixtureOptions o;
    o.robots = 2;
    o.episodes = 8;
    o.min_queries = 5;
    o.max_queries = 10;
    o.frame_every = 0;
    o.eval_run = false;
    if (auto s = qualm::dashboard::write_fixture(path, o); !s.ok())
      throw std::runtime_error(s.message());
    auto opened = qualm::storage::EpisodeReader::open(path);
    if (!opened.ok()) throw std::runtime_error(opened.status().message());
    return std::move(opened).value();
  }();
  return *r;
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  spdlog::set_level(spdlog::level::off);
  reader();
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  std::vector<std::string> args = {"episodes"};
  std::istringstream lines{std::string(qualm::fuzz::as_text(data, size))};
  for (std::string line; std::getline(lines, line);) args.push_back(line);
  if (args.size() > 64) return 0;  // a shell's command line, not a fuzzer's memory

  CLI::App app("qualm query episodes");
  qualm::tools::EpisodeFilterFlags flags;
  bool ascending = false;
  qualm::tools::add_episode_filter_flags(app, flags);
  app.add_flag("--ascending", ascending, "oldest first");
  std::vector<const char*> argv;
  for (const auto& a : args) argv.push_back(a.c_str());
  try {
    app.parse(int(argv.size()), argv.data());
  } catch (const CLI::Error&) {
    return 0;  // `qualm` prints the message and exits with status 2
  }
  qualm::storage::EpisodeFilter filter = flags.resolved();
  filter.descending = !ascending;
  auto& db = reader();
  const auto rows = db.episodes(filter);
  const auto total = db.count_episodes(filter);
  // Flags the CLI accepts make a query the database runs.
  if (!rows.ok() || !total.ok()) __builtin_trap();
  if (std::int64_t(rows.value().size()) > total.value()) __builtin_trap();
  for (const auto& row : rows.value())
    (void)qualm::storage::to_json(row).dump(-1, ' ', false,
                                            nlohmann::json::error_handler_t::replace);
  return 0;
}
