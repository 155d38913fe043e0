// bench_dashboard: API latency of the fleet dashboard on a 10 000-episode database.
// Generates the database through the storage library (qualm::dashboard::write_fixture)
// into a temporary directory removed at exit (or into --db PATH, kept and reused), starts
// the server in-process on 127.0.0.1 (--port, default 0: a free port the kernel picks) and
// times a bounded loop of keep-alive requests from httplib::Client: the episode list
// (filters, sorts, pages) and the episode detail (random episodes). The peer, measured in
// the same run, is the same API call without HTTP (the JSON the handler builds,
// serialised), so the ratio shows what the HTTP layer costs. The two alternate in blocks
// of --block requests (HTTP, direct, HTTP, ...), so a change in the machine's load hits
// both.
//
//   build/bench/bench_dashboard [--db PATH] [--port 0] [--episodes 10000] [--requests 1000]
//                               [--block 50] [--json PATH]
#include "services/dashboard/api.hpp"
#include "services/dashboard/fixture.hpp"
#include "services/dashboard/server.hpp"

#include <httplib.h>
#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include <unistd.h>
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <functional>
#include <random>
#include <system_error>
#include <thread>

namespace {

using Clock = std::chrono::steady_clock;

struct Summary {
  double p50, p95, p99, max;
};

Summary summarise(std::vector<double> ms) {
  std::sort(ms.begin(), ms.end());
  auto at = [&](double q) {
    return ms[std::min(ms.size() - 1, std::size_t(q * double(ms.size())))];
  };
  return {at(0.50), at(0.95), at(0.99), ms.back()};
}

std::string cpu_model() {
  std::ifstream in("/proc/cpuinfo");
  for (std::string line; std::getline(in, line);) {
    if (line.rfind("model name", 0) == 0) return line.substr(line.find(':') + 2);
  }
  return "unknown CPU";
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"bench_dashboard: dashboard API p50/p95 on a generated episode database"};
  std::string db, json_path;
  int episodes = 10000, requests = 1000, port = 0, block = 50;
  std::uint64_t seed = 1;
  app.add_option("--db", db,
                 "database, generated if missing and kept (default: a temporary one, removed "
                 "at exit)");
  app.add_option("--port", port, "loopback port of the server (0: a free one)")
      ->capture_default_str()
      ->check(CLI::Range(0, 65535));
  app.add_option("--episodes", episodes, "episodes when generating")->capture_default_str();
  app.add_option("--requests", requests, "requests per scenario")->capture_default_str();
  app.add_option("--block", block, "requests per alternating block (HTTP, direct, ...)")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--seed", seed, "request mix seed")->capture_default_str();
  app.add_option("--json", json_path, "also write the figures as JSON to this file");
  CLI11_PARSE(app, argc, argv);

  // The temporary database's directory goes when main returns, however it returns.
  struct TempDir {
    std::filesystem::path path;
    ~TempDir() {
      std::error_code ec;
      if (!path.empty()) std::filesystem::remove_all(path, ec);
    }
  } temp;
  if (db.empty()) {
    temp.path = std::filesystem::temp_directory_path() /
                ("qualm-bench-dashboard-" + std::to_string(::getpid()));
    std::filesystem::create_directories(temp.path);
    db = (temp.path / "bench-dashboard.db").string();
  }

  if (!std::filesystem::exists(db)) {
    std::fprintf(stderr, "generating %d episodes into %s ...\n", episodes, db.c_str());
    qualm::dashboard::FixtureOptions o;
    o.robots = 8;
    o.episodes = episodes;
    o.running = 1;
    o.frame_every = 0;  // frames do not enter list or detail latency (own endpoint)
    const auto t0 = Clock::now();
    if (auto s = qualm::dashboard::write_fixture(db, o); !s.ok()) {
      std::fprintf(stderr, "bench_dashboard: %s\n", s.message().c_str());
      return 1;
    }
    std::fprintf(stderr, "generated in %.1f s\n",
                 std::chrono::duration<double>(Clock::now() - t0).count());
  }

  qualm::dashboard::DashboardConfig config;
  config.db_path = db;
  config.port = port;
  config.live = false;
  qualm::dashboard::DashboardServer server(config);
  server.start();
  httplib::Client client("127.0.0.1", server.port());
  client.set_keep_alive(true);
  client.set_tcp_nodelay(true);

  auto total = client.Get("/api/status");
  if (!total || total->status != 200) {
    std::fprintf(stderr, "bench_dashboard: the server did not answer\n");
    return 1;
  }
  auto reader = qualm::storage::EpisodeReader::open(db);
  if (!reader.ok()) {
    std::fprintf(stderr, "bench_dashboard: %s\n", reader.status().message().c_str());
    return 1;
  }
  const auto stats = reader.value()->stats().value();
  std::vector<std::string> ids;
  {
    auto st = reader.value()->database().prepare("SELECT episode_id FROM episodes");
    while (st.step()) ids.push_back(st.text(0));
  }

