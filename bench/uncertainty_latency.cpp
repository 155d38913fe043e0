// PolicyOutput -> Uncertainty latency through the real qualm-uncertainty process, next to
// a bare Fast DDS peer that answers like the service, measured in one run, interleaved.
//
//   bench_uncertainty_latency [--samples N] [--blocks B] [--domain D] [--service PATH]
//                             [--security] [--json PATH]
//
// The driver (this process) sends one PolicyOutput (K = 5, H = 8, d = 7, ~2.4 KB) at a time
// and waits for the reply, from one of two child processes:
//  - the peer: a bare Fast DDS process that reads PolicyOutput as the service does (its
//    reader profile qualm.stream.recorder, dispatched by the same dds::Dispatcher loop) and
//    answers with an Uncertainty of the same shape as the service's (four MethodScores,
//    the request's ids and step) on the state QoS the service writes it with. Only its
//    topic names differ. So the difference is what the service does: validation, tracking
//    and scoring the four detectors;
//  - qualm-uncertainty: its Uncertainty message for that step.
// The two are measured in alternating blocks (peer, service, peer, service, ...; B blocks
// of N / B round trips each, after a warm-up of each), so a change in the machine's load
// hits both. Printed: pooled p50/p99/mean of each, the service's overhead, and the ratio
// service p50 / peer p50 per block pair (median and range over the pairs).
// With --security the service path is measured again, after the plain run, on domain
// D + 1 under DDS Security (certificates made for the run by scripts/make-certs: the
// driver is the `feed` identity, the service `uncertainty`), and the secure path's p50/p99
// are given as ratios to the plain one's.
#include "install/paths.hpp"
#include "services/common/dds.hpp"
#include "services/common/dispatcher.hpp"

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <limits>
#include <optional>
#include <random>
#include <thread>

namespace {
using namespace std::chrono_literals;
using qualm::topics::PolicyOutput;
constexpr const char* kEchoRequest = "qualm/bench/echo_request";
constexpr const char* kEchoReply = "qualm/bench/echo_reply";

PolicyOutput payload(std::uint32_t step, std::mt19937_64& rng) {
  constexpr int K = 5, H = 8, D = 7;
  std::normal_distribution<float> noise(0.f, 0.1f);
  PolicyOutput o;
  o.robot_id("bench-robot");
  o.version(qualm::topics::TOPIC_VERSION);
  o.episode_id("bench-episode");
  o.step(step);
  o.model_id("bench");
  o.head("flow");
  o.horizon(H);
  o.action_dim(D);
  o.samples(K);
  o.sigma(0.25f);
  o.nominal().resize(H * D);
  o.perturbed().resize(K * H * D);
  o.sampled().resize(K * H * D);
  for (auto* v : {&o.nominal(), &o.perturbed(), &o.sampled()}) {
    for (auto& x : *v) x = noise(rng);
  }
  return o;
}

// The bare peer: reads each request as the service reads PolicyOutput and answers with an
// Uncertainty of the service's shape on the service's QoS (state), from a Dispatcher loop.
qualm::topics::MethodScore score(double u) {
  qualm::topics::MethodScore m;
  m.valid(true);
  m.chunk(u);
  m.window(u);
  m.running_max(u);
  m.threshold(std::numeric_limits<double>::infinity());
  m.alert(false);
  return m;
}

int run_echo(int domain) {
  qualm::dds::ParticipantOptions options;
  options.domain_id = domain;
  options.name = "bench-echo";
  qualm::dds::Participant participant(options);
  auto reply = participant.make_writer<qualm::topics::Uncertainty>(kEchoReply);
  auto request = participant.make_reader<PolicyOutput>(kEchoRequest, "qualm.stream.recorder");
  qualm::dds::Dispatcher dispatcher;
  std::uint32_t query = 0;
  dispatcher.on<PolicyOutput>(request, [&](PolicyOutput& o) {
    qualm::topics::Uncertainty u;
    u.robot_id(o.robot_id());
    u.version(qualm::topics::TOPIC_VERSION);
    u.episode_id(o.episode_id());
    u.step(o.step());
    u.stamp_ns(qualm::dds::now_ns());
    u.query(query++);
    const double x = o.perturbed().empty() ? 0.0 : double(o.perturbed()[0]);
    u.perturbation(score(x));
    u.sampling(score(x));
    u.consistency(score(x));
    u.fused(score(x));
    u.dropped(0);
    reply.write(u);
  });
  dispatcher.run();  // until the driver kills it
  return 0;
}

struct Stats {
  double p50, p99, mean;
};

Stats summarise(std::vector<double> us) {
  std::sort(us.begin(), us.end());
  auto at = [&](double q) {
    return us[std::min(us.size() - 1, std::size_t(q * double(us.size())))];
  };
  double sum = 0;
  for (double v : us) sum += v;
  return {at(0.50), at(0.99), sum / double(us.size())};
}

template <typename Reply, typename Match>
std::vector<double> ping_pong(qualm::dds::Writer<PolicyOutput>& out, qualm::dds::Reader<Reply>& in,
                              int samples, int warmup, std::uint32_t first_step, Match match) {
  std::mt19937_64 rng(1);
  std::vector<double> latencies_us;
  for (int i = 0; i < warmup + samples; ++i) {
    const std::uint32_t step = first_step + std::uint32_t(i) * 4;
    PolicyOutput o = payload(step, rng);
    const auto t0 = std::chrono::steady_clock::now();
    o.stamp_ns(qualm::dds::now_ns());
    out.write(o);
    bool got = false;
    while (!got) {
      if (!in.raw()->wait_for_unread_message(eprosima::fastrtps::Duration_t(5, 0))) {
        throw std::runtime_error("no reply within 5 s at sample " + std::to_string(i));
      }
      for (auto& r : in.take()) got = got || match(r, step);
    }
    const double us =
        std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now() - t0).count();
    if (i >= warmup) latencies_us.push_back(us);
  }
  return latencies_us;
}

