// Simulator speed: rendering both cameras through the observation function, Bullet physics
// steps, and whole expert episodes (with and without observations).
//   build-sim/bench/bench_sim --benchmark_min_time=1
// Counters: obs_per_s (both cameras = one observation), physics_steps_per_s,
// control_steps_per_s. The peer in the same run: the same World on an empty table
// (BM_PhysicsStepEmptyTable), the floor any scene's physics step is compared to.
#include <benchmark/benchmark.h>

#include "sim/episode.hpp"
#include "sim/expert.hpp"
#include "sim/scene.hpp"
#include "sim/world.hpp"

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

void BM_PhysicsStep(benchmark::State& state) {
  const char* suites[] = {"goal", "object", "long"};
  World world(library().scene(suites[state.range(0)], 1), 1);
  Expert expert(1);
  std::int64_t n = 0;
  for (auto _ : state) {
    world.step(expert.act(world));  // one control step = 12 physics steps
    ++n;
  }
  state.SetLabel(suites[state.range(0)]);
  state.counters["physics_steps_per_s"] =
      benchmark::Counter(static_cast<double>(n * Control::kSubsteps), benchmark::Counter::kIsRate);
}
BENCHMARK(BM_PhysicsStep)->DenseRange(0, 2)->Unit(benchmark::kMicrosecond);

// Peer: the same World with an empty table (only the table and the gripper).
void BM_PhysicsStepEmptyTable(benchmark::State& state) {
  Scene scene = library().scene("goal", 1);
  scene.objects.clear();
  scene.fixtures.clear();
  scene.regions.clear();
  scene.goal.clear();
  World world(scene, 1);
  std::int64_t n = 0;
  for (auto _ : state) {
    world.step({0.1f, 0, 0, 0, 0, 0, -1});
    ++n;
  }
  state.counters["physics_steps_per_s"] =
      benchmark::Counter(static_cast<double>(n * Control::kSubsteps), benchmark::Counter::kIsRate);
}
BENCHMARK(BM_PhysicsStepEmptyTable)->Unit(benchmark::kMicrosecond);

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
