// Open-loop replay over DDS, like `ros2 bag play` for policies: a recorded episode's
// EpisodeEvent start, one Observation per recorded query step (decoded frames, proprio,
// instruction) and its EpisodeEvent end are published as a replay robot, so running
// qualm-policy and qualm-uncertainty services process them. The replayer listens to
// PolicyOutput, Uncertainty and FailureAlert of that robot and returns what came back
// for the episode (a CandidateEpisode for the compare report).
//
// The replay robot id defaults to "replay-<recorded robot>" and each replayed episode id
// is "<recorded id>-replay-<unix ms>[-<loop>]", so live robots are not confused and the
// storage service keeps replays apart from the originals.
//
// Thread-safety: one thread uses a Replayer; the Participant must outlive it.
#pragma once

#include "replay/compare.hpp"
#include "replay/recording.hpp"
#include "services/common/dds.hpp"

#include <atomic>
#include <chrono>
#include <string>

namespace qualm::replay {

struct DdsReplayConfig {
  double rate_hz = 0;  // observations per second; 0 = lock-step (wait for each answer)
  std::chrono::milliseconds answer_timeout{5000};  // lock-step: per observation
  std::chrono::milliseconds settle_timeout{3000};  // after the end: late scores
  std::chrono::milliseconds discovery_timeout{10000};
  int start_offset = 0;         // skip the first N query steps of each episode
  std::string robot_id;         // empty: "replay-<recorded robot id>"
  std::string run_tag;          // in episode ids; empty: unix milliseconds at construction
  bool collect_scores = true;   // wait for Uncertainty / FailureAlert (--compare)
  double early_fraction = 0.7;  // the uncertainty service's early cut (for the report)
};

class Replayer {
 public:
  Replayer(dds::Participant& participant, DdsReplayConfig config);

  /// Waits until a policy service (and, when collecting scores, an uncertainty service)
  /// has matched; throws std::runtime_error naming the domain when none does in time.
  void wait_for_services();
  /// Publishes one episode and returns what the services answered. `loop` (0-based) is
  /// appended to the episode id when > 0. Throws std::runtime_error if the recording has
  /// a step without frames.
  CandidateEpisode replay(const RecordedEpisode& recorded, int loop = 0);
  void stop() { stopping_ = true; }

  std::string robot_id_for(const RecordedEpisode& recorded) const;
  std::string episode_id_for(const RecordedEpisode& recorded, int loop) const;

 private:
  void drain(const std::string& robot, const std::string& episode, CandidateEpisode& out);

  DdsReplayConfig config_;
  int domain_id_ = 0;
  dds::Writer<topics::EpisodeEvent> events_;
  dds::Writer<topics::Observation> observations_;
  dds::Reader<topics::PolicyOutput> outputs_;
  dds::Reader<topics::Uncertainty> uncertainty_;
  dds::Reader<topics::FailureAlert> alerts_;
  std::atomic<bool> stopping_{false};
};

}  // namespace qualm::replay
