// The connection front (see front.hpp): one epoll thread accepts, reads each request
// header under its deadline and refuses what the header alone condemns; two worker pools
// run cpp-httplib's request processing over a stream that starts with the bytes the
// front already read.
// No Eigen in this translation unit: httplib.h pulls in <resolv.h> (see server.cpp).
#include "services/dashboard/front.hpp"

#include <nlohmann/json.hpp>

#include <arpa/inet.h>
#include <ifaddrs.h>
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sys/epoll.h>
#include <sys/eventfd.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <thread>
#include <unordered_map>

namespace qualm::dashboard {
namespace {

using Clock = std::chrono::steady_clock;
constexpr std::chrono::milliseconds kBackOff{10};
constexpr rlim_t kSpareDescriptors = 128;  // SQLite readers, DDS sockets, web files

std::string lowercase(std::string_view s) {
  std::string out(s);
  std::transform(out.begin(), out.end(), out.begin(),
                 [](unsigned char c) { return char(std::tolower(c)); });
  return out;
}

int hex_value(char c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  return -1;
}

bool valid_utf8(std::string_view s) {
  std::size_t i = 0;
  while (i < s.size()) {
    const auto c = static_cast<unsigned char>(s[i]);
    std::size_t length = 0;
    std::uint32_t code = 0;
    if (c < 0x80) {
      ++i;
      continue;
    } else if ((c & 0xe0) == 0xc0) {
      length = 2, code = c & 0x1f;
    } else if ((c & 0xf0) == 0xe0) {
      length = 3, code = c & 0x0f;
    } else if ((c & 0xf8) == 0xf0) {
      length = 4, code = c & 0x07;
    } else {
      return false;
    }
    if (i + length > s.size()) return false;
    for (std::size_t k = 1; k < length; ++k) {
      const auto next = static_cast<unsigned char>(s[i + k]);
      if ((next & 0xc0) != 0x80) return false;
      code = (code << 6) | (next & 0x3f);
    }
    static constexpr std::uint32_t kShortest[] = {0, 0, 0x80, 0x800, 0x10000};
    if (code < kShortest[length] || code > 0x10ffff || (code >= 0xd800 && code <= 0xdfff)) {
      return false;  // overlong, beyond Unicode, or a surrogate
    }
    i += length;
  }
  return true;
}

// An IP literal in its canonical text form ("0:0::1" -> "::1"), or empty if not one.
std::string canonical_address(const std::string& s) {
  in6_addr v6{};
  in_addr v4{};
  char text[INET6_ADDRSTRLEN] = {};
  if (::inet_pton(AF_INET6, s.c_str(), &v6) == 1) {
    return ::inet_ntop(AF_INET6, &v6, text, sizeof text) ? text : "";
  }
  if (::inet_pton(AF_INET, s.c_str(), &v4) == 1) {
    return ::inet_ntop(AF_INET, &v4, text, sizeof text) ? text : "";
  }
  return "";
}

bool is_loopback(const std::string& host) {
  if (host == "localhost") return true;
  in6_addr v6{};
  in_addr v4{};
  if (::inet_pton(AF_INET, host.c_str(), &v4) == 1) return (ntohl(v4.s_addr) >> 24) == 127;
  return ::inet_pton(AF_INET6, host.c_str(), &v6) == 1 && IN6_IS_ADDR_LOOPBACK(&v6);
}

bool is_wildcard(const std::string& host) {
  return host.empty() || host == "0.0.0.0" || host == "::" || host == "*";
}

std::string response(int status, const std::string& message, const std::string& extra_headers) {
  const std::string body = error_body(status, message);
  return "HTTP/1.1 " + std::to_string(status) + " " + reason_phrase(status) +
         "\r\nContent-Type: application/json; charset=utf-8\r\nCache-Control: no-store\r\n"
         "Content-Length: " +
         std::to_string(body.size()) + "\r\nConnection: close\r\n" + extra_headers + "\r\n" + body;
}

// A request's bytes after what the front read: the buffered header first, then the
// socket, with poll() deadlines (the socket is non-blocking).
class BufferedStream : public httplib::Stream {
 public:
  BufferedStream(int fd, std::string buffered, std::chrono::seconds write_timeout, bool per_write)
      : fd_(fd),
        in_(std::move(buffered)),
        write_timeout_(write_timeout),
        per_write_(per_write),
        write_deadline_(Clock::now() + write_timeout) {}

