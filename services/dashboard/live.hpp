// The dashboard's live side, independent of DDS and HTTP: a LiveHub that numbers events
// and lets server-sent-event streams wait for the next ones, and a FleetState that keeps
// each robot's current episode and recent windowed uncertainty for the Fleet page, and
// each service's last ServiceStatus. The DDS bridge (dds_bridge.hpp) feeds both from
// EpisodeEvent, Uncertainty, FailureAlert and ServiceStatus samples, already converted to JSON (see
// docs/api.md, "Live events").
//
// Thread-safety: every method of LiveHub and FleetState is thread-safe.
#pragma once

#include <nlohmann/json.hpp>

#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <map>
#include <mutex>
#include <string>
#include <vector>

namespace qualm::dashboard {

struct LiveEvent {
  std::uint64_t id = 0;  // 1, 2, ... in publication order (the SSE `id:`)
  std::string type;      // "episode" | "uncertainty" | "alert" | "status"
  std::string data;      // one line of JSON
};

class LiveHub {
 public:
  explicit LiveHub(std::size_t capacity = 4096) : capacity_(capacity) {}

  /// Numbers `data` and wakes every waiting stream. Keeps the last `capacity` events.
  void publish(const std::string& type, const nlohmann::json& data);
  /// Events with id > `after`, waiting up to `timeout` for the first one. Empty on
  /// timeout or once closed(). Events older than the buffer are skipped.
  std::vector<LiveEvent> wait_after(std::uint64_t after, std::chrono::milliseconds timeout);
  /// Wakes every waiter for good (server shutdown).
  void close();
  bool closed() const;
  std::uint64_t last_id() const;

 private:
  mutable std::mutex mutex_;
  std::condition_variable changed_;
  std::deque<LiveEvent> events_;
  std::size_t capacity_;
  std::uint64_t next_id_ = 1;
  bool closed_ = false;
};

/// What the dashboard has heard about each robot on DDS since it started.
class FleetState {
 public:
  /// Points kept per robot for the sparkline of the current episode.
  static constexpr std::size_t kHistory = 240;

  void on_episode(const nlohmann::json& event);
  void on_uncertainty(const nlohmann::json& sample);
  void on_alert(const nlohmann::json& alert);
  /// A ServiceStatus: kept per service_id (at most kMaxServices; the oldest heard goes).
  void on_status(const nlohmann::json& status);

  /// robot_id -> live JSON (see docs/api.md, GET /api/robots, `live`); `problems` lists
  /// the recent statuses that are not "ok" and name the robot.
  std::map<std::string, nlohmann::json> snapshot() const;
  /// Every service's last ServiceStatus with `seconds_since_heard` (GET /api/status).
  nlohmann::json services() const;

  /// A status older than this no longer marks a robot (its service stopped sending).
  static constexpr double kStatusFreshSeconds = 30.0;
  static constexpr std::size_t kMaxServices = 256;

 private:
  struct Robot {
    nlohmann::json episode;  // the last EpisodeEvent start (or end) seen
    bool running = false;
    std::string outcome;  // of the last ended episode
    int step = 0;
    nlohmann::json last;  // last Uncertainty sample
    // step, U_pert, U_samp, delta_pert, delta_samp, U_cons, U_fused, delta_cons, delta_fused
    std::deque<std::array<double, 9>> history;
    nlohmann::json alert;  // this episode's first alert, or null
    std::chrono::steady_clock::time_point heard;
  };
  struct Service {
    nlohmann::json status;
    std::chrono::steady_clock::time_point heard;
  };
  Robot& robot(const std::string& id);
  mutable std::mutex mutex_;
  std::map<std::string, Robot> robots_;
  std::map<std::string, Service> services_;
};

}  // namespace qualm::dashboard
