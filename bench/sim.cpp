// Simulator speed: rendering both cameras through the observation function, Bullet physics
// steps, and whole expert episodes (with and without observations).
//   build/bench/bench_sim --benchmark_min_time=1
//   build/bench/bench_sim --benchmark_filter=PhysicsStep --benchmark_repetitions=10
//       --benchmark_enable_random_interleaving=true (--benchmark_out=F.json for scripts/bench)
// Counters: obs_per_s (both cameras = one observation), physics_steps_per_s,
// control_steps_per_s. The peer in the same run: the same World on an empty table
// (BM_PhysicsStepEmptyTable), the floor any scene's physics step is compared to. Both sides
// replay the same actions: the expert planner's, recorded once per suite on the full scene
// (the planner needs the scene's objects, so it cannot run on the empty table), so the
// ratio is what the scene's objects cost Bullet and neither side pays for planning. With
// --benchmark_enable_random_interleaving and repetitions, the two run in alternating
// (shuffled) blocks, which is how scripts/bench runs them.
#include <benchmark/benchmark.h>

#include "sim/episode.hpp"
#include "sim/expert.hpp"
#include "sim/scene.hpp"
#include "sim/world.hpp"

#include <memory>
#include <vector>

namespace {

using namespace qualm::sim;

const SceneLibrary& library() {
  static SceneLibrary lib(default_scene_directory());
  return lib;
}

void BM_RenderObservation(benchmark::State& state) {
  int size = static_cast<int>(state.range(0));
  World world(library().scene("goal", 1), 1);
  Renderer renderer;
  std::vector<RenderItem> items;
  Observation obs;
  for (auto _ : state) {
    render_observation(world, renderer, {size, size}, items, obs);
    benchmark::DoNotOptimize(obs.agentview.pixels.data());
  }
  state.counters["obs_per_s"] =
      benchmark::Counter(static_cast<double>(state.iterations()), benchmark::Counter::kIsRate);
}
BENCHMARK(BM_RenderObservation)->Arg(64)->Arg(128)->Unit(benchmark::kMicrosecond);

const char* const kPhysicsSuites[] = {"goal", "object", "long"};
constexpr int kRecordedSteps = 300;

// The expert's actions on suite's task 1 (seed 1), kRecordedSteps control steps; after a
// success the expert's last action repeats.
const std::vector<Action>& expert_actions(int suite) {
  static std::vector<Action> recorded[3];
  auto& actions = recorded[suite];
  if (actions.empty()) {
    World world(library().scene(kPhysicsSuites[suite], 1), 1);
    Expert expert(1);
    Action last{};
    for (int n = 0; n < kRecordedSteps; ++n) {
      if (!world.success()) last = expert.act(world);
      actions.push_back(last);
      world.step(last);
    }
  }
  return actions;
}

// Replays the recorded actions on `scene`, a fresh World every kRecordedSteps steps
// (construction untimed).
void replay_physics(benchmark::State& state, const Scene& scene, int suite) {
  const auto& actions = expert_actions(suite);
  auto world = std::make_unique<World>(scene, 1);
  std::size_t at = 0;
  std::int64_t n = 0;
  for (auto _ : state) {
    if (at == actions.size()) {
      state.PauseTiming();
      world = std::make_unique<World>(scene, 1);
      at = 0;
      state.ResumeTiming();
    }
    world->step(actions[at++]);  // one control step = 12 physics steps
    ++n;
  }
  state.SetLabel(kPhysicsSuites[suite]);
  state.counters["physics_steps_per_s"] =
      benchmark::Counter(static_cast<double>(n * Control::kSubsteps), benchmark::Counter::kIsRate);
}

void BM_PhysicsStep(benchmark::State& state) {
  const int suite = static_cast<int>(state.range(0));
  replay_physics(state, library().scene(kPhysicsSuites[suite], 1), suite);
}
BENCHMARK(BM_PhysicsStep)->DenseRange(0, 2)->Unit(benchmark::kMicrosecond);

// Peer: the same World with an empty table (only the table and the gripper), the same
// expert actions.
void BM_PhysicsStepEmptyTable(benchmark::State& state) {
  const int suite = static_cast<int>(state.range(0));
  Scene scene = library().scene(kPhysicsSuites[suite], 1);
  scene.objects.clear();
  scene.fixtures.clear();
  scene.regions.clear();
  scene.goal.clear();
  replay_physics(state, scene, suite);
}
BENCHMARK(BM_PhysicsStepEmptyTable)->DenseRange(0, 2)->Unit(benchmark::kMicrosecond);

// A whole expert episode (world construction included), no rendering.
void BM_ExpertEpisode(benchmark::State& state) {
  const std::string suites[] = {"spatial", "object", "goal", "long"};
  const std::string& suite = suites[state.range(0)];
  std::int64_t steps = 0, episodes = 0;
  for (auto _ : state) {
    int task = static_cast<int>(episodes % library().num_tasks(suite));
    Scene scene = library().scene(suite, task);
    World world(scene, episodes);
    Expert expert(episodes);
    for (int n = 0; n < scene.max_steps && !world.success(); ++n, ++steps)
      world.step(expert.act(world));
    ++episodes;
  }
  state.SetLabel(suite);
  state.counters["control_steps_per_s"] =
      benchmark::Counter(static_cast<double>(steps), benchmark::Counter::kIsRate);
  state.counters["steps_per_episode"] = static_cast<double>(steps) / episodes;
}
BENCHMARK(BM_ExpertEpisode)->DenseRange(0, 3)->Unit(benchmark::kMillisecond);

// A whole episode as a learned policy sees it: 64x64 observations at every step.
void BM_EpisodeWithObservations(benchmark::State& state) {
  std::int64_t steps = 0, episodes = 0;
  for (auto _ : state) {
    Episode ep(library(), "goal", static_cast<int>(episodes % 7), episodes, {64, 64});
    Expert expert(episodes);
    while (!ep.done()) {
      benchmark::DoNotOptimize(ep.observation().agentview.pixels.data());
      ep.step(expert.act(ep.world()));
      ++steps;
    }
    ++episodes;
  }
  state.counters["control_steps_per_s"] =
      benchmark::Counter(static_cast<double>(steps), benchmark::Counter::kIsRate);
}
BENCHMARK(BM_EpisodeWithObservations)->Unit(benchmark::kMillisecond);

}  // namespace

BENCHMARK_MAIN();
