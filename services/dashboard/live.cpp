#include "services/dashboard/live.hpp"

#include <algorithm>

#include <array>
#include <cmath>

namespace qualm::dashboard {

void LiveHub::publish(const std::string& type, const nlohmann::json& data) {
  std::string line = data.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);
  {
    std::lock_guard lock(mutex_);
    if (closed_) return;
    events_.push_back({next_id_++, type, std::move(line)});
    while (events_.size() > capacity_) events_.pop_front();
  }
  changed_.notify_all();
}

std::vector<LiveEvent> LiveHub::wait_after(std::uint64_t after, std::chrono::milliseconds timeout) {
  std::unique_lock lock(mutex_);
  changed_.wait_for(lock, timeout, [&] { return closed_ || next_id_ - 1 > after; });
  std::vector<LiveEvent> out;
  if (closed_) return out;
  for (const auto& e : events_) {
    if (e.id > after) out.push_back(e);
  }
  return out;
}

void LiveHub::close() {
  {
    std::lock_guard lock(mutex_);
    closed_ = true;
  }
  changed_.notify_all();
}

bool LiveHub::closed() const {
  std::lock_guard lock(mutex_);
  return closed_;
}

std::uint64_t LiveHub::last_id() const {
  std::lock_guard lock(mutex_);
  return next_id_ - 1;
}

FleetState::Robot& FleetState::robot(const std::string& id) {
  Robot& r = robots_[id];
  r.heard = std::chrono::steady_clock::now();
  return r;
}

void FleetState::on_episode(const nlohmann::json& e) {
  std::lock_guard lock(mutex_);
  Robot& r = robot(e.value("robot_id", ""));
  if (e.value("phase", "") == "start") {
    r.episode = e;
    r.running = true;
    r.step = 0;
    r.history.clear();
    r.alert = nullptr;
    r.last = nullptr;
  } else {
    // An end for another episode than the one shown (a missed start) still ends it.
    if (r.episode.is_null() || r.episode.value("episode_id", "") != e.value("episode_id", "")) {
      r.episode = e;
      r.history.clear();
      r.alert = nullptr;
    }
    r.running = false;
    // "outcome" is null in an end that names none (OUTCOME_NONE), and value() throws on it.
    const auto outcome = e.find("outcome");
    r.outcome = outcome != e.end() && outcome->is_string() ? outcome->get<std::string>() : "";
  }
}

void FleetState::on_uncertainty(const nlohmann::json& u) {
  std::lock_guard lock(mutex_);
  Robot& r = robot(u.value("robot_id", ""));
  const std::string episode = u.value("episode_id", "");
  if (r.episode.is_null() || r.episode.value("episode_id", "") != episode) {
    // Scores of an episode whose start we did not hear (the dashboard started later).
    r.episode = {{"robot_id", u.value("robot_id", "")}, {"episode_id", episode}};
    r.running = true;
    r.history.clear();
    r.alert = nullptr;
  }
  r.step = u.value("step", 0);
  r.last = u;
  auto value = [](const nlohmann::json& m, const char* key) {
    return m.is_object() && m.contains(key) && m[key].is_number() ? m[key].get<double>() : NAN;
  };
  auto method = [&](const char* name) {
    return u.contains(name) ? u[name] : nlohmann::json();  // null: not scored at this query
  };
  const auto p = method("perturbation"), s = method("sampling"), c = method("consistency"),
             f = method("fused");
  r.history.push_back({double(r.step), value(p, "U"), value(s, "U"), value(p, "threshold"),
                       value(s, "threshold"), value(c, "U"), value(f, "U"), value(c, "threshold"),
                       value(f, "threshold")});
  while (r.history.size() > kHistory) r.history.pop_front();
}

void FleetState::on_alert(const nlohmann::json& a) {
  std::lock_guard lock(mutex_);
  Robot& r = robot(a.value("robot_id", ""));
  if (r.alert.is_null() &&
      (r.episode.is_null() || r.episode.value("episode_id", "") == a.value("episode_id", ""))) {
    r.alert = a;
  }
}

void FleetState::on_status(const nlohmann::json& status) {
  std::lock_guard lock(mutex_);
  const std::string id = status.value("service_id", "");
  if (!services_.count(id) && services_.size() >= kMaxServices) {
    auto oldest = std::min_element(
        services_.begin(), services_.end(),
        [](const auto& a, const auto& b) { return a.second.heard < b.second.heard; });
    services_.erase(oldest);
  }
  services_[id] = {status, std::chrono::steady_clock::now()};
}

nlohmann::json FleetState::services() const {
  std::lock_guard lock(mutex_);
  const auto now = std::chrono::steady_clock::now();
  nlohmann::json out = nlohmann::json::array();
  for (const auto& [id, s] : services_) {
    nlohmann::json j = s.status;
    j["seconds_since_heard"] = std::chrono::duration<double>(now - s.heard).count();
    out.push_back(std::move(j));
  }
  return out;
}

std::map<std::string, nlohmann::json> FleetState::snapshot() const {
  std::lock_guard lock(mutex_);
  std::map<std::string, nlohmann::json> out;
  const auto now = std::chrono::steady_clock::now();
  // robot -> the fresh statuses that are not "ok" and name it.
  std::map<std::string, nlohmann::json> problems;
  for (const auto& [id, s] : services_) {
    if (s.status.value("state", "ok") == "ok") continue;
    if (std::chrono::duration<double>(now - s.heard).count() > kStatusFreshSeconds) continue;
    for (const auto& robot : s.status.value("robots", nlohmann::json::array())) {
      if (!robot.is_string()) continue;
      problems[robot.get<std::string>()].push_back({{"service_id", id},
                                                    {"state", s.status.value("state", "")},
                                                    {"detail", s.status.value("detail", "")}});
    }
  }
  for (const auto& [id, r] : robots_) {
    nlohmann::json history = nlohmann::json::array();
    for (const auto& h : r.history) {
      nlohmann::json point = nlohmann::json::array();
      for (double v : h) point.push_back(std::isfinite(v) ? nlohmann::json(v) : nlohmann::json());
      history.push_back(std::move(point));
    }
    out[id] = {
        {"episode", r.episode},
        {"running", r.running},
        {"outcome", r.outcome.empty() ? nlohmann::json() : nlohmann::json(r.outcome)},
        {"step", r.step},
        {"last", r.last},
        {"history", std::move(history)},
        {"alert", r.alert},
        {"seconds_since_heard", std::chrono::duration<double>(now - r.heard).count()},
        {"problems", problems.count(id) ? problems.at(id) : nlohmann::json::array()},
    };
  }
  // A robot named only by a status (no episode heard yet) still gets its banner.
  for (auto& [id, list] : problems) {
    if (out.count(id)) continue;
    out[id] = {{"episode", nullptr}, {"running", false},
               {"outcome", nullptr}, {"step", 0},
               {"last", nullptr},    {"history", nlohmann::json::array()},
               {"alert", nullptr},   {"seconds_since_heard", nullptr},
               {"problems", list}};
  }
  return out;
}

}  // namespace qualm::dashboard
