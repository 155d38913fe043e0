// HTTP glue only: routing, static files, SSE. The API's logic is in api.cpp.
// No Eigen in this translation unit: httplib.h pulls in <resolv.h>, whose `_res` macro
// breaks Eigen headers included after it (see reference/toolchain.md).
#include "services/dashboard/server.hpp"

#include "install/paths.hpp"
#include "services/dashboard/api.hpp"
#include "services/dashboard/dds_bridge.hpp"
#include "services/dashboard/front.hpp"

#include <httplib.h>
#include <spdlog/spdlog.h>

#include <algorithm>
#include <atomic>
#include <charconv>
#include <filesystem>
#include <fstream>
#include <mutex>
#include <set>
#include <sstream>
#include <thread>
#include <variant>

namespace qualm::dashboard {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

std::uint64_t now_ns() {
  return std::uint64_t(std::chrono::duration_cast<std::chrono::nanoseconds>(
                           std::chrono::system_clock::now().time_since_epoch())
                           .count());
}

void send_json(httplib::Response& res, const json& body, int status = 200) {
  res.status = status;
  res.set_header("Cache-Control", "no-store");
  res.set_content(body.dump(-1, ' ', false, json::error_handler_t::replace),
                  "application/json; charset=utf-8");
}

void send_error(httplib::Response& res, int status, const std::string& message) {
  res.status = status;
  res.set_header("Cache-Control", "no-store");
  res.set_content(error_body(status, message), "application/json; charset=utf-8");
}

FrontOptions front_options(const DashboardConfig& c) {
  FrontOptions o;
  o.host = c.host;
  o.port = c.port;
  o.api_threads = c.api_threads;
  o.max_sse_clients = c.max_sse_clients;
  o.header_timeout = c.header_timeout;
  o.idle_timeout = c.idle_timeout;
  o.max_connections = c.max_connections;
  o.allowed_hosts = c.allowed_hosts;
  return o;
}

const char* content_type(const std::string& extension) {
  static const std::map<std::string, const char*> types = {
      {".html", "text/html; charset=utf-8"},
      {".js", "text/javascript; charset=utf-8"},
      {".mjs", "text/javascript; charset=utf-8"},
      {".css", "text/css; charset=utf-8"},
      {".json", "application/json; charset=utf-8"},
      {".map", "application/json; charset=utf-8"},
      {".png", "image/png"},
      {".svg", "image/svg+xml"},
      {".ico", "image/x-icon"},
      {".txt", "text/plain; charset=utf-8"},
      {".woff2", "font/woff2"},
      {".webp", "image/webp"}};
  const auto it = types.find(extension);
  return it == types.end() ? "application/octet-stream" : it->second;
}

// The file under `root` that a request path names, or an HTTP status explaining why not.
// Refuses `..` and `.` segments (decoded, so `%2e%2e` too), empty segments (`//etc`
// would make an absolute path), backslashes, control characters and hidden files.
std::variant<fs::path, std::pair<int, std::string>> resolve_static(const fs::path& root,
                                                                   std::string path) {
  using Refusal = std::pair<int, std::string>;
  if (path.empty() || path[0] != '/') return Refusal{400, "path must start with '/'"};
  if (path.back() == '/') path += "index.html";
  std::vector<std::string> segments;
  std::string segment;
  std::istringstream in(path.substr(1));
  while (std::getline(in, segment, '/')) segments.push_back(segment);
  for (const auto& s : segments) {
    if (s.empty()) return Refusal{400, "empty path segment (absolute paths are refused)"};
    if (s == ".." || s == ".") return Refusal{400, "path traversal refused"};
    for (unsigned char c : s) {
      if (c < 0x20 || c == '\\' || c == 0x7f) return Refusal{400, "bad character in path"};
    }
    if (s[0] == '.') return Refusal{404, "not found"};
  }
  fs::path file = root;
  for (const auto& s : segments) file /= s;
  std::error_code ec;
  const fs::path canonical = fs::weakly_canonical(file, ec);
  const std::string prefix = root.string() + "/";
  if (ec || canonical.string().compare(0, prefix.size(), prefix) != 0) {
    return Refusal{404, "not found"};
  }
  if (!fs::is_regular_file(canonical, ec)) return Refusal{404, "not found"};
  return canonical;
}

}  // namespace

