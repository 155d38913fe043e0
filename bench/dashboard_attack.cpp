// bench_dashboard_attack: the dashboard's API latency while hostile and slow clients hold
// connections. Starts qualm-dashboard (the installed binary's build, --no-dds) on a free
// loopback port over a generated 300-episode database, then runs, from one epoll thread:
//   - slowloris connections that send one header line every 2 s and never finish;
//     when the server closes one, it reconnects at once, so the pressure stays;
//   - SSE clients (GET /api/events), more than the server's limit; a refused one
//     retries after 1 s, as a browser's EventSource does;
//   - closed-loop API clients: each sends GET /api/episodes on a keep-alive connection,
//     waits for the whole answer, thinks, and sends the next one; their first requests
//     are spread over one think time.
// Reports the API clients' latency (from sending, or from connecting when the server had
// closed the connection, to the last byte), requests lost (no answer within 10 s, or the
// connection dropped before the answer), non-200 answers, what the SSE and slowloris
// clients saw, and the server's RSS over the run. Loopback only; bounded by --seconds.
//
//   build/bench/bench_dashboard_attack [--seconds 20] [--slowloris 200] [--sse 100]
//                                      [--clients 300] [--think-ms 1000]
#include "services/dashboard/fixture.hpp"

#include <CLI/CLI.hpp>

#include <arpa/inet.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <sys/epoll.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>
#include <csignal>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <random>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

namespace {

using Clock = std::chrono::steady_clock;
using namespace std::chrono_literals;

constexpr auto kAnswerTimeout = 10s;  // an API request or SSE greeting not answered: lost

enum class Kind { kSlowloris, kSse, kApi };
enum class State { kConnecting, kWaiting, kThinking, kDribbling, kStreaming, kClosed };

struct Conn {
  Kind kind = Kind::kApi;
  State state = State::kClosed;
  int fd = -1;
  std::string in;
  Clock::time_point started;  // of the request in flight (or of the connect before it)
  Clock::time_point next;     // when to act next (send, dribble, reconnect)
  int lines = 0;
};

struct Counts {
  std::vector<double> api_ms;
  long api_ok = 0, api_non200 = 0, api_lost = 0, api_reconnects = 0;
  long sse_streaming = 0, sse_refused = 0, sse_no_answer = 0, sse_dropped = 0;
  long slow_closed_by_server = 0, slow_connects = 0, connect_failures = 0;
};

long rss_kb(pid_t pid) {
  std::ifstream in("/proc/" + std::to_string(pid) + "/status");
  for (std::string line; std::getline(in, line);) {
    if (line.rfind("VmRSS:", 0) == 0) return std::stol(line.substr(6));
  }
  return -1;
}

// CPU seconds (user + system) a process has used so far.
double cpu_seconds(pid_t pid) {
  std::ifstream in("/proc/" + std::to_string(pid) + "/stat");
  std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  std::istringstream fields(text.substr(text.rfind(')') + 2));
  std::string field;
  double ticks = 0;
  for (int i = 3; i <= 15 && fields >> field; ++i) {
    if (i >= 14) ticks += std::stod(field);  // utime, stime
  }
  return ticks / double(::sysconf(_SC_CLK_TCK));
}

int free_port() {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  ::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a);
  socklen_t len = sizeof a;
  ::getsockname(fd, reinterpret_cast<sockaddr*>(&a), &len);
  ::close(fd);
  return ntohs(a.sin_port);
}

class Load {
 public:
  Load(int port, std::chrono::milliseconds think) : port_(port), think_(think) {
    epoll_ = ::epoll_create1(EPOLL_CLOEXEC);
    host_ = "Host: 127.0.0.1:" + std::to_string(port) + "\r\n";
  }
  ~Load() {
    for (auto& c : conns_) close(c);
    ::close(epoll_);
  }

  // `n` clients of a kind, starting spread over `spread` (seeded), as independent
  // clients would; started together, closed-loop clients stay in lock-step bursts.
  void add(Kind kind, int n, std::chrono::milliseconds spread = {}) {
    std::uniform_int_distribution<long> offset_ms(0, std::max<long>(0, spread.count()));
    for (int i = 0; i < n; ++i) {
      Conn c;
      c.kind = kind;
      c.next = Clock::now() + std::chrono::milliseconds(offset_ms(rng_));
      conns_.push_back(c);
    }
  }

  // Runs every connection's state machine until `end`; API figures count from `measure`.
  void run(Clock::time_point end, Clock::time_point measure) {
    measure_ = measure;
    std::vector<epoll_event> events(1024);
    while (Clock::now() < end && !(draining_ && in_flight() == 0)) {
      const int n = ::epoll_wait(epoll_, events.data(), int(events.size()), 5);
      for (int i = 0; i < n; ++i) on_event(conns_[events[i].data.u32], events[i].events);
      const auto now = Clock::now();
      for (auto& c : conns_) on_timer(c, now);
    }
  }

