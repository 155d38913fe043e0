#include "sim/render.hpp"

#include <algorithm>
#include <bit>
#include <cmath>
#include <limits>
#include <map>
#include <numbers>
#include <stdexcept>
#include <string>
#include <tuple>
#include <utility>

#include "sim/render_mesh.hpp"

namespace qualm::sim {

std::array<std::uint8_t, 3> Rgb8Image::at(int x, int y) const {
  if (x < 0 || y < 0 || x >= width || y >= height)
    throw std::out_of_range("Rgb8Image::at(" + std::to_string(x) + ", " + std::to_string(y) +
                            ") outside a " + std::to_string(width) + "x" + std::to_string(height) +
                            " image");
  const std::size_t i = (static_cast<std::size_t>(y) * width + x) * 3;
  return {pixels[i], pixels[i + 1], pixels[i + 2]};
}

namespace {

// A vertex in the rasterizer's clip space. X / W and Y / W are pixel coordinates (x right,
// y down, pixel centres at +0.5); W is the depth along the view direction in metres. All
// attributes are linear in 3-D, so clipping interpolates them linearly.
struct ClipVertex {
  float X, Y, W;
  float light[3];  // Solid: the lit colour; patterns: the light factor per channel
  float obj[3];    // object-space position, metres (patterns only)
};

// The five clip planes, as bits of an outcode.
enum : unsigned { kNear = 1u, kLeft = 2u, kRight = 4u, kTop = 8u, kBottom = 16u };

struct Frame {
  int width = 0, height = 0;
  float near_clip = 0.f;
  float guard = 0.f;  // pixels beyond each image border that the rasterizer accepts unclipped
  std::uint8_t* rgb = nullptr;  // U8 [height, width, 3]
  float* depth = nullptr;       // F32 [height, width], 1 / W of the nearest fragment, 0 = none
};

// Signed distance-like value of v to a clip plane (>= 0 inside). `guard` widens the four
// side planes; the near plane is never widened.
inline float plane_value(const ClipVertex& v, unsigned plane, float guard, const Frame& f) {
  switch (plane) {
    case kNear:
      return v.W - f.near_clip;
    case kLeft:
      return v.X + guard * v.W;
    case kRight:
      return (static_cast<float>(f.width) + guard) * v.W - v.X;
    case kTop:
      return v.Y + guard * v.W;
    default:  // kBottom
      return (static_cast<float>(f.height) + guard) * v.W - v.Y;
  }
}

inline unsigned outcode(const ClipVertex& v, float guard, const Frame& f) {
  unsigned code = 0;
  for (unsigned plane = kNear; plane <= kBottom; plane <<= 1)
    if (plane_value(v, plane, guard, f) < 0.f) code |= plane;
  return code;
}

ClipVertex lerp(const ClipVertex& a, const ClipVertex& b, float t) {
  ClipVertex r;
  r.X = a.X + t * (b.X - a.X);
  r.Y = a.Y + t * (b.Y - a.Y);
  r.W = a.W + t * (b.W - a.W);
  for (int c = 0; c < 3; ++c) {
    r.light[c] = a.light[c] + t * (b.light[c] - a.light[c]);
    r.obj[c] = a.obj[c] + t * (b.obj[c] - a.obj[c]);
  }
  return r;
}

// Sutherland-Hodgman against one plane; returns the output vertex count.
int clip_polygon(const ClipVertex* in, int n, ClipVertex* out, unsigned plane, float guard,
                 const Frame& f) {
  int m = 0;
  for (int i = 0; i < n; ++i) {
    const ClipVertex& a = in[i];
    const ClipVertex& b = in[(i + 1) % n];
    const float da = plane_value(a, plane, guard, f), db = plane_value(b, plane, guard, f);
    if (da >= 0.f) out[m++] = a;
    if ((da >= 0.f) != (db >= 0.f)) out[m++] = lerp(a, b, da / (da - db));
  }
  return m;
}

// ---- Procedural patterns ------------------------------------------------------------------

// floor() for pattern coordinates, which stay far inside int range (object size / scale,
// with pattern_scale clamped to >= 0.1 mm).
inline std::int32_t ifloor(float x) {
  const auto i = static_cast<std::int32_t>(x);
  return i - (x < static_cast<float>(i));
}

inline float fract(float x) { return x - static_cast<float>(ifloor(x)); }

// The value-noise lattice: a fixed table of hashed values in [0, 1), repeating every
// kLatticeSize cells (many metres at any useful pattern_scale).
constexpr int kLatticeSize = 128;

struct Lattice {
  std::array<float, kLatticeSize * kLatticeSize> values;
  Lattice() {
    for (std::uint32_t i = 0; i < values.size(); ++i) {
      std::uint32_t h = i * 0x9e3779b9u + 0x7f4a7c15u;  // integer hash: deterministic
      h ^= h >> 16;
      h *= 0x7feb352du;
      h ^= h >> 15;
      h *= 0x846ca68bu;
      h ^= h >> 16;
      values[i] = static_cast<float>(h >> 8) * (1.f / 16777216.f);
    }
  }
};

const Lattice& lattice() {
  static const Lattice table;
  return table;
}

// Smooth 2-D value noise in [0, 1) with unit feature size.
inline float value_noise(const Lattice& lat, float x, float y) {
  const std::int32_t ix = ifloor(x), iy = ifloor(y);
  float tx = x - static_cast<float>(ix), ty = y - static_cast<float>(iy);
  tx = tx * tx * (3.f - 2.f * tx);
  ty = ty * ty * (3.f - 2.f * ty);
  constexpr std::int32_t kMask = kLatticeSize - 1;
  const std::int32_t x0 = ix & kMask, x1 = (ix + 1) & kMask;
  const std::int32_t y0 = (iy & kMask) * kLatticeSize, y1 = ((iy + 1) & kMask) * kLatticeSize;
  const float a = lat.values[y0 + x0], b = lat.values[y0 + x1];
  const float c = lat.values[y1 + x0], d = lat.values[y1 + x1];
  const float top = a + tx * (b - a), bottom = c + tx * (d - c);
  return top + ty * (bottom - top);
}

// Smooth 1-D value noise in [0, 1) with unit feature size (one lattice row).
inline float smooth_noise_1d(const Lattice& lat, float x) {
  const std::int32_t ix = ifloor(x);
  float tx = x - static_cast<float>(ix);
  tx = tx * tx * (3.f - 2.f * tx);
  constexpr std::int32_t kMask = kLatticeSize * kLatticeSize - 1;
  const float a = lat.values[ix & kMask], b = lat.values[(ix + 1) & kMask];
  return a + tx * (b - a);
}

// The pattern's mix between color (0) and color2 (1) at face coordinates (u, v) and the
// coordinate w along the face normal, all in units of pattern_scale.
template <Pattern kPattern>
inline float pattern_mix(const Lattice& lat, float u, float v, float w) {
  switch (kPattern) {
    case Pattern::Checker:
      return static_cast<float>((ifloor(u) + ifloor(v)) & 1);
    case Pattern::Stripes:
      return fract(u) < 0.5f ? 0.f : 1.f;
    case Pattern::Wood: {
      // Rings across v, warped by low-frequency noise, plus fine streaks along the grain.
      const float warp = value_noise(lat, 0.35f * u + 3.1f * w, 0.6f * v);
      const float t = v + 0.9f * warp;
      const float ring = std::abs(2.f * fract(t) - 1.f);
      const float streak = smooth_noise_1d(lat, 9.f * t + 5.3f * w);
      return std::clamp(0.75f * ring * ring + 0.35f * streak - 0.1f, 0.f, 1.f);
    }
    case Pattern::Noise:
      return 0.65f * value_noise(lat, u + 1.7f * w, v - 2.3f * w) +
             0.35f * value_noise(lat, 2.f * u + 5.2f, 2.f * v + 1.3f);
    case Pattern::Solid:
      break;
  }
  return 0.f;
}

inline std::uint8_t to_u8(float c) {
  return static_cast<std::uint8_t>(std::clamp(c, 0.f, 1.f) * 255.f + 0.5f);
}

// What a triangle's pixels need besides its vertices.
struct Surface {
  const Material* material = nullptr;
  float inv_scale = 1.f;                   // 1 / pattern_scale
  int axis_u = 0, axis_v = 1, axis_w = 2;  // object axes of the face plane and its normal
};

// Rasterizes one triangle whose vertices have W >= near and lie inside the guard band.
// Front faces (counter-clockwise seen from outside) stay counter-clockwise on screen; others
// have a non-positive area here and are culled.
template <Pattern kPattern>
void raster_triangle(const ClipVertex& v0, const ClipVertex& v1, const ClipVertex& v2,
                     const Surface& surface, const Frame& f, RenderStats& stats) {
  const float iw0 = 1.f / v0.W, iw1 = 1.f / v1.W, iw2 = 1.f / v2.W;
  const float x0 = v0.X * iw0, y0 = v0.Y * iw0;
  const float x1 = v1.X * iw1, y1 = v1.Y * iw1;
  const float x2 = v2.X * iw2, y2 = v2.Y * iw2;
  const float area = (x2 - x0) * (y1 - y0) - (y2 - y0) * (x1 - x0);
  if (!(area > 1e-12f)) {  // back-facing, degenerate or NaN
    ++stats.triangles_culled;
    return;
  }
  const int xmin = std::max(0, static_cast<int>(std::ceil(std::min({x0, x1, x2}) - 0.5f)));
  const int xmax =
      std::min(f.width - 1, static_cast<int>(std::floor(std::max({x0, x1, x2}) - 0.5f)));
  const int ymin = std::max(0, static_cast<int>(std::ceil(std::min({y0, y1, y2}) - 0.5f)));
  const int ymax =
      std::min(f.height - 1, static_cast<int>(std::floor(std::max({y0, y1, y2}) - 0.5f)));
  if (xmin > xmax || ymin > ymax) return;

  // Edge functions scaled by 1 / area, so that they are the barycentric coordinates:
  // b0 = edge(v1, v2, p), b1 = edge(v2, v0, p), b2 = edge(v0, v1, p), with
  // edge(a, b, p) = ((p - a) x (b - a)) / area.
  const float ia = 1.f / area;
  const float dx0 = (y2 - y1) * ia, dy0 = -(x2 - x1) * ia;
  const float dx1 = (y0 - y2) * ia, dy1 = -(x0 - x2) * ia;
  const float dx2 = (y1 - y0) * ia, dy2 = -(x1 - x0) * ia;
  const float px = static_cast<float>(xmin) + 0.5f, py = static_cast<float>(ymin) + 0.5f;
  float row0 = (px - x1) * dx0 + (py - y1) * dy0;
  float row1 = (px - x2) * dx1 + (py - y2) * dy1;
  float row2 = (px - x0) * dx2 + (py - y0) * dy2;

  // Perspective-correct interpolation: interpolate attribute / W and 1 / W.
  float light[3][3], obj[3][3];
  const ClipVertex* v[3] = {&v0, &v1, &v2};
  const float iw[3] = {iw0, iw1, iw2};
  for (int k = 0; k < 3; ++k)
    for (int c = 0; c < 3; ++c) {
      light[k][c] = v[k]->light[c] * iw[k];
      obj[k][c] = kPattern != Pattern::Solid ? v[k]->obj[c] * iw[k] : 0.f;
    }

  // Locals, not references: the byte stores below may alias anything, which would force
  // the compiler to reload every value reached through a pointer on every pixel.
  const Lattice& lat = lattice();
  const float inv_scale = surface.inv_scale;
  const int au = surface.axis_u, av = surface.axis_v, aw = surface.axis_w;
  float base[3], delta[3];
  for (int k = 0; k < 3; ++k) {
    base[k] = surface.material->color[k];
    delta[k] = surface.material->color2[k] - base[k];
  }
  // Reciprocal edge slopes, for the span of each row inside all three edges.
  const float dx[3] = {dx0, dx1, dx2};
  const int last = xmax - xmin;
  // Flat-lit triangles (box faces, cylinder caps: one normal) need no light interpolation;
  // flat-lit solid ones are a single colour.
  const bool flat =
      std::equal(v0.light, v0.light + 3, v1.light) && std::equal(v0.light, v0.light + 3, v2.light);
  const bool flat_solid = flat && kPattern == Pattern::Solid;
  const float flat_light[3] = {v0.light[0], v0.light[1], v0.light[2]};
  const std::uint8_t flat_rgb[3] = {to_u8(v0.light[0]), to_u8(v0.light[1]), to_u8(v0.light[2])};
  int written = 0;
  for (int y = ymin; y <= ymax; ++y, row0 += dy0, row1 += dy1, row2 += dy2) {
    // Columns k (from xmin) with b_i + k * dx_i >= 0 for all i, widened by one pixel on
    // each side against rounding; the per-pixel test below stays exact.
    const float row[3] = {row0, row1, row2};
    float kmin = 0.f, kmax = static_cast<float>(last);
    for (int i = 0; i < 3; ++i) {
      if (dx[i] > 0.f)
        kmin = std::max(kmin, -row[i] / dx[i] - 1.f);
      else if (dx[i] < 0.f)
        kmax = std::min(kmax, row[i] / -dx[i] + 1.f);
      else if (row[i] < 0.f)
        kmax = -1.f;
    }
    if (!(kmin <= kmax)) continue;
    const int k0 = static_cast<int>(std::ceil(kmin)), k1 = static_cast<int>(kmax);
    const float kf = static_cast<float>(k0);
    float b0 = row0 + kf * dx0, b1 = row1 + kf * dx1, b2 = row2 + kf * dx2;
    float* depth = f.depth + static_cast<std::size_t>(y) * f.width + xmin;
    std::uint8_t* rgb = f.rgb + (static_cast<std::size_t>(y) * f.width + xmin) * 3;
    for (int k = k0; k <= k1; ++k, b0 += dx0, b1 += dx1, b2 += dx2) {
      if (b0 < 0.f || b1 < 0.f || b2 < 0.f) continue;
      const float inv_w = b0 * iw0 + b1 * iw1 + b2 * iw2;
      if (inv_w <= depth[k]) continue;
      depth[k] = inv_w;
      ++written;
      if (flat_solid) {
        rgb[3 * k] = flat_rgb[0];
        rgb[3 * k + 1] = flat_rgb[1];
        rgb[3 * k + 2] = flat_rgb[2];
        continue;
      }
      const float w = 1.f / inv_w;
      float c[3];
      if (flat) {
        for (int j = 0; j < 3; ++j) c[j] = flat_light[j];
      } else {
        for (int j = 0; j < 3; ++j)
          c[j] = (b0 * light[0][j] + b1 * light[1][j] + b2 * light[2][j]) * w;
      }
      if constexpr (kPattern != Pattern::Solid) {
        float p[3];
        const float ws = w * inv_scale;
        for (int j = 0; j < 3; ++j) p[j] = (b0 * obj[0][j] + b1 * obj[1][j] + b2 * obj[2][j]) * ws;
        const float t = pattern_mix<kPattern>(lat, p[au], p[av], p[aw]);
        for (int j = 0; j < 3; ++j) c[j] *= base[j] + t * delta[j];
      }
      rgb[3 * k] = to_u8(c[0]);
      rgb[3 * k + 1] = to_u8(c[1]);
      rgb[3 * k + 2] = to_u8(c[2]);
    }
  }
  stats.pixels_written += written;
}

struct MeshKey {
  int shape;
  std::uint32_t a, b, c;  // bit patterns of the size components that matter
  auto operator<=>(const MeshKey&) const = default;
};

MeshKey mesh_key(Shape shape, const Eigen::Vector3f& size) {
  const auto bits = [](float x) { return std::bit_cast<std::uint32_t>(x); };
  switch (shape) {
    case Shape::Box:
      return {0, bits(size.x()), bits(size.y()), bits(size.z())};
    case Shape::Sphere:
      return {1, bits(size.x()), 0, 0};
    case Shape::Cylinder:
      return {2, bits(size.x()), bits(size.y()), 0};
    case Shape::Capsule:
      return {3, bits(size.x()), bits(size.y()), 0};
  }
  return {4, 0, 0, 0};
}

// Beyond this many distinct sizes the cache starts over, so memory stays bounded.
constexpr std::size_t kMaxCachedMeshes = 512;

}  // namespace

struct Renderer::Scratch {
  std::map<MeshKey, TriMesh> meshes;
  std::vector<float> depth;                  // F32 [height, width]
  std::vector<ClipVertex> vertices;          // one item's transformed vertices
  std::vector<unsigned char> screen_codes;   // outcode of each vertex against the image
  std::vector<unsigned char> guard_codes;    // outcode against the guard band
  std::vector<std::pair<float, int>> order;  // (view depth of item origin, item index)
  RenderStats stats;

