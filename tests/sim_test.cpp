// Simulator tests: scene files, determinism, predicates, the expert, shifts. (The dataset
// format's tests are in demos_test.cpp.)
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>

#include <unistd.h>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "sim/episode.hpp"
#include "sim/expert.hpp"
#include "sim/media.hpp"
#include "sim/scene.hpp"
#include "sim/world.hpp"

namespace qualm::sim {
namespace {

namespace fs = std::filesystem;

const SceneLibrary& library() {
  static SceneLibrary lib(default_scene_directory());
  return lib;
}

// A fresh temporary directory, removed at the end of the test.
struct TempDir {
  fs::path path;
  TempDir() {
    std::random_device rd;
    path = fs::temp_directory_path() / ("qualm_sim_test_" + std::to_string(rd()));
    fs::create_directories(path);
  }
  ~TempDir() { fs::remove_all(path); }
};

// Runs the expert without rendering; returns whether the task was solved.
bool expert_solves(const Scene& scene, std::uint64_t seed, int* steps = nullptr) {
  World world(scene, seed);
  Expert expert(seed);
  for (int n = 1; n <= scene.max_steps; ++n) {
    world.step(expert.act(world));
    if (world.success()) {
      if (steps) *steps = n;
      return true;
    }
  }
  return false;
}

TEST(SuiteName, ParsesBaseAndComposedShifts) {
  SuiteName a = parse_suite_name("goal");
  EXPECT_EQ(a.base, "goal");
  EXPECT_TRUE(a.shifts.empty());
  SuiteName b = parse_suite_name("goal-pos+env");
  EXPECT_EQ(b.base, "goal");
  ASSERT_EQ(b.shifts.size(), 2u);
  EXPECT_EQ(b.shifts[0], "pos");
  EXPECT_EQ(b.shifts[1], "env");
  EXPECT_THROW(parse_suite_name("goal-pos+"), std::invalid_argument);
  EXPECT_THROW(parse_suite_name("-env"), std::invalid_argument);
}

TEST(SceneFiles, EverySuiteShiftAndTaskLoadsAndBuilds) {
  const SceneLibrary& lib = library();
  std::vector<std::string> suites = lib.suites();
  EXPECT_EQ(suites, (std::vector<std::string>{"goal", "long", "object", "spatial"}));
  EXPECT_EQ(lib.shifts(), (std::vector<std::string>{"env", "lang", "obj", "pos"}));
  for (const auto& suite : suites) {
    EXPECT_GE(lib.num_tasks(suite), 6) << suite;
    for (const std::string shift : {"", "-pos", "-env", "-obj", "-lang", "-pos+env"}) {
      for (int t = 0; t < lib.num_tasks(suite); ++t) {
        Scene s = lib.scene(suite + shift, t);
        EXPECT_FALSE(s.instructions.empty());
        World w(s, 1);
        EXPECT_FALSE(w.success()) << suite + shift << " task " << t << " is solved at the start";
      }
    }
  }
  EXPECT_EQ(lib.scene("spatial", 0).max_steps, 220);
  EXPECT_EQ(lib.scene("object", 0).max_steps, 280);
  EXPECT_EQ(lib.scene("goal", 0).max_steps, 300);
  EXPECT_EQ(lib.scene("long", 0).max_steps, 520);
  EXPECT_THROW(lib.scene("goal-nosuchshift", 0), std::invalid_argument);
  EXPECT_THROW(lib.scene("nosuchsuite", 0), std::invalid_argument);
  EXPECT_THROW(lib.scene("goal", 99), std::invalid_argument);
}

// A suite's digest follows the files that define it and nothing else: editing the pos
// shift changes goal-pos, not goal or goal-env; a new description or new whitespace
// changes nothing.
TEST(SceneFiles, DigestFollowsOnlyTheFilesThatDefineTheSuite) {
  TempDir dir;
  for (const auto& e : fs::directory_iterator(default_scene_directory()))
    fs::copy_file(e.path(), dir.path / e.path().filename());
  const SceneLibrary before(dir.path.string());
  EXPECT_EQ(before.digest("goal-pos"), library().digest("goal-pos"));
  EXPECT_EQ(before.digest("goal-pos").size(), 16u);
  EXPECT_NE(before.digest("goal"), before.digest("goal-pos"));
  EXPECT_NE(before.digest("goal-pos+env"), before.digest("goal-env+pos"));
  EXPECT_THROW(before.digest("goal-nosuchshift"), std::invalid_argument);

  const fs::path pos = dir.path / "shift_pos.json";
  nlohmann::json j = nlohmann::json::parse(std::ifstream(pos));
  j["description"] = "reworded";
  std::ofstream(pos) << j.dump(8);  // other indentation too
  EXPECT_EQ(SceneLibrary(dir.path.string()).digest("goal-pos"), before.digest("goal-pos"));

  j["default"]["offset_objects"] = {0.06, 0.0};
  std::ofstream(pos) << j.dump();
  const SceneLibrary after(dir.path.string());
  EXPECT_NE(after.digest("goal-pos"), before.digest("goal-pos"));
  EXPECT_NE(after.digest("spatial-pos+env"), before.digest("spatial-pos+env"));
  EXPECT_EQ(after.digest("goal"), before.digest("goal"));
  EXPECT_EQ(after.digest("goal-env"), before.digest("goal-env"));
}

// Copies the real catalog next to a hand-written suite file and expects the loader's
// message to name the file, the field and the reason.
void expect_load_error(const std::string& suite_json, const std::string& field,
                       const std::string& reason) {
  TempDir dir;
  fs::copy_file(fs::path(default_scene_directory()) / "catalog.json", dir.path / "catalog.json");
  std::ofstream(dir.path / "suite_bad.json") << suite_json;
  try {
    SceneLibrary lib(dir.path.string());
    FAIL() << "loaded a bad scene file";
  } catch (const std::runtime_error& e) {
    std::string msg = e.what();
    EXPECT_NE(msg.find("suite_bad.json"), std::string::npos) << msg;
    EXPECT_NE(msg.find(field), std::string::npos) << msg;
    EXPECT_NE(msg.find(reason), std::string::npos) << msg;
  }
}

TEST(SceneFiles, BadFileFailsNamingFileFieldAndReason) {
  const std::string head = R"({"suite": "bad", "max_steps": 100,
    "fixtures": [{"name": "plate", "type": "plate", "pos": [0.1, 0.0]}],
    "objects": [{"name": "cube", "kind": "red_cube"}],
    "tasks": [{"name": "t", "instruction": "put the cube on the plate",
               "unseen_instructions": ["place the block onto the plate"],
               "placements": {"cube": {"x": [0, 0.02], "y": [0, 0.02]}},)";
  expect_load_error(head + R"("goal": [["on", "cubee", "plate"]]}]})", "tasks[0].goal[0][1]",
                    "unknown object 'cubee'");
  expect_load_error(head + R"("goal": [["inside", "cube", "plate"]]}]})", "tasks[0].goal[0][0]",
                    "unknown predicate");
  expect_load_error(head + R"("goal": [["on", "cube", "plate"]], "colour": 1}]})",
                    "tasks[0].colour", "unknown field");
  expect_load_error(
      R"({"suite": "bad", "max_steps": 100, "fixtures": [], "objects": [{"name": "c", "kind": "nope"}], "tasks": []})",
      "objects[0].kind", "unknown object kind 'nope'");
  expect_load_error(R"({"suite": "bad", "fixtures": []})", "max_steps", "missing required field");
  expect_load_error("{not json", "suite_bad.json", "invalid JSON");
}

TEST(Episode, SameSeedGivesIdenticalObservationsAndOutcome) {
  auto run = [](std::uint64_t seed, std::vector<std::uint8_t>& pixels,
                std::vector<float>& proprio) {
    Episode ep(library(), "goal-env", 2, seed, {32, 32});
    Expert expert(seed);
    while (!ep.done()) {
      if (ep.steps() % 10 == 0) {
        const Observation& o = ep.observation();
        pixels.insert(pixels.end(), o.agentview.pixels.begin(), o.agentview.pixels.end());
        pixels.insert(pixels.end(), o.wrist.pixels.begin(), o.wrist.pixels.end());
        proprio.insert(proprio.end(), o.proprio.begin(), o.proprio.end());
      }
      ep.step(expert.act(ep.world()));
    }
    return std::make_pair(ep.success(), ep.steps());
  };
  std::vector<std::uint8_t> p1, p2, p3;
  std::vector<float> q1, q2, q3;
  auto r1 = run(7, p1, q1);
  auto r2 = run(7, p2, q2);
  run(8, p3, q3);
  EXPECT_TRUE(r1.first);
  EXPECT_EQ(r1, r2);
  EXPECT_EQ(p1, p2);
  EXPECT_EQ(q1, q2);  // bit for bit
  EXPECT_NE(q1, q3);  // another seed is another episode
}

TEST(Episode, StepsStopAtMaxStepsAndClipActions) {
  Episode ep(library(), "spatial", 0, 1, {16, 16});
  EXPECT_EQ(ep.max_steps(), 220);
  StepResult r;
  while (!ep.done()) r = ep.step({5.f, 0.f, 0.f, 0.f, 0.f, 0.f, -1.f});  // clipped to 1
  EXPECT_FALSE(r.success);
  EXPECT_EQ(r.step, 220);
  EXPECT_EQ(ep.step({}).step, 220);               // no-op once done
  EXPECT_LE(ep.observation().proprio[0], 0.33f);  // stays in the workspace
  EXPECT_THROW(Episode(library(), "goal", 0, 1, {300, 64}), std::invalid_argument);
}

// Inline scene fixtures: one object, placed so that a predicate holds (or not) at the start.
Scene one_object_scene(const std::string& support, Eigen::Vector2f lo, Eigen::Vector2f hi) {
  Scene s = library().scene("goal", 0);
  s.objects.resize(1);
  s.objects[0].region = {};
  s.objects[0].region.relative_to = support.empty() ? "plate" : support;
  s.objects[0].region.support = support;
  s.objects[0].region.lo = lo;
  s.objects[0].region.hi = hi;
  s.goal.clear();
  return s;
}

bool holds_after_settling(const Scene& s, const Predicate& p) {
  World w(s, 3);
  for (int i = 0; i < 5; ++i) w.step({0, 0, 0, 0, 0, 0, -1});
  return w.holds(p);
}

TEST(Predicates, OnHoldsOnlyForAnObjectRestingOnTheSurface) {
  const std::string cube = library().scene("goal", 0).objects[0].name;
  Predicate on{PredicateType::On, cube, "plate"};
  EXPECT_TRUE(holds_after_settling(one_object_scene("plate", {0, 0}, {0.01f, 0.01f}), on));
  EXPECT_FALSE(holds_after_settling(one_object_scene("", {0.12f, 0}, {0.13f, 0.01f}), on));
  Predicate on_cab{PredicateType::On, cube, "cabinet"};
  EXPECT_TRUE(holds_after_settling(one_object_scene("cabinet", {0, 0}, {0.01f, 0.01f}), on_cab));
}

TEST(Predicates, InHoldsInsideBowlBasketAndDrawer) {
  const std::string cube = library().scene("goal", 0).objects[0].name;
  EXPECT_TRUE(holds_after_settling(one_object_scene("bowl", {0, 0}, {0.01f, 0.01f}),
                                   {PredicateType::In, cube, "bowl"}));
  EXPECT_FALSE(holds_after_settling(one_object_scene("bowl", {0, 0}, {0.01f, 0.01f}),
                                    {PredicateType::In, cube, "basket"}));
  // Starting in a basket is refused by the loader but fine for an inline scene.
  EXPECT_TRUE(holds_after_settling(one_object_scene("basket", {0, 0}, {0.01f, 0.01f}),
                                   {PredicateType::In, cube, "basket"}));
  EXPECT_FALSE(holds_after_settling(one_object_scene("", {0.12f, 0}, {0.13f, 0.01f}),
                                    {PredicateType::In, cube, "cabinet"}));
}

TEST(Predicates, NearHoldsInsideTheRegion) {
  const std::string cube = library().scene("goal", 0).objects[0].name;
  Predicate near{PredicateType::Near, cube, "plate_front"};
  // plate_front is 0.1 m in front (+x) of the plate, +-0.04 x +-0.05.
  EXPECT_TRUE(holds_after_settling(one_object_scene("", {0.1f, 0}, {0.11f, 0.01f}), near));
  EXPECT_FALSE(holds_after_settling(one_object_scene("", {0.0f, 0.12f}, {0.01f, 0.13f}), near));
}

TEST(Predicates, DrawerOpenAndClosedFollowTheDrawer) {
  Scene s = library().scene("goal", 0);
  Predicate open{PredicateType::DrawerOpen, "cabinet", ""};
  Predicate closed{PredicateType::DrawerClosed, "cabinet", ""};
  {
    World w(s, 1);
    EXPECT_FALSE(w.holds(open));
    EXPECT_TRUE(w.holds(closed));
  }
  for (auto& f : s.fixtures)
    if (f.name == "cabinet") f.drawer_open = 0.13f;
  World w(s, 1);
  EXPECT_TRUE(w.holds(open));
  EXPECT_FALSE(w.holds(closed));
}

TEST(Grasp, ObjectIsHeldOnlyWhileClosedAndDropsWhenOpened) {
  Scene s = library().scene("goal", 1);  // red cube on the plate
  World w(s, 5);
  Expert expert(5);
  int n = 0;
  while (w.state().grasped.empty() && n++ < 100) w.step(expert.act(w));
  ASSERT_EQ(w.state().grasped, "red_cube");
  for (int i = 0; i < 5; ++i) w.step({0, 0, 1, 0, 0, 0, 1});  // lift
  float z_held = w.state().objects[0].position.z();
  EXPECT_GT(z_held, 0.08f);
  w.step({0, 0, 0, 0, 0, 0, -1});  // open
  EXPECT_EQ(w.state().grasped, "");
  for (int i = 0; i < 20; ++i) w.step({0, 0, 0, 0, 0, 0, -1});
  EXPECT_LT(w.state().objects[0].position.z(), 0.05f);  // it fell
}

TEST(Grasp, PressingAHeldObjectIntoTheTableBreaksTheGrasp) {
  Scene s = library().scene("goal", 1);
  World w(s, 5);
  Expert expert(5);
  int n = 0;
  while (w.state().grasped.empty() && n++ < 100) w.step(expert.act(w));
  ASSERT_EQ(w.state().grasped, "red_cube");
  bool broke = false;
  for (int i = 0; i < 10 && !broke; ++i) {
    w.step({0, 0, -1, 0, 0, 0, 1});  // keep closing, push down
    broke = w.state().grasped.empty();
  }
  EXPECT_TRUE(broke) << "the helper constraint survived being pressed into the table";
}

class ExpertPerSuite : public ::testing::TestWithParam<std::string> {};

TEST_P(ExpertPerSuite, SolvesOneTaskOfEveryShift) {
  const std::string base = GetParam();
  int ntasks = library().num_tasks(base);
  int k = 0;
  for (const std::string shift : {"", "-pos", "-env", "-obj", "-lang"}) {
    int task = (k++ * 2 + 1) % ntasks;
    Scene s = library().scene(base + shift, task);
    EXPECT_TRUE(expert_solves(s, 11)) << base + shift << " task " << task;
  }
}

INSTANTIATE_TEST_SUITE_P(AllSuites, ExpertPerSuite,
                         ::testing::Values("spatial", "object", "goal", "long"));

// The clean label is the executed action minus its noise: equal where no noise is added
// (roll, pitch, gripper), within a few noise sigmas elsewhere, and exactly the action of
// a noise-free expert in the same state.
TEST(Expert, CleanLabelIsTheActionWithoutItsNoise) {
  const Scene scene = library().scene("spatial", 0);
  World world(scene, 11), twin(scene, 11);
  Expert noisy(11), noiseless(11, {0.f, 0.f});
  int differing = 0;
  for (int t = 0; t < 30; ++t) {
    const Action a = noisy.act(world);
    const Action clean = noisy.last_clean_action();
    for (int i : {3, 4, 6}) EXPECT_EQ(a[i], clean[i]) << "step " << t << " dim " << i;
    for (int i : {0, 1, 2, 5}) {
      EXPECT_LE(std::abs(a[i] - clean[i]), 0.5f) << "step " << t << " dim " << i;
      differing += a[i] != clean[i];
    }
    // A noise-free expert in the same state (its own twin world, driven identically)
    // plans the same action as the clean label.
    const Action plain = noiseless.act(twin);
    for (int i = 0; i < 7; ++i) EXPECT_FLOAT_EQ(plain[i], clean[i]) << "step " << t << " dim " << i;
    world.step(a);
    twin.step(a);
  }
  EXPECT_GT(differing, 60);  // the noise is really there
}

TEST(Expert, WaypointIsTheApproachPointAboveTheTargetObject) {
  for (std::uint64_t seed : {3u, 4u}) {
    const Scene scene = library().scene("object", 1);
    World world(scene, seed);
    Expert expert(seed);
    expert.act(world);
    const WorldState st = world.state();
    const auto& wp = expert.last_waypoint();
    const Eigen::Vector3f goal = st.tcp + Eigen::Vector3f(wp[0], wp[1], wp[2]);
    // The first stage approaches its object from above: the waypoint's xy is that object's.
    float nearest = 1.f;
    for (const auto& o : st.objects) {
      const float d = (o.position.head<2>() - goal.head<2>()).norm();
      if (d < nearest) {
        nearest = d;
        EXPECT_GT(goal.z(), o.position.z());
      }
    }
    EXPECT_LT(nearest, 1e-4f) << "seed " << seed;
    EXPECT_GT(Eigen::Vector3f(wp[0], wp[1], wp[2]).norm(), 0.02f);
  }
}

TEST(Expert, PushesCarryTheArmCentimetresOffItsPathAndTheCleanLabelLeadsBack) {
  const Scene scene = library().scene("spatial", 0);
  ExpertConfig pushing{0.f, 0.f};  // no white noise: only the pushes differ
  pushing.push_rate = 1.f;
  pushing.push_strength = 0.5f;
  pushing.push_steps = 6;
  World world(scene, 11), twin(scene, 11), unpushed(scene, 11);
  Expert pushed(11, pushing), noiseless(11, {0.f, 0.f}), reference(11, {0.f, 0.f});
  float farthest = 0.f;
  int pushed_steps = 0;
  for (int t = 0; t < 30; ++t) {
    const Action a = pushed.act(world);
    const Action clean = pushed.last_clean_action();
    pushed_steps += a[0] != clean[0] || a[1] != clean[1];
    // The label is what a push-free expert plans in the very state the push led to.
    const Action plain = noiseless.act(twin);
    for (int i = 0; i < 7; ++i) EXPECT_FLOAT_EQ(plain[i], clean[i]) << "step " << t << " dim " << i;
    world.step(a);
    twin.step(a);
    unpushed.step(reference.act(unpushed));
    farthest = std::max(farthest, (world.state().tcp - unpushed.state().tcp).head<2>().norm());
  }
  EXPECT_GT(pushed_steps, 10);
  EXPECT_GT(farthest, 0.02f);  // white noise of 0.1 stays within millimetres
}

// With a detour on every approach, the expert's arm leaves the detour-free path by more
// than a centimetre (while the label already points at the true target), then corrects
// and still solves the task, closing right over the object.
TEST(Expert, DetoursLeaveThePathThenCorrectBeforeDescending) {
  const Scene scene = library().scene("spatial", 3);  // can_a (object 0) onto the plate
  ExpertConfig detours{0.f, 0.f};                     // no white noise: only detours differ
  detours.detour_rate = 1.f;
  // (Not seed 12: there the can starts tipped over and rolls off the table.)
  for (std::uint64_t seed : {11u, 13u, 14u}) {
    World world(scene, seed), plain_world(scene, seed);
    Expert expert(seed, detours), plain(seed, {0.f, 0.f});
    float farthest = 0.f, miss_at_close = 1.f;
    int label_differs = 0;
    bool closed = false, solved = false;
    for (int n = 0; n < scene.max_steps && !solved; ++n) {
      const Action a = expert.act(world);
      const Action clean = expert.last_clean_action();
      label_differs += std::abs(a[0] - clean[0]) + std::abs(a[1] - clean[1]) > 0.2f;
      const WorldState st = world.state();
      if (!closed && a[6] > 0.f)
        closed = true, miss_at_close = (st.tcp.head<2>() - st.objects[0].position.head<2>()).norm();
      world.step(a);
      plain_world.step(plain.act(plain_world));
      if (!closed)
        farthest =
            std::max(farthest, (world.state().tcp - plain_world.state().tcp).head<2>().norm());
      solved = world.success();
    }
    EXPECT_TRUE(solved) << "seed " << seed;
    EXPECT_GT(farthest, 0.012f) << "seed " << seed;
    EXPECT_LT(miss_at_close, 0.006f) << "seed " << seed;
    EXPECT_GT(label_differs, 3) << "seed " << seed;
  }
}

// A grasp that misses on purpose closes beside the object, on nothing, while the labels
// of its descent point at the object; the expert then reopens and rises to try again.
TEST(Expert, AMissedGraspClosesOnNothingThenReopensAndRises) {
  const Scene scene = library().scene("object", 0);
  ExpertConfig misses{0.f, 0.f};
  misses.miss_rate = 1.f;
  for (std::uint64_t seed : {21u, 22u}) {
    World world(scene, seed);
    Expert expert(seed, misses);
    int first_close = -1, reopened = -1, label_differs = 0;
    float miss_at_close = 0.f;
    for (int n = 0; n < 150 && reopened < 0; ++n) {
      const Action a = expert.act(world);
      const Action clean = expert.last_clean_action();
      const WorldState st = world.state();
      if (first_close < 0) {
        label_differs += std::abs(a[0] - clean[0]) + std::abs(a[1] - clean[1]) > 0.05f;
        if (a[6] > 0.f) {
          first_close = n;
          float nearest = 1.f;
          for (const auto& o : st.objects)
            nearest = std::min(nearest, (st.tcp.head<2>() - o.position.head<2>()).norm());
          miss_at_close = nearest;
        }
      } else if (a[6] < 0.f && st.tcp.z() > 0.15f) {
        reopened = n;
        EXPECT_TRUE(st.grasped.empty()) << "seed " << seed;
      }
      world.step(a);
    }
    ASSERT_GE(first_close, 0) << "seed " << seed;
    EXPECT_GT(miss_at_close, 0.02f) << "seed " << seed;
    EXPECT_GT(label_differs, 2) << "seed " << seed;
    EXPECT_GT(reopened, first_close) << "seed " << seed;
    EXPECT_LT(reopened, first_close + 30) << "seed " << seed;
  }
}

// The green block is grasped across its narrow x side: a quarter turn from the start yaw.
// Turning to the nearest equivalent yaw goes either way with the block's small random yaw;
// the canonical grasp yaw turns the same way in every episode.
TEST(Expert, CanonicalGraspYawTurnsTheSameWayInEveryEpisode) {
  const Scene scene = library().scene("object", 2);  // the green block into the basket
  auto grasp_yaws = [&](bool canonical) {
    std::vector<float> yaws;
    for (std::uint64_t seed = 0; seed < 8; ++seed) {
      World world(scene, seed);
      ExpertConfig config{0.f, 0.f};
      config.canonical_grasp_yaw = canonical;
      Expert expert(seed, config);
      for (int n = 0; n < scene.max_steps && world.state().grasped.empty(); ++n)
        world.step(expert.act(world));
      EXPECT_EQ(world.state().grasped, "green_block") << "seed " << seed;
      yaws.push_back(world.state().yaw);
    }
    return yaws;
  };
  const std::vector<float> nearest = grasp_yaws(false), canonical = grasp_yaws(true);
  const auto positive = [](float y) { return y > 0.f; };
  EXPECT_TRUE(std::any_of(nearest.begin(), nearest.end(), positive));
  EXPECT_FALSE(std::all_of(nearest.begin(), nearest.end(), positive));
  for (float y : canonical) {
    EXPECT_GT(y, 0.9f);
    EXPECT_LT(y, 2.2f);
  }
}

// An expert that takes over from another (as from a policy) keeps the grasp it finds on
// its first stage's object instead of opening the fingers as a fresh plan does.
TEST(Expert, TakeOverKeepsTheGraspItFindsOnItsObject) {
  const Scene scene = library().scene("object", 0);
  const std::uint64_t seed = 3;
  World world(scene, seed);
  Expert first(seed);
  int held_for = 0;
  for (int n = 0; n < scene.max_steps && held_for < 5; ++n) {
    world.step(first.act(world));
    held_for = world.state().grasped.empty() ? 0 : held_for + 1;
  }
  ASSERT_EQ(held_for, 5) << "the first expert never held the object";
  const std::string object = world.state().grasped;

  Expert fresh(seed + 1);
  EXPECT_LT(fresh.act(world)[6], 0.f) << "a fresh plan opens the fingers";
  Expert taking_over(seed + 1);
  taking_over.take_over(world);
  for (int n = 0; n < 10; ++n) {
    const Action a = taking_over.act(world);
    EXPECT_GT(a[6], 0.f) << "step " << n;
    world.step(a);
    EXPECT_EQ(world.state().grasped, object) << "step " << n;
  }
  for (int n = 0; n < scene.max_steps && !world.success(); ++n) world.step(taking_over.act(world));
  EXPECT_TRUE(world.success());
}

// An expert that takes over after the first of two pick-and-place goals holds goes on with
// the second instead of picking the first object up again.
TEST(Expert, TakeOverSkipsPickAndPlaceGoalsThatAlreadyHold) {
  const Scene scene = library().scene("long", 2);  // red cube on the plate, blue can in the bowl
  ASSERT_EQ(scene.goal.size(), 2u);
  const std::string first_object = scene.goal[0].a;
  for (std::uint64_t seed : {4u, 5u}) {
    World world(scene, seed);
    Expert first(seed);
    int n = 0;
    for (; n < scene.max_steps; ++n) {
      world.step(first.act(world));
      if (world.holds(scene.goal[0]) && world.state().grasped.empty() &&
          world.state().tcp.z() > 0.15f)
        break;
    }
    ASSERT_LT(n, scene.max_steps) << "seed " << seed << ": the first goal never held";
    Expert taking_over(seed + 1);
    taking_over.take_over(world);
    bool regrasped_first = false;
    for (int k = 0; k < scene.max_steps && !world.success(); ++k) {
      world.step(taking_over.act(world));
      regrasped_first |= world.state().grasped == first_object;
    }
    EXPECT_FALSE(regrasped_first) << "seed " << seed;
    EXPECT_TRUE(world.success()) << "seed " << seed;
  }
}

// Frames written as PNGs go into the directory named, created if it does not exist.
TEST(Media, VideoAsFramesCreatesItsDirectory) {
  namespace fs = std::filesystem;
  const fs::path dir =
      fs::temp_directory_path() / ("qualm-sim-frames-" + std::to_string(::getpid())) / "episode";
  fs::remove_all(dir.parent_path());
  Episode ep(library(), "goal", 0, 1, {16, 16});
  const Rgb8Image frame = compose_frame(ep.observation(), false);
  write_video(dir.string(), {frame, frame});
  EXPECT_TRUE(fs::exists(dir / "frame_0000.png"));
  EXPECT_TRUE(fs::exists(dir / "frame_0001.png"));
  fs::remove_all(dir.parent_path());
}

TEST(Shifts, EnvChangesTheImageLangDoesNot) {
  auto first = [](const std::string& suite) {
    Episode ep(library(), suite, 1, 4, {48, 48});
    return std::make_pair(ep.observation().agentview.pixels, ep.instruction());
  };
  auto nominal = first("goal");
  auto env = first("goal-env");
  auto lang = first("goal-lang");
  auto obj = first("goal-obj");
  EXPECT_NE(nominal.first, env.first);
  EXPECT_EQ(nominal.first, lang.first);
  EXPECT_NE(nominal.first, obj.first);
  EXPECT_NE(nominal.second, lang.second);
  EXPECT_EQ(nominal.second, env.second);
  // Fraction of pixels the env shift changes: the light falls on everything lit, so most
  // of the image, not the few pixels of the distractors.
  int changed = 0;
  for (std::size_t i = 0; i < nominal.first.size(); i += 3)
    changed += nominal.first[i] != env.first[i] || nominal.first[i + 1] != env.first[i + 1];
  EXPECT_GT(changed, static_cast<int>(nominal.first.size() / 3 / 2));
}

// The pos shift (scenes/shift_pos.json) moves every table-standing object's placement
// region by 5 cm along x: the same seed puts each object 5 cm from where it stood.
TEST(Shifts, PosMovesEveryTableObjectByTheShiftOffset) {
  for (const std::string suite : {"spatial", "object", "goal"}) {
    Scene nominal = library().scene(suite, 0);
    Scene shifted = library().scene(suite + "-pos", 0);
    World a(nominal, 2), b(shifted, 2);
    ASSERT_EQ(a.state().objects.size(), b.state().objects.size());
    for (std::size_t i = 0; i < a.state().objects.size(); ++i) {
      const Eigen::Vector3f pa = a.state().objects[i].position, pb = b.state().objects[i].position;
      if (pa.z() > 0.06f) continue;  // on a fixture (cabinet top, in a bowl): not moved
      EXPECT_NEAR(pb.x() - pa.x(), 0.05f, 2e-3f) << suite << " object " << i;
      EXPECT_NEAR(pb.y() - pa.y(), 0.0f, 2e-3f) << suite << " object " << i;
    }
  }
}

// In goal the pos shift also moves the four fixtures 4 cm toward the table's middle line:
// with the objects alone moved, goal kept 96 % success at 4 cm (docs/sim.md).
TEST(Shifts, PosMovesTheGoalFixturesTowardTheMiddle) {
  const Scene nominal = library().scene("goal", 1), shifted = library().scene("goal-pos", 1);
  ASSERT_EQ(nominal.fixtures.size(), shifted.fixtures.size());
  for (std::size_t i = 0; i < nominal.fixtures.size(); ++i) {
    const auto& a = nominal.fixtures[i].pos;
    const auto& b = shifted.fixtures[i].pos;
    EXPECT_FLOAT_EQ(b.x(), a.x()) << nominal.fixtures[i].name;
    EXPECT_NEAR(std::abs(b.y()) - std::abs(a.y()), -0.04f, 1e-5f) << nominal.fixtures[i].name;
  }
}

TEST(Shifts, LangUsesOnlyUnseenInstructions) {
  for (const auto& suite : library().suites())
    for (int t = 0; t < library().num_tasks(suite); ++t) {
      std::string train = library().scene(suite, t).instructions.at(0);
      for (const auto& u : library().scene(suite + "-lang", t).instructions) EXPECT_NE(u, train);
    }
}

}  // namespace
}  // namespace qualm::sim