std::string default_web_root() { return install::web_root(); }

struct DashboardServer::Impl {
  explicit Impl(DashboardConfig c)
      : config(std::move(c)), readers(config.db_path), http(front_options(config)) {}

  void routes();
  void serve_static(const httplib::Request& req, httplib::Response& res);
  void serve_events(const httplib::Request& req, httplib::Response& res);
  json status();

  template <typename Fn>
  httplib::Server::Handler api(Fn fn) {
    return [fn](const httplib::Request& req, httplib::Response& res) {
      try {
        fn(req, res);
      } catch (const ApiError& e) {
        send_error(res, e.status, e.what());
      } catch (const std::exception& e) {
        send_error(res, 500, e.what());
      }
    };
  }

  DashboardConfig config;
  fs::path web_root;
  ReaderPool readers;
  LiveHub hub;
  FleetState fleet;
  std::unique_ptr<DdsBridge> bridge;
  HttpFront http;
  int port = 0;
  std::thread thread;
  std::atomic<bool> stopped{false};
  std::mutex stats_mutex;
  json stats_cache;  // /api/status's database stats, at most 5 s old
  std::chrono::steady_clock::time_point stats_time;
};

void DashboardServer::Impl::routes() {
  // Limits, Host and encoding are checked by the front (front.hpp) before a request
  // gets here; what cpp-httplib refuses itself (a bad header line, a bad range) gets
  // the API's JSON body too.
  httplib::Server::HandlerWithResponse on_error = [](const httplib::Request&,
                                                     httplib::Response& res) {
    if (!res.body.empty()) return httplib::Server::HandlerResponse::Unhandled;
    std::string message = reason_phrase(res.status);
    std::transform(message.begin(), message.end(), message.begin(),
                   [](unsigned char c) { return char(std::tolower(c)); });
    send_error(res, res.status, message);
    return httplib::Server::HandlerResponse::Handled;
  };
  http.set_error_handler(on_error);
  http.set_exception_handler(
      [](const httplib::Request&, httplib::Response& res, std::exception_ptr ep) {
        std::string message = "internal error";
        try {
          if (ep) std::rethrow_exception(ep);
        } catch (const std::exception& e) {
          message = e.what();
        } catch (...) {
        }
        send_error(res, 500, message);
      });

  http.Get("/api/status", api([this](const httplib::Request& req, httplib::Response& res) {
             check_params(req.params, {});
             send_json(res, status());
           }));
  http.Get("/api/robots", api([this](const httplib::Request& req, httplib::Response& res) {
             std::shared_ptr<storage::EpisodeReader> db;
             json database = {{"path", config.db_path}, {"ok", true}, {"error", nullptr}};
             try {
               db = readers.acquire();
             } catch (const ApiError& e) {
               // No database yet: the robots DDS told us about are still worth showing.
               database["ok"] = false;
               database["error"] = e.what();
             }
             json out = list_robots(db.get(), fleet.snapshot(), req.params);
             out["database"] = std::move(database);
             out["live_enabled"] = bridge != nullptr;
             send_json(res, out);
           }));
  http.Get("/api/facets", api([this](const httplib::Request& req, httplib::Response& res) {
             check_params(req.params, {});
             send_json(res, facets(*readers.acquire()));
           }));
  http.Get("/api/episodes", api([this](const httplib::Request& req, httplib::Response& res) {
             send_json(res, list_episodes(*readers.acquire(), req.params));
           }));
  http.Get("/api/episodes.csv", api([this](const httplib::Request& req, httplib::Response& res) {
             const std::string csv = episodes_csv(*readers.acquire(), req.params);
             res.set_header("Cache-Control", "no-store");
             res.set_header("Content-Disposition", "attachment; filename=\"episodes.csv\"");
             res.set_content(csv, "text/csv; charset=utf-8; header=present");
           }));
  http.Get("/api/thresholds", api([this](const httplib::Request& req, httplib::Response& res) {
             check_params(req.params, {});
             send_json(res, thresholds(*readers.acquire()));
           }));
  http.Get(R"(/api/episodes/([^/]+)/frames/([^/]+)/([^/]+))",
           api([this](const httplib::Request& req, httplib::Response& res) {
             check_params(req.params, {});
             const auto png =
                 episode_frame(*readers.acquire(), req.matches[1], req.matches[2], req.matches[3]);
             // A stored frame never changes: let the browser keep it.
             res.set_header("Cache-Control", "public, max-age=86400, immutable");
             res.set_content(reinterpret_cast<const char*>(png.data()), png.size(), "image/png");
           }));
  http.Get(R"(/api/episodes/([^/]+))",
           api([this](const httplib::Request& req, httplib::Response& res) {
             check_params(req.params, {});
             send_json(res, episode_detail(*readers.acquire(), req.matches[1]));
           }));
  http.Get("/api/alerts", api([this](const httplib::Request& req, httplib::Response& res) {
             send_json(res, list_alerts(*readers.acquire(), req.params));
           }));
  http.Get("/api/eval-runs", api([this](const httplib::Request& req, httplib::Response& res) {
             send_json(res, list_eval_runs(*readers.acquire(), req.params));
           }));
  http.Get(R"(/api/eval-runs/([^/]+))",
           api([this](const httplib::Request& req, httplib::Response& res) {
             check_params(req.params, {});
             send_json(res, eval_run(*readers.acquire(), req.matches[1]));
           }));
  http.Get("/api/replay-reports", api([this](const httplib::Request& req, httplib::Response& res) {
             send_json(res, list_replay_reports(*readers.acquire(), req.params));
           }));
  http.Get(R"(/api/replay-reports/([^/]+))",
           api([this](const httplib::Request& req, httplib::Response& res) {
             check_params(req.params, {});
             send_json(res, replay_report(*readers.acquire(), req.matches[1]));
           }));
  http.Get("/api/events", api([this](const httplib::Request& req, httplib::Response& res) {
             serve_events(req, res);
           }));
  http.Get("/api(/.*)?", [](const httplib::Request& req, httplib::Response& res) {
    send_error(res, 404, "no API endpoint " + req.path.substr(0, 200) + " (see docs/api.md)");
  });
  http.Get(".*",
           [this](const httplib::Request& req, httplib::Response& res) { serve_static(req, res); });
}

