// The simulated world's changing state (like MuJoCo's mjData): Bullet bodies for the table,
// fixtures, graspable objects, the cabinet drawer and a floating parallel-jaw gripper.
//
// A World is built from a constant Scene (sim/scene.hpp) and a seed, which together fix the
// initial state bit for bit; step() advances it by one 20 Hz control step (12 physics steps
// at 240 Hz). Rebuilding a World from the same (scene, seed) and stepping it with the same
// actions reproduces every pose exactly (single-threaded Bullet, no wall clock).
//
// Gripper and grasp (docs/sim.md): the gripper is kinematic (its pose follows the commanded
// deltas); two kinematic fingers slide along the gripper's local y axis and stop when they
// touch something. While BOTH fingers touch the same object and the gripper is commanded
// to close, a helper constraint attaches the object to the palm; it is removed when the
// gripper opens, when its impulse exceeds a breaking threshold, or when the object slips
// more than 2 cm from where it was grasped. The drawer follows the palm along its axis
// under the same rule when both fingers hold its knob.
//
// Not thread-safe; one World per thread (Worlds are independent).
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include <Eigen/Geometry>

#include "sim/render.hpp"
#include "sim/scene.hpp"

namespace qualm::sim {

/// 7-D action, each in [-1, 1] (clipped): delta position x/y/z, delta rotation (only the
/// third, yaw about world z, is used; the gripper stays vertical), gripper (-1 open, +1 close).
using Action = std::array<float, 7>;

/// Control constants (LIBERO-like OSC scaling, reduced for learnability, see docs/sim.md).
struct Control {
  static constexpr float kPositionScale = 0.025f;  // metres per step at |a| = 1
  static constexpr float kYawScale = 0.25f;        // radians per step at |a| = 1
  static constexpr int kControlHz = 20;
  static constexpr int kPhysicsHz = 240;
  static constexpr int kSubsteps = kPhysicsHz / kControlHz;
  static constexpr float kFingerOpen = 0.045f;    // finger offset from centre, open
  static constexpr float kFingerClosed = 0.004f;  // fully closed
  static constexpr float kFingerSpeed = 0.12f;    // m/s per finger
  static constexpr float kDrawerMax = 0.13f;      // maximum drawer opening, metres
};

/// Pose of one graspable object.
struct ObjectState {
  std::string name;
  Eigen::Vector3f position;
  Eigen::Quaternionf orientation;
  Eigen::Vector3f velocity;
  float bottom_z = 0.f;  // lowest point (axis-aligned bounds)
};

/// A snapshot of where things are now (the expert's "true state").
struct WorldState {
  int step = 0;                       // control steps taken
  Eigen::Vector3f tcp;                // tool centre point, between the fingertips
  float yaw = 0.f;                    // gripper yaw (radians, wrapped to (-pi, pi])
  std::array<float, 2> finger{};      // finger offsets from the centre (metres)
  std::string grasped;                // object (or cabinet) held by the helper constraint, or ""
  std::vector<ObjectState> objects;   // same order as Scene::objects
  std::vector<float> drawer;          // opening of each fixture's drawer (0 if none)
  std::vector<Eigen::Vector3f> knob;  // world position of each cabinet's knob centre
};

class World {
 public:
  /// Samples the initial state from (scene, seed): object positions in their regions
  /// (rejection sampling so nothing overlaps), yaws, drawer openings. Keeps a copy of scene.
  World(const Scene& scene, std::uint64_t seed);
  ~World();
  World(const World&) = delete;
  World& operator=(const World&) = delete;

  /// One control step: the gripper moves by the scaled deltas (clamped to the workspace),
  /// fingers move toward open/closed, 12 physics steps run.
  void step(const Action& action);

  const Scene& scene() const;
  WorldState state() const;
  /// Proprio, 8-D: TCP position 3, gripper axis-angle 3 (0, 0, yaw), two finger offsets.
  std::array<float, 8> proprio() const;

  /// Whether a goal predicate holds now; success() = all of Scene::goal hold.
  bool holds(const Predicate& p) const;
  bool success() const;

  /// Everything to draw, in world coordinates (appends to out after clearing it).
  void render_items(std::vector<RenderItem>& out) const;
  Camera agentview_camera(int width, int height) const;
  Camera wrist_camera(int width, int height) const;

  /// Support-surface height of a fixture (plate top, bowl/basket floor, cabinet top).
  float surface_height(const std::string& fixture) const;
  /// Height of a container's rim (bowl/basket walls, drawer walls), world z.
  float rim_height(const std::string& fixture) const;
  /// World xy where an object should be dropped to end up in / on a fixture (for the
  /// drawer: the exposed part of the open drawer).
  Eigen::Vector2f drop_point(const std::string& fixture) const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace qualm::sim