  bool is_readable() const override { return pos_ < in_.size() || wait(POLLIN, read_deadline()); }
  bool is_writable() const override { return wait(POLLOUT, write_deadline()); }

  ssize_t read(char* ptr, size_t size) override {
    if (pos_ < in_.size()) {
      const std::size_t n = std::min(size, in_.size() - pos_);
      std::memcpy(ptr, in_.data() + pos_, n);
      pos_ += n;
      return ssize_t(n);
    }
    const auto deadline = read_deadline();
    for (;;) {
      const ssize_t n = ::recv(fd_, ptr, size, 0);
      if (n >= 0) return n;
      if (errno == EINTR) continue;
      if ((errno != EAGAIN && errno != EWOULDBLOCK) || !wait(POLLIN, deadline)) return -1;
    }
  }

  ssize_t write(const char* ptr, size_t size) override {
    const auto deadline = write_deadline();
    std::size_t done = 0;
    while (done < size) {
      const ssize_t n = ::send(fd_, ptr + done, size - done, MSG_NOSIGNAL);
      if (n > 0) {
        done += std::size_t(n);
        continue;
      }
      if (n < 0 && errno == EINTR) continue;
      if (n == 0 || (errno != EAGAIN && errno != EWOULDBLOCK) || !wait(POLLOUT, deadline)) {
        return -1;
      }
    }
    return ssize_t(done);
  }

  void get_remote_ip_and_port(std::string& ip, int& port) const override {
    address(::getpeername, ip, port);
  }
  void get_local_ip_and_port(std::string& ip, int& port) const override {
    address(::getsockname, ip, port);
  }
  socket_t socket() const override { return fd_; }

  /// Bytes read but not consumed by the request (a pipelined next request).
  std::string leftover() const { return in_.substr(pos_); }

 private:
  // The header is already here; a read is for a body, which the front refuses.
  static Clock::time_point read_deadline() { return Clock::now() + std::chrono::seconds(5); }
  // An API answer has one deadline in all, so a client that reads slowly holds its
  // worker for at most write_timeout; a stream has one per write.
  Clock::time_point write_deadline() const {
    return per_write_ ? Clock::now() + write_timeout_ : write_deadline_;
  }
  bool wait(short events, Clock::time_point deadline) const {
    for (;;) {
      const auto left =
          std::chrono::duration_cast<std::chrono::milliseconds>(deadline - Clock::now()).count();
      if (left <= 0) return false;
      pollfd p{fd_, events, 0};
      const int r = ::poll(&p, 1, int(left));
      if (r > 0) return (p.revents & (events | POLLHUP | POLLERR)) != 0;
      if (r == 0 || errno != EINTR) return false;
    }
  }
  template <typename Fn>
  void address(Fn fn, std::string& ip, int& port) const {
    sockaddr_storage a{};
    socklen_t length = sizeof a;
    ip.clear();
    port = 0;
    if (fn(fd_, reinterpret_cast<sockaddr*>(&a), &length) != 0) return;
    char text[INET6_ADDRSTRLEN] = {};
    if (a.ss_family == AF_INET) {
      const auto* v4 = reinterpret_cast<const sockaddr_in*>(&a);
      ::inet_ntop(AF_INET, &v4->sin_addr, text, sizeof text);
      port = ntohs(v4->sin_port);
    } else if (a.ss_family == AF_INET6) {
      const auto* v6 = reinterpret_cast<const sockaddr_in6*>(&a);
      ::inet_ntop(AF_INET6, &v6->sin6_addr, text, sizeof text);
      port = ntohs(v6->sin6_port);
    }
    ip = text;
  }