json DashboardServer::Impl::status() {
  json database = {{"path", config.db_path}, {"ok", false}, {"error", nullptr}};
  {
    // Counting every step takes ~0.2 s on 10 000 episodes: reuse a recent count.
    std::lock_guard lock(stats_mutex);
    const auto now = std::chrono::steady_clock::now();
    if (stats_cache.is_null() || now - stats_time > std::chrono::seconds(5)) {
      try {
        stats_cache = database_stats(*readers.acquire());
        stats_time = now;
      } catch (const std::exception& e) {
        stats_cache = nullptr;
        database["error"] = e.what();
      }
    }
    if (!stats_cache.is_null()) {
      database["stats"] = stats_cache;
      database["ok"] = true;
    }
  }
  json live = {{"enabled", bridge != nullptr},
               {"domain", bridge ? json(bridge->domain_id()) : json()},
               {"received", bridge ? bridge->received() : 0},
               {"dropped", bridge ? bridge->dropped() : 0},
               {"robots", fleet.snapshot().size()},
               {"last_event_id", hub.last_id()},
               {"sse_clients", http.sse_clients()},
               {"max_sse_clients", config.max_sse_clients}};
  const FrontCounters c = http.counters();
  json connections = {{"accepted", c.accepted},
                      {"open", c.open},
                      {"header_timeouts", c.header_timeouts},
                      {"idle_closed", c.idle_closed},
                      {"refused",
                       {{"host", c.refused_host},
                        {"request", c.refused_request},
                        {"sse", c.refused_sse},
                        {"connections", c.refused_connections}}}};
  return {{"service", "qualm-dashboard"}, {"now_ns", now_ns()},
          {"database", database},         {"live", live},
          {"http", connections},          {"services", fleet.services()}};
}