  std::mt19937_64 rng(seed);
  const std::vector<std::string> sorts = {"started_ns", "score_perturbation", "score_sampling",
                                          "length", "robot_id"};
  const std::vector<std::string> filters = {"",
                                            "&outcome=failure",
                                            "&robot=robot-3",
                                            "&alerted=true",
                                            "&suite=goal-env",
                                            "&min_score=0.01&max_score=0.05",
                                            "&outcome=success&robot=robot-5"};
  // One request mix per scenario: (path, params for the direct peer call).
  struct Request {
    std::string path;
    qualm::dashboard::Params params;
    std::string id;
  };
  auto list_request = [&] {
    Request r;
    const std::string sort = sorts[rng() % sorts.size()];
    const std::string filter = filters[rng() % filters.size()];
    const int offset = int(rng() % 20) * 50;  // the first 20 pages
    r.path = "/api/episodes?limit=50&sort=" + sort + "&offset=" + std::to_string(offset) + filter;
    httplib::detail::parse_query_text(r.path.substr(r.path.find('?') + 1), r.params);
    return r;
  };
  auto detail_request = [&] {
    Request r;
    r.id = ids[rng() % ids.size()];
    r.path = "/api/episodes/" + r.id;
    return r;
  };

  std::printf("bench_dashboard: %s, %u threads; database %s: %lld episodes, %lld steps, %.0f MB\n",
              cpu_model().c_str(), std::thread::hardware_concurrency(), db.c_str(),
              (long long)stats.episodes, (long long)stats.steps, double(stats.file_bytes) / 1e6);
  std::printf("%-16s %9s %9s %9s %9s   %s\n", "scenario", "p50 ms", "p95 ms", "p99 ms", "max ms",
              "peer: same call without HTTP (p50 / p95 ms)");
  int failures = 0;
  nlohmann::json json;
  json["cpu"] = cpu_model();
  json["episodes"] = stats.episodes;
  json["requests"] = requests;
  json["block"] = block;
  auto scenario = [&](const char* name, const std::function<Request()>& make) {
    std::vector<Request> mix;
    for (int i = 0; i < requests; ++i) mix.push_back(make());
    for (int i = 0; i < 20; ++i) client.Get(mix[std::size_t(i) % mix.size()].path.c_str());  // warm
    std::vector<double> http_ms, direct_ms;
    std::size_t bytes = 0;
    for (std::size_t from = 0; from < mix.size(); from += std::size_t(block)) {
      const std::size_t to = std::min(mix.size(), from + std::size_t(block));
      for (std::size_t i = from; i < to; ++i) {
        const auto& r = mix[i];
        const auto t0 = Clock::now();
        auto res = client.Get(r.path.c_str());
        http_ms.push_back(std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
        if (!res || res->status != 200) {
          ++failures;
        } else {
          bytes += res->body.size();
        }
      }
      for (std::size_t i = from; i < to; ++i) {
        const auto& r = mix[i];
        const auto t0 = Clock::now();
        const auto j = r.id.empty() ? qualm::dashboard::list_episodes(*reader.value(), r.params)
                                    : qualm::dashboard::episode_detail(*reader.value(), r.id);
        const std::string body = j.dump();
        direct_ms.push_back(std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
      }
    }
    const auto h = summarise(http_ms), d = summarise(direct_ms);
    std::printf("%-16s %9.2f %9.2f %9.2f %9.2f   %.2f / %.2f (HTTP p95 %.2fx); %.0f KB/response\n",
                name, h.p50, h.p95, h.p99, h.max, d.p50, d.p95, h.p95 / d.p95,
                double(bytes) / double(mix.size()) / 1024.0);
    json["scenarios"][name] = {{"http_p50_ms", h.p50},      {"http_p95_ms", h.p95},
                               {"http_p99_ms", h.p99},      {"http_max_ms", h.max},
                               {"direct_p50_ms", d.p50},    {"direct_p95_ms", d.p95},
                               {"ratio_p95", h.p95 / d.p95}};
  };
  scenario("episode list", list_request);
  scenario("episode detail", detail_request);
  std::printf("goal: p95 <= 50 ms; %d requests per scenario, one keep-alive client, %d failed\n",
              requests, failures);
  server.stop();
  json["failures"] = failures;
  if (!json_path.empty()) {
    std::ofstream f(json_path);
    f << json.dump(2) << "\n";
    if (!f) {
      std::fprintf(stderr, "bench_dashboard: cannot write %s\n", json_path.c_str());
      return 1;
    }
  }
  return failures ? 1 : 0;
}