  int fd_;
  std::string in_;
  std::size_t pos_ = 0;
  std::chrono::seconds write_timeout_;
  bool per_write_;
  Clock::time_point write_deadline_;
};

}  // namespace

std::string error_body(int status, const std::string& message) {
  const nlohmann::json body = {{"error", message}, {"status", status}};
  return body.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);
}

const char* reason_phrase(int status) {
  switch (status) {
    case 200:
      return "OK";
    case 304:
      return "Not Modified";
    case 400:
      return "Bad Request";
    case 403:
      return "Forbidden";
    case 404:
      return "Not Found";
    case 405:
      return "Method Not Allowed";
    case 408:
      return "Request Timeout";
    case 413:
      return "Payload Too Large";
    case 414:
      return "URI Too Long";
    case 416:
      return "Range Not Satisfiable";
    case 421:
      return "Misdirected Request";
    case 431:
      return "Request Header Fields Too Large";
    case 500:
      return "Internal Server Error";
    case 503:
      return "Service Unavailable";
    default:
      return status < 500 ? "Client Error" : "Server Error";
  }
}

bool valid_percent_encoding(std::string_view target) {
  std::string decoded;
  decoded.reserve(target.size());
  for (std::size_t i = 0; i < target.size(); ++i) {
    if (target[i] != '%') {
      decoded += target[i];
      continue;
    }
    if (i + 2 >= target.size()) return false;
    const int high = hex_value(target[i + 1]), low = hex_value(target[i + 2]);
    if (high < 0 || low < 0) return false;
    decoded += char(high * 16 + low);
    i += 2;
  }
  return valid_utf8(decoded);
}

std::string host_name(std::string_view value) {
  while (!value.empty() && (value.front() == ' ' || value.front() == '\t')) value.remove_prefix(1);
  while (!value.empty() && (value.back() == ' ' || value.back() == '\t')) value.remove_suffix(1);
  std::string_view name = value, port;
  if (!value.empty() && value.front() == '[') {
    const auto close = value.find(']');
    if (close == std::string_view::npos) return "";
    name = value.substr(1, close - 1);
    const auto rest = value.substr(close + 1);
    if (!rest.empty() && rest.front() != ':') return "";
    if (!rest.empty()) port = rest.substr(1);
    const std::string address = canonical_address(std::string(name));
    if (address.empty() || address.find(':') == std::string::npos) return "";
    return address;
  }
  if (const auto colon = value.find(':'); colon != std::string_view::npos) {
    name = value.substr(0, colon);
    port = value.substr(colon + 1);
    if (port.empty()) return "";
  }
  if (!std::all_of(port.begin(), port.end(), [](char c) { return c >= '0' && c <= '9'; })) {
    return "";
  }
  std::string host = lowercase(name);
  if (!host.empty() && host.back() == '.') host.pop_back();  // "localhost." is localhost
  const bool plain = std::all_of(host.begin(), host.end(), [](unsigned char c) {
    return std::isalnum(c) || c == '-' || c == '.' || c == '_';
  });
  return plain ? host : "";
}

std::set<std::string> accepted_host_names(const std::string& bind_host,
                                          const std::vector<std::string>& allowed) {
  std::set<std::string> names;
  for (const auto& a : allowed) {
    const std::string name = host_name(a);
    if (!name.empty()) names.insert(name);
  }
  const std::string bound = lowercase(bind_host);
  const std::string bound_address = canonical_address(bound);
  if (is_loopback(bound) || is_wildcard(bound)) {
    names.insert({"localhost", "127.0.0.1", "::1"});
  }
  if (!bound_address.empty() && !is_wildcard(bound)) names.insert(bound_address);
  if (!is_loopback(bound)) {
    char hostname[256] = {};
    if (::gethostname(hostname, sizeof hostname - 1) == 0 && hostname[0]) {
      names.insert(lowercase(hostname));
    }
    if (!is_wildcard(bound) && bound_address.empty()) names.insert(bound);
  }
  if (is_wildcard(bound)) {
    ifaddrs* list = nullptr;
    if (::getifaddrs(&list) == 0) {
      for (const ifaddrs* i = list; i; i = i->ifa_next) {
        if (!i->ifa_addr) continue;
        char text[INET6_ADDRSTRLEN] = {};
        if (i->ifa_addr->sa_family == AF_INET) {
          ::inet_ntop(AF_INET, &reinterpret_cast<const sockaddr_in*>(i->ifa_addr)->sin_addr, text,
                      sizeof text);
        } else if (i->ifa_addr->sa_family == AF_INET6) {
          ::inet_ntop(AF_INET6, &reinterpret_cast<const sockaddr_in6*>(i->ifa_addr)->sin6_addr,
                      text, sizeof text);
        }
        if (text[0]) names.insert(text);
      }
      ::freeifaddrs(list);
    }
  }
  return names;
}

