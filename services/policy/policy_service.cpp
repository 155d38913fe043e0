#include "services/policy/policy_service.hpp"

#include "model/build_info.hpp"
#include "model/layers.hpp"
#include "services/common/robot_config.hpp"
#include "services/common/validate.hpp"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <chrono>
#include <fstream>
#include <stdexcept>

namespace qualm::policy {

namespace {

namespace fdds = eprosima::fastdds::dds;
constexpr auto kOk = eprosima::fastrtps::types::ReturnCode_t::RETCODE_OK;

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
  if (config_.max_batch < 1) throw std::invalid_argument("max_batch must be at least 1");
  for (auto* condition :
       {&events_.raw()->get_statuscondition(), &observations_.raw()->get_statuscondition()}) {
    if (condition->set_enabled_statuses(fdds::StatusMask::data_available()) != kOk ||
        wait_set_.attach_condition(*condition) != kOk)
      throw std::runtime_error("policy: cannot wait on a reader");
  }
  if (wait_set_.attach_condition(stop_condition_) != kOk)
    throw std::runtime_error("policy: cannot attach the stop condition to the WaitSet");
}

PolicyService::~PolicyService() {
  wait_set_.detach_condition(events_.raw()->get_statuscondition());
  wait_set_.detach_condition(observations_.raw()->get_statuscondition());
  wait_set_.detach_condition(stop_condition_);
}

void PolicyService::stop() {
  stopped_ = true;
  if (stop_condition_.set_trigger_value(true) != kOk)
    spdlog::warn("policy: could not trigger the stop condition");
}

void PolicyService::guarded(const char* what, const std::function<void()>& f) {
  try {
    f();
  } catch (const std::exception& e) {
    ++handler_errors_;
    if (logged_errors_.size() < 256 && logged_errors_.insert({what, e.what()}).second)
      spdlog::error("policy: handling {} threw: {} (skipped; logged once per kind and message)",
                    what, e.what());
  }
}

void PolicyService::run() {
  publish_status();  // at once: robots wait for it before their first episode
  using clock = std::chrono::steady_clock;
  auto next_status = clock::now() + config_.status_period;
  fdds::ConditionSeq active;
  while (!stopped_) {
    // Until data, stop, the next status, or the moment the oldest queued observation has
    // waited batch_wait (nanoseconds: the dispatcher's millisecond steps would spin).
    auto until = std::min(next_status, clock::now() + std::chrono::seconds(1));
    if (!pending_.empty()) until = std::min(until, pending_.front().since + config_.batch_wait);
    const auto ns = std::max<std::int64_t>(
        0, std::chrono::duration_cast<std::chrono::nanoseconds>(until - clock::now()).count());
    const auto rc =
        wait_set_.wait(active, eprosima::fastrtps::Duration_t(std::int32_t(ns / 1000000000),
                                                              std::uint32_t(ns % 1000000000)));
    if (rc != kOk && rc != eprosima::fastrtps::types::ReturnCode_t::RETCODE_TIMEOUT)
      throw std::runtime_error("policy: WaitSet::wait failed");
    if (stopped_) break;
    for (auto& e : events_.take()) guarded("an EpisodeEvent", [&] { on_event(e); });
    for (auto& o : observations_.take()) guarded("an Observation", [&] { on_observation(o); });
    guarded("a batch", [&] { answer_due(); });
    if (clock::now() >= next_status) {
      guarded("the status", [&] {
        publish_status();
        std::string drops;
        for (const auto& [reason, n] : drops_) drops += " " + reason + "=" + std::to_string(n);
        spdlog::info("policy: answered={} robots={}{}", answered_, robots_.size(),
                     drops.empty() ? "" : " dropped:" + drops);
      });
      next_status = clock::now() + config_.status_period;
    }
  }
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
  // Its queued observation is answered with the state it was queued for.
  if (robot.pending) flush();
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
  if (it->second.pending) {
    const auto queued = std::find_if(pending_.begin(), pending_.end(), [&](const Pending& p) {
      return p.observation.robot_id() == o.robot_id();
    });
    if (queued != pending_.end() && queued->observation.episode_id() == o.episode_id() &&
        o.step() <= queued->observation.step())
      return;  // sent again while queued
    flush();   // one observation per robot in a batch, in order
  }
  if (std::int64_t(o.step()) <= it->second.last_answered_step) return;  // sent again
  const int size = weights_.config.image_size;
  const topics::Image* cams[2] = {nullptr, nullptr};
  std::size_t index[2] = {0, 0};
  for (std::size_t i = 0; i < o.images().size(); ++i) {
    const auto& image = o.images()[i];
    if (image.camera() == "agentview") cams[0] = &image, index[0] = i;
    if (image.camera() == "wrist") cams[1] = &image, index[1] = i;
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

  pending_.push_back({o, {index[0], index[1]}, std::chrono::steady_clock::now()});
  it->second.pending = true;
}

bool PolicyService::expecting_more() const {
  // A served robot in a running episode that was answered lately and has not sent its
  // next observation yet: a lock-step peer a few milliseconds behind. One silent for a
  // second has stopped or is between episodes.
  const auto now = std::chrono::steady_clock::now();
  for (const auto& [id, robot] : robots_) {
    if (!robot.pending && robot.state && !robot.episode_id.empty() &&
        robot.last_answered_step >= 0 && now - robot.last_answered < std::chrono::seconds(1))
      return true;
  }
  return false;
}

void PolicyService::answer_due() {
  if (pending_.empty()) return;
  if (int(pending_.size()) >= config_.max_batch || !expecting_more() ||
      std::chrono::steady_clock::now() - pending_.front().since >= config_.batch_wait)
    flush();
}

void PolicyService::flush() {
  std::vector<Pending> batch;
  batch.swap(pending_);
  for (const auto& p : batch) robots_.at(p.observation.robot_id()).pending = false;
  std::vector<bool> done(batch.size(), false);
  std::vector<model::InferenceState*> states;
  std::vector<model::Observation> inputs;
  std::vector<std::size_t> members;
  const int size = weights_.config.image_size;
  for (std::size_t first = 0; first < batch.size(); ++first) {
    if (done[first]) continue;
    // The queued observations whose queries can share one pass with this one's.
    states.clear(), inputs.clear(), members.clear();
    const model::QueryConfig& q = robots_.at(batch[first].observation.robot_id()).state->config();
    for (std::size_t i = first; i < batch.size(); ++i) {
      Robot& robot = robots_.at(batch[i].observation.robot_id());
      if (done[i] || !model::batchable(q, robot.state->config())) continue;
      done[i] = true;
      const topics::Observation& o = batch[i].observation;
      model::Observation input;
      input.agentview = o.images()[batch[i].cams[0]].data().data();
      input.wrist = o.images()[batch[i].cams[1]].data().data();
      input.image_size = size;
      std::copy(o.proprio().begin(), o.proprio().end(), input.proprio.begin());
      input.instruction = o.instruction();
      states.push_back(&*robot.state);
      inputs.push_back(std::move(input));
      members.push_back(i);
    }
    results_.resize(std::max(results_.size(), members.size()));
    const auto t0 = std::chrono::steady_clock::now();
    model::query_batch(weights_, workspace_, states,
                       std::span<const model::Observation>(inputs.data(), inputs.size()),
                       std::span<model::QueryResult>(results_.data(), members.size()));
    // In a batch each robot waited for the whole pass: that is its inference time.
    const double ms =
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    for (std::size_t m = 0; m < members.size(); ++m) publish(batch[members[m]], results_[m], ms);
  }
}

void PolicyService::publish(const Pending& p, const model::QueryResult& result, double ms) {
  const topics::Observation& o = p.observation;
  Robot& robot = robots_.at(o.robot_id());
  const auto& q = robot.state->config();
  topics::PolicyOutput out;
  out.robot_id(o.robot_id());
  out.version(topics::TOPIC_VERSION);
  out.episode_id(o.episode_id());
  out.step(o.step());
  out.stamp_ns(dds::now_ns());
  out.model_id(config_.model_id);
  out.head(model::head_name(q.head));
  out.horizon(std::uint16_t(result.H));
  out.action_dim(std::uint16_t(result.d));
  out.samples(std::uint16_t(result.K));
  out.sigma(q.sigma);
  out.nominal(result.nominal);
  out.perturbed(result.perturbed);
  out.sampled(result.sampled);
  out.inference_ms(ms);
  out.build_isa(build_isa_);
  out.cpu_model(cpu_model_);
  out.model_threads(std::uint16_t(model::threads()));
  if (!outputs_.write(out)) spdlog::warn("policy: DDS refused a PolicyOutput for {}", o.robot_id());
  robot.last_answered_step = o.step();
  robot.last_answered = std::chrono::steady_clock::now();
  ++answered_;
}

}  // namespace qualm::policy
