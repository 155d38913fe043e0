// qualm::demos — expert demonstration datasets: what `qualm dataset` writes and
// `qualm train` reads.
//
// A dataset is a list of demonstrations; each demonstration is one expert episode on a
// nominal scene with a training instruction. The file format is documented in
// docs/dataset.md (implemented in demos/dataset.cpp). This header is the contract between
// `qualm dataset`, which records the simulator's expert (writer), and the model trainer
// (reader). It is a library of its own, depending on neither qualm::sim nor qualm::model,
// so the trainer includes no simulator header and the simulator nothing of training:
// keep it small and stable.
#pragma once

#include <array>
#include <cstdint>
#include <string>
#include <vector>

namespace qualm::demos {

/// One control step of a demonstration (20 Hz).
struct DemoStep {
  std::vector<std::uint8_t> agentview;  // U8 [height, width, 3] RGB, row-major
  std::vector<std::uint8_t> wrist;      // U8 [height, width, 3] RGB, row-major
  std::array<float, 8> proprio{};       // EEF position 3, EEF axis-angle 3, 2 finger positions
  std::array<float, 7> action{};        // delta pos 3, delta rot 3, gripper; each in [-1, 1]
  std::array<float, 3> waypoint{};      // the expert's waypoint minus the TCP, metres (if any)
};

/// One expert episode.
struct Demo {
  std::string suite;        // nominal suite name: spatial | object | goal | long
  int task = 0;             // task index within the suite
  std::uint64_t seed = 0;   // episode seed (initial state and expert noise)
  std::string instruction;  // the training instruction used for this episode
  int image_width = 64;
  int image_height = 64;
  bool success = false;  // the expert's outcome (datasets normally keep successes only)
  // What `action` holds: "clean" (the expert's action before its noise, while the noisy
  // one was executed) or "executed" (the noisy action; files written before labels had a
  // name hold this).
  std::string label = "clean";
  // Whether steps carry the expert's waypoint (sim::Expert::last_waypoint; files written
  // before it was recorded do not, and read with zeros).
  bool has_waypoints = false;
  std::vector<DemoStep> steps;
};

/// Appends demonstrations to a dataset file, creating it with a header if absent.
/// Each demo is flushed as it is written, so an interrupted run loses at most one demo.
/// Not thread-safe.
class DatasetWriter {
 public:
  /// Opens or creates `path`. Throws std::runtime_error naming the file and the reason
  /// if it exists but is not a Qualm dataset or has other image dimensions.
  DatasetWriter(const std::string& path, int image_width, int image_height);
  ~DatasetWriter();
  DatasetWriter(const DatasetWriter&) = delete;
  DatasetWriter& operator=(const DatasetWriter&) = delete;

  void append(const Demo& demo);
  /// Number of demos in the file (including those present before opening).
  int size() const;
  /// Whether a demo with this (suite, task, seed) is already in the file (for --resume).
  bool contains(const std::string& suite, int task, std::uint64_t seed) const;

 private:
  struct Impl;
  Impl* impl_;
};

/// Reads a whole dataset into memory. Throws std::runtime_error naming the file, the
/// demo index and byte offset when the file is truncated or corrupt.
std::vector<Demo> read_dataset(const std::string& path);

}  // namespace qualm::demos
