// The scripted expert: solves any task from the true world state with waypoints
// (approach above, descend, close, lift, move, descend, open, retreat; drawers: grasp the
// knob, pull or push), retrying when an object slips or a stage's predicate fails. Small
// seeded Gaussian noise is added to its actions so demonstrations show recoveries; pushes,
// detours and missed grasps (ExpertConfig, all off by default) carry the executed path
// further off while the clean label still says how to get back.
// Deterministic for a given seed. Not thread-safe (one per episode).
#pragma once

#include <array>
#include <cstdint>
#include <memory>

#include "sim/world.hpp"

namespace qualm::sim {

struct ExpertConfig {
  float noise = 0.1f;        // std of the action noise while moving (position and yaw dims)
  float fine_noise = 0.03f;  // std while descending / grasping
  // Pushes: with probability push_rate per moving step (never while descending or
  // grasping), a constant velocity of push_strength in a random xy direction replaces the
  // executed action's xy for 1..push_steps steps. White noise of std `noise` is corrected
  // within a step or two, so demos stay within millimetres of the expert's path; a push
  // carries the arm centimetres off it, which is how far a learned policy drifts, and
  // the clean labels there say how to come back (DART with correlated noise).
  float push_rate = 0.f;
  float push_strength = 0.6f;  // action units (x kPositionScale metres per step)
  int push_steps = 6;          // longest push
  // Detours: with probability detour_rate per approach (above an object to grasp, above
  // the place to put it, above a drawer knob) the executed approach heads for a point
  // detour_min..detour_max metres off the true one, at the same height, and on arriving
  // there corrects to the true point before it descends. The labels stay the clean
  // expert's, toward the true point. A learned policy arrives above its target a
  // centimetre or two off (it aims near the task's mean placement); white noise and
  // pushes seldom leave the expert there, so without detours the demos never show the
  // wrist camera with the target off-centre at that moment, nor the correction.
  float detour_rate = 0.f;
  float detour_min = 0.015f;
  float detour_max = 0.04f;
  // Misses: with probability miss_rate per grasp of an object, the executed descent goes
  // to a point miss_min..miss_max metres beside the grasp point and closes there. The
  // labels stay the clean expert's (down onto the object). The expert then reopens, rises
  // and tries again; with misses on it retries as soon as its fingers have shut on
  // nothing (otherwise after 14 steps of closing, as before). A learned policy that
  // misses has never seen its fingers shut on nothing, so it carries on as if it held
  // the object.
  float miss_rate = 0.f;
  float miss_min = 0.025f;
  float miss_max = 0.045f;
  // Which of the two equivalent gripper yaws (they differ by pi) grasps a box. Off: the
  // one nearest the gripper's current yaw. A box grasped across its x side (the green
  // block: its narrow side is x) needs a quarter turn from the start yaw 0, and with its
  // own yaw drawn in +-0.4 rad "nearest" turns one way when the box leans left and the
  // other when it leans right: two opposite answers for nearly the same image, which a
  // learned policy averages to no turn and grasps across the wide side. On: the yaw
  // nearest kGraspYawReference, so the turn's direction is the same in every episode and
  // the target a continuous function of the box's yaw. Off by default: older datasets
  // are reproduced as they were.
  bool canonical_grasp_yaw = false;
  static constexpr float kGraspYawReference = 0.5f;  // radians, between 0 and the turn
};

class Expert {
 public:
  explicit Expert(std::uint64_t seed, ExpertConfig config = {});
  ~Expert();
  Expert(Expert&&) noexcept;
  Expert& operator=(Expert&&) noexcept;

  /// The next action for this world (plans on the first call), with its seeded noise.
  Action act(const World& world);
  /// Plans from the world as it is now, for an expert that takes over an episode a learned
  /// policy has been driving (`qualm dataset --takeover-model`): stages whose goals already
  /// hold are skipped, pick-and-place ones too (a fresh plan would pick up an object the
  /// policy has already put down), and a grasp the policy holds on the first open stage's
  /// object or drawer knob is kept, that stage starting at its lift or pull (a fresh plan
  /// would open the fingers and let go). Call before the first act(); an ordinary episode
  /// never calls it, so demonstrations are unchanged.
  void take_over(const World& world);
  /// The last act()'s action without the noise: the label a demonstration records while
  /// the noisy action is executed (DART: the noise shows the learner off-path states,
  /// the clean label says how to recover from them).
  const Action& last_clean_action() const;
  /// Where the last act() drove the TCP: its waypoint minus the TCP position, metres,
  /// world frame (before noise and the speed limit). Unlike the action, which saturates
  /// at full speed a few centimetres out, this follows the target object's exact position
  /// at every distance: the auxiliary training target that makes a policy locate it.
  const std::array<float, 3>& last_waypoint() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace qualm::sim
