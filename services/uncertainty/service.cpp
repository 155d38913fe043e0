#include "services/uncertainty/service.hpp"

#include <spdlog/spdlog.h>

namespace qualm::uncertainty {

UncertaintyService::UncertaintyService(dds::Participant& participant, ServiceConfig config)
    : config_(std::move(config)),
      tracker_(config_.tracker),
      // Every output is a step of an episode score, so outputs are read like the storage
      // service records them (keep-last 256 per robot): at keep-last 8 a dispatcher thread
      // descheduled for ~50 ms on a loaded machine lost scores of a fast fleet.
      // Only the served robots' samples (a content filter applied by the writers).
      outputs_(participant.make_robot_reader<topics::PolicyOutput>(config_.robots,
                                                                   "qualm.stream.recorder")),
      events_(participant.make_robot_reader<topics::EpisodeEvent>(config_.robots)),
      uncertainty_(participant.make_writer<topics::Uncertainty>()),
      alerts_(participant.make_writer<topics::FailureAlert>()),
      status_(participant.make_writer<topics::ServiceStatus>()) {
  auto mine = [this](const std::string& robot) {
    return config_.robots.empty() || config_.robots.count(robot) > 0;
  };
  auto on_event = [this, mine](const topics::EpisodeEvent& e) {
    if (!mine(e.robot_id())) return;
    for (const auto& out : tracker_.on_episode_event(e)) publish(out);
  };
  dispatcher_.on<topics::EpisodeEvent>(events_, on_event);
  dispatcher_.on<topics::PolicyOutput>(outputs_, [this, mine, on_event](topics::PolicyOutput& o) {
    // Events first: a start published just before this output may sit unread in the
    // other reader.
    for (auto& e : events_.take()) on_event(e);
    if (mine(o.robot_id())) publish(tracker_.on_policy_output(o));
  });
  dispatcher_.every(config_.status_period, [this] { publish_status(); });
  // Outputs held for a start event that never came are dropped (and counted) here.
  dispatcher_.every(std::chrono::milliseconds(100), [this] { tracker_.expire_held(); });
}

void UncertaintyService::publish(const TrackerOutput& out) {
  if (out.uncertainty && !uncertainty_.write(*out.uncertainty)) ++write_failures_;
  for (const auto& alert : out.alerts) {
    spdlog::info("ALERT robot={} episode={} step={} method={} U={:.6g} > delta={:.6g}",
                 alert.robot_id(), alert.episode_id(), alert.step(), alert.method(), alert.score(),
                 alert.threshold());
    if (!alerts_.write(alert)) ++write_failures_;
  }
}

void UncertaintyService::publish_status() {
  topics::ServiceStatus s;
  s.service_id(config_.service_id);
  s.version(topics::TOPIC_VERSION);
  s.stamp_ns(dds::now_ns());
  s.received(tracker_.received());
  s.published(tracker_.published());
  s.dropped(tracker_.drops_message());
  const Health health = tracker_.take_health();
  s.state(health.state);
  s.detail(health.detail);
  s.robots().assign(health.robots.begin(), health.robots.end());
  // A service-wide state concerns exactly the robots it serves, when it serves a list.
  if (health.state != "ok" && health.robots.empty()) {
    s.robots().assign(config_.robots.begin(), config_.robots.end());
  }
  if (!status_.write(s)) ++write_failures_;
  if (health.state == "error") {
    spdlog::error("uncertainty: state error: {}", health.detail);
  } else if (health.state == "degraded" && health.detail != said_degraded_) {
    spdlog::warn("uncertainty: state degraded: {}", health.detail);
    // A chosen mode (no calibration given, a calibration without fused references), not
    // news every period; a new reason is.
    said_degraded_ = health.detail;
  }
  spdlog::info(
      "uncertainty: received={} published={} dropped={} open_episodes={} "
      "write_failures={}",
      tracker_.received(), tracker_.published(), tracker_.dropped_total(), tracker_.open_episodes(),
      write_failures_);
}

void UncertaintyService::run() {
  publish_status();  // at once, not after a period: robots wait for it before an episode
  dispatcher_.run();
  publish_status();
}

}  // namespace qualm::uncertainty
