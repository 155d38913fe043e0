// The dashboard's connection front: an httplib::Server whose connections are accepted and
// read by one epoll thread instead of by cpp-httplib's own accept loop. A worker thread
// only ever sees a request whose whole header has arrived, so a client that sends its
// header slowly (slowloris), or not at all, costs a file descriptor for at most the
// header deadline and never a worker. The front also answers what it can refuse from the
// header alone, with the API's JSON error body and without a worker: a foreign Host
// (421, DNS rebinding), a malformed target or percent-encoding (400), a target over
// 4096 bytes (414), a header over 16 KiB (431), a request body (413), and a live stream
// (SSE, GET /api/events) beyond the limit (503).
//
// Complete requests go to one of two worker pools, so neither can starve the other:
// /api/events to `max_sse_clients` stream workers (a slot is taken in the front, before
// the hand-over), everything else to `api_threads` API workers. An API worker serves one
// request and hands a keep-alive connection back to the front to wait for the next one,
// so idle keep-alive clients hold no worker either.
//
// Why not cpp-httplib's own loop: the Debian package builds its server into
// libcpp-httplib.so, so CPPHTTPLIB_LISTEN_BACKLOG (5 there) and its per-read timeouts
// cannot be changed from our translation units; the front makes its own listening socket
// (backlog kListenBacklog) and keeps deadlines per request header, not per read.
//
// Thread-safety: bind() and the routes (httplib::Server's Get(), handlers) before run();
// run() on one thread; stop() from any thread, idempotent; counters() from any thread.
#pragma once

#include <httplib.h>

#include <atomic>
#include <chrono>
#include <cstdint>
#include <memory>
#include <mutex>
#include <set>
#include <string>
#include <string_view>
#include <vector>

namespace qualm::dashboard {

inline constexpr int kListenBacklog = 1024;            // the kernel caps it at net.core.somaxconn
inline constexpr std::size_t kMaxTargetLength = 4096;  // request-line target (path + query)
inline constexpr std::size_t kMaxHeaderBytes = 16 * 1024;
inline constexpr std::size_t kMaxHeaderLineBytes = 8192;  // cpp-httplib's own limit

struct FrontOptions {
  std::string host = "127.0.0.1";  // address to listen on (name or literal)
  int port = 0;                    // 0: any free port
  int api_threads = 8;
  int max_sse_clients = 16;
  std::chrono::milliseconds header_timeout{5000};  // first byte to end of header
  std::chrono::milliseconds idle_timeout{5000};    // keep-alive wait for the next request
  std::chrono::seconds write_timeout{10};          // a whole API answer; a stream's each write
  int max_connections = 1024;                      // open at once; more are closed at accept
  std::vector<std::string> allowed_hosts;          // Host names accepted besides the bound ones
};

struct FrontCounters {
  std::uint64_t accepted = 0;
  std::uint64_t open = 0;
  std::uint64_t header_timeouts = 0;      // 408: the header began, did not end in time
  std::uint64_t idle_closed = 0;          // closed silently: nothing sent before the deadline
  std::uint64_t refused_host = 0;         // 421
  std::uint64_t refused_request = 0;      // 400, 413, 414, 431
  std::uint64_t refused_sse = 0;          // 503
  std::uint64_t refused_connections = 0;  // closed at accept: max_connections open
};

/// The API's error body, `{"error": message, "status": status}`.
std::string error_body(int status, const std::string& message);
/// The reason phrase of an HTTP status ("Misdirected Request").
const char* reason_phrase(int status);

/// True if every `%` in `target` starts a `%XX` hex escape and the decoded target is
/// valid UTF-8 (so `%zz` and a lone `%ff` are refused).
bool valid_percent_encoding(std::string_view target);

/// The host part of a Host header value, lowercased, without port or brackets
/// (`[::1]:8080` -> `::1`); empty if malformed.
std::string host_name(std::string_view host_header);

/// Host names a dashboard bound to `bind_host` accepts: for a loopback address,
/// localhost, 127.0.0.1 and ::1; for a wildcard address (0.0.0.0, ::), those plus this
/// machine's host name and every interface address; for another address, that address
/// and the host name; always `allowed` (lowercased). The port is never checked: an ssh
/// tunnel forwards the dashboard to another port.
std::set<std::string> accepted_host_names(const std::string& bind_host,
                                          const std::vector<std::string>& allowed);

class HttpFront : public httplib::Server {
 public:
  explicit HttpFront(FrontOptions options);
  ~HttpFront() override;
  HttpFront(const HttpFront&) = delete;
  HttpFront& operator=(const HttpFront&) = delete;

  /// Creates the listening socket; returns the port, or -1 (with `error` set).
  int bind(std::string& error);
  /// Accepts and dispatches until stop(); returns false if never bound.
  bool run();
  /// Stops accepting, closes waiting connections, joins the workers (after the
  /// streams they serve have returned: close the LiveHub first).
  void stop();
  bool running() const { return running_.load(); }

  int sse_clients() const { return sse_active_.load(); }
  FrontCounters counters() const;

 private:
  struct Connection;
  struct Counters;
  void serve(Connection* c, bool stream);  // on a worker; takes ownership of c
  void close_connection(Connection* c);

  FrontOptions options_;
  std::set<std::string> hosts_;
  int listen_fd_ = -1;
  int wake_fd_ = -1;  // eventfd: stop(), or a worker handed a connection back
  std::atomic<bool> stop_requested_{false};
  std::atomic<bool> running_{false};
  std::atomic<int> sse_active_{0};
  std::unique_ptr<Counters> counters_;
  std::unique_ptr<httplib::ThreadPool> api_pool_, sse_pool_;
  std::mutex returned_mutex_;
  std::vector<Connection*> returned_;  // keep-alive connections back from the workers
  bool accepting_returns_ = true;      // guarded by returned_mutex_
};

}  // namespace qualm::dashboard