  const TriMesh& mesh(Shape shape, const Eigen::Vector3f& size) {
    const MeshKey key = mesh_key(shape, size);
    auto it = meshes.find(key);
    if (it != meshes.end()) return it->second;
    if (meshes.size() >= kMaxCachedMeshes) meshes.clear();
    return meshes.emplace(key, tessellate(shape, size)).first->second;
  }
};

Renderer::Renderer() : scratch_(std::make_unique<Scratch>()) {}
Renderer::~Renderer() = default;
Renderer::Renderer(Renderer&&) noexcept = default;
Renderer& Renderer::operator=(Renderer&&) noexcept = default;

const RenderStats& Renderer::last_stats() const { return scratch_->stats; }

void Renderer::render(std::span<const RenderItem> items, const Camera& camera,
                      const Lighting& lighting, Rgb8Image& out) {
  if (camera.width < 1 || camera.width > 4096 || camera.height < 1 || camera.height > 4096)
    throw std::invalid_argument("Renderer::render: camera size " + std::to_string(camera.width) +
                                "x" + std::to_string(camera.height) +
                                " is outside [1, 4096] x [1, 4096]");
  if (!(camera.fov_y_deg > 0.f && camera.fov_y_deg < 180.f))
    throw std::invalid_argument("Renderer::render: camera fov_y_deg " +
                                std::to_string(camera.fov_y_deg) + " is outside (0, 180)");
  if (!(camera.near_clip > 0.f))
    throw std::invalid_argument("Renderer::render: camera near_clip must be positive");
  const Eigen::Vector3f forward_raw = camera.target - camera.eye;
  if (!(forward_raw.norm() > 1e-9f))
    throw std::invalid_argument("Renderer::render: camera eye and target coincide");

  if (!scratch_) throw std::logic_error("Renderer::render on a moved-from Renderer");
  Scratch& s = *scratch_;
  s.stats = RenderStats{};
  s.stats.items = static_cast<int>(items.size());

  const int width = camera.width, height = camera.height;
  const std::size_t n_pixels = static_cast<std::size_t>(width) * height;
  out.width = width;
  out.height = height;
  out.pixels.resize(n_pixels * 3);
  s.depth.assign(n_pixels, 0.f);

  // Background: a vertical gradient, one colour per row.
  for (int y = 0; y < height; ++y) {
    const float t = (static_cast<float>(y) + 0.5f) / static_cast<float>(height);
    const Eigen::Vector3f c =
        lighting.background_top + t * (lighting.background_bottom - lighting.background_top);
    const std::array<std::uint8_t, 3> px{to_u8(c.x()), to_u8(c.y()), to_u8(c.z())};
    std::uint8_t* row = out.pixels.data() + static_cast<std::size_t>(y) * width * 3;
    for (int x = 0; x < width; ++x) std::copy(px.begin(), px.end(), row + 3 * x);
  }

  // View basis: right, up, forward; image x follows right, image y follows -up.
  const Eigen::Vector3f forward = forward_raw.normalized();
  Eigen::Vector3f up = camera.up;
  if (!(forward.cross(up).norm() > 1e-6f * std::max(up.norm(), 1e-30f))) {
    const Eigen::Vector3f a = forward.cwiseAbs();
    up = a.x() <= a.y() && a.x() <= a.z() ? Eigen::Vector3f::UnitX()
         : a.y() <= a.z()                 ? Eigen::Vector3f::UnitY()
                                          : Eigen::Vector3f::UnitZ();
  }
  const Eigen::Vector3f right = forward.cross(up).normalized();
  const Eigen::Vector3f view_up = right.cross(forward);
  const float focal = 0.5f * static_cast<float>(height) /
                      std::tan(0.5f * camera.fov_y_deg * std::numbers::pi_v<float> / 180.f);
  const float cx = 0.5f * static_cast<float>(width), cy = 0.5f * static_cast<float>(height);
  // World point -> (X, Y, W): X = focal * right.(p - eye) + cx * W, Y = -focal * up.(p - eye)
  // + cy * W, W = forward.(p - eye).
  Eigen::Matrix<float, 3, 4> view_projection;
  view_projection.block<1, 3>(0, 0) = (focal * right + cx * forward).transpose();
  view_projection.block<1, 3>(1, 0) = (-focal * view_up + cy * forward).transpose();
  view_projection.block<1, 3>(2, 0) = forward.transpose();
  view_projection.col(3) = -view_projection.block<3, 3>(0, 0) * camera.eye;

  Eigen::Vector3f to_light = -lighting.direction;
  to_light = to_light.norm() > 0.f ? to_light.normalized() : Eigen::Vector3f::Zero();
  const Eigen::Vector3f diffuse = lighting.intensity * lighting.light_color;

  Frame frame;
  frame.width = width;
  frame.height = height;
  frame.near_clip = camera.near_clip;
  frame.guard = static_cast<float>(std::max(width, height));
  frame.rgb = out.pixels.data();
  frame.depth = s.depth.data();

  // Front to back, so the depth test rejects hidden pixels before they are shaded.
  s.order.clear();
  for (std::size_t i = 0; i < items.size(); ++i) {
    float depth =
        view_projection.row(2).head<3>().dot(items[i].pose.translation()) + view_projection(2, 3);
    if (!std::isfinite(depth)) depth = std::numeric_limits<float>::max();  // keeps sort valid
    s.order.emplace_back(depth, static_cast<int>(i));
  }
  std::sort(s.order.begin(), s.order.end());

  for (const auto& [unused_depth, index] : s.order) {
    const RenderItem& item = items[index];
    const TriMesh& mesh = s.mesh(item.shape, item.size);
    const Material& material = item.material;
    const bool textured = material.pattern != Pattern::Solid;
    const Eigen::Matrix<float, 3, 4> m = view_projection * item.pose.matrix();
    const Eigen::Matrix3f rotation = item.pose.linear();

    const std::size_t n = mesh.positions.size();
    s.vertices.resize(n);
    s.screen_codes.resize(n);
    s.guard_codes.resize(n);
    for (std::size_t i = 0; i < n; ++i) {
      const Eigen::Vector3f& p = mesh.positions[i];
      const Eigen::Vector3f clip = m.block<3, 3>(0, 0) * p + m.col(3);
      const float lambert = std::max(0.f, (rotation * mesh.normals[i]).dot(to_light));
      Eigen::Vector3f light = Eigen::Vector3f::Constant(lighting.ambient) + lambert * diffuse;
      if (!textured) light = light.cwiseProduct(material.color);
      ClipVertex& v = s.vertices[i];
      v = {clip.x(), clip.y(), clip.z(), {light.x(), light.y(), light.z()}, {p.x(), p.y(), p.z()}};
      s.screen_codes[i] = static_cast<unsigned char>(outcode(v, 0.f, frame));
      s.guard_codes[i] = static_cast<unsigned char>(outcode(v, frame.guard, frame));
    }

    Surface surface;
    surface.material = &material;
    surface.inv_scale = 1.f / std::max(material.pattern_scale, 1e-4f);
    for (const auto& tri : mesh.triangles) {
      ++s.stats.triangles;
      const ClipVertex &a = s.vertices[tri[0]], &b = s.vertices[tri[1]], &c = s.vertices[tri[2]];
      if (s.screen_codes[tri[0]] & s.screen_codes[tri[1]] & s.screen_codes[tri[2]]) {
        ++s.stats.triangles_culled;  // entirely outside one side of the view
        continue;
      }
      if (textured) {
        // The pattern's face plane: the two object axes most perpendicular to the normal.
        const Eigen::Vector3f normal = (mesh.positions[tri[1]] - mesh.positions[tri[0]])
                                           .cross(mesh.positions[tri[2]] - mesh.positions[tri[0]])
                                           .cwiseAbs();
        surface.axis_w = normal.x() >= normal.y() && normal.x() >= normal.z() ? 0
                         : normal.y() >= normal.z()                           ? 1
                                                                              : 2;
        surface.axis_u = surface.axis_w == 0 ? 1 : 0;
        surface.axis_v = surface.axis_w == 2 ? 1 : 2;
      }
      const auto draw = [&](const ClipVertex& p, const ClipVertex& q, const ClipVertex& r) {
        switch (material.pattern) {
          case Pattern::Solid:
            return raster_triangle<Pattern::Solid>(p, q, r, surface, frame, s.stats);
          case Pattern::Checker:
            return raster_triangle<Pattern::Checker>(p, q, r, surface, frame, s.stats);
          case Pattern::Wood:
            return raster_triangle<Pattern::Wood>(p, q, r, surface, frame, s.stats);
          case Pattern::Stripes:
            return raster_triangle<Pattern::Stripes>(p, q, r, surface, frame, s.stats);
          case Pattern::Noise:
            return raster_triangle<Pattern::Noise>(p, q, r, surface, frame, s.stats);
        }
      };
      const unsigned crossing =
          s.guard_codes[tri[0]] | s.guard_codes[tri[1]] | s.guard_codes[tri[2]];
      if (crossing == 0) {
        draw(a, b, c);
        continue;
      }
      // Clip against the near plane and whichever guard-band planes the triangle crosses.
      ++s.stats.triangles_clipped;
      ClipVertex poly[2][16];
      poly[0][0] = a;
      poly[0][1] = b;
      poly[0][2] = c;
      int count = 3, cur = 0;
      for (unsigned plane = kNear; plane <= kBottom && count >= 3; plane <<= 1) {
        if (!(crossing & plane)) continue;
        count = clip_polygon(poly[cur], count, poly[1 - cur], plane, frame.guard, frame);
        cur = 1 - cur;
      }
      for (int i = 1; i + 1 < count; ++i) draw(poly[cur][0], poly[cur][i], poly[cur][i + 1]);
    }
  }
}

}  // namespace qualm::sim
