// Scenes: what a simulated world IS (constant, like MuJoCo's mjModel), loaded from the data
// files in scenes/ (schema: docs/scenes.md) and modified by shifts.
//
// A suite name is "base[-shift[+shift...]]", e.g. "goal", "goal-env", "goal-pos+env".
// SceneLibrary::scene(suite_name, task) resolves it to a Scene: fixtures, graspable objects
// with their placement regions, the environment (table, lighting, distractors), the goal
// predicates and the instructions. Where things ARE at a given time is sim::World's business
// (sim/world.hpp); a Scene never changes while an episode runs.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include <Eigen/Core>

#include "sim/render.hpp"

namespace qualm::sim {

/// A rectangle on the table from which an object's initial xy is sampled. If relative_to
/// names a fixture, lo/hi are offsets from that fixture's position (so moving the fixture
/// moves the region). support names the fixture the object rests on or in ("" = table).
struct Region {
  std::string relative_to;
  Eigen::Vector2f lo{0.f, 0.f}, hi{0.f, 0.f};  // metres, world x/y (or offsets)
  std::string support;
};

/// A graspable rigid object.
struct ObjectSpec {
  std::string name;  // unique in the scene (e.g. "can_a")
  std::string kind;  // catalogue entry (e.g. "black_can"); words used by instructions
  Shape shape = Shape::Box;
  Eigen::Vector3f size{0.02f, 0.02f, 0.02f};  // as RenderItem::size (half extents etc.)
  Material material;
  float mass = 0.1f;  // kg
  Region region;
  Eigen::Vector2f yaw_range{-0.4f, 0.4f};  // radians, sampled uniformly
};

enum class FixtureType { Plate, Bowl, Basket, Cabinet, Distractor };

/// A static piece of furniture (the cabinet's drawer is the one moving part).
struct FixtureSpec {
  std::string name;
  FixtureType type = FixtureType::Plate;
  Eigen::Vector2f pos{0.f, 0.f};  // world x/y of its centre; it stands on the table
  Material material;
  float drawer_open = 0.f;  // cabinet: initial drawer opening in metres (0 = closed)
  // Distractor only: its one primitive (it stands on the table, bottom at z = 0).
  Shape shape = Shape::Box;
  Eigen::Vector3f size{0.03f, 0.03f, 0.1f};
};

enum class PredicateType { On, In, Near, DrawerOpen, DrawerClosed };

/// A success predicate: on(a, b), in(a, b), near(a, region b), drawer_open(a),
/// drawer_closed(a). A task succeeds when all its predicates hold at the same step.
struct Predicate {
  PredicateType type = PredicateType::On;
  std::string a, b;
};

/// A named rectangle used by near(): centre = fixture position + offset.
struct NamedRegion {
  std::string name;
  std::string relative_to;  // fixture name, or "" for world coordinates
  Eigen::Vector2f offset{0.f, 0.f}, half{0.05f, 0.05f};
};

struct Environment {
  Material table;
  Lighting lighting;
};

/// Everything constant about one (suite, shift, task).
struct Scene {
  std::string suite;                // base suite: spatial | object | goal | long
  std::vector<std::string> shifts;  // applied shifts, in order (empty = nominal)
  std::string suite_name;           // as given, e.g. "goal-pos+env"
  int task_index = 0;
  std::string task_name;
  int max_steps = 300;
  std::vector<std::string> instructions;  // candidates; the episode picks one by seed
  bool unseen_instructions = false;       // true under the lang shift
  std::vector<FixtureSpec> fixtures;
  std::vector<ObjectSpec> objects;
  std::vector<NamedRegion> regions;
  std::vector<Predicate> goal;
  Environment env;

  /// nullptr if absent.
  const ObjectSpec* object(const std::string& name) const;
  const FixtureSpec* fixture(const std::string& name) const;
  const NamedRegion* region(const std::string& name) const;
  /// World xy centre of a named region.
  Eigen::Vector2f region_center(const NamedRegion& r) const;
};

/// "goal-pos+env" -> {"goal", {"pos", "env"}}. Throws std::invalid_argument if empty.
struct SuiteName {
  std::string base;
  std::vector<std::string> shifts;
};
SuiteName parse_suite_name(const std::string& name);

/// All scene files of a directory (scenes/): catalog.json, suite_*.json, shift_*.json.
/// Loading validates everything and throws std::runtime_error naming the file, the field
/// (a JSON path like tasks[2].goal[0].b) and the reason. Immutable after construction;
/// safe to share between threads.
class SceneLibrary {
 public:
  explicit SceneLibrary(const std::string& directory);
  ~SceneLibrary();
  SceneLibrary(SceneLibrary&&) noexcept;
  SceneLibrary& operator=(SceneLibrary&&) noexcept;

  std::vector<std::string> suites() const;  // base suites, sorted
  std::vector<std::string> shifts() const;  // shift names, sorted
  int num_tasks(const std::string& suite) const;
  /// Throws std::invalid_argument for an unknown suite/shift or a task out of range.
  Scene scene(const std::string& suite_name, int task) const;
  /// A fingerprint (16 hex digits) of the files that define `suite_name`: the catalogue,
  /// its suite file and its shift files, as parsed, descriptions left out. Equal digests
  /// mean the same scenes; `qualm eval run` keeps it in run.json so a resumed run cannot
  /// mix episodes of two versions of a suite. Throws std::invalid_argument as scene().
  std::string digest(const std::string& suite_name) const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

/// Where the shipped scene files are: install::scene_dir() (install/paths.hpp says the
/// order: $QUALM_DATA_DIR, $QUALM_SOURCE_DIR, an installed prefix, the source tree).
std::string default_scene_directory();

}  // namespace qualm::sim