struct HttpFront::Connection {
  int fd = -1;
  std::string in;  // read, not yet handed to a worker
  Clock::time_point deadline;
  bool idle = false;  // a kept-alive connection that has sent nothing of its next request
};

struct HttpFront::Counters {
  std::atomic<std::uint64_t> accepted{0}, open{0}, header_timeouts{0}, idle_closed{0},
      refused_host{0}, refused_request{0}, refused_sse{0}, refused_connections{0};
};

HttpFront::HttpFront(FrontOptions options)
    : options_(std::move(options)),
      hosts_(accepted_host_names(options_.host, options_.allowed_hosts)),
      wake_fd_(::eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC)),
      counters_(std::make_unique<Counters>()) {
  // Connections must fit in the descriptor limit with room to spare: raise the soft
  // limit as far as needed and allowed, and hold fewer connections if it stays low.
  rlimit files{};
  if (::getrlimit(RLIMIT_NOFILE, &files) == 0) {
    const rlim_t wanted = rlim_t(options_.max_connections) + kSpareDescriptors;
    if (files.rlim_cur < wanted) {
      files.rlim_cur = std::min(wanted, files.rlim_max);
      ::setrlimit(RLIMIT_NOFILE, &files);
      ::getrlimit(RLIMIT_NOFILE, &files);
    }
    if (files.rlim_cur < wanted) {
      options_.max_connections = int(std::max<rlim_t>(
          16, files.rlim_cur > kSpareDescriptors ? files.rlim_cur - kSpareDescriptors : 16));
    }
  }
}

HttpFront::~HttpFront() {
  stop();
  if (listen_fd_ >= 0) ::close(listen_fd_);
  if (wake_fd_ >= 0) ::close(wake_fd_);
  for (auto* c : returned_) close_connection(c);
}

int HttpFront::bind(std::string& error) {
  addrinfo hints{};
  hints.ai_family = AF_UNSPEC;
  hints.ai_socktype = SOCK_STREAM;
  hints.ai_flags = AI_PASSIVE;
  addrinfo* found = nullptr;
  const std::string service = std::to_string(options_.port);
  const char* node =
      is_wildcard(options_.host) && options_.host != "::" ? "0.0.0.0" : options_.host.c_str();
  if (const int rc = ::getaddrinfo(node, service.c_str(), &hints, &found); rc != 0) {
    error = std::string("cannot resolve ") + options_.host + ": " + ::gai_strerror(rc);
    return -1;
  }
  error = "no address";
  for (const addrinfo* a = found; a && listen_fd_ < 0; a = a->ai_next) {
    const int fd = ::socket(a->ai_family, a->ai_socktype | SOCK_NONBLOCK | SOCK_CLOEXEC, 0);
    if (fd < 0) continue;
    const int one = 1;
    ::setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    if (::bind(fd, a->ai_addr, a->ai_addrlen) == 0 && ::listen(fd, kListenBacklog) == 0) {
      listen_fd_ = fd;
    } else {
      error = std::strerror(errno);
      ::close(fd);
    }
  }
  ::freeaddrinfo(found);
  if (listen_fd_ < 0) return -1;
  // cpp-httplib's streaming loop runs while svr_sock_ is valid (stop() invalidates it).
  svr_sock_ = listen_fd_;
  sockaddr_storage bound{};
  socklen_t length = sizeof bound;
  ::getsockname(listen_fd_, reinterpret_cast<sockaddr*>(&bound), &length);
  return bound.ss_family == AF_INET6 ? ntohs(reinterpret_cast<sockaddr_in6*>(&bound)->sin6_port)
                                     : ntohs(reinterpret_cast<sockaddr_in*>(&bound)->sin_port);
}

