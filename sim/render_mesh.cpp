#include "sim/render_mesh.hpp"

#include <cmath>
#include <numbers>
#include <span>
#include <stdexcept>
#include <string>

namespace qualm::sim {
namespace {

// A point of a surface of revolution around Z: distance from the axis, height, and the
// outward normal's (radial, z) components.
struct ProfilePoint {
  float rho, z, n_rho, n_z;
};

// Sweeps a profile (ordered from top to bottom, or from axis outwards on a top cap) around
// Z. A point with rho == 0 is a pole: one vertex instead of a ring.
void add_lathe(std::span<const ProfilePoint> profile, int slices, TriMesh& mesh) {
  std::vector<std::uint32_t> ring_start;  // first vertex of each profile point's ring
  for (const ProfilePoint& p : profile) {
    ring_start.push_back(static_cast<std::uint32_t>(mesh.positions.size()));
    const int count = p.rho == 0.f ? 1 : slices;
    for (int j = 0; j < count; ++j) {
      const float phi = 2.f * std::numbers::pi_v<float> * static_cast<float>(j) / slices;
      const float c = std::cos(phi), s = std::sin(phi);
      mesh.positions.emplace_back(p.rho * c, p.rho * s, p.z);
      mesh.normals.push_back(Eigen::Vector3f(p.n_rho * c, p.n_rho * s, p.n_z).normalized());
    }
  }
  auto at = [&](std::size_t k, int j) {
    return profile[k].rho == 0.f ? ring_start[k]
                                 : ring_start[k] + static_cast<std::uint32_t>(j % slices);
  };
  for (std::size_t k = 0; k + 1 < profile.size(); ++k) {
    const bool upper_pole = profile[k].rho == 0.f, lower_pole = profile[k + 1].rho == 0.f;
    for (int j = 0; j < slices; ++j) {
      const std::uint32_t a = at(k, j), b = at(k, j + 1), c = at(k + 1, j), d = at(k + 1, j + 1);
      if (!lower_pole) mesh.triangles.push_back({a, c, d});
      if (!upper_pole) mesh.triangles.push_back({a, d, b});
    }
  }
}

TriMesh box_mesh(const Eigen::Vector3f& h) {
  TriMesh mesh;
  // Each face: outward normal n and tangents t1 x t2 = n.
  const Eigen::Vector3f X = Eigen::Vector3f::UnitX(), Y = Eigen::Vector3f::UnitY(),
                        Z = Eigen::Vector3f::UnitZ();
  const std::array<std::array<Eigen::Vector3f, 3>, 6> faces{
      {{X, Y, Z}, {-X, Z, Y}, {Y, Z, X}, {-Y, X, Z}, {Z, X, Y}, {-Z, Y, X}}};
  for (const auto& [n, t1, t2] : faces) {
    const auto base = static_cast<std::uint32_t>(mesh.positions.size());
    const Eigen::Vector3f c = n.cwiseProduct(h), e1 = t1.cwiseProduct(h), e2 = t2.cwiseProduct(h);
    const std::array<Eigen::Vector3f, 4> corners{c - e1 - e2, c + e1 - e2, c + e1 + e2,
                                                 c - e1 + e2};
    for (const Eigen::Vector3f& corner : corners) {
      mesh.positions.push_back(corner);
      mesh.normals.push_back(n);
    }
    mesh.triangles.push_back({base, base + 1, base + 2});
    mesh.triangles.push_back({base, base + 2, base + 3});
  }
  return mesh;
}

// Sphere (half_height == 0) or capsule: a sphere split at the equator, the top half raised
// by half_height and the bottom half lowered by it.
TriMesh round_mesh(float r, float half_height) {
  std::vector<ProfilePoint> profile;
  for (int i = 0; i <= kMeshStacks; ++i) {
    const float theta = std::numbers::pi_v<float> * static_cast<float>(i) / kMeshStacks;
    const float n_rho = i == 0 || i == kMeshStacks ? 0.f : std::sin(theta);
    const float n_z = std::cos(theta);
    const bool top = 2 * i <= kMeshStacks;
    if (half_height > 0.f && 2 * i == kMeshStacks) {  // equator ring twice: cylinder between
      profile.push_back({r * n_rho, half_height, n_rho, 0.f});
      profile.push_back({r * n_rho, -half_height, n_rho, 0.f});
      continue;
    }
    profile.push_back({r * n_rho, r * n_z + (top ? half_height : -half_height), n_rho, n_z});
  }
  TriMesh mesh;
  add_lathe(profile, kMeshSlices, mesh);
  return mesh;
}

TriMesh cylinder_mesh(float r, float hh) {
  TriMesh mesh;
  const std::array<ProfilePoint, 2> top{{{0.f, hh, 0.f, 1.f}, {r, hh, 0.f, 1.f}}};
  const std::array<ProfilePoint, 2> side{{{r, hh, 1.f, 0.f}, {r, -hh, 1.f, 0.f}}};
  const std::array<ProfilePoint, 2> bottom{{{r, -hh, 0.f, -1.f}, {0.f, -hh, 0.f, -1.f}}};
  add_lathe(top, kMeshSlices, mesh);
  add_lathe(side, kMeshSlices, mesh);
  add_lathe(bottom, kMeshSlices, mesh);
  return mesh;
}

void require_positive(float v, const char* what) {
  if (!(v > 0.f) || !std::isfinite(v))
    throw std::invalid_argument(std::string("tessellate: ") + what +
                                " must be positive and finite, got " + std::to_string(v));
}

}  // namespace

TriMesh tessellate(Shape shape, const Eigen::Vector3f& size) {
  switch (shape) {
    case Shape::Box:
      require_positive(size.x(), "box half extent x");
      require_positive(size.y(), "box half extent y");
      require_positive(size.z(), "box half extent z");
      return box_mesh(size);
    case Shape::Sphere:
      require_positive(size.x(), "sphere radius");
      return round_mesh(size.x(), 0.f);
    case Shape::Cylinder:
      require_positive(size.x(), "cylinder radius");
      require_positive(size.y(), "cylinder half height");
      return cylinder_mesh(size.x(), size.y());
    case Shape::Capsule:
      require_positive(size.x(), "capsule radius");
      if (!(size.y() >= 0.f) || !std::isfinite(size.y()))
        throw std::invalid_argument("tessellate: capsule half height must be >= 0, got " +
                                    std::to_string(size.y()));
      return round_mesh(size.x(), size.y());
  }
  throw std::invalid_argument("tessellate: unknown shape");
}

}  // namespace qualm::sim
