#include "replay/dds_replay.hpp"

#include "services/common/validate.hpp"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <thread>

namespace qualm::replay {
namespace {

using namespace std::chrono_literals;
using clock = std::chrono::steady_clock;

topics::Outcome outcome_of(const std::string& outcome) {
  if (outcome == "success") return topics::OUTCOME_SUCCESS;
  if (outcome == "failure") return topics::OUTCOME_FAILURE;
  if (outcome == "aborted") return topics::OUTCOME_ABORTED;
  return topics::OUTCOME_NONE;
}

topics::Image image(const char* camera, int size, const std::vector<std::uint8_t>& rgb) {
  topics::Image out;
  out.camera(camera);
  out.width(std::uint16_t(size));
  out.height(std::uint16_t(size));
  out.encoding("rgb8");
  out.data(rgb);
  return out;
}

}  // namespace

Replayer::Replayer(dds::Participant& participant, DdsReplayConfig config)
    : config_(std::move(config)),
      domain_id_(participant.domain_id()),
      events_(participant.make_writer<topics::EpisodeEvent>()),
      observations_(participant.make_writer<topics::Observation>()),
      outputs_(participant.make_reader<topics::PolicyOutput>()),
      uncertainty_(participant.make_reader<topics::Uncertainty>()),
      alerts_(participant.make_reader<topics::FailureAlert>()) {
  if (config_.rate_hz < 0) throw std::invalid_argument("rate must be >= 0 (0: lock-step)");
  if (config_.run_tag.empty()) config_.run_tag = std::to_string(dds::now_ns() / 1000000);
}

std::string Replayer::robot_id_for(const RecordedEpisode& recorded) const {
  return config_.robot_id.empty() ? "replay-" + recorded.row.robot_id : config_.robot_id;
}

std::string Replayer::episode_id_for(const RecordedEpisode& recorded, int loop) const {
  std::string id = recorded.row.episode_id + "-replay-" + config_.run_tag;
  if (loop > 0) {
    id += '-';
    id += std::to_string(loop);
  }
  return id;
}

void Replayer::wait_for_services() {
  const auto deadline = clock::now() + config_.discovery_timeout;
  auto ready = [&] {
    const bool policy = observations_.matched_readers() > 0 && outputs_.matched_writers() > 0 &&
                        events_.matched_readers() > 0;
    return policy && (!config_.collect_scores || uncertainty_.matched_writers() > 0);
  };
  while (!stopping_ && !ready() && clock::now() < deadline) std::this_thread::sleep_for(20ms);
  if (stopping_) return;
  if (observations_.matched_readers() == 0 || outputs_.matched_writers() == 0) {
    throw std::runtime_error("no policy service answered on domain " + std::to_string(domain_id_) +
                             " within " + std::to_string(config_.discovery_timeout.count()) +
                             " ms (is qualm-policy running there?)");
  }
  if (config_.collect_scores && uncertainty_.matched_writers() == 0) {
    throw std::runtime_error("no uncertainty service on domain " + std::to_string(domain_id_) +
                             " within " + std::to_string(config_.discovery_timeout.count()) +
                             " ms (is qualm-uncertainty running? --compare needs its scores)");
  }
  // The services' other readers (episode events) match a moment later; a start event
  // sent before they do would only arrive at the next heartbeat.
  std::this_thread::sleep_for(200ms);
}

void Replayer::drain(const std::string& robot, const std::string& episode, CandidateEpisode& out) {
  // Samples of other robots or episodes (an earlier replay's history: the state topics
  // are transient-local) are ignored, and so is what the topic's validator refuses.
  auto find = [&](int step) -> CandidateQuery& {
    for (auto it = out.queries.rbegin(); it != out.queries.rend(); ++it) {
      if (it->step == step) return *it;
    }
    auto pos = std::find_if(out.queries.begin(), out.queries.end(),
                            [&](const CandidateQuery& q) { return q.step > step; });
    CandidateQuery q;
    q.step = step;
    return *out.queries.insert(pos, q);
  };
  for (auto& p : outputs_.take()) {
    if (p.robot_id() != robot || p.episode_id() != episode || dds::validate(p)) continue;
    out.model_id = p.model_id();
    out.head = p.head();
    out.K = p.samples();
    out.sigma = p.sigma();
    find(int(p.step())).nominal = std::move(p.nominal());
  }
  for (const auto& u : uncertainty_.take()) {
    if (u.robot_id() != robot || u.episode_id() != episode || dds::validate(u)) continue;
    CandidateQuery& q = find(int(u.step()));
    const topics::MethodScore* m[kMethodCount] = {&u.perturbation(), &u.sampling(),
                                                  &u.consistency(), &u.fused()};
    for (int i = 0; i < kMethodCount; ++i) {
      q.valid[i] = m[i]->valid();
      q.chunk[i] = m[i]->chunk();
      q.window[i] = m[i]->window();
      // The service flags every method's crossing, but alerts only for its alert methods.
      q.alert[i] = m[i]->valid() && m[i]->alert();
      // The running service chose delta for the candidate's settings (+inf: it has none).
      if (!m[i]->valid()) continue;
      AlertThreshold& t = out.threshold[i];
      t.source = "service";
      if (std::isfinite(m[i]->threshold())) {
        t.delta = m[i]->threshold();
        t.note.clear();
      } else if (std::isnan(t.delta)) {
        t.source.clear();
        t.note = std::string("the running qualm-uncertainty has no ") + method_name(i) +
                 " threshold for the candidate's settings: alerts are not compared";
      }
    }
  }
  for (const auto& a : alerts_.take()) {
    if (a.robot_id() != robot || a.episode_id() != episode || dds::validate(a)) continue;
    const int i = method_index(a.method());  // validated: one of the four
    if (i < 0 || out.alerted[i]) continue;
    out.alerted[i] = true;
    out.first_alert_step[i] = int(a.step());
  }
}

CandidateEpisode Replayer::replay(const RecordedEpisode& recorded, int loop) {
  const auto& row = recorded.row;
  if (const auto missing = recorded.steps_without_frames(); !missing.empty()) {
    throw std::runtime_error("episode '" + row.episode_id + "' step " +
                             std::to_string(missing.front()) + " (and " +
                             std::to_string(missing.size() - 1) +
                             " more) has no stored frames (recorded with qualm-storage "
                             "--frame-every > 1?): it cannot be replayed");
  }
  const std::string robot = robot_id_for(recorded);
  CandidateEpisode out;
  out.episode_id = episode_id_for(recorded, loop);

  topics::EpisodeEvent e;
  e.robot_id(robot);
  e.version(topics::TOPIC_VERSION);
  e.episode_id(out.episode_id);
  e.step(0);
  e.stamp_ns(dds::now_ns());
  e.phase(topics::EPISODE_START);
  e.suite(row.suite);
  e.shift(row.shift);
  e.task(std::uint32_t(row.task));
  e.seed(row.seed);
  e.instruction(row.instruction);
  e.max_steps(std::uint32_t(row.max_steps));
  e.model_id(row.model_id);
  e.outcome(topics::OUTCOME_NONE);
  if (!events_.write(e)) throw std::runtime_error("DDS refused the episode start event");

  const auto period = config_.rate_hz > 0
                          ? std::chrono::duration_cast<clock::duration>(
                                std::chrono::duration<double>(1.0 / config_.rate_hz))
                          : clock::duration::zero();
  auto next = clock::now();
  int sent = 0, last_step = 0;
  for (std::size_t i = std::size_t(std::max(0, config_.start_offset));
       i < recorded.queries.size() && !stopping_; ++i) {
    const RecordedQuery& q = recorded.queries[i];
    topics::Observation o;
    o.robot_id(robot);
    o.version(topics::TOPIC_VERSION);
    o.episode_id(out.episode_id);
    o.step(std::uint32_t(q.step));
    o.stamp_ns(dds::now_ns());
    o.suite(row.suite);
    o.shift(row.shift);
    o.task(std::uint32_t(row.task));
    o.instruction(row.instruction);
    o.proprio(std::vector<float>(q.proprio.begin(), q.proprio.end()));
    o.images(
        {image("agentview", q.image_size, q.agentview), image("wrist", q.image_size, q.wrist)});
    if (!observations_.write(o)) {
      out.notes.push_back("step " + std::to_string(q.step) + ": DDS refused the observation");
      continue;
    }
    ++sent;
    last_step = q.step;
    if (config_.rate_hz > 0) {
      next += period;
      std::this_thread::sleep_until(next);
      drain(robot, out.episode_id, out);
      continue;
    }
    // Lock-step: the policy's answer to this step before the next observation.
    const auto deadline = clock::now() + config_.answer_timeout;
    auto answered = [&] {
      for (const auto& c : out.queries) {
        if (c.step == q.step && !c.nominal.empty()) return true;
      }
      return false;
    };
    while (!stopping_ && !answered() && clock::now() < deadline) {
      outputs_.raw()->wait_for_unread_message(eprosima::fastrtps::Duration_t(0, 50000000));
      drain(robot, out.episode_id, out);
    }
    if (!answered() && !stopping_) {
      out.notes.push_back("step " + std::to_string(q.step) + ": no PolicyOutput within " +
                          std::to_string(config_.answer_timeout.count()) + " ms");
      spdlog::warn("replay: {} step {}: no policy answer within {} ms", out.episode_id, q.step,
                   config_.answer_timeout.count());
    }
  }

  // The end, with the recorded outcome and length (the replay does not act).
  e.step(std::uint32_t(row.length));
  e.stamp_ns(dds::now_ns());
  e.phase(topics::EPISODE_END);
  e.outcome(stopping_ ? topics::OUTCOME_ABORTED : outcome_of(row.outcome));
  e.length(std::uint32_t(row.length));
  e.reason(stopping_ ? "replay stopped" : row.reason);
  if (!events_.write(e)) out.notes.push_back("DDS refused the episode end event");

  // Late answers and scores: wait until every sent step has them, or the settle timeout.
  auto complete = [&] {
    int outputs = 0, scores = 0;
    for (const auto& c : out.queries) {
      outputs += !c.nominal.empty();
      scores += c.valid[kPerturbation];
    }
    return outputs >= sent && (!config_.collect_scores || scores >= sent);
  };
  const auto settle = clock::now() + config_.settle_timeout;
  while (!stopping_ && !complete() && clock::now() < settle) {
    std::this_thread::sleep_for(10ms);
    drain(robot, out.episode_id, out);
  }
  drain(robot, out.episode_id, out);
  if (!complete()) {
    int outputs = 0, scores = 0;
    for (const auto& c : out.queries) {
      outputs += !c.nominal.empty();
      scores += c.valid[kPerturbation];
    }
    out.notes.push_back(std::to_string(sent) + " observations sent, " + std::to_string(outputs) +
                        " policy outputs and " + std::to_string(scores) +
                        " uncertainty scores received (last step " + std::to_string(last_step) +
                        ")");
  }
  out.summarise(row.max_steps, config_.early_fraction);
  return out;
}

}  // namespace qualm::replay
