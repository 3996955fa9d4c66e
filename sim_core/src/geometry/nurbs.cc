#include "surfgrind/sim/geometry/nurbs.h"

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <string>

#include "surfgrind/sim/error.h"

namespace surfgrind::sim {
namespace {

constexpr int kMaxDegree = 15;  // bounds the stack arrays of the evaluator

// The knot span index i with knots[i] <= u < knots[i+1], in [p, n] (The NURBS Book, A2.1).
int FindSpan(int n, int p, double u, const std::vector<double>& U) {
  if (u >= U[n + 1]) return n;
  if (u <= U[p]) return p;
  // The last i in [p, n] with U[i] <= u.
  const auto it = std::upper_bound(U.begin() + p, U.begin() + n + 1, u);
  return static_cast<int>(it - U.begin()) - 1;
}

// ders[k][j] = k-th derivative of N_{span-p+j,p} at u, k <= nd (The NURBS Book, A2.3).
void DersBasisFuns(int span, double u, int p, int nd, const std::vector<double>& U,
                   double ders[3][kMaxDegree + 1]) {
  double ndu[kMaxDegree + 1][kMaxDegree + 1];
  double left[kMaxDegree + 1], right[kMaxDegree + 1];
  ndu[0][0] = 1.0;
  for (int j = 1; j <= p; ++j) {
    left[j] = u - U[span + 1 - j];
    right[j] = U[span + j] - u;
    double saved = 0.0;
    for (int r = 0; r < j; ++r) {
      ndu[j][r] = right[r + 1] + left[j - r];  // lower triangle: knot differences
      const double temp = ndu[r][j - 1] / ndu[j][r];
      ndu[r][j] = saved + right[r + 1] * temp;  // upper triangle: basis functions
      saved = left[j - r] * temp;
    }
    ndu[j][j] = saved;
  }
  for (int j = 0; j <= p; ++j) ders[0][j] = ndu[j][p];
  double a[2][kMaxDegree + 1];
  for (int r = 0; r <= p; ++r) {
    int s1 = 0, s2 = 1;
    a[0][0] = 1.0;
    for (int k = 1; k <= nd; ++k) {
      double d = 0.0;
      const int rk = r - k, pk = p - k;
      if (r >= k) {
        a[s2][0] = a[s1][0] / ndu[pk + 1][rk];
        d = a[s2][0] * ndu[rk][pk];
      }
      const int j1 = rk >= -1 ? 1 : -rk;
      const int j2 = (r - 1 <= pk) ? k - 1 : p - r;
      for (int j = j1; j <= j2; ++j) {
        a[s2][j] = (a[s1][j] - a[s1][j - 1]) / ndu[pk + 1][rk + j];
        d += a[s2][j] * ndu[rk + j][pk];
      }
      if (r <= pk) {
        a[s2][k] = -a[s1][k - 1] / ndu[pk + 1][r];
        d += a[s2][k] * ndu[r][pk];
      }
      ders[k][r] = d;
      std::swap(s1, s2);
    }
  }
  int r = p;
  for (int k = 1; k <= nd; ++k) {
    for (int j = 0; j <= p; ++j) ders[k][j] *= r;
    r *= (p - k);
  }
  for (int k = p + 1; k <= nd; ++k) {
    for (int j = 0; j <= p; ++j) ders[k][j] = 0.0;  // derivatives above the degree vanish
  }
}

// Basis functions and derivatives at one parameter, for one direction.
struct Basis {
  int span = 0;
  double d[3][kMaxDegree + 1];  // value, first, second derivative
};

Basis MakeBasis(int count, int degree, const std::vector<double>& knots, double t, int nd) {
  Basis b;
  const double lo = knots[degree], hi = knots[count];
  t = std::clamp(t, lo, hi);
  b.span = FindSpan(count - 1, degree, t, knots);
  DersBasisFuns(b.span, t, degree, nd, knots, b.d);
  return b;
}

double Weight(const NurbsSurface& s, int index) {
  return s.weights.empty() ? 1.0 : s.weights[index];
}

// Homogeneous derivatives A^(k,l) (xyz times w) and w^(k,l) for k + l <= nd (A3.6 on 4D points),
// then the rational ones by A4.4.
void RationalDerivatives(const NurbsSurface& s, const Basis& bu, const Basis& bv, int nd,
                         Eigen::Vector3d skl[3][3]) {
  Eigen::Vector3d a[3][3];
  double w[3][3] = {};
  for (auto& row : a) {
    for (auto& x : row) x.setZero();
  }
  const int p = s.degree_u, q = s.degree_v;
  for (int jj = 0; jj <= q; ++jj) {
    const int j = bv.span - q + jj;
    // temp^(k) = sum_i N_i^(k)(u) Pw_ij, for this row j.
    Eigen::Vector3d ta[3] = {Eigen::Vector3d::Zero(), Eigen::Vector3d::Zero(),
                             Eigen::Vector3d::Zero()};
    double tw[3] = {0, 0, 0};
    for (int ii = 0; ii <= p; ++ii) {
      const int idx = (bu.span - p + ii) + s.count_u * j;
      const double wi = Weight(s, idx);
      const Eigen::Vector3d pw = s.control_points[idx] * wi;
      for (int k = 0; k <= nd; ++k) {
        ta[k] += bu.d[k][ii] * pw;
        tw[k] += bu.d[k][ii] * wi;
      }
    }
    for (int k = 0; k <= nd; ++k) {
      for (int l = 0; l + k <= nd; ++l) {
        a[k][l] += bv.d[l][jj] * ta[k];
        w[k][l] += bv.d[l][jj] * tw[k];
      }
    }
  }
  static constexpr double kBinom[3][3] = {{1, 0, 0}, {1, 1, 0}, {1, 2, 1}};
  for (int k = 0; k <= nd; ++k) {
    for (int l = 0; l + k <= nd; ++l) {
      Eigen::Vector3d v = a[k][l];
      for (int j = 1; j <= l; ++j) v -= kBinom[l][j] * w[0][j] * skl[k][l - j];
      for (int i = 1; i <= k; ++i) {
        v -= kBinom[k][i] * w[i][0] * skl[k - i][l];
        Eigen::Vector3d v2 = Eigen::Vector3d::Zero();
        for (int j = 1; j <= l; ++j) v2 += kBinom[l][j] * w[i][j] * skl[k - i][l - j];
        v -= kBinom[k][i] * v2;
      }
      skl[k][l] = v / w[0][0];
    }
  }
}

SurfaceFrame FrameFrom(const NurbsSurface& s, const Eigen::Vector3d skl[3][3]) {
  SurfaceFrame f;
  f.p = skl[0][0];
  f.du = skl[1][0];
  f.dv = skl[0][1];
  const Eigen::Vector3d n = f.du.cross(f.dv);
  const double len = n.norm();
  const double scale = f.du.norm() * f.dv.norm();
  if (len > 1e-12 * scale && len > 0) f.n = (s.reverse_normal ? -n : n) / len;
  return f;
}

void CheckKnots(const std::vector<double>& knots, int count, int degree, std::string_view where,
                const char* name, const char* count_name, const char* degree_name) {
  const std::string field = std::string(where) + "." + name;
  const size_t expected = static_cast<size_t>(count) + degree + 1;
  if (knots.size() != expected) {
    ThrowInvalid(field, "has " + std::to_string(knots.size()) + " knots, expected " + count_name +
                            " + " + degree_name + " + 1 = " + std::to_string(expected));
  }
  for (size_t i = 0; i < knots.size(); ++i) {
    if (!std::isfinite(knots[i])) {
      ThrowInvalid(field + "[" + std::to_string(i) + "]",
                   "is not finite (" + FormatNumber(knots[i]) + ")");
    }
    if (i > 0 && knots[i] < knots[i - 1]) {
      ThrowInvalid(field + "[" + std::to_string(i) + "]",
                   "decreases: " + FormatNumber(knots[i]) + " after " + FormatNumber(knots[i - 1]) +
                       " (knots must be non-decreasing)");
    }
  }
  if (!(knots[count] > knots[degree])) {
    ThrowInvalid(field, "spans an empty parameter domain [" + FormatNumber(knots[degree]) + ", " +
                            FormatNumber(knots[count]) + "]");
  }
  // Interior knots of multiplicity > degree make the surface discontinuous.
  for (int i = degree + 1; i < count;) {
    int m = 1;
    while (i + m < count && knots[i + m] == knots[i]) ++m;
    if (m > degree) {
      ThrowInvalid(field, "has interior knot " + FormatNumber(knots[i]) + " of multiplicity " +
                              std::to_string(m) + " > " + degree_name + " " +
                              std::to_string(degree) + " (the surface would break apart)");
    }
    i += m;
  }
}

}  // namespace

void ValidateNurbs(const NurbsSurface& s, std::string_view where) {
  const std::string w(where);
  if (s.degree_u < 1 || s.degree_u > kMaxDegree) {
    ThrowInvalid(w + ".degreeU", "is " + std::to_string(s.degree_u) + ", expected 1 to " +
                                     std::to_string(kMaxDegree));
  }
  if (s.degree_v < 1 || s.degree_v > kMaxDegree) {
    ThrowInvalid(w + ".degreeV", "is " + std::to_string(s.degree_v) + ", expected 1 to " +
                                     std::to_string(kMaxDegree));
  }
  if (s.count_u < s.degree_u + 1) {
    ThrowInvalid(w + ".countU",
                 "is " + std::to_string(s.count_u) +
                     ", expected at least degreeU + 1 = " + std::to_string(s.degree_u + 1));
  }
  if (s.count_v < s.degree_v + 1) {
    ThrowInvalid(w + ".countV",
                 "is " + std::to_string(s.count_v) +
                     ", expected at least degreeV + 1 = " + std::to_string(s.degree_v + 1));
  }
  if (static_cast<int64_t>(s.count_u) * s.count_v > 100'000'000) {
    ThrowInvalid(w, "has " + std::to_string(static_cast<int64_t>(s.count_u) * s.count_v) +
                        " control points, more than the limit of 100000000");
  }
  CheckKnots(s.knots_u, s.count_u, s.degree_u, where, "knotsU", "countU", "degreeU");
  CheckKnots(s.knots_v, s.count_v, s.degree_v, where, "knotsV", "countV", "degreeV");
  const size_t n = static_cast<size_t>(s.count_u) * s.count_v;
  if (s.control_points.size() != n) {
    ThrowInvalid(w + ".controlPointsMm",
                 "has " + std::to_string(s.control_points.size()) +
                     " points, expected countU * countV = " + std::to_string(n));
  }
  for (size_t i = 0; i < n; ++i) {
    const Eigen::Vector3d& c = s.control_points[i];
    if (!c.allFinite()) {
      ThrowInvalid(w + ".controlPointsMm[" + std::to_string(i) + "]",
                   "is not finite (" + FormatNumber(c.x()) + ", " + FormatNumber(c.y()) + ", " +
                       FormatNumber(c.z()) + ")");
    }
  }
  if (!s.weights.empty()) {
    if (s.weights.size() != n) {
      ThrowInvalid(w + ".weights",
                   "has " + std::to_string(s.weights.size()) +
                       " weights, expected none or countU * countV = " + std::to_string(n));
    }
    for (size_t i = 0; i < n; ++i) {
      if (!(std::isfinite(s.weights[i]) && s.weights[i] > 0)) {
        ThrowInvalid(w + ".weights[" + std::to_string(i) + "]",
                     "is " + FormatNumber(s.weights[i]) + ", expected a finite weight > 0");
      }
    }
  }
  // Degenerate: the patch must have area. Sample it and compare its area with its size.
  constexpr int kProbe = 9;
  double area = 0.0;
  Eigen::AlignedBox3d box;
  const double u0 = s.knots_u[s.degree_u], u1 = s.knots_u[s.count_u];
  const double v0 = s.knots_v[s.degree_v], v1 = s.knots_v[s.count_v];
  for (int j = 0; j < kProbe; ++j) {
    for (int i = 0; i < kProbe; ++i) {
      const double u = u0 + (u1 - u0) * (i + 0.5) / kProbe;
      const double v = v0 + (v1 - v0) * (j + 0.5) / kProbe;
      const SurfaceDerivatives d = EvaluateNurbs(s, u, v);
      area += d.du.cross(d.dv).norm() * (u1 - u0) * (v1 - v0) / (kProbe * kProbe);
    }
  }
  for (const auto& c : s.control_points) box.extend(c);
  const double size = box.diagonal().norm();
  if (!(area > 1e-12 * size * size) || size == 0) {
    ThrowInvalid(w, "is degenerate: its surface has no area (" + FormatNumber(area) +
                        " mm^2; control net spans " + FormatNumber(size) + " mm)");
  }
}

SurfaceDerivatives EvaluateNurbs(const NurbsSurface& s, double u, double v) {
  const Basis bu = MakeBasis(s.count_u, s.degree_u, s.knots_u, u, 2);
  const Basis bv = MakeBasis(s.count_v, s.degree_v, s.knots_v, v, 2);
  Eigen::Vector3d skl[3][3];
  RationalDerivatives(s, bu, bv, 2, skl);
  return {skl[0][0], skl[1][0], skl[0][1], skl[2][0], skl[1][1], skl[0][2]};
}

NurbsPatch::NurbsPatch(NurbsSurface surface, std::string name)
    : s_(std::move(surface)), name_(std::move(name)) {}

ParamBox NurbsPatch::Domain() const {
  return {s_.knots_u[s_.degree_u], s_.knots_u[s_.count_u], s_.knots_v[s_.degree_v],
          s_.knots_v[s_.count_v]};
}

void NurbsPatch::Evaluate(std::span<const Eigen::Vector2d> uv, std::span<SurfaceFrame> out) const {
  for (size_t k = 0; k < uv.size(); ++k) {
    const Basis bu = MakeBasis(s_.count_u, s_.degree_u, s_.knots_u, uv[k].x(), 1);
    const Basis bv = MakeBasis(s_.count_v, s_.degree_v, s_.knots_v, uv[k].y(), 1);
    Eigen::Vector3d skl[3][3];
    RationalDerivatives(s_, bu, bv, 1, skl);
    out[k] = FrameFrom(s_, skl);
  }
}

void NurbsPatch::EvaluateGrid(std::span<const double> us, std::span<const double> vs,
                              std::span<SurfaceFrame> out) const {
  // Row by row: contract the homogeneous control net with the v basis (and its derivative) once
  // per row, leaving two 4D control polygons in u; each point then costs 3 (p+1) 4D multiply-adds
  // instead of (p+1)(q+1) times that.
  const int p = s_.degree_u, q = s_.degree_v, nu_ctrl = s_.count_u;
  std::vector<Basis> bus(us.size());
  for (size_t i = 0; i < us.size(); ++i) {
    bus[i] = MakeBasis(s_.count_u, s_.degree_u, s_.knots_u, us[i], 1);
  }
  std::vector<Eigen::Vector4d> c(nu_ctrl), dc(nu_ctrl);  // (xw, yw, zw, w) contracted in v
  for (size_t j = 0; j < vs.size(); ++j) {
    const Basis bv = MakeBasis(s_.count_v, s_.degree_v, s_.knots_v, vs[j], 1);
    for (int k = 0; k < nu_ctrl; ++k) {
      Eigen::Vector4d a = Eigen::Vector4d::Zero(), b = Eigen::Vector4d::Zero();
      for (int jj = 0; jj <= q; ++jj) {
        const int idx = k + nu_ctrl * (bv.span - q + jj);
        const double w = Weight(s_, idx);
        const Eigen::Vector4d pw(s_.control_points[idx].x() * w, s_.control_points[idx].y() * w,
                                 s_.control_points[idx].z() * w, w);
        a += bv.d[0][jj] * pw;
        b += bv.d[1][jj] * pw;
      }
      c[k] = a;
      dc[k] = b;
    }
    for (size_t i = 0; i < us.size(); ++i) {
      const Basis& bu = bus[i];
      Eigen::Vector4d s = Eigen::Vector4d::Zero(), su = Eigen::Vector4d::Zero(),
                      sv = Eigen::Vector4d::Zero();
      for (int ii = 0; ii <= p; ++ii) {
        const int k = bu.span - p + ii;
        s += bu.d[0][ii] * c[k];
        su += bu.d[1][ii] * c[k];
        sv += bu.d[0][ii] * dc[k];
      }
      Eigen::Vector3d skl[3][3];
      skl[0][0] = s.head<3>() / s.w();
      skl[1][0] = (su.head<3>() - su.w() * skl[0][0]) / s.w();
      skl[0][1] = (sv.head<3>() - sv.w() * skl[0][0]) / s.w();
      out[i + us.size() * j] = FrameFrom(s_, skl);
    }
  }
}

std::vector<std::vector<Eigen::Vector2d>> NurbsPatch::BoundaryPolylines(double max_step_mm) const {
  const ParamBox b = Domain();
  // The four domain edges as one loop: v = v0, u = u1, v = v1, u = u0.
  const Eigen::Vector2d corners[5] = {
      {b.u0, b.v0}, {b.u1, b.v0}, {b.u1, b.v1}, {b.u0, b.v1}, {b.u0, b.v0}};
  std::vector<std::vector<Eigen::Vector2d>> lines;
  constexpr int kProbe = 64;
  for (int e = 0; e < 4; ++e) {
    std::vector<Eigen::Vector2d> probe(kProbe + 1);
    for (int k = 0; k <= kProbe; ++k) {
      probe[k] = corners[e] + (corners[e + 1] - corners[e]) * (static_cast<double>(k) / kProbe);
    }
    std::vector<SurfaceFrame> f(probe.size());
    Evaluate(probe, f);
    double length = 0.0;
    for (int k = 0; k < kProbe; ++k) length += (f[k + 1].p - f[k].p).norm();
    Eigen::AlignedBox3d box;
    for (const auto& c : s_.control_points) box.extend(c);
    if (length <= 1e-9 * (1.0 + box.diagonal().norm())) continue;  // a pole: no boundary curve
    const int segments =
        static_cast<int>(std::clamp(std::ceil(length / std::max(max_step_mm, 1e-9)), 1.0, 1e6));
    std::vector<Eigen::Vector2d> line(segments + 1);
    for (int k = 0; k <= segments; ++k) {
      line[k] = corners[e] + (corners[e + 1] - corners[e]) * (static_cast<double>(k) / segments);
    }
    lines.push_back(std::move(line));
  }
  return lines;
}

}  // namespace surfgrind::sim