  /// API clients send no new request; run() returns once those in flight are answered.
  void drain() { draining_ = true; }

  // API requests sent after `measure` and not answered yet.
  long in_flight() const {
    long n = 0;
    for (const auto& c : conns_) {
      const bool waiting = c.state == State::kWaiting || c.state == State::kConnecting;
      n += c.kind == Kind::kApi && waiting && c.started >= measure_;
    }
    return n;
  }

  Counts counts;

 private:
  void connect(Conn& c) {
    c.fd = ::socket(AF_INET, SOCK_STREAM | SOCK_NONBLOCK | SOCK_CLOEXEC, 0);
    const int one = 1;
    ::setsockopt(c.fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_port = htons(std::uint16_t(port_));
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (c.kind != Kind::kApi || c.state == State::kClosed) c.started = Clock::now();
    c.in.clear();
    c.lines = 0;
    if (::connect(c.fd, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0 && errno != EINPROGRESS) {
      ++counts.connect_failures;
      ::close(c.fd);
      c.fd = -1;
      c.state = State::kClosed;
      c.next = Clock::now() + 100ms;
      return;
    }
    c.state = State::kConnecting;
    epoll_event e{};
    e.events = EPOLLOUT | EPOLLIN | EPOLLRDHUP;
    e.data.u32 = std::uint32_t(&c - conns_.data());
    ::epoll_ctl(epoll_, EPOLL_CTL_ADD, c.fd, &e);
    if (c.kind == Kind::kSlowloris) ++counts.slow_connects;
  }

  void close(Conn& c) {
    if (c.fd >= 0) ::close(c.fd);  // also leaves the epoll set
    c.fd = -1;
    c.state = State::kClosed;
  }

  bool send(Conn& c, const std::string& text) {
    return ::send(c.fd, text.data(), text.size(), MSG_NOSIGNAL) == ssize_t(text.size());
  }

  void send_first(Conn& c) {
    std::string request;
    switch (c.kind) {
      case Kind::kApi:
        request = "GET /api/episodes?limit=50 HTTP/1.1\r\n" + host_ + "\r\n";
        c.state = State::kWaiting;
        break;
      case Kind::kSse:
        request = "GET /api/events HTTP/1.1\r\n" + host_ + "Accept: text/event-stream\r\n\r\n";
        c.state = State::kWaiting;
        break;
      case Kind::kSlowloris:
        request = "GET /api/episodes HTTP/1.1\r\n" + host_;
        c.state = State::kDribbling;
        c.next = Clock::now() + 2s;
        break;
    }
    if (!send(c, request)) lost(c);
  }

  // The request in flight will not be answered: count it (API, SSE) and start over.
  void lost(Conn& c) {
    const bool answered = !c.in.empty();
    close(c);
    if (c.kind == Kind::kApi) {
      if (c.started >= measure_) ++counts.api_lost;
      c.next = Clock::now();
      c.started = Clock::now();
      c.state = State::kClosed;
    } else if (c.kind == Kind::kSse) {
      ++(answered ? counts.sse_dropped : counts.sse_no_answer);
      c.next = Clock::now() + 1s;
    } else {
      ++counts.slow_closed_by_server;
      c.next = Clock::now();
    }
  }

  void on_event(Conn& c, std::uint32_t ev) {
    if (c.fd < 0) return;
    if (c.state == State::kConnecting) {
      int error = 0;
      socklen_t len = sizeof error;
      ::getsockopt(c.fd, SOL_SOCKET, SO_ERROR, &error, &len);
      if (error != 0) {
        ++counts.connect_failures;
        lost(c);
        return;
      }
      epoll_event e{};
      e.events = EPOLLIN | EPOLLRDHUP;
      e.data.u32 = std::uint32_t(&c - conns_.data());
      ::epoll_ctl(epoll_, EPOLL_CTL_MOD, c.fd, &e);
      send_first(c);
      if (c.fd < 0) return;
    }
    if (!(ev & (EPOLLIN | EPOLLRDHUP | EPOLLHUP | EPOLLERR))) return;
    char buffer[16384];
    for (;;) {
      const ssize_t n = ::recv(c.fd, buffer, sizeof buffer, 0);
      if (n > 0) {
        if (c.kind != Kind::kSlowloris && c.in.size() < (1 << 20)) c.in.append(buffer, n);
        if (c.kind == Kind::kSlowloris) c.in = "x";
        continue;
      }
      if (n < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) break;
      // Closed: an API answer complete before the close still counts.
      on_data(c);
      if (c.fd >= 0) lost(c);
      return;
    }
    on_data(c);
  }

  void on_data(Conn& c) {
    if (c.state != State::kWaiting) return;
    const auto header_end = c.in.find("\r\n\r\n");
    if (header_end == std::string::npos) return;
    const int status = c.in.size() > 12 ? std::atoi(c.in.c_str() + 9) : 0;
    if (c.kind == Kind::kSse) {
      if (status == 200) {
        ++counts.sse_streaming;
        c.state = State::kStreaming;
        c.in.clear();
      } else {
        ++counts.sse_refused;
        close(c);
        c.next = Clock::now() + 1s;
      }
      return;
    }
    std::string head = c.in.substr(0, header_end);
    std::transform(head.begin(), head.end(), head.begin(), ::tolower);
    std::size_t length = 0;
    if (const auto at = head.find("\r\ncontent-length:"); at != std::string::npos) {
      length = std::size_t(std::atol(head.c_str() + at + 17));
    }
    if (c.in.size() < header_end + 4 + length) return;
    const auto now = Clock::now();
    if (c.started >= measure_) {
      counts.api_ms.push_back(std::chrono::duration<double, std::milli>(now - c.started).count());
      ++(status == 200 ? counts.api_ok : counts.api_non200);
    }
    c.in.erase(0, header_end + 4 + length);
    if (head.find("\r\nconnection: close") != std::string::npos) {
      close(c);
      ++counts.api_reconnects;
    } else {
      c.state = State::kThinking;
    }
    c.next = now + think_;
  }

  void on_timer(Conn& c, Clock::time_point now) {
    switch (c.state) {
      case State::kClosed:
        if (now >= c.next && !(draining_ && c.kind == Kind::kApi)) {
          if (c.kind == Kind::kApi) c.started = now;
          connect(c);
        }
        break;
      case State::kThinking:
        if (now >= c.next && !draining_) {
          c.started = now;
          send_first(c);
        }
        break;
      case State::kDribbling:
        if (now >= c.next) {
          c.next = now + 2s;
          if (!send(c, "X-Slow-" + std::to_string(++c.lines) + ": 1\r\n")) lost(c);
        }
        break;
      case State::kConnecting:
      case State::kWaiting:
        if (c.kind != Kind::kSlowloris && now - c.started > kAnswerTimeout) lost(c);
        break;
      case State::kStreaming:
        break;
    }
  }

  int port_;
  std::chrono::milliseconds think_;
  int epoll_;
  std::string host_;
  std::vector<Conn> conns_;
  Clock::time_point measure_;
  std::mt19937_64 rng_{1};
  bool draining_ = false;
};

double percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[std::min(v.size() - 1, std::size_t(q * double(v.size())))];
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"bench_dashboard_attack: dashboard API p95 under slowloris, SSE and client load"};
  std::string db =
      (std::filesystem::path(argv[0]).parent_path() / "bench-dashboard-attack.db").string();
  std::string server_binary = QUALM_DASHBOARD_BINARY;
  int seconds = 20, slowloris = 200, sse = 100, clients = 300, think_ms = 1000;
  app.add_option("--db", db, "database (generated if missing)")->capture_default_str();
  app.add_option("--server", server_binary, "qualm-dashboard binary")->capture_default_str();
  app.add_option("--seconds", seconds, "measured duration")
      ->capture_default_str()
      ->check(CLI::Range(1, 300));
  app.add_option("--slowloris", slowloris, "slowloris connections")
      ->capture_default_str()
      ->check(CLI::Range(0, 2000));
  app.add_option("--sse", sse, "SSE clients")->capture_default_str()->check(CLI::Range(0, 2000));
  app.add_option("--clients", clients, "closed-loop API clients")
      ->capture_default_str()
      ->check(CLI::Range(1, 2000));
  app.add_option("--think-ms", think_ms, "an API client's pause between answer and next request")
      ->capture_default_str()
      ->check(CLI::Range(0, 60000));
  CLI11_PARSE(app, argc, argv);