void DashboardServer::Impl::serve_events(const httplib::Request& req, httplib::Response& res) {
  check_params(req.params, {"topics"});
  std::set<std::string> topics = {"episode", "uncertainty", "alert", "status"};
  if (req.has_param("topics") && !req.get_param_value("topics").empty()) {
    std::set<std::string> wanted;
    std::istringstream in(req.get_param_value("topics"));
    for (std::string t; std::getline(in, t, ',');) {
      if (!topics.count(t)) {
        throw ApiError(400,
                       "topics must be a comma-separated subset of episode, uncertainty, "
                       "alert, status; not '" +
                           t + "'");
      }
      wanted.insert(t);
    }
    topics = wanted;
  }
  // The front took this stream's slot before handing it over (and refused it with 503
  // when none was left), so the bound holds under a burst of connections.
  std::uint64_t after = hub.last_id();
  if (req.has_header("Last-Event-ID")) {
    // A reconnecting browser resumes where it left off (as far as the buffer reaches).
    const std::string v = req.get_header_value("Last-Event-ID");
    std::uint64_t id = 0;
    const auto [end, ec] = std::from_chars(v.data(), v.data() + v.size(), id);
    if (ec == std::errc() && end == v.data() + v.size() && id <= after) after = id;
  }
  struct Stream {
    std::uint64_t after;
    bool greeted = false;
  };
  auto stream = std::make_shared<Stream>(Stream{after});
  res.set_header("Cache-Control", "no-store");
  res.set_header("X-Accel-Buffering", "no");
  res.set_chunked_content_provider(
      "text/event-stream",
      [this, stream, topics](std::size_t, httplib::DataSink& sink) {
        if (!stream->greeted) {
          stream->greeted = true;
          const json hello = {{"last_event_id", stream->after},
                              {"clients", http.sse_clients()},
                              {"max_clients", config.max_sse_clients},
                              {"live", bridge != nullptr}};
          const std::string text = "retry: 1000\nevent: hello\ndata: " + hello.dump() + "\n\n";
          return sink.write(text.data(), text.size());
        }
        const auto events = hub.wait_after(stream->after, config.heartbeat);
        if (stopped.load() || hub.closed()) {
          sink.done();
          return true;
        }
        std::string text;
        for (const auto& e : events) {
          stream->after = e.id;
          if (!topics.count(e.type)) continue;
          text +=
              "id: " + std::to_string(e.id) + "\nevent: " + e.type + "\ndata: " + e.data + "\n\n";
        }
        // A comment line when idle: a closed browser shows up as a failed write.
        if (text.empty() && events.empty()) text = ": keep-alive\n\n";
        if (text.empty()) return true;
        return sink.write(text.data(), text.size());
      },
      [](bool) {});
}

