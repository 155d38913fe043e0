// The episode runner: one (suite, shift, task, seed) from start to success or max steps.
// This is what a policy drives (the expert, a learned VLA, a DDS robot bridge):
//
//   qualm::sim::SceneLibrary lib(qualm::sim::default_scene_directory());
//   qualm::sim::Episode ep(lib, "goal-env", /*task=*/2, /*seed=*/7, {64, 64});
//   while (!ep.done()) {
//     const auto& obs = ep.observation();   // agentview, wrist, proprio, instruction
//     auto chunk = policy(obs);              // e.g. 8 actions; execute 4, then re-query
//     for (int i = 0; i < 4 && !ep.done(); ++i) ep.step(chunk[i]);
//   }
//   bool ok = ep.success();
//
// The same (suite name, task, seed) and the same actions give the same observations and
// outcome bit for bit. Not thread-safe; one Episode per thread.
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "sim/render.hpp"
#include "sim/scene.hpp"
#include "sim/world.hpp"

namespace qualm::sim {

/// Observation images: both cameras, width x height in [1, 256].
struct ObsConfig {
  int width = 64;
  int height = 64;
};

struct Observation {
  Rgb8Image agentview;             // U8 [height, width, 3]
  Rgb8Image wrist;                 // U8 [height, width, 3]
  std::array<float, 8> proprio{};  // TCP position 3, axis-angle 3, finger offsets 2
  std::string instruction;
  int step = 0;
};

struct StepResult {
  bool done = false;     // success or max steps reached
  bool success = false;  // all goal predicates hold
  int step = 0;          // control steps taken so far
};

class Episode {
 public:
  /// Resolves the suite name (e.g. "goal-pos+env") and builds the world. Throws
  /// std::invalid_argument for an unknown suite/shift/task or a bad ObsConfig.
  Episode(const SceneLibrary& library, const std::string& suite_name, int task, std::uint64_t seed,
          ObsConfig config = {});
  Episode(const Scene& scene, std::uint64_t seed, ObsConfig config = {});
  ~Episode();
  Episode(Episode&&) noexcept;
  Episode& operator=(Episode&&) noexcept;

  /// The observation of the current state (rendered on first call after each step).
  const Observation& observation();
  /// Applies one action (clipped to [-1, 1]); a no-op once done().
  StepResult step(const Action& action);

  bool done() const;
  bool success() const;
  int steps() const;
  int max_steps() const;
  std::uint64_t seed() const;
  const std::string& instruction() const;
  const Scene& scene() const;
  const World& world() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

/// Renders both cameras of a world (used by Episode; exposed for tools and benchmarks).
void render_observation(const World& world, Renderer& renderer, ObsConfig config,
                        std::vector<RenderItem>& scratch, Observation& out);

}  // namespace qualm::sim
