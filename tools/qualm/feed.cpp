// `qualm feed`: publishes episodes of PolicyOutputs on DDS (synthetic, or from a JSON
// lines recording) and prints the Uncertainty and FailureAlerts that the running
// uncertainty service sends back, one line per query. A smoke test of a deployment,
// like `ros2 topic pub` plus `ros2 topic echo` for Qualm's topics.
#include "services/common/dds.hpp"
#include "tools/qualm/verbs.hpp"

#include <spdlog/spdlog.h>
#include <nlohmann/json.hpp>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <limits>
#include <map>
#include <random>
#include <thread>
#include <variant>

namespace qualm::tools {
namespace {

using namespace std::chrono_literals;
using Message = std::variant<topics::EpisodeEvent, topics::PolicyOutput>;

struct FeedOptions {
  std::optional<int> domain;
  std::string qos_file;
  std::string security_dir;      // empty: $QUALM_SECURITY, else no security
  std::string discovery_server;  // empty: $QUALM_DISCOVERY_SERVER, else multicast
  std::string input;             // JSON lines; empty: synthetic
  int robots = 2;
  int episodes = 2;                    // per robot (synthetic)
  int queries = 40;                    // per episode (synthetic)
  int samples = 5;                     // K (synthetic)
  float sigma = 0.25f;                 // (synthetic)
  std::string model_id = "synthetic";  // (synthetic) the model the outputs claim to be
  std::uint64_t seed = 7;
  double rate_hz = 50.0;  // queries per second per robot
  double reply_timeout_s = 5.0;
  bool quiet = false;
};

topics::EpisodeEvent episode_event(const std::string& robot, const std::string& episode,
                                   topics::EpisodePhase phase, std::uint32_t length,
                                   topics::Outcome outcome, const std::string& model_id) {
  topics::EpisodeEvent e;
  e.robot_id(robot);
  e.version(topics::TOPIC_VERSION);
  e.episode_id(episode);
  e.phase(phase);
  e.stamp_ns(dds::now_ns());
  e.suite("synthetic");
  e.max_steps(4 * 60);
  e.model_id(model_id);
  e.step(phase == topics::EPISODE_START ? 0 : length);
  e.length(length);
  e.outcome(outcome);
  return e;
}

// A synthetic episode: perturbed chunks whose spread stays small on a healthy episode
// and, on a drifting one, grows after a random onset while the sampled chunks stay
// calm (the paper's Fig. 2 pattern). Not a policy: this exercises the pipeline.
std::vector<Message> synthetic(const FeedOptions& o) {
  std::mt19937_64 rng(o.seed);
  std::normal_distribution<float> noise(0.f, 1.f);
  std::vector<Message> messages;
  constexpr int H = 8, D = 7;
  for (int e = 0; e < o.episodes; ++e) {
    for (int r = 0; r < o.robots; ++r) {
      const std::string robot = "robot-" + std::to_string(r + 1);
      const std::string episode = robot + "-synthetic-" + std::to_string(e + 1);
      const bool drifting = (r + e) % 2 == 1;
      const int onset = o.queries / 3 + int(rng() % std::uint64_t(std::max(1, o.queries / 3)));
      messages.push_back(episode_event(robot, episode, topics::EPISODE_START, 0,
                                       topics::OUTCOME_NONE, o.model_id));
      for (int q = 0; q < o.queries; ++q) {
        topics::PolicyOutput p;
        p.robot_id(robot);
        p.version(topics::TOPIC_VERSION);
        p.episode_id(episode);
        p.step(std::uint32_t(4 * q));
        p.model_id(o.model_id);
        p.head("flow");
        p.horizon(H);
        p.action_dim(D);
        p.samples(std::uint16_t(o.samples));
        p.sigma(o.sigma);
        const float base = 0.02f;
        const float spread = drifting && q >= onset ? base * (1.f + 0.4f * float(q - onset)) : base;
        p.nominal().resize(H * D);
        for (auto& x : p.nominal()) x = 0.3f * noise(rng);
        p.perturbed().resize(std::size_t(o.samples) * H * D);
        p.sampled().resize(std::size_t(o.samples) * H * D);
        for (std::size_t i = 0; i < p.perturbed().size(); ++i) {
          p.perturbed()[i] = p.nominal()[i % (H * D)] + spread * noise(rng);
          p.sampled()[i] = p.nominal()[i % (H * D)] + base * noise(rng);
        }
        messages.push_back(std::move(p));
      }
      messages.push_back(
          episode_event(robot, episode, topics::EPISODE_END, std::uint32_t(4 * o.queries),
                        drifting ? topics::OUTCOME_FAILURE : topics::OUTCOME_SUCCESS, o.model_id));
    }
  }
  return messages;
}

std::vector<float> floats(const nlohmann::json& j, const char* key) {
  return j.contains(key) ? j.at(key).get<std::vector<float>>() : std::vector<float>{};
}

// JSON lines: {"type":"episode_event"|"policy_output", ...fields as in idl/qualm.idl}.
std::vector<Message> read_recording(const std::string& path) {
  std::ifstream in(path);
  if (!in) throw UsageError("cannot open " + path);
  std::vector<Message> messages;
  std::string line;
  for (int n = 1; std::getline(in, line); ++n) {
    if (line.empty()) continue;
    try {
      const auto j = nlohmann::json::parse(line);
      const std::string type = j.at("type");
      if (type == "episode_event") {
        const bool start = j.at("phase") == "start";
        auto e = episode_event(j.at("robot_id"), j.at("episode_id"),
                               start ? topics::EPISODE_START : topics::EPISODE_END,
                               j.value("length", 0u), topics::OUTCOME_NONE,
                               j.value("model_id", std::string()));
        e.max_steps(j.value("max_steps", 300u));
        e.suite(j.value("suite", std::string()));
        const std::string outcome = j.value("outcome", std::string("none"));
        e.outcome(outcome == "success"   ? topics::OUTCOME_SUCCESS
                  : outcome == "failure" ? topics::OUTCOME_FAILURE
                  : outcome == "aborted" ? topics::OUTCOME_ABORTED
                                         : topics::OUTCOME_NONE);
        messages.push_back(e);
      } else if (type == "policy_output") {
        topics::PolicyOutput p;
        p.robot_id(j.at("robot_id"));
        p.version(topics::TOPIC_VERSION);
        p.episode_id(j.at("episode_id"));
        p.step(j.at("step"));
        p.model_id(j.value("model_id", std::string()));
        p.head(j.value("head", std::string("flow")));
        p.horizon(j.at("horizon"));
        p.action_dim(j.at("action_dim"));
        p.samples(j.at("K"));
        p.sigma(j.value("sigma", 0.f));
        p.nominal(floats(j, "nominal"));
        p.perturbed(floats(j, "perturbed"));
        p.sampled(floats(j, "sampled"));
        messages.push_back(std::move(p));
      } else {
        throw std::runtime_error("unknown type '" + type + "'");
      }
    } catch (const std::exception& e) {
      throw UsageError(path + ":" + std::to_string(n) + ": " + e.what());
    }
  }
  return messages;
}

void run_feed(const FeedOptions& o) {
  const auto messages = o.input.empty() ? synthetic(o) : read_recording(o.input);
  dds::ParticipantOptions options;
  options.domain_id = dds::resolve_domain_id(o.domain);
  options.qos_file = o.qos_file;
  options.discovery_server = o.discovery_server;
  options.name = "qualm-feed";
  options.security_dir = dds::resolve_security_dir(o.security_dir);
  options.identity = "feed";
  dds::Participant participant(options);
  auto events = participant.make_writer<topics::EpisodeEvent>();
  auto outputs = participant.make_writer<topics::PolicyOutput>();
  auto scores = participant.make_reader<topics::Uncertainty>();
  auto alerts = participant.make_reader<topics::FailureAlert>();
  auto statuses = participant.make_reader<topics::ServiceStatus>();

  std::fprintf(stderr, "qualm feed: waiting for an uncertainty service on domain %d ...\n",
               options.domain_id);
  const auto deadline = std::chrono::steady_clock::now() + 10s;
  while ((outputs.matched_readers() < 1 || scores.matched_writers() < 1) &&
         std::chrono::steady_clock::now() < deadline) {
    std::this_thread::sleep_for(20ms);
  }
  if (outputs.matched_readers() < 1) {
    throw std::runtime_error("no uncertainty service answered on domain " +
                             std::to_string(options.domain_id) +
                             " within 10 s (is qualm-uncertainty running?)");
  }
  std::this_thread::sleep_for(200ms);  // let the service's readers match the event writer too

  std::size_t sent = 0, answered = 0, alerted = 0;
  // What is needed to say why no alert came: the thresholds the service applied, the
  // highest score it saw, and its own word on its state.
  std::size_t uncalibrated = 0;
  double max_score = 0, min_threshold = std::numeric_limits<double>::infinity();
  std::map<std::string, topics::ServiceStatus> last_status;
  // Scores and alerts are kept (transient-local) for late joiners, so this reader also
  // gets an earlier feed's, under the same episode ids: count only those stamped since
  // this feed began (the service's clock; on another host, as far as the clocks agree).
  const std::uint64_t since_ns = dds::now_ns();
  auto print_replies = [&] {
    for (auto& st : statuses.take()) last_status[st.service_id()] = st;
    for (const auto& u : scores.take()) {
      if (u.stamp_ns() < since_ns) continue;
      ++answered;
      const double threshold = u.perturbation().threshold();
      if (!std::isfinite(threshold)) ++uncalibrated;
      min_threshold = std::min(min_threshold, threshold);
      max_score = std::max(max_score, u.perturbation().running_max());
      if (o.quiet) continue;
      std::printf("%-9s %-26s step %4u  U_pert %.5f (max %.5f)  U_samp %.5f%s\n",
                  u.robot_id().c_str(), u.episode_id().c_str(), u.step(), u.perturbation().window(),
                  u.perturbation().running_max(), u.sampling().window(),
                  u.perturbation().alert() ? "  [alerted]" : "");
    }
    for (const auto& a : alerts.take()) {
      if (a.stamp_ns() < since_ns) continue;
      ++alerted;
      std::printf(">>> ALERT %s %s step %u: %s U=%.5f > delta=%.5f\n", a.robot_id().c_str(),
                  a.episode_id().c_str(), a.step(), a.method().c_str(), a.score(), a.threshold());
    }
    std::fflush(stdout);
  };
  const auto period = std::chrono::duration<double>(1.0 / o.rate_hz);
  for (const auto& m : messages) {
    if (const auto* e = std::get_if<topics::EpisodeEvent>(&m)) {
      if (!events.write(*e)) spdlog::warn("feed: episode event refused by DDS");
      if (e->phase() == topics::EPISODE_END) {
        std::printf("--- %s %s ended: %s\n", e->robot_id().c_str(), e->episode_id().c_str(),
                    dds::outcome_name(e->outcome()));
      }
      std::this_thread::sleep_for(20ms);
    } else {
      if (!outputs.write(std::get<topics::PolicyOutput>(m)))
        spdlog::warn("feed: output refused by DDS");
      ++sent;
      std::this_thread::sleep_for(period);
    }
    print_replies();
  }
  const auto wait_end =
      std::chrono::steady_clock::now() + std::chrono::duration<double>(o.reply_timeout_s);
  while (answered < sent && std::chrono::steady_clock::now() < wait_end) {
    std::this_thread::sleep_for(10ms);
    print_replies();
  }
  std::fprintf(stderr, "qualm feed: %zu policy outputs sent, %zu scored, %zu alerts\n", sent,
               answered, alerted);
  if (alerted == 0 && answered > 0) {
    if (uncalibrated > 0) {
      std::fprintf(stderr,
                   "qualm feed: no alerts because %zu of %zu scores had no threshold (model '%s', "
                   "K=%d, sigma=%g): the service has no calibrated threshold for these settings\n",
                   uncalibrated, answered, o.input.empty() ? o.model_id.c_str() : "as recorded",
                   o.samples, double(o.sigma));
    } else {
      std::fprintf(stderr,
                   "qualm feed: no alerts because no score crossed its threshold (highest "
                   "U_pert %.5g, lowest threshold %.5g)\n",
                   max_score, min_threshold);
    }
  }
  for (const auto& [id, st] : last_status) {
    if (!st.state().empty() && st.state() != "ok") {
      std::fprintf(stderr, "qualm feed: %s reports state %s: %s\n", id.c_str(), st.state().c_str(),
                   st.detail().c_str());
    }
  }
  if (answered < sent) throw std::runtime_error("the service scored fewer outputs than were sent");
}

void add_feed(CLI::App& verb) {
  auto o = std::make_shared<FeedOptions>();
  verb.add_option(
          "recording", o->input,
          "JSON lines of episode_event / policy_output records (default: synthetic episodes)")
      ->check(CLI::ExistingFile);
  verb.add_option("--domain", o->domain, "DDS domain id (default: $QUALM_DOMAIN, else 0)");
  verb.add_option("--discovery-server", o->discovery_server,
                  "Fast DDS discovery server(s) host:port[,...] to use instead of multicast "
                  "(default: $QUALM_DISCOVERY_SERVER)");
  verb.add_option("--qos-file", o->qos_file,
                  "QoS profile XML (default: " + dds::resolve_qos_file() + ")");
  verb.add_option("--security", o->security_dir,
                  "DDS Security: the directory scripts/make-certs made (default: $QUALM_SECURITY; "
                  "unset: no security)");
  verb.add_option("--robots", o->robots, "synthetic robots")
      ->capture_default_str()
      ->check(CLI::Range(1, 64));
  verb.add_option("--episodes", o->episodes, "synthetic episodes per robot")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  verb.add_option("--queries", o->queries, "policy queries per synthetic episode")
      ->capture_default_str()
      ->check(CLI::Range(1, 10000));
  verb.add_option("--K", o->samples, "samples per method in synthetic outputs")
      ->capture_default_str()
      ->check(CLI::Range(1, 64));
  verb.add_option("--sigma", o->sigma, "sigma the synthetic outputs claim")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  verb.add_option("--model-id", o->model_id,
                  "model id the synthetic outputs claim (the deployed model's id, e.g. flow-kp3, "
                  "to be scored against its calibration)")
      ->capture_default_str();
  verb.add_option("--seed", o->seed, "seed of the synthetic episodes")->capture_default_str();
  verb.add_option("--rate", o->rate_hz, "policy outputs per second")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  verb.add_option("--reply-timeout", o->reply_timeout_s, "seconds to wait for the last scores")
      ->capture_default_str();
  verb.add_flag("--quiet", o->quiet, "print alerts and the summary only");
  verb.callback([o] { run_feed(*o); });
}

VerbRegistrar registrar{"feed",
                        "Publish policy outputs (synthetic or recorded) and print the uncertainty "
                        "service's scores and alerts",
                        add_feed};

}  // namespace
}  // namespace qualm::tools