void DashboardServer::Impl::serve_static(const httplib::Request& req, httplib::Response& res) {
  if (!req.params.empty() && req.params.size() > kMaxParams) {
    send_error(res, 400, "too many parameters");
    return;
  }
  auto resolved = resolve_static(web_root, req.path);
  if (auto* refusal = std::get_if<std::pair<int, std::string>>(&resolved)) {
    res.status = refusal->first;
    res.set_header("Cache-Control", "no-store");
    res.set_content(refusal->second + "\n", "text/plain; charset=utf-8");
    return;
  }
  const fs::path& file = std::get<fs::path>(resolved);
  std::error_code ec;
  const auto size = fs::file_size(file, ec);
  const auto mtime = fs::last_write_time(file, ec).time_since_epoch().count();
  std::ostringstream tag;
  tag << "W/\"" << std::hex << size << "-" << mtime << "\"";
  const std::string etag = tag.str();
  // Vendored libraries change only with the lockfile; our own files revalidate each time.
  const bool vendored = file.string().find("/node_modules/") != std::string::npos;
  res.set_header("Cache-Control", vendored ? "public, max-age=86400" : "no-cache");
  res.set_header("ETag", etag);
  res.set_header("X-Content-Type-Options", "nosniff");
  if (req.get_header_value("If-None-Match") == etag) {
    res.status = 304;
    return;
  }
  std::ifstream in(file, std::ios::binary);
  std::string body((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  if (!in.good() && !in.eof()) {
    send_error(res, 500, "cannot read " + req.path);
    return;
  }
  res.set_content(std::move(body), content_type(file.extension().string()));
}

DashboardServer::DashboardServer(DashboardConfig config)
    : impl_(std::make_unique<Impl>(std::move(config))) {
  Impl& s = *impl_;
  const std::string root = s.config.web_root.empty() ? default_web_root() : s.config.web_root;
  std::error_code ec;
  s.web_root = fs::canonical(root, ec);
  if (ec || !fs::is_regular_file(s.web_root / "index.html")) {
    throw std::runtime_error("web root " + root + " has no index.html");
  }
  if (s.config.max_sse_clients < 0 || s.config.api_threads < 1) {
    throw std::runtime_error("max_sse_clients must be >= 0 and api_threads >= 1");
  }
  // What the Keep-Alive header announces; the front closes idle connections after it.
  s.http.set_keep_alive_timeout(std::max<time_t>(
      1, std::chrono::duration_cast<std::chrono::seconds>(s.config.idle_timeout).count()));
  s.http.set_payload_max_length(64 * 1024);
  s.routes();
  std::string error;
  s.port = s.http.bind(error);
  if (s.port <= 0) {
    throw std::runtime_error("cannot listen on " + s.config.host + ":" +
                             std::to_string(s.config.port) + ": " + error +
                             " (in use, or a bad --host?)");
  }
  if (s.config.live) {
    BridgeOptions options;
    options.domain = s.config.domain;
    options.qos_file = s.config.qos_file;
    options.discovery_server = s.config.discovery_server;
    options.security_dir = s.config.security_dir;
    s.bridge = std::make_unique<DdsBridge>(options, s.hub, s.fleet);
  }
}

DashboardServer::~DashboardServer() { stop(); }

int DashboardServer::port() const { return impl_->port; }

void DashboardServer::start() {
  impl_->thread = std::thread([this] { run(); });
  // stop() before the accept loop runs would be lost; wait until it runs.
  for (int i = 0; i < 500 && !impl_->http.running(); ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
}

void DashboardServer::run() {
  if (!impl_->http.run() && !impl_->stopped.load()) {
    spdlog::error("the HTTP server stopped unexpectedly");
  }
}

void DashboardServer::stop() {
  Impl& s = *impl_;
  if (s.stopped.exchange(true)) return;
  s.hub.close();  // SSE streams return, freeing their workers
  s.http.stop();  // the serving thread joins the workers

  if (s.thread.joinable()) s.thread.join();
  s.bridge.reset();
}

LiveHub& DashboardServer::hub() { return impl_->hub; }
FleetState& DashboardServer::fleet() { return impl_->fleet; }
int DashboardServer::sse_clients() const { return impl_->http.sse_clients(); }

}  // namespace qualm::dashboard