  rlimit files{};
  ::getrlimit(RLIMIT_NOFILE, &files);
  files.rlim_cur = files.rlim_max;
  ::setrlimit(RLIMIT_NOFILE, &files);

  if (!std::filesystem::exists(db)) {
    qualm::dashboard::FixtureOptions o;
    o.robots = 8;
    o.episodes = 300;
    o.running = 1;
    o.frame_every = 0;
    if (auto s = qualm::dashboard::write_fixture(db, o); !s.ok()) {
      std::fprintf(stderr, "bench_dashboard_attack: %s\n", s.message().c_str());
      return 1;
    }
  }

  const int port = free_port();
  const pid_t server = ::fork();
  if (server == 0) {
    const int null = ::open("/dev/null", O_WRONLY);
    ::dup2(null, 1);
    ::dup2(null, 2);
    const std::string port_text = std::to_string(port);
    execl(server_binary.c_str(), server_binary.c_str(), "--db", db.c_str(), "--host", "127.0.0.1",
          "--port", port_text.c_str(), "--no-dds", static_cast<char*>(nullptr));
    _exit(127);
  }
  // Ready when one request is answered.
  {
    bool ready = false;
    for (int i = 0; i < 100 && !ready; ++i) {
      std::this_thread::sleep_for(50ms);
      Load once(port, 100000ms);
      once.add(Kind::kApi, 1);
      const auto t = Clock::now();
      once.run(t + 300ms, t);
      ready = once.counts.api_ok > 0;
    }
    if (!ready) {
      std::fprintf(stderr, "bench_dashboard_attack: %s did not answer on port %d\n",
                   server_binary.c_str(), port);
      ::kill(server, SIGKILL);
      return 1;
    }
  }

