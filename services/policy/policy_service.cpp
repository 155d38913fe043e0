#include "services/policy/policy_service.hpp"

#include "model/build_info.hpp"
#include "model/layers.hpp"
#include "services/common/robot_config.hpp"
#include "services/common/validate.hpp"

#include <spdlog/spdlog.h>

#include <chrono>
#include <fstream>
#include <stdexcept>

namespace qualm::policy {

namespace {

void apply(const dds::RobotSettings& s, RobotPolicyConfig& c) {
  if (s.head) c.query.head = model::parse_head(*s.head);
  if (s.samples) c.query.K = *s.samples;
  if (s.sigma) c.query.sigma = *s.sigma;
  if (s.site_begin) c.query.site_begin = *s.site_begin;
  if (s.site_end) c.query.site_end = *s.site_end;
  if (s.sampling) c.query.sampling = *s.sampling;
  if (s.start_noise) c.query.start_noise_scale = *s.start_noise;
}

}  // namespace

void load_robot_config(const std::string& path, PolicyConfig& config) {
  const dds::RobotConfigFile file = dds::read_robot_config(path);
  apply(file.defaults, config.defaults);
  for (const auto& [robot, settings] : file.robots) {
    RobotPolicyConfig c = config.defaults;
    apply(settings, c);
    config.per_robot[robot] = c;
  }
}

PolicyService::PolicyService(dds::Participant& participant, const model::Weights& weights,
                             PolicyConfig config)
    : weights_(weights),
      config_(std::move(config)),
      build_isa_(model::build_isa()),
      cpu_model_(model::cpu_model()),
      // Only the served robots' samples reach this process (a content filter the robots'
      // writers apply), so its cost does not grow with the rest of the fleet's images.
      events_(participant.make_robot_reader<topics::EpisodeEvent>(config_.robots)),
      observations_(participant.make_robot_reader<topics::Observation>(config_.robots)),
      outputs_(participant.make_writer<topics::PolicyOutput>()),
      status_(participant.make_writer<topics::ServiceStatus>()) {
  if (config_.service_id.empty()) {
    config_.service_id = "policy";
    for (const auto& r : config_.robots)
      config_.service_id += (r == *config_.robots.begin() ? "/" : ",") + r;
  }
  // Fail at start-up, not at the first episode, if a robot's settings cannot work.
  model::InferenceState(weights_, config_.defaults.query, 0);
  for (const auto& [robot, c] : config_.per_robot) model::InferenceState(weights_, c.query, 0);
  dispatcher_.on<topics::EpisodeEvent>(events_, [this](auto& e) { on_event(e); });
  dispatcher_.on<topics::Observation>(observations_, [this](auto& o) { on_observation(o); });
  dispatcher_.every(config_.status_period, [this] {
    publish_status();
    std::string drops;
    for (const auto& [reason, n] : drops_) drops += " " + reason + "=" + std::to_string(n);
    spdlog::info("policy: answered={} robots={}{}", answered_, robots_.size(),
                 drops.empty() ? "" : " dropped:" + drops);
  });
}

void PolicyService::run() {
  publish_status();  // at once: robots wait for it before their first episode
  dispatcher_.run();
}

void PolicyService::publish_status() {
  topics::ServiceStatus s;
  s.service_id(config_.service_id);
  s.version(topics::TOPIC_VERSION);
  s.stamp_ns(dds::now_ns());
  s.received(received_);
  s.published(answered_);
  for (const auto& [reason, n] : drops_) {
    topics::DropCount d;
    d.reason(reason);
    d.count(n);
    s.dropped().push_back(d);
  }
  s.state("ok");
  s.robots().assign(config_.robots.begin(), config_.robots.end());
  if (!status_.write(s)) spdlog::warn("policy: DDS refused a ServiceStatus");
}

const RobotPolicyConfig& PolicyService::config_for(const std::string& robot) const {
  auto it = config_.per_robot.find(robot);
  return it == config_.per_robot.end() ? config_.defaults : it->second;
}

void PolicyService::drop(const std::string& robot, const std::string& reason,
                         const std::string& detail) {
  ++drops_[reason];
  if (logged_.insert({robot, reason}).second) {
    spdlog::warn(
        "policy: dropping observation from robot '{}': {} ({}) (logged once per robot and reason)",
        robot, reason, detail);
  }
}

void PolicyService::on_event(const topics::EpisodeEvent& e) {
  if (!config_.robots.empty() && !config_.robots.count(e.robot_id())) return;
  // The same checks as every other reader (services/common/validate.hpp): a start the
  // others refuse must not begin an episode here either.
  if (auto invalid = dds::validate(e)) {
    return drop(e.robot_id(), dds::drop_reason_name(invalid->reason),
                "episode event: " + invalid->detail);
  }
  Robot& robot = robots_[e.robot_id()];
  if (e.phase() == topics::EPISODE_START) {
    robot.episode_id = e.episode_id();
    robot.last_answered_step = -1;
    // This episode's perturbation noise, from its seed: the same seed replays the same
    // "nearby models".
    if (robot.state) {
      robot.state->reset(e.seed());
    } else {
      robot.state.emplace(weights_, config_for(e.robot_id()).query, e.seed());
    }
    if (auto held = held_.find(e.robot_id()); held != held_.end()) {
      topics::Observation o = std::move(held->second);
      held_.erase(held);
      if (o.episode_id() == e.episode_id()) {
        answer(o);
      } else {
        drop(o.robot_id(), "unknown_episode", "no start event for " + o.episode_id());
      }
    }
  } else if (robot.episode_id == e.episode_id()) {
    robot.episode_id.clear();
  }
}

void PolicyService::on_observation(const topics::Observation& o) {
  if (!config_.robots.empty() && !config_.robots.count(o.robot_id())) return;
  ++received_;
  // Take pending episode events first, so a start sent just before this observation counts.
  for (auto& e : events_.take()) on_event(e);
  if (auto invalid = dds::validate(o)) {
    return drop(o.robot_id(), dds::drop_reason_name(invalid->reason), invalid->detail);
  }
  auto it = robots_.find(o.robot_id());
  if (it == robots_.end() || !it->second.state || it->second.episode_id != o.episode_id()) {
    // Its start may still be on the way (see held_).
    if (auto held = held_.find(o.robot_id()); held != held_.end()) {
      drop(o.robot_id(), "unknown_episode", "no start event for " + held->second.episode_id());
      held->second = o;
    } else if (held_.size() < kMaxHeld) {
      held_.emplace(o.robot_id(), o);
    } else {
      drop(o.robot_id(), "unknown_episode", "no start event for " + o.episode_id());
    }
    return;
  }
  answer(o);
}

void PolicyService::answer(const topics::Observation& o) {
  auto it = robots_.find(o.robot_id());
  if (std::int64_t(o.step()) <= it->second.last_answered_step) return;  // sent again
  const int size = weights_.config.image_size;
  const topics::Image* cams[2] = {nullptr, nullptr};
  for (const auto& image : o.images()) {
    if (image.camera() == "agentview") cams[0] = &image;
    if (image.camera() == "wrist") cams[1] = &image;
  }
  for (const auto* image : cams) {
    if (!image) return drop(o.robot_id(), "missing_camera", "needs agentview and wrist");
    if (image->encoding() != "rgb8" || image->width() != size || image->height() != size ||
        image->data().size() != std::size_t(size) * size * 3) {
      return drop(o.robot_id(), "bad_image",
                  "needs rgb8 " + std::to_string(size) + "x" + std::to_string(size) + ", got " +
                      image->encoding() + " " + std::to_string(image->width()) + "x" +
                      std::to_string(image->height()));
    }
  }
  if (o.proprio().size() != 8) return drop(o.robot_id(), "bad_proprio", "needs 8 values");

  model::Observation input;
  input.agentview = cams[0]->data().data();
  input.wrist = cams[1]->data().data();
  input.image_size = size;
  std::copy(o.proprio().begin(), o.proprio().end(), input.proprio.begin());
  input.instruction = o.instruction();
  const auto t0 = std::chrono::steady_clock::now();
  model::query(weights_, *it->second.state, input, result_);
  const double ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();

  const auto& q = it->second.state->config();
  topics::PolicyOutput out;
  out.robot_id(o.robot_id());
  out.version(topics::TOPIC_VERSION);
  out.episode_id(o.episode_id());
  out.step(o.step());
  out.stamp_ns(dds::now_ns());
  out.model_id(config_.model_id);
  out.head(model::head_name(q.head));
  out.horizon(std::uint16_t(result_.H));
  out.action_dim(std::uint16_t(result_.d));
  out.samples(std::uint16_t(result_.K));
  out.sigma(q.sigma);
  out.nominal(result_.nominal);
  out.perturbed(result_.perturbed);
  out.sampled(result_.sampled);
  out.inference_ms(ms);
  out.build_isa(build_isa_);
  out.cpu_model(cpu_model_);
  out.model_threads(std::uint16_t(model::threads()));
  if (!outputs_.write(out)) spdlog::warn("policy: DDS refused a PolicyOutput for {}", o.robot_id());
  it->second.last_answered_step = o.step();
  ++answered_;
}

}  // namespace qualm::policy
