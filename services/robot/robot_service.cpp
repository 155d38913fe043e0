#include "services/robot/robot_service.hpp"

#include "services/common/json_file.hpp"
#include "services/common/validate.hpp"

#include <spdlog/spdlog.h>

#include <nlohmann/json.hpp>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <optional>
#include <sstream>
#include <stdexcept>
#include <thread>

namespace qualm::robot {
namespace {

// What the robot needs of a policy answer to execute it: the topic version, a nominal
// chunk of H x d values within the validators' bounds, and every one of them finite.
std::optional<dds::Invalid> check_answer(const topics::PolicyOutput& o) {
  using dds::DropReason;
  if (!dds::has_current_version(o)) {
    return dds::Invalid{DropReason::kVersionMismatch, "version " + std::to_string(o.version())};
  }
  if (o.horizon() < 1 || o.horizon() > dds::Limits::kMaxHorizon || o.action_dim() < 1 ||
      o.action_dim() > dds::Limits::kMaxActionDim) {
    return dds::Invalid{DropReason::kOutOfRange, "H=" + std::to_string(o.horizon()) +
                                                     " d=" + std::to_string(o.action_dim())};
  }
  if (o.nominal().size() != std::size_t(o.horizon()) * o.action_dim()) {
    return dds::Invalid{DropReason::kSizeMismatch,
                        "nominal chunk of " + std::to_string(o.nominal().size()) + " values"};
  }
  for (float x : o.nominal()) {
    if (!std::isfinite(x)) return dds::Invalid{DropReason::kNonFinite, "NaN or Inf in the chunk"};
  }
  return std::nullopt;
}

using namespace std::chrono_literals;
using clock = std::chrono::steady_clock;

topics::Image image_of(const std::string& camera, const sim::Rgb8Image& img) {
  topics::Image out;
  out.camera(camera);
  out.width(std::uint16_t(img.width));
  out.height(std::uint16_t(img.height));
  out.encoding("rgb8");
  out.data(img.pixels);
  return out;
}

std::string seconds(std::chrono::milliseconds d) {
  char text[32];
  std::snprintf(text, sizeof text, "%.1f s", d.count() / 1000.0);
  return text;
}

}  // namespace

bool serves(const topics::ServiceStatus& status, const std::string& robot) {
  const auto& list = status.robots();
  if (!list.empty()) return std::find(list.begin(), list.end(), robot) != list.end();
  const std::string& id = status.service_id();
  const auto slash = id.find('/');
  if (slash == std::string::npos) return true;
  std::stringstream named(id.substr(slash + 1));
  for (std::string r; std::getline(named, r, ',');) {
    if (r == robot) return true;
  }
  return false;
}

bool is_policy_service(const std::string& service_id) { return service_id.rfind("policy", 0) == 0; }

bool is_uncertainty_service(const std::string& service_id) {
  return service_id.rfind("uncertainty", 0) == 0;
}

std::vector<EpisodePlan> make_schedule(const sim::SceneLibrary& library,
                                       const std::vector<std::string>& suites, int episodes,
                                       std::uint64_t first_seed) {
  std::vector<EpisodePlan> plans;
  for (const auto& suite : suites) {
    const int tasks = library.num_tasks(suite.substr(0, suite.find('-')));
    for (int i = 0; i < episodes; ++i)
      plans.push_back({suite, i % tasks, first_seed + std::uint64_t(i)});
  }
  return plans;
}

std::vector<EpisodePlan> load_schedule(const std::string& path) {
  const nlohmann::json j = dds::read_json_file(path);
  if (!j.is_array()) throw std::runtime_error(path + ": must be an array of {suite, task, seed}");
  std::vector<EpisodePlan> plans;
  for (std::size_t i = 0; i < j.size(); ++i) {
    const std::string where = path + ": [" + std::to_string(i) + "]";
    try {
      plans.push_back({j[i].at("suite").get<std::string>(), j[i].at("task").get<int>(),
                       j[i].at("seed").get<std::uint64_t>()});
    } catch (const std::exception& e) {
      throw std::runtime_error(where + ": " + e.what());
    }
  }
  return plans;
}

RobotService::RobotService(dds::Participant& participant, const sim::SceneLibrary& library,
                           RobotConfig config)
    : library_(library),
      config_(std::move(config)),
      events_(participant.make_writer<topics::EpisodeEvent>()),
      observations_(participant.make_writer<topics::Observation>()),
      outputs_(participant.make_robot_reader<topics::PolicyOutput>({config_.robot_id})),
      statuses_(participant.make_reader<topics::ServiceStatus>()) {
  if (config_.schedule.empty())
    throw std::runtime_error("robot " + config_.robot_id + ": empty schedule");
  if (config_.open_loop < 1) throw std::runtime_error("open_loop must be >= 1");
  // Resolve every suite and task now: a typo fails at start-up, not hours in.
  for (const auto& p : config_.schedule) (void)library_.scene(p.suite, p.task);
}

bool RobotService::wait_until_ready() {
  const std::string& id = config_.robot_id;
  const bool want_status = config_.wait_services.count() > 0;
  const auto timeout = want_status ? config_.wait_services : config_.discovery_timeout;
  if (want_status) {
    spdlog::info(
        "robot {}: waiting for qualm-policy and qualm-uncertainty for {} (their "
        "ServiceStatus) and a policy matched on its topics, up to {} ...",
        id, id, seconds(timeout));
  } else {
    spdlog::info(
        "robot {}: waiting for a policy matched on its topics, up to {} (not for "
        "ServiceStatus) ...",
        id, seconds(timeout));
  }
  std::string policy, uncertainty;  // the first serving service ids seen
  const auto start = clock::now();
  const auto matched = [this] {
    return observations_.matched_readers() > 0 && outputs_.matched_writers() > 0 &&
           events_.matched_readers() > 0;
  };
  for (;;) {
    for (const auto& st : statuses_.take()) {
      if (!dds::has_current_version(st) || !serves(st, id)) continue;
      std::string* seen = is_policy_service(st.service_id())        ? &policy
                          : is_uncertainty_service(st.service_id()) ? &uncertainty
                                                                    : nullptr;
      if (!seen || !seen->empty()) continue;
      *seen = st.service_id();
      spdlog::info("robot {}: {} is up (state {}{}{})", id, st.service_id(), st.state(),
                   st.detail().empty() ? "" : ": ", st.detail());
    }
    const bool statuses = !want_status || (!policy.empty() && !uncertainty.empty());
    if (statuses && matched()) {
      spdlog::info(
          "robot {}: ready after {}", id,
          seconds(std::chrono::duration_cast<std::chrono::milliseconds>(clock::now() - start)));
      return true;
    }
    if (stopping_) return false;
    if (clock::now() - start >= timeout) break;
    if (config_.rejoin_after.count() > 0 && clock::now() - start >= config_.rejoin_after) {
      throw NotReadyRejoin("robot " + id + ": not ready after " + seconds(config_.rejoin_after) +
                           " (qualm-policy: " + (policy.empty() ? "not seen" : "up") +
                           ", qualm-uncertainty: " + (uncertainty.empty() ? "not seen" : "up") +
                           ", policy topics " + (matched() ? "matched" : "not matched") + ")");
    }
    std::this_thread::sleep_for(20ms);
  }
  std::string missing;
  const auto add = [&](const std::string& what) {
    missing += (missing.empty() ? "" : ", ") + what;
  };
  if (observations_.matched_readers() == 0) add("a reader of its observations");
  if (outputs_.matched_writers() == 0) add("a writer of policy outputs");
  if (events_.matched_readers() == 0) add("a reader of its episode events");
  if (!missing.empty()) {
    throw std::runtime_error("robot " + id + ": no policy service matched within " +
                             seconds(timeout) + ": missing " + missing);
  }
  if (want_status && policy.empty()) add("qualm-policy");
  if (want_status && uncertainty.empty()) add("qualm-uncertainty");
  spdlog::warn(
      "robot {}: no ServiceStatus from {} for {} within {}; going on with the "
      "services matched (a service that publishes none, not Qualm's, works this way)",
      id, missing, id, seconds(timeout));
  return true;
}

void RobotService::publish_event(const EpisodeSummary& s, const sim::Episode& ep,
                                 topics::EpisodePhase phase) {
  topics::EpisodeEvent e;
  e.robot_id(config_.robot_id);
  e.version(topics::TOPIC_VERSION);
  e.episode_id(s.episode_id);
  e.step(phase == topics::EPISODE_START ? 0 : std::uint32_t(s.length));
  e.stamp_ns(dds::now_ns());
  e.phase(phase);
  e.suite(s.plan.suite);
  const auto dash = s.plan.suite.find('-');
  e.shift(dash == std::string::npos ? "" : s.plan.suite.substr(dash + 1));
  e.task(std::uint32_t(s.plan.task));
  e.seed(s.plan.seed);
  e.instruction(ep.instruction());
  e.max_steps(std::uint32_t(ep.max_steps()));
  e.model_id(config_.model_id);
  e.outcome(phase == topics::EPISODE_START ? topics::OUTCOME_NONE : s.outcome);
  e.length(std::uint32_t(s.length));
  e.reason(s.reason);
  if (!events_.write(e)) spdlog::warn("robot {}: DDS refused an episode event", config_.robot_id);
}

EpisodeSummary RobotService::run_episode(const EpisodePlan& plan, int index) {
  sim::Episode ep(library_, plan.suite, plan.task, plan.seed,
                  {config_.image_size, config_.image_size});
  EpisodeSummary s;
  s.plan = plan;
  s.episode_id = config_.robot_id + "-" + std::to_string(dds::now_ns() / 1000000) + "-" +
                 std::to_string(index);
  publish_event(s, ep, topics::EPISODE_START);
  auto next_tick = clock::now();
  while (!ep.done() && !stopping_) {
    const sim::Observation& obs = ep.observation();
    topics::Observation o;
    o.robot_id(config_.robot_id);
    o.version(topics::TOPIC_VERSION);
    o.episode_id(s.episode_id);
    o.step(std::uint32_t(ep.steps()));
    o.stamp_ns(dds::now_ns());
    o.suite(plan.suite);
    o.task(std::uint32_t(plan.task));
    o.instruction(obs.instruction);
    o.proprio(std::vector<float>(obs.proprio.begin(), obs.proprio.end()));
    o.images({image_of("agentview", obs.agentview), image_of("wrist", obs.wrist)});
    if (!observations_.write(o))
      spdlog::warn("robot {}: DDS refused an observation", config_.robot_id);

    // ServiceStatus matters only before the first episode, but its reader keeps what
    // arrives (transient-local, 256 per service): left untaken it grew this process by
    // about 0.9 MB a minute in an 8-robot soak. Drained here, unread.
    statuses_.take();

    // Wait for the answer to this step; anything else (an old episode's late answer) is skipped.
    std::optional<topics::PolicyOutput> answer;
    const auto deadline = clock::now() + config_.answer_timeout;
    // A policy service that (re)starts while the robot waits never sees this observation:
    // its reader is volatile. It shows as a new match on all three of the robot's topics
    // the policy uses (a restarted storage or uncertainty service matches at most two).
    // From then on the observation is sent again every second until answered: the first
    // repeat can precede the new reader's own match of this writer, which a volatile
    // reader does not recover. A policy that has answered the step skips the repeats.
    const auto policy_joins = [this] {
      return std::array{outputs_.writers_ever_matched(), observations_.readers_ever_matched(),
                        events_.readers_ever_matched()};
    };
    const auto joins_at_send = policy_joins();
    std::optional<clock::time_point> last_repeat;
    while (!answer && !stopping_ && clock::now() < deadline) {
      if (!last_repeat) {
        if (const auto joins = policy_joins(); joins[0] > joins_at_send[0] &&
                                               joins[1] > joins_at_send[1] &&
                                               joins[2] > joins_at_send[2]) {
          spdlog::info("robot {}: a policy service joined while step {} waited; sending it again",
                       config_.robot_id, o.step());
          last_repeat = clock::time_point{};
        }
      }
      if (last_repeat && clock::now() - *last_repeat >= std::chrono::seconds(1)) {
        if (!observations_.write(o))
          spdlog::warn("robot {}: DDS refused an observation", config_.robot_id);
        last_repeat = clock::now();
      }
      if (!outputs_.raw()->wait_for_unread_message(eprosima::fastrtps::Duration_t(0, 100000000)))
        continue;
      for (auto& out : outputs_.take()) {
        if (out.robot_id() != config_.robot_id) continue;
        // An answer with NaN actions or sizes that disagree must not move the arm: it is
        // refused (logged once per reason) and the robot keeps waiting until the deadline.
        // Only what the robot executes is checked, so a policy that is not Qualm's (no
        // perturbed chunks, no K) still drives it.
        if (auto invalid = check_answer(out)) {
          answer_drops_.count(invalid->reason, config_.robot_id, invalid->detail);
          continue;
        }
        if (out.episode_id() == s.episode_id && out.step() == o.step()) answer = std::move(out);
      }
    }
    if (!answer) {
      s.outcome = topics::OUTCOME_ABORTED;
      if (stopping_) {
        s.reason = "robot stopped";
      } else {
        s.reason = "no policy answer within " + std::to_string(config_.answer_timeout.count()) +
                   " ms (the answer deadline) at step " + std::to_string(ep.steps());
        spdlog::warn("robot {}: {}: {}; aborting the episode", config_.robot_id, s.episode_id,
                     s.reason);
      }
      break;
    }
    const int d = answer->action_dim();
    const int h = answer->horizon();
    if (d < 1 || answer->nominal().size() != std::size_t(h) * d) {
      s.outcome = topics::OUTCOME_ABORTED;
      s.reason = "malformed policy answer (nominal chunk of " +
                 std::to_string(answer->nominal().size()) + " values)";
      break;
    }
    for (int a = 0; a < std::min(config_.open_loop, h) && !ep.done(); ++a) {
      sim::Action action{};
      for (int i = 0; i < std::min<int>(d, int(action.size())); ++i)
        action[i] = answer->nominal()[std::size_t(a) * d + i];
      ep.step(action);
      if (config_.realtime) {
        next_tick += 50ms;
        std::this_thread::sleep_until(next_tick);
      }
    }
  }
  s.length = ep.steps();
  if (s.outcome == topics::OUTCOME_NONE) {
    if (stopping_ && !ep.done()) {
      s.outcome = topics::OUTCOME_ABORTED;
      s.reason = "robot stopped";
    } else {
      s.outcome = ep.success() ? topics::OUTCOME_SUCCESS : topics::OUTCOME_FAILURE;
    }
  }
  publish_event(s, ep, topics::EPISODE_END);
  return s;
}

std::vector<EpisodeSummary> RobotService::run(
    const std::function<void(const EpisodeSummary&)>& on_end) {
  std::vector<EpisodeSummary> done;
  if (!wait_until_ready()) return done;  // stopped while waiting
  int index = 0;
  std::uint64_t pass = 0;
  do {
    for (EpisodePlan plan : config_.schedule) {
      if (stopping_) break;
      plan.seed += pass * 10007;  // a looping robot meets new initial states each pass
      auto s = run_episode(plan, index++);
      spdlog::info("robot {}: {} {} task {} seed {}: {} after {} steps{}{}", config_.robot_id,
                   s.episode_id, plan.suite, plan.task, plan.seed, dds::outcome_name(s.outcome),
                   s.length, s.reason.empty() ? "" : " - ", s.reason);
      if (on_end) on_end(s);
      done.push_back(std::move(s));
    }
    ++pass;
  } while (config_.loop && !stopping_);
  return done;
}

}  // namespace qualm::robot