void HttpFront::stop() {
  if (stop_requested_.exchange(true)) return;
  svr_sock_ = INVALID_SOCKET;  // ends cpp-httplib's chunked (SSE) loops
  const std::uint64_t one = 1;
  [[maybe_unused]] const auto n = ::write(wake_fd_, &one, sizeof one);
}

FrontCounters HttpFront::counters() const {
  const Counters& c = *counters_;
  return {c.accepted.load(),        c.open.load(),
          c.header_timeouts.load(), c.idle_closed.load(),
          c.refused_host.load(),    c.refused_request.load(),
          c.refused_sse.load(),     c.refused_connections.load()};
}

void HttpFront::close_connection(Connection* c) {
  ::close(c->fd);
  --counters_->open;
  delete c;
}

void HttpFront::serve(Connection* raw, bool stream) {
  std::unique_ptr<Connection> c(raw);
  BufferedStream strm(c->fd, std::move(c->in), options_.write_timeout, stream);
  bool closed = false;
  const bool close_after = stream || stop_requested_.load();
  const bool ok = process_request(strm, close_after, closed, [](httplib::Request&) {});
  if (stream) --sse_active_;
  if (ok && !closed && !close_after) {
    c->in = strm.leftover();
    c->idle = c->in.empty();
    c->deadline = Clock::now() + options_.idle_timeout;
    std::lock_guard lock(returned_mutex_);
    if (accepting_returns_) {
      returned_.push_back(c.release());
      const std::uint64_t one = 1;
      [[maybe_unused]] const auto n = ::write(wake_fd_, &one, sizeof one);
      return;
    }
  }
  close_connection(c.release());
}

