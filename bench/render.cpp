// Software rasterizer throughput: observations (agent view + wrist, both rendered) per second
// on one core, for a LIBERO-like tabletop of 28 items, at 64x64 and 128x128.
//
//   build-render/bench/bench_render --benchmark_counters_tabular=true
//
// Peer measured in the same run: the same two renders of an empty scene (background fill and
// per-frame setup only), so the ratio shows what the geometry costs.
#include <benchmark/benchmark.h>

#include <vector>

#include "sim/render.hpp"

namespace {

using qualm::sim::Camera;
using qualm::sim::Lighting;
using qualm::sim::Material;
using qualm::sim::Pattern;
using qualm::sim::Renderer;
using qualm::sim::RenderItem;
using qualm::sim::Rgb8Image;
using qualm::sim::Shape;

RenderItem item(Shape shape, Eigen::Vector3f size, Eigen::Vector3f at, Eigen::Vector3f color,
                float yaw = 0.f) {
  RenderItem r;
  r.shape = shape;
  r.size = size;
  r.pose = Eigen::Translation3f(at) * Eigen::AngleAxisf(yaw, Eigen::Vector3f::UnitZ());
  r.material.color = color;
  return r;
}

RenderItem textured(RenderItem r, Pattern p, Eigen::Vector3f color2, float scale) {
  r.material.pattern = p;
  r.material.color2 = color2;
  r.material.pattern_scale = scale;
  return r;
}

// Table (top at z = 0), floor, three walls, four fixtures of three boxes each, eight objects
// and a two-finger gripper of three boxes: 28 items.
std::vector<RenderItem> tabletop_scene() {
  std::vector<RenderItem> s;
  s.push_back(
      textured(item(Shape::Box, {0.5f, 0.4f, 0.02f}, {0.f, 0.f, -0.02f}, {0.62f, 0.45f, 0.28f}),
               Pattern::Wood, {0.45f, 0.3f, 0.17f}, 0.06f));
  s.push_back(textured(item(Shape::Box, {2.f, 2.f, 0.01f}, {0.f, 0.f, -0.76f}, {0.5f, 0.5f, 0.52f}),
                       Pattern::Checker, {0.38f, 0.38f, 0.4f}, 0.25f));
  s.push_back(textured(item(Shape::Box, {2.f, 0.01f, 1.2f}, {0.f, 0.9f, 0.f}, {0.78f, 0.76f, 0.7f}),
                       Pattern::Noise, {0.7f, 0.68f, 0.6f}, 0.2f));
  s.push_back(item(Shape::Box, {0.01f, 2.f, 1.2f}, {-1.2f, 0.f, 0.f}, {0.72f, 0.74f, 0.7f}));
  s.push_back(item(Shape::Box, {0.01f, 2.f, 1.2f}, {1.2f, 0.f, 0.f}, {0.72f, 0.74f, 0.7f}));
  // Basket: bottom and two sides.
  const Eigen::Vector3f wicker{0.55f, 0.4f, 0.25f};
  s.push_back(item(Shape::Box, {0.08f, 0.06f, 0.005f}, {0.25f, 0.2f, 0.005f}, wicker));
  s.push_back(item(Shape::Box, {0.08f, 0.005f, 0.03f}, {0.25f, 0.14f, 0.03f}, wicker));
  s.push_back(item(Shape::Box, {0.08f, 0.005f, 0.03f}, {0.25f, 0.26f, 0.03f}, wicker));
  // Cabinet: body, drawer front, handle.
  s.push_back(item(Shape::Box, {0.1f, 0.08f, 0.08f}, {-0.3f, 0.25f, 0.08f}, {0.85f, 0.85f, 0.82f}));
  s.push_back(item(Shape::Box, {0.09f, 0.01f, 0.03f}, {-0.3f, 0.165f, 0.1f}, {0.7f, 0.7f, 0.68f}));
  s.push_back(item(Shape::Box, {0.03f, 0.01f, 0.006f}, {-0.3f, 0.15f, 0.1f}, {0.2f, 0.2f, 0.2f}));
  // Tray: base and two rims.
  const Eigen::Vector3f tray{0.3f, 0.35f, 0.45f};
  s.push_back(item(Shape::Box, {0.07f, 0.05f, 0.004f}, {0.2f, -0.15f, 0.004f}, tray));
  s.push_back(item(Shape::Box, {0.004f, 0.05f, 0.012f}, {0.13f, -0.15f, 0.012f}, tray));
  s.push_back(item(Shape::Box, {0.004f, 0.05f, 0.012f}, {0.27f, -0.15f, 0.012f}, tray));
  // Shelf: two posts and a board.
  const Eigen::Vector3f shelf{0.4f, 0.25f, 0.15f};
  s.push_back(item(Shape::Box, {0.01f, 0.03f, 0.06f}, {-0.05f, 0.3f, 0.06f}, shelf));
  s.push_back(item(Shape::Box, {0.01f, 0.03f, 0.06f}, {0.09f, 0.3f, 0.06f}, shelf));
  s.push_back(item(Shape::Box, {0.08f, 0.035f, 0.005f}, {0.02f, 0.3f, 0.125f}, shelf));
  // Eight graspable objects.
  s.push_back(
      item(Shape::Cylinder, {0.025f, 0.05f, 0.f}, {-0.1f, 0.05f, 0.05f}, {0.85f, 0.15f, 0.1f}));
  s.push_back(
      item(Shape::Cylinder, {0.02f, 0.04f, 0.f}, {0.05f, 0.08f, 0.04f}, {0.1f, 0.1f, 0.12f}));
  s.push_back(
      item(Shape::Sphere, {0.025f, 0.f, 0.f}, {-0.18f, -0.08f, 0.025f}, {0.95f, 0.6f, 0.1f}));
  s.push_back(item(Shape::Sphere, {0.02f, 0.f, 0.f}, {0.3f, 0.02f, 0.02f}, {0.2f, 0.7f, 0.25f}));
  s.push_back(item(Shape::Box, {0.025f, 0.025f, 0.025f}, {-0.02f, -0.1f, 0.025f},
                   {0.15f, 0.35f, 0.85f}, 0.4f));
  s.push_back(
      item(Shape::Box, {0.04f, 0.015f, 0.02f}, {0.12f, 0.0f, 0.02f}, {0.9f, 0.9f, 0.2f}, -0.7f));
  RenderItem lying =
      item(Shape::Capsule, {0.015f, 0.035f, 0.f}, {-0.12f, -0.2f, 0.015f}, {0.6f, 0.2f, 0.7f});
  lying.pose.rotate(Eigen::AngleAxisf(1.5708f, Eigen::Vector3f::UnitY()));
  s.push_back(lying);
  s.push_back(
      item(Shape::Capsule, {0.018f, 0.02f, 0.f}, {0.35f, -0.22f, 0.038f}, {0.9f, 0.45f, 0.6f}));
  // Gripper above the table: palm and two open fingers.
  const Eigen::Vector3f metal{0.55f, 0.57f, 0.6f};
  s.push_back(item(Shape::Box, {0.05f, 0.015f, 0.015f}, {0.f, -0.05f, 0.3f}, metal));
  s.push_back(item(Shape::Box, {0.006f, 0.012f, 0.035f}, {-0.04f, -0.05f, 0.25f}, metal));
  s.push_back(item(Shape::Box, {0.006f, 0.012f, 0.035f}, {0.04f, -0.05f, 0.25f}, metal));
  return s;
}

Camera agent_camera(int size) {
  Camera c;
  c.eye = {0.f, -0.85f, 0.7f};
  c.target = {0.f, 0.05f, 0.02f};
  c.fov_y_deg = 45.f;
  c.width = c.height = size;
  return c;
}

// Between the fingers, under the palm, looking down and slightly forward.
Camera wrist_camera(int size) {
  Camera c;
  c.eye = {0.f, -0.07f, 0.28f};
  c.target = {0.f, 0.f, 0.f};
  c.up = {0.f, 1.f, 0.f};
  c.fov_y_deg = 75.f;
  c.width = c.height = size;
  return c;
}

void observations(benchmark::State& state, bool empty_scene) {
  const int size = static_cast<int>(state.range(0));
  const std::vector<RenderItem> scene = empty_scene ? std::vector<RenderItem>{} : tabletop_scene();
  const Camera agent = agent_camera(size), wrist = wrist_camera(size);
  const Lighting light;
  Renderer renderer;
  Rgb8Image agent_img, wrist_img;
  long triangles = 0, pixels = 0;
  for (auto _ : state) {
    renderer.render(scene, agent, light, agent_img);
    triangles += renderer.last_stats().triangles;
    pixels += renderer.last_stats().pixels_written;
    renderer.render(scene, wrist, light, wrist_img);
    triangles += renderer.last_stats().triangles;
    pixels += renderer.last_stats().pixels_written;
    benchmark::DoNotOptimize(agent_img.pixels.data());
    benchmark::DoNotOptimize(wrist_img.pixels.data());
  }
  state.counters["obs/s"] =
      benchmark::Counter(static_cast<double>(state.iterations()), benchmark::Counter::kIsRate);
  state.counters["tris/obs"] =
      static_cast<double>(triangles) / static_cast<double>(state.iterations());
  state.counters["frags/obs"] =
      static_cast<double>(pixels) / static_cast<double>(state.iterations());
  state.counters["items"] = static_cast<double>(scene.size());
}

void BM_Observation(benchmark::State& state) { observations(state, false); }
void BM_ObservationEmptyScene(benchmark::State& state) { observations(state, true); }

BENCHMARK(BM_Observation)->Arg(64)->Arg(128)->Arg(256)->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_ObservationEmptyScene)->Arg(64)->Arg(128)->Arg(256)->Unit(benchmark::kMicrosecond);

}  // namespace

BENCHMARK_MAIN();
