// Fuzz target: the dashboard's request parsing and JSON API (services/dashboard/api.hpp),
// without sockets. The input is a request target ("/api/episodes?robot=r1&limit=5"),
// split and decoded with cpp-httplib's own functions as the server does, routed by the
// server's patterns (server.cpp) to the API function, and answered over a fixture
// database (services/dashboard/fixture.hpp) written once per process. A request may be
// refused with ApiError (400, 404); any other exception is a server error (500) a
// client's request must not cause, and stops the fuzzer.
#include "fuzz/fuzz_support.hpp"
#include "services/dashboard/api.hpp"
#include "services/dashboard/fixture.hpp"

#include <httplib.h>
#include <spdlog/spdlog.h>

#include <regex>

namespace {

namespace qd = qualm::dashboard;

qualm::storage::EpisodeReader& reader() {
  static std::unique_ptr<qualm::storage::EpisodeReader> r = [] {
    const auto path = (qualm::fuzz::scratch_dir() / "dashboard.db").string();
    qd::FixtureOptions o;
    o.robots = 2;
    o.episodes = 6;
    o.running = 1;
    o.min_queries = 5;
    o.max_queries = 10;
    o.frame_every = 4;
    o.frame_size = 8;
    if (auto s = qd::write_fixture(path, o); !s.ok()) throw std::runtime_error(s.message());
    auto opened = qualm::storage::EpisodeReader::open(path);
    if (!opened.ok()) throw std::runtime_error(opened.status().message());
    return std::move(opened).value();
  }();
  return *r;
}

void send(const nlohmann::json& body) {
  (void)body.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);
}

void route(const std::string& path, const qd::Params& params) {
  static const std::regex frame(R"(/api/episodes/([^/]+)/frames/([^/]+)/([^/]+))");
  static const std::regex episode(R"(/api/episodes/([^/]+))");
  static const std::regex eval_run(R"(/api/eval-runs/([^/]+))");
  static const std::regex replay_report(R"(/api/replay-reports/([^/]+))");
  auto& db = reader();
  std::smatch m;
  if (path == "/api/status") {
    send(qd::database_stats(db));
  } else if (path == "/api/robots") {
    send(qd::list_robots(&db, {}, params));
  } else if (path == "/api/facets") {
    send(qd::facets(db));
  } else if (path == "/api/episodes") {
    send(qd::list_episodes(db, params));
  } else if (path == "/api/episodes.csv") {
    (void)qd::episodes_csv(db, params);
  } else if (path == "/api/thresholds") {
    qd::check_params(params, {});
    send(qd::thresholds(db));
  } else if (std::regex_match(path, m, frame)) {
    qd::check_params(params, {});
    (void)qd::episode_frame(db, m[1], m[2], m[3]);
  } else if (std::regex_match(path, m, episode)) {
    qd::check_params(params, {});
    send(qd::episode_detail(db, m[1]));
  } else if (path == "/api/alerts") {
    send(qd::list_alerts(db, params));
  } else if (path == "/api/eval-runs") {
    send(qd::list_eval_runs(db, params));
  } else if (std::regex_match(path, m, eval_run)) {
    qd::check_params(params, {});
    send(qd::eval_run(db, m[1]));
  } else if (path == "/api/replay-reports") {
    send(qd::list_replay_reports(db, params));
  } else if (std::regex_match(path, m, replay_report)) {
    qd::check_params(params, {});
    send(qd::replay_report(db, m[1]));
  }
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  spdlog::set_level(spdlog::level::off);
  reader();
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  // The server answers 414 beyond 4096 bytes of target before routing.
  if (size > 4096) return 0;
  const std::string target(qualm::fuzz::as_text(data, size));
  const auto q = target.find('?');
  const std::string path = httplib::detail::decode_url(target.substr(0, q), false);
  qd::Params params;
  if (q != std::string::npos) httplib::detail::parse_query_text(target.substr(q + 1), params);
  try {
    route(path, params);
  } catch (const qd::ApiError& e) {
    if (e.status != 400 && e.status != 404) __builtin_trap();
  }
  return 0;
}
