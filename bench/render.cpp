// Software rasterizer throughput: observations (agent view + wrist, both rendered) per second
// on one core, for a LIBERO-like tabletop of 28 items, at 64x64 and 128x128.
//
//   build/bench/bench_render --benchmark_counters_tabular=true
//
// Peer measured in the same run (BM_ObservationReference): the same scene, cameras, meshes
// (sim::tessellate, the same triangles) and lighting drawn by a straightforward textbook
// rasteriser written below: per triangle, project the three vertices, cull back faces,
// scan the bounding box testing every pixel centre against three edge functions,
// interpolate depth and the Gouraud colour with screen-space barycentrics, z-buffer. It is
// what one would write first, without Qualm's incremental edge stepping over per-row
// spans, perspective-correct interpolation, front-to-back ordering, guard band and
// near-plane clipping (a triangle with a vertex behind the near
// plane is dropped) or per-pixel patterns (a patterned item is drawn in its base colour),
// so it shades less per pixel than Qualm (no pattern) but tests every pixel of each
// triangle's bounding box. Its pictures show the same geometry; pixels_agree (the fraction
// within 8 levels of Qualm's) is ~0.56 on this scene because the wood table, checker floor
// and noise wall, most of the picture, are drawn in plain colour. A
// library such as OpenCV's polygon fill was not chosen: it has no z-buffer and no shading,
// so it would not draw the same picture. The empty-scene line (background fill and
// per-frame setup only) stays as the floor.
//
// For scripts/bench, run with --benchmark_repetitions=N and
// --benchmark_enable_random_interleaving=true: the repetitions of every line run in one
// shuffled sequence, so Qualm and the reference alternate in blocks.
#include <benchmark/benchmark.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <limits>
#include <numbers>
#include <vector>

#include "sim/render.hpp"
#include "sim/render_mesh.hpp"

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

// ---- the reference rasteriser (the peer) -------------------------------------------------

std::uint8_t to_byte(float v) {
  return static_cast<std::uint8_t>(std::lround(std::clamp(v, 0.f, 1.f) * 255.f));
}

// Draws items as Renderer::render does, the textbook way (see the header comment).
void reference_render(const std::vector<RenderItem>& items, const Camera& camera,
                      const Lighting& light, std::vector<qualm::sim::TriMesh>& meshes,
                      std::vector<float>& depth, Rgb8Image& out) {
  const int w = camera.width, h = camera.height;
  out.width = w;
  out.height = h;
  out.pixels.resize(std::size_t(w) * h * 3);
  depth.assign(std::size_t(w) * h, std::numeric_limits<float>::infinity());
  for (int y = 0; y < h; ++y) {
    const float t = (float(y) + 0.5f) / float(h);
    const Eigen::Vector3f c =
        light.background_top + t * (light.background_bottom - light.background_top);
    for (int x = 0; x < w; ++x)
      for (int k = 0; k < 3; ++k) out.pixels[(std::size_t(y) * w + x) * 3 + k] = to_byte(c[k]);
  }
  const Eigen::Vector3f forward = (camera.target - camera.eye).normalized();
  const Eigen::Vector3f right = forward.cross(camera.up).normalized();
  const Eigen::Vector3f up = right.cross(forward);
  const float focal =
      0.5f * float(h) / std::tan(0.5f * camera.fov_y_deg * std::numbers::pi_v<float> / 180.f);
  const Eigen::Vector3f to_light = -light.direction.normalized();
  if (meshes.size() != items.size()) {
    meshes.clear();
    for (const auto& it : items) meshes.push_back(qualm::sim::tessellate(it.shape, it.size));
  }
  struct V {
    float x, y, z;
    Eigen::Vector3f color;
  };
  std::vector<V> vs;
  for (std::size_t i = 0; i < items.size(); ++i) {
    const RenderItem& item = items[i];
    const auto& mesh = meshes[i];
    vs.resize(mesh.positions.size());
    for (std::size_t j = 0; j < mesh.positions.size(); ++j) {
      const Eigen::Vector3f p = item.pose * mesh.positions[j] - camera.eye;
      const float z = forward.dot(p);
      const float lambert = std::max(0.f, (item.pose.linear() * mesh.normals[j]).dot(to_light));
      const Eigen::Vector3f shade =
          Eigen::Vector3f::Constant(light.ambient) + lambert * light.intensity * light.light_color;
      vs[j] = {0.5f * float(w) + focal * right.dot(p) / z, 0.5f * float(h) - focal * up.dot(p) / z,
               z, shade.cwiseProduct(item.material.color)};
    }
    for (const auto& tri : mesh.triangles) {
      const V &a = vs[tri[0]], &b = vs[tri[1]], &c = vs[tri[2]];
      if (a.z < camera.near_clip || b.z < camera.near_clip || c.z < camera.near_clip) continue;
      const float area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
      if (area >= 0.f) continue;  // back-facing (image y points down) or degenerate
      const int x0 = std::max(0, int(std::floor(std::min({a.x, b.x, c.x}))));
      const int x1 = std::min(w - 1, int(std::ceil(std::max({a.x, b.x, c.x}))));
      const int y0 = std::max(0, int(std::floor(std::min({a.y, b.y, c.y}))));
      const int y1 = std::min(h - 1, int(std::ceil(std::max({a.y, b.y, c.y}))));
      for (int y = y0; y <= y1; ++y)
        for (int x = x0; x <= x1; ++x) {
          const float px = float(x) + 0.5f, py = float(y) + 0.5f;
          const float wa = ((c.x - b.x) * (py - b.y) - (c.y - b.y) * (px - b.x)) / area;
          const float wb = ((a.x - c.x) * (py - c.y) - (a.y - c.y) * (px - c.x)) / area;
          const float wc = 1.f - wa - wb;
          if (wa < 0.f || wb < 0.f || wc < 0.f) continue;
          const float z = wa * a.z + wb * b.z + wc * c.z;
          float& d = depth[std::size_t(y) * w + x];
          if (z >= d) continue;
          d = z;
          const Eigen::Vector3f col = wa * a.color + wb * b.color + wc * c.color;
          std::uint8_t* px8 = &out.pixels[(std::size_t(y) * w + x) * 3];
          for (int k = 0; k < 3; ++k) px8[k] = to_byte(col[k]);
        }
    }
  }
}

