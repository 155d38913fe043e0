#include "services/dashboard/dds_bridge.hpp"

#include "services/common/dispatcher.hpp"
#include "services/common/validate.hpp"

#include <spdlog/spdlog.h>

#include <atomic>
#include <cmath>
#include <thread>

namespace qualm::dashboard {
namespace {

nlohmann::json finite_or_null(double v) {
  return std::isfinite(v) ? nlohmann::json(v) : nlohmann::json();
}

nlohmann::json to_json(const topics::MethodScore& m) {
  return {{"valid", m.valid()},
          {"u", finite_or_null(m.chunk())},
          {"U", finite_or_null(m.window())},
          {"max", finite_or_null(m.running_max())},
          {"threshold", finite_or_null(m.threshold())},
          {"alert", m.alert()}};
}

}  // namespace

nlohmann::json to_json(const topics::Uncertainty& u) {
  return {{"robot_id", u.robot_id()},
          {"episode_id", u.episode_id()},
          {"step", u.step()},
          {"query", u.query()},
          {"stamp_ns", u.stamp_ns()},
          {"perturbation", to_json(u.perturbation())},
          {"sampling", u.sampling().valid() ? to_json(u.sampling()) : nlohmann::json()},
          {"consistency", u.consistency().valid() ? to_json(u.consistency()) : nlohmann::json()},
          {"fused", u.fused().valid() ? to_json(u.fused()) : nlohmann::json()}};
}

nlohmann::json to_json(const topics::FailureAlert& a) {
  return {{"robot_id", a.robot_id()},
          {"episode_id", a.episode_id()},
          {"step", a.step()},
          {"stamp_ns", a.stamp_ns()},
          {"method", a.method()},
          {"score", finite_or_null(a.score())},
          {"threshold", finite_or_null(a.threshold())},
          {"alpha", finite_or_null(a.alpha())},
          {"max_steps", a.max_steps()}};
}

nlohmann::json to_json(const topics::EpisodeEvent& e) {
  const bool start = e.phase() == topics::EPISODE_START;
  const std::string outcome = dds::outcome_name(e.outcome());
  return {{"robot_id", e.robot_id()},
          {"episode_id", e.episode_id()},
          {"phase", start ? "start" : "end"},
          {"step", e.step()},
          {"stamp_ns", e.stamp_ns()},
          {"suite", e.suite()},
          {"shift", e.shift()},
          {"task", e.task()},
          {"seed", e.seed()},
          {"instruction", e.instruction()},
          {"max_steps", e.max_steps()},
          {"model_id", e.model_id()},
          {"outcome", outcome == "none" ? nlohmann::json() : nlohmann::json(outcome)},
          {"length", e.length()},
          {"reason", e.reason()}};
}

nlohmann::json to_json(const topics::ServiceStatus& s) {
  nlohmann::json dropped = nlohmann::json::object();
  for (const auto& d : s.dropped()) dropped[d.reason()] = d.count();
  return {
      {"service_id", s.service_id()},  {"stamp_ns", s.stamp_ns()},
      {"received", s.received()},      {"published", s.published()},
      {"dropped", std::move(dropped)}, {"state", s.state().empty() ? std::string("ok") : s.state()},
      {"detail", s.detail()},          {"robots", s.robots()}};
}

struct DdsBridge::Impl {
  Impl(const BridgeOptions& options, LiveHub& hub, FleetState& fleet)
      : participant([&] {
          dds::ParticipantOptions p;
          p.domain_id = dds::resolve_domain_id(options.domain);
          p.qos_file = options.qos_file;
          p.discovery_server = options.discovery_server;
          p.name = "qualm-dashboard";
          p.security_dir = dds::resolve_security_dir(options.security_dir);
          p.identity = "dashboard";
          return p;
        }()),
        events(participant.make_reader<topics::EpisodeEvent>()),
        scores(participant.make_reader<topics::Uncertainty>()),
        alerts(participant.make_reader<topics::FailureAlert>()),
        statuses(participant.make_reader<topics::ServiceStatus>()) {
    LiveHub* h = &hub;
    FleetState* f = &fleet;
    // Alerts first: when an alert and the scores that caused it arrive together, the
    // browser should not wait behind a batch of scores for the alert.
    dispatcher.on<topics::FailureAlert>(alerts, [this, h, f](topics::FailureAlert& a) {
      if (refused(dds::validate(a), a.robot_id())) return;
      ++count;
      auto j = to_json(a);
      f->on_alert(j);
      h->publish("alert", j);
    });
    dispatcher.on<topics::EpisodeEvent>(events, [this, h, f](topics::EpisodeEvent& e) {
      if (refused(dds::validate(e), e.robot_id())) return;
      ++count;
      auto j = to_json(e);
      f->on_episode(j);
      h->publish("episode", j);
    });
    dispatcher.on<topics::Uncertainty>(scores, [this, h, f](topics::Uncertainty& u) {
      if (refused(dds::validate(u), u.robot_id())) return;
      ++count;
      auto j = to_json(u);
      f->on_uncertainty(j);
      h->publish("uncertainty", j);
    });
    dispatcher.on<topics::ServiceStatus>(statuses, [this, h, f](topics::ServiceStatus& st) {
      if (refused(dds::validate(st), st.service_id())) return;
      ++count;
      auto j = to_json(st);
      f->on_status(j);
      h->publish("status", j);
    });
    thread = std::thread([this] {
      try {
        dispatcher.run();
      } catch (const std::exception& e) {
        spdlog::error("dashboard: DDS loop stopped: {}", e.what());
      }
    });
  }
  // Nothing refused reaches the fleet state or a browser (a robot named "" or a NaN score).
  bool refused(const std::optional<dds::Invalid>& invalid, const std::string& source) {
    if (!invalid) return false;
    ++dropped;
    drops.count(invalid->reason, source, invalid->detail);
    return true;
  }
  ~Impl() {
    dispatcher.stop();
    if (thread.joinable()) thread.join();
  }

  dds::Participant participant;
  dds::Reader<topics::EpisodeEvent> events;
  dds::Reader<topics::Uncertainty> scores;
  dds::Reader<topics::FailureAlert> alerts;
  dds::Reader<topics::ServiceStatus> statuses;
  dds::Dispatcher dispatcher;
  std::atomic<std::uint64_t> count{0}, dropped{0};
  dds::DropCounts drops{"dashboard"};  // bridge thread only
  std::thread thread;
};

DdsBridge::DdsBridge(const BridgeOptions& options, LiveHub& hub, FleetState& fleet)
    : impl_(std::make_unique<Impl>(options, hub, fleet)) {}

DdsBridge::~DdsBridge() = default;

int DdsBridge::domain_id() const { return impl_->participant.domain_id(); }

std::uint64_t DdsBridge::received() const { return impl_->count.load(); }

std::uint64_t DdsBridge::dropped() const { return impl_->dropped.load(); }

}  // namespace qualm::dashboard
