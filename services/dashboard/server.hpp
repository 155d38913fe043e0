// qualm-dashboard as a class: an HTTP server (cpp-httplib) with the JSON API of
// docs/api.md over a read-only episode database, server-sent events fed from DDS, and
// the static pages of web/. Tests start it in-process on an ephemeral port.
//
// Ownership: owns its HTTP server, reader pool and (unless `live` is off) a DDS
// participant. Thread-safety: start()/stop() from one thread; stop() is idempotent and
// also runs in the destructor.
#pragma once

#include "services/dashboard/live.hpp"

#include <chrono>
#include <memory>
#include <optional>
#include <string>
#include <vector>

namespace qualm::dashboard {

struct DashboardConfig {
  std::string db_path;                        // the episode database (opened read-only)
  std::string host = "127.0.0.1";             // loopback unless told otherwise
  int port = 8080;                            // 0: any free port (see port())
  std::string web_root;                       // empty: default_web_root()
  bool live = true;                           // subscribe to DDS for live updates
  std::optional<int> domain;                  // nullopt: $QUALM_DOMAIN, else 0
  std::string qos_file;                       // empty: install::qos_file()
  std::string discovery_server;               // empty: $QUALM_DISCOVERY_SERVER, else multicast
  std::string security_dir;                   // empty: $QUALM_SECURITY, else no DDS Security
  int max_sse_clients = 16;                   // beyond: 503 at once (and a stream worker each)
  int api_threads = 8;                        // workers for everything but SSE streams
  std::chrono::milliseconds heartbeat{2000};  // SSE comment lines keep proxies and us honest
  std::vector<std::string> allowed_hosts;     // Host names accepted besides the bound address's
  std::chrono::milliseconds header_timeout{5000};  // a request's whole header, else closed
  std::chrono::milliseconds idle_timeout{5000};    // keep-alive wait for the next request
  int max_connections = 1024;  // open at once (each waiting one costs no worker)
};

/// The shipped web pages: install::web_root() (an installed prefix's share/qualm/web, or
/// the source tree's web/; install/paths.hpp says the order).
std::string default_web_root();

class DashboardServer {
 public:
  /// Binds the socket (so port() is known) and joins DDS; throws std::runtime_error
  /// with what failed (port in use, web root missing, DDS).
  explicit DashboardServer(DashboardConfig config);
  ~DashboardServer();
  DashboardServer(const DashboardServer&) = delete;
  DashboardServer& operator=(const DashboardServer&) = delete;

  int port() const;
  /// Serves on a background thread; returns at once (requests queue until accepted).
  void start();
  /// Serves on the calling thread until stop().
  void run();
  /// Ends SSE streams, stops accepting, joins the workers.
  void stop();

  LiveHub& hub();
  FleetState& fleet();
  int sse_clients() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace qualm::dashboard