// Fraction of pixels whose three channels are all within `tolerance` levels.
double agreement(const Rgb8Image& a, const Rgb8Image& b, int tolerance) {
  std::size_t same = 0, n = a.pixels.size() / 3;
  for (std::size_t i = 0; i < n; ++i) {
    bool ok = true;
    for (int k = 0; k < 3; ++k)
      ok = ok && std::abs(int(a.pixels[3 * i + k]) - int(b.pixels[3 * i + k])) <= tolerance;
    same += ok;
  }
  return double(same) / double(n);
}

void BM_ObservationReference(benchmark::State& state) {
  const int size = static_cast<int>(state.range(0));
  const std::vector<RenderItem> scene = tabletop_scene();
  const Camera agent = agent_camera(size), wrist = wrist_camera(size);
  const Lighting light;
  std::vector<qualm::sim::TriMesh> meshes;
  std::vector<float> depth;
  Rgb8Image agent_img, wrist_img;
  for (auto _ : state) {
    reference_render(scene, agent, light, meshes, depth, agent_img);
    reference_render(scene, wrist, light, meshes, depth, wrist_img);
    benchmark::DoNotOptimize(agent_img.pixels.data());
    benchmark::DoNotOptimize(wrist_img.pixels.data());
  }
  // How close the two pictures are (untimed): Qualm's render of the same view.
  Renderer renderer;
  Rgb8Image q_agent, q_wrist;
  renderer.render(scene, agent, light, q_agent);
  renderer.render(scene, wrist, light, q_wrist);
  state.counters["obs/s"] =
      benchmark::Counter(static_cast<double>(state.iterations()), benchmark::Counter::kIsRate);
  state.counters["pixels_agree"] =
      0.5 * (agreement(agent_img, q_agent, 8) + agreement(wrist_img, q_wrist, 8));
  state.counters["items"] = static_cast<double>(scene.size());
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
BENCHMARK(BM_ObservationReference)->Arg(64)->Arg(128)->Arg(256)->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_ObservationEmptyScene)->Arg(64)->Arg(128)->Arg(256)->Unit(benchmark::kMicrosecond);

}  // namespace

BENCHMARK_MAIN();