bool HttpFront::run() {
  if (listen_fd_ < 0) return false;
  api_pool_ = std::make_unique<httplib::ThreadPool>(std::size_t(options_.api_threads));
  sse_pool_ = std::make_unique<httplib::ThreadPool>(std::size_t(options_.max_sse_clients));
  const int epoll_fd = ::epoll_create1(EPOLL_CLOEXEC);
  std::unordered_map<int, Connection*> waiting;
  Counters& count = *counters_;

  auto watch = [&](Connection* c) {
    epoll_event e{};
    e.events = EPOLLIN | EPOLLRDHUP;
    e.data.fd = c->fd;
    ::epoll_ctl(epoll_fd, EPOLL_CTL_ADD, c->fd, &e);
    waiting[c->fd] = c;
  };
  auto forget = [&](Connection* c) {
    ::epoll_ctl(epoll_fd, EPOLL_CTL_DEL, c->fd, nullptr);
    waiting.erase(c->fd);
  };
  // Answers from the front: small, sent once without waiting; a client that does not
  // read them loses them.
  auto refuse = [&](Connection* c, int status, const std::string& message,
                    const std::string& extra_headers = "") {
    const std::string text = response(status, message, extra_headers);
    [[maybe_unused]] const auto n =
        ::send(c->fd, text.data(), text.size(), MSG_NOSIGNAL | MSG_DONTWAIT);
    ::shutdown(c->fd, SHUT_WR);
    forget(c);
    close_connection(c);
  };

  // The header is complete (it ends at `end`): refuse it here, or hand it to a worker.
  auto dispatch = [&](Connection* c, std::size_t end) {
    const std::string_view header(c->in.data(), end);
    const auto line_end = header.find("\r\n");
    const std::string_view line = header.substr(0, line_end);
    const auto first_space = line.find(' ');
    const auto last_space = line.rfind(' ');
    if (first_space == std::string_view::npos || first_space == last_space) {
      ++count.refused_request;
      return refuse(c, 400, "malformed request line");
    }
    const std::string_view target = line.substr(first_space + 1, last_space - first_space - 1);
    const std::string_view version = line.substr(last_space + 1);
    if (version != "HTTP/1.1" && version != "HTTP/1.0") {
      ++count.refused_request;
      return refuse(c, 400, "unsupported HTTP version");
    }
    if (target.size() > kMaxTargetLength) {
      ++count.refused_request;
      return refuse(c, 414,
                    "request target longer than " + std::to_string(kMaxTargetLength) + " bytes");
    }
    if (target.empty() || target.front() != '/') {
      ++count.refused_request;
      return refuse(c, 400, "request target must be a path starting with '/'");
    }
    if (!valid_percent_encoding(target)) {
      ++count.refused_request;
      return refuse(c, 400,
                    "malformed percent-encoding in the request target (not %XX, or not UTF-8)");
    }
    int hosts = 0;
    std::string host;
    bool body = false;
    for (std::size_t at = line_end + 2; at < end;) {
      const auto next = header.find("\r\n", at);
      const std::string_view field = header.substr(at, next - at);
      at = next + 2;
      if (field.empty()) break;  // the blank line that ends the header
      if (field.size() > kMaxHeaderLineBytes) {
        ++count.refused_request;
        return refuse(c, 431,
                      "header line longer than " + std::to_string(kMaxHeaderLineBytes) + " bytes");
      }
      const auto colon = field.find(':');
      if (colon == std::string_view::npos || colon == 0) {
        ++count.refused_request;
        return refuse(c, 400, "malformed header line");
      }
      const std::string name = lowercase(field.substr(0, colon));
      std::string_view value = field.substr(colon + 1);
      while (!value.empty() && value.front() == ' ') value.remove_prefix(1);
      if (name == "host") {
        ++hosts;
        host = std::string(value);
      } else if (name == "transfer-encoding" || (name == "content-length" && value != "0")) {
        body = true;
      }
    }
    if (hosts > 1 || (hosts == 0 && version == "HTTP/1.1")) {
      ++count.refused_request;
      return refuse(c, 400, hosts ? "more than one Host header" : "missing Host header");
    }
    if (hosts == 1 && !hosts_.count(host_name(host))) {
      ++count.refused_host;
      return refuse(c, 421,
                    "Host '" + host.substr(0, 200) +
                        "' is not this dashboard's name (start it with --allowed-host NAME to "
                        "accept another)");
    }
    if (body) {
      ++count.refused_request;
      return refuse(c, 413, "the dashboard accepts no request body");
    }
    const bool stream = target.substr(0, target.find('?')) == "/api/events";
    if (stream && sse_active_.fetch_add(1) >= options_.max_sse_clients) {
      --sse_active_;
      ++count.refused_sse;
      return refuse(c, 503,
                    "too many live clients (at most " + std::to_string(options_.max_sse_clients) +
                        "); retry later",
                    "Retry-After: 5\r\n");
    }
    forget(c);
    (stream ? sse_pool_ : api_pool_)->enqueue([this, c, stream] { serve(c, stream); });
  };

  // New bytes (or none, for a connection handed back): dispatch, refuse, or wait on.
  auto examine = [&](Connection* c) {
    // The request line: method, target, version; a few bytes beyond the target's limit.
    const std::size_t line_length = std::min(c->in.find("\r\n"), c->in.size());
    if (line_length > kMaxTargetLength + 32) {
      ++count.refused_request;
      return refuse(c, 414,
                    "request target longer than " + std::to_string(kMaxTargetLength) + " bytes");
    }
    const auto end = c->in.find("\r\n\r\n");
    if (end != std::string::npos && end + 4 <= kMaxHeaderBytes) return dispatch(c, end + 4);
    if (c->in.size() > kMaxHeaderBytes) {
      ++count.refused_request;
      return refuse(c, 431,
                    "request header longer than " + std::to_string(kMaxHeaderBytes) + " bytes");
    }
  };

  auto on_readable = [&](Connection* c) {
    char buffer[4096];
    bool peer_closed = false;
    while (c->in.size() <= kMaxHeaderBytes) {
      const ssize_t n = ::recv(c->fd, buffer, sizeof buffer, 0);
      if (n > 0) {
        if (c->idle) {
          // The next request begins: its header gets the full deadline from here.
          c->idle = false;
          c->deadline = Clock::now() + options_.header_timeout;
        }
        c->in.append(buffer, std::size_t(n));
        continue;
      }
      if (n < 0 && errno == EINTR) continue;
      peer_closed = n == 0 || (errno != EAGAIN && errno != EWOULDBLOCK);
      break;
    }
    if (peer_closed && c->in.find("\r\n\r\n") == std::string::npos) {
      forget(c);
      close_connection(c);
      return;
    }
    examine(c);
  };

  epoll_event listen_event{};
  listen_event.events = EPOLLIN;
  listen_event.data.fd = listen_fd_;
  ::epoll_ctl(epoll_fd, EPOLL_CTL_ADD, listen_fd_, &listen_event);
  epoll_event wake_event{};
  wake_event.events = EPOLLIN;
  wake_event.data.fd = wake_fd_;
  ::epoll_ctl(epoll_fd, EPOLL_CTL_ADD, wake_fd_, &wake_event);
  running_ = true;

  std::vector<epoll_event> events(256);
  auto last_sweep = Clock::now();
  while (!stop_requested_.load()) {
    const int n = ::epoll_wait(epoll_fd, events.data(), int(events.size()), 100);
    for (int i = 0; i < n && !stop_requested_.load(); ++i) {
      const int fd = events[std::size_t(i)].data.fd;
      if (fd == listen_fd_) {
        for (;;) {
          const int client = ::accept4(listen_fd_, nullptr, nullptr, SOCK_NONBLOCK | SOCK_CLOEXEC);
          if (client < 0) {
            // Out of descriptors: back off instead of spinning on a readable socket.
            if (errno == EMFILE || errno == ENFILE) std::this_thread::sleep_for(kBackOff);
            break;
          }
          ++count.accepted;
          if (count.open.load() >= std::uint64_t(options_.max_connections)) {
            ++count.refused_connections;
            ::close(client);
            continue;
          }
          ++count.open;
          const int one = 1;
          ::setsockopt(client, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
          auto* c = new Connection{client, {}, Clock::now() + options_.header_timeout, false};
          watch(c);
        }
      } else if (fd == wake_fd_) {
        std::uint64_t ignored = 0;
        [[maybe_unused]] const auto r = ::read(wake_fd_, &ignored, sizeof ignored);
        std::vector<Connection*> back;
        {
          std::lock_guard lock(returned_mutex_);
          back.swap(returned_);
        }
        for (auto* c : back) {
          watch(c);
          examine(c);  // a pipelined request may be complete already
        }
      } else if (const auto it = waiting.find(fd); it != waiting.end()) {
        on_readable(it->second);
      }
    }
    const auto now = Clock::now();
    if (now - last_sweep >= std::chrono::milliseconds(100)) {
      last_sweep = now;
      std::vector<Connection*> expired;
      for (const auto& [fd, c] : waiting) {
        if (now >= c->deadline) expired.push_back(c);
      }
      for (auto* c : expired) {
        forget(c);
        if (c->in.empty()) {
          // Nothing sent (a browser's preconnect, or an idle keep-alive): no answer, which
          // the client could take for that of a request it sends just now.
          ++count.idle_closed;
          close_connection(c);
        } else {
          ++count.header_timeouts;
          refuse(c, 408,
                 "the request header did not arrive within " +
                     std::to_string(options_.header_timeout.count()) + " ms");
        }
      }
    }
  }

  // Stopping: no new connections; what waits is closed; the workers finish their
  // requests (streams end as svr_sock_ is invalid and the hub is closed).
  for (const auto& [fd, c] : waiting) close_connection(c);
  waiting.clear();
  ::close(epoll_fd);
  ::close(listen_fd_);
  listen_fd_ = -1;
  {
    std::lock_guard lock(returned_mutex_);
    accepting_returns_ = false;
  }
  api_pool_->shutdown();
  sse_pool_->shutdown();
  for (auto* c : returned_) close_connection(c);
  returned_.clear();
  running_ = false;
  return true;
}

}  // namespace qualm::dashboard
