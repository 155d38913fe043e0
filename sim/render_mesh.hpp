// Triangle meshes of Bullet's primitive shapes, for the software rasterizer (render.hpp).
#pragma once

#include <array>
#include <cstdint>
#include <vector>

#include <Eigen/Core>

#include "sim/render.hpp"

namespace qualm::sim {

/// An indexed triangle mesh in the shape's own frame. Triangles wind counter-clockwise seen
/// from outside (normal = (b - a) x (c - a) points out); the surface is closed. Flat parts
/// (box faces, cylinder caps) have their own vertices so their normals stay sharp.
struct TriMesh {
  std::vector<Eigen::Vector3f> positions;               // F32 [n_vertices, 3], metres
  std::vector<Eigen::Vector3f> normals;                 // F32 [n_vertices, 3], unit length
  std::vector<std::array<std::uint32_t, 3>> triangles;  // [n_triangles, 3] vertex indices
};

/// Round shapes are cut into this many slices around their axis.
inline constexpr int kMeshSlices = 16;
/// A sphere is cut into this many stacks from pole to pole (a capsule's two caps share them).
inline constexpr int kMeshStacks = 8;

/// The mesh of one primitive; size as in RenderItem::size.
/// Throws std::invalid_argument if a used size component is not positive.
TriMesh tessellate(Shape shape, const Eigen::Vector3f& size);

}  // namespace qualm::sim
