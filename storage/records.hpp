// What the episode database stores, as plain structs independent of DDS: the storage
// service converts topic samples into these, replay and tests build them directly.
#pragma once

#include <cstdint>
#include <string>
#include <variant>
#include <vector>

namespace qualm::storage {

struct EpisodeStartRecord {
  std::string episode_id, robot_id;
  std::string suite, shift;
  int task = 0;
  std::uint64_t seed = 0;
  std::string instruction;
  int max_steps = 0;
  std::string model_id;
  std::uint64_t stamp_ns = 0;
};

struct EpisodeEndRecord {
  std::string episode_id, robot_id;
  std::string outcome;  // success | failure | aborted
  int length = 0;
  std::string reason;
  std::uint64_t stamp_ns = 0;
};

/// One method's scores at one query (see uq::MonitorUpdate).
struct MethodScores {
  bool valid = true;
  double chunk = 0, window = 0, running_max = 0;
  double threshold = 0;  // +inf when uncalibrated
  bool alert = false;
};

struct StepRecord {
  std::string episode_id, robot_id;
  int step = 0, query = 0;
  std::uint64_t stamp_ns = 0;
  MethodScores perturbation, sampling;
  // valid = false where the uncertainty service did not score them (older services;
  // consistency at a query with no overlap; fused without a calibration reference).
  MethodScores consistency{.valid = false}, fused{.valid = false};
};

struct ChunkRecord {
  std::string episode_id, robot_id;
  int step = 0;
  std::string model_id, head;
  int horizon = 0, action_dim = 0, samples = 0;
  double sigma = 0, inference_ms = 0;
  std::vector<float> nominal, perturbed, sampled;  // [H,d], [K,H,d], [K,H,d] or empty
  std::uint64_t stamp_ns = 0;
  std::string build_isa, cpu_model;  // the policy's build (model/build_info.hpp); "" unknown
  int model_threads = 0;
};

struct FrameRecord {
  std::string camera;
  int width = 0, height = 0;
  std::vector<std::uint8_t> png;
};

struct ObservationRecord {
  std::string episode_id, robot_id;
  int step = 0;
  std::uint64_t stamp_ns = 0;
  std::vector<float> proprio;
  std::vector<FrameRecord> frames;  // may be empty (thinned)
};

struct AlertRecord {
  std::string episode_id, robot_id, method;
  int step = 0;
  double score = 0, threshold = 0, alpha = 0;
  std::uint64_t stamp_ns = 0;
};

/// A named counter to add to (e.g. samples the storage service could not recover).
struct CounterRecord {
  std::string name;
  std::int64_t delta = 0;
};

using Record = std::variant<EpisodeStartRecord, EpisodeEndRecord, StepRecord, ChunkRecord,
                            ObservationRecord, AlertRecord, CounterRecord>;

}  // namespace qualm::storage
