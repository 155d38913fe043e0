// Discovery through a Fast DDS discovery server (fastdds-tools' `fast-discovery-server`,
// what `fastdds discovery` runs) on loopback, for networks without multicast: the
// uncertainty service and a peer playing a robot's policy service are both clients.
// They find nothing before the server runs, find each other once it does, scores flow,
// and a participant using multicast discovery on the same domain never sees them.
#include "services/common/dds.hpp"
#include "services/uncertainty/service.hpp"
#include "tests/topic_samples.hpp"

#include <gtest/gtest.h>

#include <arpa/inet.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <signal.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <random>
#include <sstream>
#include <thread>

namespace qualm {
namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;
using Clock = std::chrono::steady_clock;

// The discovery server binary on PATH: fast-discovery-server, else the `fastdds` CLI
// (whose `discovery` verb runs the former in a subprocess; we kill its process group).
std::vector<std::string> server_command() {
  const char* path = std::getenv("PATH");
  std::stringstream dirs(path ? path : "/usr/bin:/bin");
  std::string dir, fastdds;
  while (std::getline(dirs, dir, ':')) {
    if (dir.empty()) continue;
    if (fs::exists(fs::path(dir) / "fast-discovery-server")) {
      return {(fs::path(dir) / "fast-discovery-server").string()};
    }
    if (fastdds.empty() && fs::exists(fs::path(dir) / "fastdds")) {
      fastdds = (fs::path(dir) / "fastdds").string();
    }
  }
  if (!fastdds.empty()) return {fastdds, "discovery"};
  return {};
}

// A UDP port on loopback that nothing was bound to a moment ago.
int free_udp_port() {
  const int fd = socket(AF_INET, SOCK_DGRAM, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  addr.sin_port = 0;
  socklen_t len = sizeof(addr);
  int port = -1;
  if (fd >= 0 && bind(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) == 0 &&
      getsockname(fd, reinterpret_cast<sockaddr*>(&addr), &len) == 0) {
    port = ntohs(addr.sin_port);
  }
  if (fd >= 0) close(fd);
  return port;
}

// The discovery server as a child process in its own process group; the destructor
// stops the group (SIGINT, then SIGKILL after 5 s) and reaps it.
class ServerProcess {
 public:
  ServerProcess(std::vector<std::string> args, const std::string& log) {
    std::vector<char*> argv;
    for (auto& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    pid_ = fork();
    if (pid_ == 0) {  // async-signal-safe calls only until exec: DDS threads exist
      setpgid(0, 0);
      const int fd = ::open(log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
      if (fd >= 0) {
        dup2(fd, 1);
        dup2(fd, 2);
      }
      execv(argv[0], argv.data());
      _exit(127);
    }
    if (pid_ > 0) setpgid(pid_, pid_);  // both sides, so the group exists before kill()
  }
  ~ServerProcess() {
    if (pid_ <= 0) return;
    kill(-pid_, SIGINT);
    const auto deadline = Clock::now() + 5s;
    while (waitpid(pid_, nullptr, WNOHANG) != pid_) {
      if (Clock::now() > deadline) {
        kill(-pid_, SIGKILL);
        waitpid(pid_, nullptr, 0);
        break;
      }
      std::this_thread::sleep_for(10ms);
    }
  }
  ServerProcess(const ServerProcess&) = delete;
  ServerProcess& operator=(const ServerProcess&) = delete;
  bool started() const { return pid_ > 0; }
  bool running() const { return pid_ > 0 && waitpid(pid_, nullptr, WNOHANG) == 0; }

 private:
  pid_t pid_ = -1;
};

dds::ParticipantOptions options(int domain, const std::string& name,
                                const std::string& discovery_server) {
  dds::ParticipantOptions o;
  o.domain_id = domain;
  o.name = name;
  o.discovery_server = discovery_server;
  return o;
}

bool wait_until(const std::function<bool()>& done, std::chrono::milliseconds timeout) {
  const auto deadline = Clock::now() + timeout;
  while (!done()) {
    if (Clock::now() > deadline) return false;
    std::this_thread::sleep_for(10ms);
  }
  return true;
}

TEST(DiscoveryServer, ClientsFindEachOtherOnlyThroughTheServerAndScoresFlow) {
  constexpr int kDomain = 83;
  const auto command = server_command();
  if (command.empty()) {
    GTEST_SKIP() << "no fast-discovery-server or fastdds on PATH: install Debian's "
                    "fastdds-tools (scripts/deps does) to run this test";
  }
  const int port = free_udp_port();
  ASSERT_GT(port, 0);
  const std::string server = "127.0.0.1:" + std::to_string(port);
  // The service takes the server from the environment, the peer from its options: both
  // routes a deployment uses. (Each ctest test is its own process.)
  ASSERT_EQ(setenv("QUALM_DISCOVERY_SERVER", server.c_str(), 1), 0);

  uncertainty::ServiceConfig config;
  config.tracker.perturbation_threshold = 1e9;  // scores only
  dds::Participant service_participant(options(kDomain, "uncertainty-client", ""));
  uncertainty::UncertaintyService service(service_participant, config);
  std::thread service_thread([&] { service.run(); });
  struct Join {
    uncertainty::UncertaintyService& s;
    std::thread& t;
    ~Join() {
      s.stop();
      t.join();
    }
  } join{service, service_thread};

  dds::Participant peer(options(kDomain, "robot-client", server));
  auto events = peer.make_writer<topics::EpisodeEvent>();
  auto outputs = peer.make_writer<topics::PolicyOutput>();
  auto scores = peer.make_reader<topics::Uncertainty>();
  // Multicast discovery, same domain: must never match the clients.
  ASSERT_EQ(unsetenv("QUALM_DISCOVERY_SERVER"), 0);
  dds::Participant multicast(options(kDomain, "multicast-bystander", ""));
  auto bystander = multicast.make_reader<topics::Uncertainty>();

  // No server yet: clients do not discover each other (no multicast fallback).
  std::this_thread::sleep_for(1500ms);
  EXPECT_EQ(outputs.matched_readers(), 0);
  EXPECT_EQ(scores.matched_writers(), 0);

  const fs::path log =
      fs::temp_directory_path() / ("qualm-discovery-server-" + std::to_string(::getpid()) + ".log");
  auto args = command;
  args.insert(args.end(), {"-i", "0", "-l", "127.0.0.1", "-p", std::to_string(port)});
  ServerProcess discovery_server(args, log.string());
  ASSERT_TRUE(discovery_server.started()) << "cannot fork the discovery server";

  ASSERT_TRUE(wait_until(
      [&] {
        return events.matched_readers() >= 1 && outputs.matched_readers() >= 1 &&
               scores.matched_writers() >= 1;
      },
      20s))
      << "clients did not discover each other through " << server
      << (discovery_server.running() ? "" : " (the server exited; see " + log.string() + ")");

  constexpr int kQueries = 10;
  std::mt19937_64 rng(5);
  ASSERT_TRUE(
      events.write(test::episode_event("robot-1", "robot-1-ep", topics::EPISODE_START, 300)));
  std::vector<topics::Uncertainty> received;
  for (int q = 0; q < kQueries; ++q) {
    ASSERT_TRUE(outputs.write(test::policy_output("robot-1", "robot-1-ep", std::uint32_t(4 * q), 4,
                                                  {0.f, 0.1f, -1.f}, rng, "l1")));
    // Lock-step, as a robot is: the next query after this one's score.
    ASSERT_TRUE(wait_until(
        [&] {
          for (auto& u : scores.take()) received.push_back(std::move(u));
          return int(received.size()) > q;
        },
        10s))
        << "no score for query " << q;
  }
  ASSERT_EQ(int(received.size()), kQueries);
  for (int q = 0; q < kQueries; ++q) {
    EXPECT_EQ(received[q].query(), std::uint32_t(q));
    EXPECT_TRUE(received[q].perturbation().valid());
    EXPECT_GT(received[q].perturbation().chunk(), 0.0);
  }
  EXPECT_EQ(bystander.matched_writers(), 0) << "a multicast participant saw the clients";
  EXPECT_TRUE(bystander.take().empty());
}

TEST(DiscoveryServer, ResolvesFlagThenEnvironmentAndRejectsABadList) {
  ASSERT_EQ(unsetenv("QUALM_DISCOVERY_SERVER"), 0);
  EXPECT_EQ(dds::resolve_discovery_server(), "");
  EXPECT_EQ(dds::resolve_discovery_server("10.0.0.1:11811"), "10.0.0.1:11811");
  ASSERT_EQ(setenv("QUALM_DISCOVERY_SERVER", "10.0.0.2:11811,10.0.0.3:11811", 1), 0);
  EXPECT_EQ(dds::resolve_discovery_server(), "10.0.0.2:11811,10.0.0.3:11811");
  EXPECT_EQ(dds::resolve_discovery_server("10.0.0.1:11811"), "10.0.0.1:11811");
  ASSERT_EQ(unsetenv("QUALM_DISCOVERY_SERVER"), 0);
  try {
    dds::Participant bad(options(84, "bad", "127.0.0.1:99999"));
    FAIL() << "a port beyond 65535 was accepted";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("127.0.0.1:99999"), std::string::npos) << e.what();
  }
}

}  // namespace
}  // namespace qualm