  Load load(port, std::chrono::milliseconds(think_ms));
  load.add(Kind::kSlowloris, slowloris);
  load.add(Kind::kSse, sse);
  // The attackers first, so they hold what they can before the API clients arrive.
  const auto t0 = Clock::now();
  load.run(t0 + 3s, t0 + 3s);
  const long rss_start = rss_kb(server);
  load.add(Kind::kApi, clients, std::chrono::milliseconds(think_ms));
  long rss_max = rss_start;
  const double server_cpu_start = cpu_seconds(server), load_cpu_start = cpu_seconds(::getpid());
  const auto measure = Clock::now();
  const auto end = measure + std::chrono::seconds(seconds);
  long rss_warm = -1;  // after 5 s of load: the readers, caches and stacks are in use
  for (auto t = measure; t < end; t += 1s) {
    load.run(std::min(end, t + 1s), measure);
    rss_max = std::max(rss_max, rss_kb(server));
    if (t + 1s >= measure + 5s && rss_warm < 0) rss_warm = rss_kb(server);
  }
  // The requests in flight at the end get their answer (or their timeout) too.
  load.drain();
  load.run(Clock::now() + kAnswerTimeout + 1s, measure);
  const long rss_end = rss_kb(server);
  const double server_cpu = cpu_seconds(server) - server_cpu_start;
  const double load_cpu = cpu_seconds(::getpid()) - load_cpu_start;
  ::kill(server, SIGTERM);
  int status = 0;
  ::waitpid(server, &status, 0);

  const Counts& c = load.counts;
  std::printf(
      "bench_dashboard_attack: %d s, %d slowloris, %d SSE, %d API clients (think %d ms), %u "
      "CPUs\n",
      seconds, slowloris, sse, clients, think_ms, std::thread::hardware_concurrency());
  std::printf(
      "API /api/episodes: %ld answered 200, %ld other status, %ld lost, %ld unanswered after the "
      "run; "
      "p50 %.1f ms, p95 "
      "%.1f ms, p99 %.1f ms, max %.1f ms; %ld reconnects after Connection: close\n",
      c.api_ok, c.api_non200, c.api_lost, load.in_flight(), percentile(c.api_ms, 0.5),
      percentile(c.api_ms, 0.95), percentile(c.api_ms, 0.99), percentile(c.api_ms, 1.0),
      c.api_reconnects);
  std::printf("SSE: %ld streams opened, %ld refused, %ld got no answer in 10 s, %ld dropped\n",
              c.sse_streaming, c.sse_refused, c.sse_no_answer, c.sse_dropped);
  std::printf("slowloris: %ld connections, %ld closed by the server; %ld connects failed\n",
              c.slow_connects, c.slow_closed_by_server, c.connect_failures);
  std::printf(
      "server RSS: %.1f MB after the attackers connected, %.1f MB after 5 s of load, %.1f MB "
      "max, %.1f MB at end\n",
      double(rss_start) / 1024, double(rss_warm) / 1024, double(rss_max) / 1024,
      double(rss_end) / 1024);
  std::printf("CPU: the server used %.0f%% of one core, this load generator %.0f%%\n",
              100 * server_cpu / seconds, 100 * load_cpu / seconds);
  const bool goal = percentile(c.api_ms, 0.95) <= 50 && c.api_lost == 0 && c.api_non200 == 0 &&
                    load.in_flight() == 0;
  std::printf("goal (p95 <= 50 ms, no request lost or refused): %s\n", goal ? "met" : "NOT met");
  return 0;
}
