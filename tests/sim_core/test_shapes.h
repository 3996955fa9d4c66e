// Analytic test shapes: exact NURBS designs and tessellated stock meshes whose chordal error is
// measured from the mesh itself, so tests compare against geometry, not against our own output.
#pragma once

#include <Eigen/Geometry>
#include <cmath>
#include <map>
#include <span>
#include <vector>

#include "surfgrind/sim/geometry/nurbs.h"
#include "surfgrind/sim/mesh/triangle_mesh.h"

namespace surfgrind::sim::testing {

// The plane z = 0 parametrised by (u, v) = (x, y): the frames of the test-only trimmed patches.
inline void EvaluateXyPlane(std::span<const Eigen::Vector2d> uv, std::span<SurfaceFrame> out) {
  for (size_t k = 0; k < uv.size(); ++k) {
    out[k].p = {uv[k].x(), uv[k].y(), 0};
    out[k].du = {1, 0, 0};
    out[k].dv = {0, 1, 0};
    out[k].n = {0, 0, 1};
  }
}

inline NurbsSurface Plate(double lx = 100, double ly = 50, double z = 0) {
  NurbsSurface s;
  s.degree_u = s.degree_v = 1;
  s.count_u = s.count_v = 2;
  s.knots_u = s.knots_v = {0, 0, 1, 1};
  s.control_points = {{0, 0, z}, {lx, 0, z}, {0, ly, z}, {lx, ly, z}};
  return s;
}

// An exact rational quadratic circle through `quarters` quarter arcs (1..4) of radius r in the
// xy plane, as (control points, weights, knots) of a degree-2 curve.
struct Arc {
  std::vector<Eigen::Vector2d> points;
  std::vector<double> weights, knots;
};
inline Arc CircleArc(double r, int quarters, double start_rad = 0) {
  Arc a;
  const double w = std::sqrt(0.5);
  a.knots = {0, 0, 0};
  for (int q = 0; q < quarters; ++q) {
    const double t0 = start_rad + q * M_PI / 2, tm = t0 + M_PI / 4;
    if (q == 0) {
      a.points.emplace_back(r * std::cos(t0), r * std::sin(t0));
      a.weights.push_back(1);
    }
    a.points.emplace_back(r / w * std::cos(tm), r / w * std::sin(tm));
    a.weights.push_back(w);
    a.points.emplace_back(r * std::cos(t0 + M_PI / 2), r * std::sin(t0 + M_PI / 2));
    a.weights.push_back(1);
    const double k = static_cast<double>(q + 1) / quarters;
    if (q + 1 < quarters) {
      a.knots.push_back(k);
      a.knots.push_back(k);
    }
  }
  a.knots.insert(a.knots.end(), {1, 1, 1});
  return a;
}

// Half a cylinder of radius r about the z axis (x >= 0 half... the arc from -90 to +90 degrees),
// z in [0, h], normals outward.
inline NurbsSurface HalfCylinder(double r, double h) {
  const Arc a = CircleArc(r, 2, -M_PI / 2);
  NurbsSurface s;
  s.degree_u = 2;
  s.degree_v = 1;
  s.count_u = static_cast<int>(a.points.size());
  s.count_v = 2;
  s.knots_u = a.knots;
  s.knots_v = {0, 0, 1, 1};
  for (double z : {0.0, h}) {
    for (size_t i = 0; i < a.points.size(); ++i) {
      s.control_points.emplace_back(a.points[i].x(), a.points[i].y(), z);
      s.weights.push_back(a.weights[i]);
    }
  }
  return s;
}

// A full sphere of radius r about the origin as one patch: u the full circle of longitude,
// v the meridian from the south pole to the north pole (two degenerate edges: the poles).
inline NurbsSurface Sphere(double r) {
  const Arc lon = CircleArc(1.0, 4);
  const Arc mer = CircleArc(r, 2, -M_PI / 2);  // (x, y) = (radius in the xy plane, z)
  NurbsSurface s;
  s.degree_u = s.degree_v = 2;
  s.count_u = static_cast<int>(lon.points.size());
  s.count_v = static_cast<int>(mer.points.size());
  s.knots_u = lon.knots;
  s.knots_v = mer.knots;
  for (size_t j = 0; j < mer.points.size(); ++j) {
    for (size_t i = 0; i < lon.points.size(); ++i) {
      const double rho = mer.points[j].x(), z = mer.points[j].y();
      s.control_points.emplace_back(rho * lon.points[i].x(), rho * lon.points[i].y(), z);
      s.weights.push_back(lon.weights[i] * mer.weights[j]);
    }
  }
  return s;
}

// A tessellated open cylinder (lateral surface) of radius r about the z axis, z in [z0, z1].
inline TriangleMesh CylinderMesh(double r, double z0, double z1, int segments, int rings = 4) {
  TriangleMesh m;
  for (int k = 0; k <= rings; ++k) {
    for (int s = 0; s < segments; ++s) {
      const double t = 2 * M_PI * s / segments, z = z0 + (z1 - z0) * k / rings;
      m.vertices_mm.emplace_back(r * std::cos(t), r * std::sin(t), z);
    }
  }
  for (int k = 0; k < rings; ++k) {
    for (int s = 0; s < segments; ++s) {
      const uint32_t a = k * segments + s, b = k * segments + (s + 1) % segments;
      m.triangles.push_back({a, b, a + segments});
      m.triangles.push_back({b, b + segments, a + segments});
    }
  }
  return m;
}

// An icosphere of radius r: an icosahedron subdivided `levels` times, vertices on the sphere.
inline TriangleMesh IcosphereMesh(double r, int levels) {
  const double t = (1 + std::sqrt(5.0)) / 2;
  std::vector<Eigen::Vector3d> v = {{-1, t, 0}, {1, t, 0}, {-1, -t, 0}, {1, -t, 0},
                                    {0, -1, t}, {0, 1, t}, {0, -1, -t}, {0, 1, -t},
                                    {t, 0, -1}, {t, 0, 1}, {-t, 0, -1}, {-t, 0, 1}};
  std::vector<std::array<uint32_t, 3>> f = {
      {0, 11, 5},  {0, 5, 1},  {0, 1, 7},  {0, 7, 10}, {0, 10, 11}, {1, 5, 9}, {5, 11, 4},
      {11, 10, 2}, {10, 7, 6}, {7, 1, 8},  {3, 9, 4},  {3, 4, 2},   {3, 2, 6}, {3, 6, 8},
      {3, 8, 9},   {4, 9, 5},  {2, 4, 11}, {6, 2, 10}, {8, 6, 7},   {9, 8, 1}};
  for (auto& p : v) p.normalize();
  for (int l = 0; l < levels; ++l) {
    std::map<std::pair<uint32_t, uint32_t>, uint32_t> mid;
    auto middle = [&](uint32_t a, uint32_t b) {
      const auto key = std::minmax(a, b);
      auto it = mid.find(key);
      if (it != mid.end()) return it->second;
      v.push_back((v[a] + v[b]).normalized());
      return mid[key] = static_cast<uint32_t>(v.size() - 1);
    };
    std::vector<std::array<uint32_t, 3>> g;
    for (const auto& tri : f) {
      const uint32_t a = middle(tri[0], tri[1]), b = middle(tri[1], tri[2]),
                     c = middle(tri[2], tri[0]);
      g.push_back({tri[0], a, c});
      g.push_back({tri[1], b, a});
      g.push_back({tri[2], c, b});
      g.push_back({a, b, c});
    }
    f = std::move(g);
  }
  TriangleMesh m;
  for (const auto& p : v) m.vertices_mm.push_back((r * p).cast<float>());
  m.triangles = f;
  return m;
}

// A plane z = a + bx x + by y as two triangles over [x0, x1] x [y0, y1].
inline TriangleMesh PlaneMesh(double a, double bx, double by, double x0 = -50, double x1 = 150,
                              double y0 = -50, double y1 = 100) {
  TriangleMesh m;
  for (double y : {y0, y1}) {
    for (double x : {x0, x1}) m.vertices_mm.emplace_back(x, y, a + bx * x + by * y);
  }
  m.triangles = {{0, 1, 3}, {0, 3, 2}};
  return m;
}

// The chordal error of a mesh whose vertices lie on a sphere (axis = false) or on a cylinder
// about z (axis = true) of radius r: r minus the least distance from the centre (axis) to a
// triangle's plane... for the cylinder, to its facet line in the xy plane.
inline double ChordalError(const TriangleMesh& m, double r, bool axis) {
  double least = r;
  for (const auto& t : m.triangles) {
    Eigen::Vector3d a = m.vertices_mm[t[0]].cast<double>(), b = m.vertices_mm[t[1]].cast<double>(),
                    c = m.vertices_mm[t[2]].cast<double>();
    if (axis) {
      a.z() = b.z() = c.z() = 0;
      // The facet is a vertical rectangle; its distance from the axis is that of its xy chord.
      const Eigen::Vector3d p = (a - b).norm() > (a - c).norm() ? b : c;
      const Eigen::Vector3d d = (p - a).normalized();
      least = std::min(least, (a - a.dot(d) * d).norm());
    } else {
      const Eigen::Vector3d n = (b - a).cross(c - a).normalized();
      least = std::min(least, std::abs(n.dot(a)));
    }
  }
  return r - least;
}

}  // namespace surfgrind::sim::testing
