// Qualm's software rasterizer: the simulator's cameras (agent view and wrist).
//
// Draws Bullet's primitive shapes as cached triangle meshes with a perspective camera,
// near-plane clipping, a z-buffer, back-face culling, Lambert shading (one directional
// light + ambient), per-object colour and per-pixel procedural patterns, over a vertical
// background gradient. No GPU, no display, no threads: the same input gives the same
// bytes. Conventions, measured speed and an example image: docs/render.md.
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <span>
#include <vector>

#include <Eigen/Geometry>

namespace qualm::sim {

/// An RGB image, 8 bits per channel.
struct Rgb8Image {
  int width = 0, height = 0;
  std::vector<std::uint8_t> pixels;  // U8 [height, width, 3], row 0 = top, RGB

  /// The pixel at column x, row y (row 0 = top). Throws std::out_of_range outside the image.
  std::array<std::uint8_t, 3> at(int x, int y) const;
};

/// Bullet's primitives; cylinder and capsule run along local Z (btCylinderShapeZ,
/// btCapsuleShapeZ).
enum class Shape { Box, Sphere, Cylinder, Capsule };

/// Procedural surface patterns, evaluated per pixel in the object's own frame (metres), so
/// a pattern moves with its object. On each triangle the pattern uses the two local axes
/// most perpendicular to the triangle's normal (a box's top face: local X and Y).
enum class Pattern {
  Solid,    // color everywhere
  Checker,  // squares of side pattern_scale, alternating color / color2
  Wood,     // grain running along the face's first axis, rings pattern_scale apart
  Stripes,  // bands of width pattern_scale / 2 across the face's first axis
  Noise,    // smooth value noise with feature size pattern_scale, color .. color2
};

struct Material {
  Eigen::Vector3f color{0.8f, 0.8f, 0.8f};  // linear RGB in [0, 1]
  Pattern pattern = Pattern::Solid;
  Eigen::Vector3f color2{0.5f, 0.5f, 0.5f};  // second colour of the pattern
  float pattern_scale = 0.05f;               // metres per tile / stripe period, object space
};

/// One thing to draw. The pose must be rigid (Isometry); the size is what Bullet's shape
/// constructor takes.
struct RenderItem {
  Shape shape = Shape::Box;
  // Box: half extents. Sphere: (radius, -, -). Cylinder: (radius, half height, -).
  // Capsule: (radius, half height of the cylindrical part, -), i.e. btCapsuleShapeZ's
  // (radius, height / 2); the capsule's total half length is half height + radius.
  Eigen::Vector3f size{0.05f, 0.05f, 0.05f};
  Eigen::Isometry3f pose = Eigen::Isometry3f::Identity();  // object frame -> world
  Material material;
};

/// A pinhole camera. The world is Z-up, in metres. Image row 0 is the top; `up` is projected
/// onto the image plane to define "top" (if it is parallel to the view direction, the world
/// axis least aligned with the view direction is used instead).
struct Camera {
  Eigen::Vector3f eye{0.f, -0.6f, 0.6f}, target{0.f, 0.f, 0.f}, up{0.f, 0.f, 1.f};
  float fov_y_deg = 60.f;  // vertical field of view
  int width = 64, height = 64;
  float near_clip = 0.005f;  // metres; geometry closer to the eye is clipped away
};

struct Lighting {
  Eigen::Vector3f direction{-0.3f, -0.2f, -1.f};  // direction the light travels (any length)
  float intensity = 0.8f;                         // diffuse strength
  float ambient = 0.3f;                           // white ambient term
  Eigen::Vector3f light_color{1.f, 1.f, 1.f};
  // Vertical gradient behind everything: top row .. bottom row.
  Eigen::Vector3f background_top{0.6f, 0.7f, 0.8f}, background_bottom{0.35f, 0.35f, 0.4f};
};

/// What the last render() did; for benchmarks and tests.
struct RenderStats {
  int items = 0;
  int triangles = 0;          // triangles submitted
  int triangles_culled = 0;   // back-facing, degenerate or outside the view
  int triangles_clipped = 0;  // crossed the near plane or the guard band and were clipped
  int pixels_written = 0;     // fragments that passed the depth test
};

/// Renders items into an RGB image. A pixel's colour is
///   base * (ambient + intensity * max(0, n . -direction) * light_color), clamped to [0, 1],
/// where base is the material colour or pattern at that point; no gamma is applied.
///
/// Scratch buffers (z-buffer, mesh cache) live here: use one Renderer per thread; a
/// Renderer is not thread-safe. Deterministic: same input -> same bytes.
class Renderer {
 public:
  Renderer();
  ~Renderer();
  Renderer(Renderer&&) noexcept;
  Renderer& operator=(Renderer&&) noexcept;
  Renderer(const Renderer&) = delete;
  Renderer& operator=(const Renderer&) = delete;

  /// Draws items as seen by camera into out (resized to camera.width x camera.height).
  /// Throws std::invalid_argument if the camera's size is not in [1, 4096], its fov is not
  /// in (0, 180), near_clip <= 0, or eye == target, and if an item's used size components
  /// are not positive (a capsule's half height may be 0). Items with non-finite poses draw
  /// nothing.
  void render(std::span<const RenderItem> items, const Camera& camera, const Lighting& lighting,
              Rgb8Image& out);

  const RenderStats& last_stats() const;

 private:
  struct Scratch;
  std::unique_ptr<Scratch> scratch_;
};

}  // namespace qualm::sim
