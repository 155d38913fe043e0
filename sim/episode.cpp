#include "sim/episode.hpp"

#include <stdexcept>

namespace qualm::sim {
namespace {

// splitmix64: picks the instruction from the seed without touching the world's generator.
std::uint64_t mix(std::uint64_t x) {
  x += 0x9e3779b97f4a7c15ull;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ull;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebull;
  return x ^ (x >> 31);
}

}  // namespace

void render_observation(const World& world, Renderer& renderer, ObsConfig config,
                        std::vector<RenderItem>& scratch, Observation& out) {
  world.render_items(scratch);
  const Lighting& light = world.scene().env.lighting;
  renderer.render(scratch, world.agentview_camera(config.width, config.height), light,
                  out.agentview);
  renderer.render(scratch, world.wrist_camera(config.width, config.height), light, out.wrist);
  out.proprio = world.proprio();
  out.step = world.state().step;
}

struct Episode::Impl {
  Scene scene;
  std::uint64_t seed;
  ObsConfig config;
  std::unique_ptr<World> world;
  Renderer renderer;
  std::vector<RenderItem> items;
  Observation obs;
  bool obs_valid = false;
  bool done = false, success = false;
  int steps = 0;
};

Episode::Episode(const SceneLibrary& library, const std::string& suite_name, int task,
                 std::uint64_t seed, ObsConfig config)
    : Episode(library.scene(suite_name, task), seed, config) {}

Episode::Episode(const Scene& scene, std::uint64_t seed, ObsConfig config)
    : impl_(std::make_unique<Impl>()) {
  if (config.width < 1 || config.width > 256 || config.height < 1 || config.height > 256)
    throw std::invalid_argument("observation size must be in [1, 256], got " +
                                std::to_string(config.width) + "x" + std::to_string(config.height));
  impl_->scene = scene;
  impl_->seed = seed;
  impl_->config = config;
  impl_->world = std::make_unique<World>(impl_->scene, seed);
  impl_->obs.instruction = scene.instructions[mix(seed) % scene.instructions.size()];
}

Episode::~Episode() = default;
Episode::Episode(Episode&&) noexcept = default;
Episode& Episode::operator=(Episode&&) noexcept = default;

const Observation& Episode::observation() {
  if (!impl_->obs_valid) {
    render_observation(*impl_->world, impl_->renderer, impl_->config, impl_->items, impl_->obs);
    impl_->obs_valid = true;
  }
  return impl_->obs;
}

StepResult Episode::step(const Action& action) {
  Impl& m = *impl_;
  if (!m.done) {
    m.world->step(action);
    ++m.steps;
    m.obs_valid = false;
    m.success = m.world->success();
    m.done = m.success || m.steps >= m.scene.max_steps;
  }
  return {m.done, m.success, m.steps};
}

bool Episode::done() const { return impl_->done; }
bool Episode::success() const { return impl_->success; }
int Episode::steps() const { return impl_->steps; }
int Episode::max_steps() const { return impl_->scene.max_steps; }
std::uint64_t Episode::seed() const { return impl_->seed; }
const std::string& Episode::instruction() const { return impl_->obs.instruction; }
const Scene& Episode::scene() const { return impl_->scene; }
const World& Episode::world() const { return *impl_->world; }

}  // namespace qualm::sim