std::string default_service_path(const char* argv0) {
  auto here = std::filesystem::absolute(argv0).parent_path();
  return (here.parent_path() / "services" / "uncertainty" / "qualm-uncertainty").string();
}

std::string self_path() { return std::filesystem::canonical("/proc/self/exe").string(); }

// One run: the echo child (plain only) and a qualm-uncertainty child on `domain`, this
// process driving both; prints the table; the service path's figures into `service_stats`.
int measure(const std::string& self, const std::string& service, int domain,
            const std::string& security_dir, int samples, int blocks, int warmup,
            Stats* service_stats, nlohmann::json* json) {
  const bool secure = !security_dir.empty();
  auto spawn = [](std::vector<std::string> args) {
    const pid_t pid = fork();
    if (pid == 0) {
      std::vector<char*> cargs;
      for (auto& a : args) cargs.push_back(a.data());
      cargs.push_back(nullptr);
      execv(cargs[0], cargs.data());
      std::perror("execv");
      _exit(127);
    }
    return pid;
  };
  const pid_t echo_pid =
      secure ? -1 : spawn({self, "--role", "echo", "--domain", std::to_string(domain)});
  std::vector<std::string> service_args = {service, "--domain", std::to_string(domain),
                                           "--log-level", "warn"};
  if (secure) service_args.insert(service_args.end(), {"--security", security_dir});
  const pid_t service_pid = spawn(service_args);
  int rc = 0;
  try {
    qualm::dds::ParticipantOptions options;
    options.domain_id = domain;
    options.name = "bench-driver";
    options.security_dir = security_dir;
    options.identity = "feed";  // publishes episode events and policy outputs
    qualm::dds::Participant participant(options);
    // The echo's topics are not in the permissions: plain runs only.
    std::optional<qualm::dds::Writer<PolicyOutput>> echo_out;
    std::optional<qualm::dds::Reader<qualm::topics::Uncertainty>> echo_in;
    if (!secure) {
      echo_out = participant.make_writer<PolicyOutput>(kEchoRequest);
      echo_in = participant.make_reader<qualm::topics::Uncertainty>(kEchoReply);
    }
    auto events = participant.make_writer<qualm::topics::EpisodeEvent>();
    auto outputs = participant.make_writer<PolicyOutput>();
    auto scores = participant.make_reader<qualm::topics::Uncertainty>();
    const auto deadline = std::chrono::steady_clock::now() + 20s;
    while (((echo_out && echo_out->matched_readers() < 1) ||
            (echo_in && echo_in->matched_writers() < 1) || outputs.matched_readers() < 1 ||
            scores.matched_writers() < 1 || events.matched_readers() < 1) &&
           std::chrono::steady_clock::now() < deadline) {
      std::this_thread::sleep_for(20ms);
    }
    if (scores.matched_writers() < 1)
      throw std::runtime_error("qualm-uncertainty not found at " + service);

    qualm::topics::EpisodeEvent start;
    start.robot_id("bench-robot");
    start.version(qualm::topics::TOPIC_VERSION);
    start.episode_id("bench-episode");
    start.phase(qualm::topics::EPISODE_START);
    start.max_steps(100000);  // the validators' bound (dds::validate)
    events.write(start);
    std::this_thread::sleep_for(200ms);

    auto same_step = [](const qualm::topics::Uncertainty& r, std::uint32_t s) {
      return r.step() == s;
    };
    // Steps keep rising across blocks: the service's tracker refuses a step that does not.
    std::uint32_t echo_step = 0, service_step = 0;
    std::vector<double> echo_us, service_us, ratios;
    const int per_block = std::max(1, samples / std::max(1, blocks));
    auto block = [&](bool echo_path, int n, int skip) {
      auto& out = echo_path ? *echo_out : outputs;
      auto& in = echo_path ? *echo_in : scores;
      std::uint32_t& step = echo_path ? echo_step : service_step;
      auto v = ping_pong(out, in, n, skip, step, same_step);
      step += std::uint32_t(n + skip) * 4;
      return v;
    };
    if (!secure) block(true, 0, warmup);
    block(false, 0, warmup);
    for (int b = 0; b < blocks; ++b) {
      std::vector<double> e;
      if (!secure) {
        e = block(true, per_block, 0);
        echo_us.insert(echo_us.end(), e.begin(), e.end());
      }
      const auto v = block(false, per_block, 0);
      service_us.insert(service_us.end(), v.begin(), v.end());
      if (!secure) ratios.push_back(summarise(v).p50 / summarise(e).p50);
    }
    const auto svc = summarise(service_us);
    if (service_stats) *service_stats = svc;
    if (!secure) {
      const auto echo = summarise(echo_us);
      std::sort(ratios.begin(), ratios.end());
      const double ratio = ratios[ratios.size() / 2];
      std::printf(
          "PolicyOutput K=5 H=8 d=7 -> Uncertainty, %d blocks x %d round trips each, "
          "alternating, two processes over Fast DDS\n",
          blocks, per_block);
      std::printf("%-28s %10s %10s %10s\n", "answered by", "p50 us", "p99 us", "mean us");
      std::printf("%-28s %10.1f %10.1f %10.1f\n", "bare Fast DDS peer", echo.p50, echo.p99,
                  echo.mean);
      std::printf("%-28s %10.1f %10.1f %10.1f\n", "qualm-uncertainty", svc.p50, svc.p99, svc.mean);
      std::printf(
          "overhead beyond the peer: p50 %+.1f us (goal <= 2000), p99 %+.1f us (goal <= 10000); "
          "ratio p50 per block pair: median %.2fx (%.2f-%.2f)\n",
          svc.p50 - echo.p50, svc.p99 - echo.p99, ratio, ratios.front(), ratios.back());
      if (json) {
        (*json)["peer"] = {{"p50_us", echo.p50}, {"p99_us", echo.p99}, {"mean_us", echo.mean}};
        (*json)["service"] = {{"p50_us", svc.p50}, {"p99_us", svc.p99}, {"mean_us", svc.mean}};
        (*json)["ratio_p50_median"] = ratio;
        (*json)["ratio_p50_min"] = ratios.front();
        (*json)["ratio_p50_max"] = ratios.back();
        (*json)["blocks"] = blocks;
        (*json)["per_block"] = per_block;
      }
    }
  } catch (const std::exception& e) {
    std::fprintf(stderr, "bench_uncertainty_latency: %s\n", e.what());
    rc = 1;
  }
  if (echo_pid > 0) kill(echo_pid, SIGTERM);
  kill(service_pid, SIGTERM);
  if (echo_pid > 0) waitpid(echo_pid, nullptr, 0);
  waitpid(service_pid, nullptr, 0);
  return rc;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{
      "PolicyOutput -> Uncertainty latency over Fast DDS, against a bare peer answering "
      "like the service, in alternating blocks"};
  int samples = 2000, warmup = 200, domain = 80, blocks = 20;
  std::string role = "driver", service, json_path;
  app.add_option("--samples", samples, "measured round trips per peer")->capture_default_str();
  app.add_option("--blocks", blocks, "alternating blocks (peer, service, ...) the samples form")
      ->capture_default_str()
      ->check(CLI::Range(1, 100000));
  app.add_option("--json", json_path, "also write the figures as JSON to this file");
  app.add_option("--warmup", warmup, "round trips before measuring")->capture_default_str();
  app.add_option("--domain", domain, "DDS domain id for the run")->capture_default_str();
  app.add_option("--service", service, "path of qualm-uncertainty (default: from the build tree)");
  app.add_option("--role", role, "driver | echo (internal: the echo child)")->capture_default_str();
  bool security = false;
  app.add_flag("--security", security,
               "also measure the service path under DDS Security (domain + 1), as ratios");
  CLI11_PARSE(app, argc, argv);
  spdlog::set_level(spdlog::level::warn);
  if (role == "echo") return run_echo(domain);
  if (service.empty()) service = default_service_path(argv[0]);

  nlohmann::json json;
  auto write_json = [&] {
    if (json_path.empty()) return 0;
    std::ofstream f(json_path);
    f << json.dump(2) << "\n";
    if (f) return 0;
    std::fprintf(stderr, "bench_uncertainty_latency: cannot write %s\n", json_path.c_str());
    return 1;
  };
  if (!security) {
    const int rc =
        measure(self_path(), service, domain, "", samples, blocks, warmup, nullptr, &json);
    return rc != 0 ? rc : write_json();
  }

  const auto dir = std::filesystem::temp_directory_path() /
                   ("qualm-bench-security-" + std::to_string(::getpid()));
  const std::string command = "bash '" + qualm::install::make_certs_script() + "' '" +
                              dir.string() + "' --robots bench-robot > /dev/null";
  if (std::system(command.c_str()) != 0) {
    std::fprintf(stderr, "bench_uncertainty_latency: %s failed\n", command.c_str());
    return 1;
  }
  Stats plain{}, secure{};
  int rc = measure(self_path(), service, domain, "", samples, blocks, warmup, &plain, &json);
  if (rc == 0)
    rc = measure(self_path(), service, domain + 1, dir.string(), samples, blocks, warmup, &secure,
                 nullptr);
  std::filesystem::remove_all(dir);
  if (rc != 0) return rc;
  std::printf("\nDDS Security (AES-GCM-GMAC: discovery, submessages and data encrypted):\n");
  std::printf("%-28s %10s %10s %10s\n", "qualm-uncertainty", "p50 us", "p99 us", "mean us");
  std::printf("%-28s %10.1f %10.1f %10.1f\n", "plain", plain.p50, plain.p99, plain.mean);
  std::printf("%-28s %10.1f %10.1f %10.1f\n", "secure", secure.p50, secure.p99, secure.mean);
  std::printf("secure / plain: p50 %.2fx, p99 %.2fx (+%.1f us, +%.1f us)\n", secure.p50 / plain.p50,
              secure.p99 / plain.p99, secure.p50 - plain.p50, secure.p99 - plain.p99);
  json["secure"] = {{"p50_us", secure.p50}, {"p99_us", secure.p99}, {"mean_us", secure.mean}};
  return write_json();
}
