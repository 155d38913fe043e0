#include "services/robot/robot_service.hpp"

#include <spdlog/spdlog.h>
#include "services/common/json_file.hpp"

#include <nlohmann/json.hpp>

#include <fstream>
#include <stdexcept>
#include <thread>

namespace qualm::robot {
namespace {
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

}  // namespace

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
      outputs_(participant.make_reader<topics::PolicyOutput>()) {
  if (config_.schedule.empty())
    throw std::runtime_error("robot " + config_.robot_id + ": empty schedule");
  if (config_.open_loop < 1) throw std::runtime_error("open_loop must be >= 1");
  // Resolve every suite and task now: a typo fails at start-up, not hours in.
  for (const auto& p : config_.schedule) (void)library_.scene(p.suite, p.task);
}

bool RobotService::wait_for_peers() {
  const auto deadline = clock::now() + config_.discovery_timeout;
  while (!stopping_ && clock::now() < deadline) {
    if (observations_.matched_readers() > 0 && outputs_.matched_writers() > 0 &&
        events_.matched_readers() > 0) {
      return true;
    }
    std::this_thread::sleep_for(20ms);
  }
  return false;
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

    // Wait for the answer to this step; anything else (an old episode's late answer) is skipped.
    std::optional<topics::PolicyOutput> answer;
    const auto deadline = clock::now() + config_.answer_timeout;
    while (!answer && !stopping_ && clock::now() < deadline) {
      if (!outputs_.raw()->wait_for_unread_message(eprosima::fastrtps::Duration_t(0, 100000000)))
        continue;
      for (auto& out : outputs_.take()) {
        if (out.robot_id() == config_.robot_id && out.episode_id() == s.episode_id &&
            out.step() == o.step()) {
          answer = std::move(out);
        }
      }
    }
    if (!answer) {
      s.outcome = topics::OUTCOME_ABORTED;
      s.reason = stopping_
                     ? "robot stopped"
                     : "no policy answer within " + std::to_string(config_.answer_timeout.count()) +
                           " ms at step " + std::to_string(ep.steps());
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
  if (!wait_for_peers()) {
    if (stopping_) return done;
    throw std::runtime_error("robot " + config_.robot_id +
                             ": no policy service answered discovery within " +
                             std::to_string(config_.discovery_timeout.count()) + " ms");
  }
  std::this_thread::sleep_for(200ms);  // let the remaining readers (storage, uncertainty) match too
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
