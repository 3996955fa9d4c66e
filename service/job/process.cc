#include "surfgrind/service/process.h"

#include <cmath>

#include "job/field_checks.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::service {
using internal::AtLeast;
using internal::AtMost;
using internal::Finite;
using internal::Positive;
using internal::WithinMagnitude;
namespace {

// Positive and within [lo, hi], else an error naming the field with the value and the bound.
double PositiveWithin(double x, double lo, double hi, const std::string& field,
                      const std::string& unit) {
  Positive(x, field);
  AtLeast(x, lo, field, unit);
  return AtMost(x, hi, field, unit);
}

}  // namespace

CellInputs CellFromProto(const v1::Cell& cell, const std::filesystem::path& base_dir,
                         const std::string& field) {
  CellInputs in;
  const std::string wf = field + ".wheel";
  if (!cell.has_wheel()) ThrowInvalid(wf, "is required");
  const v1::Wheel& w = cell.wheel();
  in.wheel.radius_mm = PositiveWithin(w.radius_mm(), limits::kMinWheelSizeMm,
                                      limits::kMaxWheelRadiusMm, wf + ".radiusMm", " mm");
  in.wheel.width_mm = PositiveWithin(w.width_mm(), limits::kMinWheelSizeMm,
                                     limits::kMaxWheelWidthMm, wf + ".widthMm", " mm");
  in.wheel.edge_radius_mm = Finite(w.edge_radius_mm(), wf + ".edgeRadiusMm");
  if (w.edge_radius_mm() < 0 || w.edge_radius_mm() > 0.5 * w.width_mm()) {
    ThrowInvalid(wf + ".edgeRadiusMm",
                 "is " + FormatNumber(w.edge_radius_mm()) +
                     ", expected 0 to widthMm / 2 = " + FormatNumber(0.5 * w.width_mm()));
  }
  in.wheel.youngs_modulus_mpa =
      PositiveWithin(w.youngs_modulus_mpa(), limits::kMinYoungsModulusMpa,
                     limits::kMaxYoungsModulusMpa, wf + ".youngsModulusMpa", " MPa");
  const double nu = Finite(w.poisson_ratio(), wf + ".poissonRatio");
  if (!(nu >= 0 && nu < 0.5)) {
    ThrowInvalid(wf + ".poissonRatio", "is " + FormatNumber(nu) + ", expected 0 <= nu < 0.5");
  }
  in.wheel.poisson_ratio = nu;
  switch (w.contact_model()) {
    case v1::ELASTIC_LAYER:
      in.wheel.model = sim::ContactModel::kElasticLayer;
      break;
    case v1::HALF_SPACE:
      in.wheel.model = sim::ContactModel::kHalfSpace;
      break;
    case v1::WINKLER:
      in.wheel.model = sim::ContactModel::kWinkler;
      break;
    default:
      ThrowInvalid(wf + ".contactModel", "is not a known contact model");
  }
  if (in.wheel.model != sim::ContactModel::kHalfSpace) {
    in.wheel.rubber_thickness_mm = Positive(w.rubber_thickness_mm(), wf + ".rubberThicknessMm");
  } else if (w.rubber_thickness_mm() != 0) {
    in.wheel.rubber_thickness_mm = Positive(w.rubber_thickness_mm(), wf + ".rubberThicknessMm");
  } else {
    in.wheel.rubber_thickness_mm = INFINITY;
  }
  if (std::isfinite(in.wheel.rubber_thickness_mm) &&
      in.wheel.rubber_thickness_mm > in.wheel.radius_mm) {
    ThrowInvalid(wf + ".rubberThicknessMm", "is " + FormatNumber(in.wheel.rubber_thickness_mm) +
                                                " mm, thicker than the wheel's radius radiusMm = " +
                                                FormatNumber(in.wheel.radius_mm) + " mm");
  }

  const std::string bf = field + ".belt";
  if (!cell.has_belt()) ThrowInvalid(bf, "is required");
  const v1::Belt& b = cell.belt();
  in.process.belt_speed_mm_s =
      1000.0 * AtMost(Positive(b.speed_m_per_s(), bf + ".speedMPerS"), limits::kMaxBeltSpeedMPerS,
                      bf + ".speedMPerS", " m/s");
  in.process.grit_factor = AtMost(Positive(b.grit_factor(), bf + ".gritFactor"),
                                  limits::kMaxGritFactor, bf + ".gritFactor", "");
  if (b.wear().has_wear_volume_mm3()) {
    in.process.wear_volume_mm3 = Positive(b.wear().wear_volume_mm3(), bf + ".wear.wearVolumeMm3");
  }
  if (b.wear().has_wear_time_s()) {
    in.process.wear_time_s = Positive(b.wear().wear_time_s(), bf + ".wear.wearTimeS");
  }

  const std::string pf = field + ".process";
  if (!cell.has_process()) ThrowInvalid(pf, "is required");
  const v1::Process& p = cell.process();
  const std::string ca = pf + ".removalCoefficientMm2PerN";
  in.process.removal_coefficient_mm2_per_n =
      AtMost(Positive(p.removal_coefficient_mm2_per_n(), ca), limits::kMaxRemovalCoefficientMm2PerN,
             ca, " mm^2/N");
  if (p.has_pressure_exponent()) {
    in.process.pressure_exponent =
        AtMost(Positive(p.pressure_exponent(), pf + ".pressureExponent"),
               limits::kMaxPressureExponent, pf + ".pressureExponent", "");
  }
  in.process.gridding =
      p.gridding() == v1::KRIGING ? sim::Gridding::kKriging : sim::Gridding::kShepard;
  auto grid_count = [&](bool has, uint32_t v, const std::string& name) {
    if (!has) return 64;
    if (v < 4 || v > 1024)
      ThrowInvalid(pf + "." + name, "is " + std::to_string(v) + ", expected 4 to 1024");
    return static_cast<int>(v);
  };
  in.process.grid_nx = grid_count(p.has_contact_grid_nx(), p.contact_grid_nx(), "contactGridNx");
  in.process.grid_ny = grid_count(p.has_contact_grid_ny(), p.contact_grid_ny(), "contactGridNy");
  if (p.has_contact_half_length_mm()) {
    in.process.half_length_mm =
        AtLeast(Positive(p.contact_half_length_mm(), pf + ".contactHalfLengthMm"),
                limits::kMinContactHalfLengthMm, pf + ".contactHalfLengthMm", " mm");
    if (in.process.half_length_mm >= in.wheel.radius_mm) {
      ThrowInvalid(pf + ".contactHalfLengthMm", "is " + FormatNumber(in.process.half_length_mm) +
                                                    ", expected less than the wheel radius " +
                                                    FormatNumber(in.wheel.radius_mm));
    }
  }
  if (p.has_kriging_nugget_mm2()) {
    in.process.kriging_nugget_mm2 = Finite(p.kriging_nugget_mm2(), pf + ".krigingNuggetMm2");
    if (in.process.kriging_nugget_mm2 < 0) ThrowInvalid(pf + ".krigingNuggetMm2", "is negative");
  }
  if (p.has_kriging_slope_mm()) {
    in.process.kriging_slope_mm = Positive(p.kriging_slope_mm(), pf + ".krigingSlopeMm");
  }
  if (p.has_max_step_mm()) in.densify.max_step_mm = Positive(p.max_step_mm(), pf + ".maxStepMm");
  if (p.has_max_step_deg()) {
    in.densify.max_step_deg = Positive(p.max_step_deg(), pf + ".maxStepDeg");
  }
  for (int k = 0; k < cell.fixtures_size(); ++k) {
    const std::string ff = field + ".fixtures[" + std::to_string(k) + "]";
    const auto& f = cell.fixtures(k);
    if (f.mesh_file().empty()) ThrowInvalid(ff + ".meshFile", "is empty");
    const std::filesystem::path path = std::filesystem::path(f.mesh_file()).is_absolute()
                                           ? std::filesystem::path(f.mesh_file())
                                           : base_dir / f.mesh_file();
    try {
      in.fixtures.push_back(sim::LoadMesh(path));
    } catch (const Error& e) {
      throw Error(e.code(), ff + ".meshFile: " + e.where(), e.reason());
    }
    in.fixture_names.push_back(f.name().empty() ? "fixture " + std::to_string(k) : f.name());
  }
  return in;
}

ProgramInputs ProgramFromProto(const v1::Program& program, const std::string& field) {
  ProgramInputs out;
  out.name = program.name();
  if (program.paths_size() == 0) ThrowInvalid(field + ".paths", "is empty: a program needs a path");
  for (int k = 0; k < program.paths_size(); ++k) {
    const v1::Path& path = program.paths(k);
    const std::string pf = field + ".paths[" + std::to_string(k) + "]";
    if (path.points_size() == 0) ThrowInvalid(pf + ".points", "is empty: a path needs a point");
    if (path.points_size() == 1) {
      // Densify would give its one contact point a dwell of 0 s: a touch that removes nothing.
      ThrowInvalid(pf + ".points",
                   "has one point" + (path.name().empty() ? "" : " (path '" + path.name() + "')") +
                       "; a path needs at least two points: its removal follows from the path "
                       "length and the feed");
    }
    std::vector<sim::PathPoint> points;
    for (int j = 0; j < path.points_size(); ++j) {
      const v1::PathPoint& p = path.points(j);
      const std::string f = pf + ".points[" + std::to_string(j) + "]";
      sim::PathPoint pp;
      if (!p.has_position_mm()) ThrowInvalid(f + ".positionMm", "is required");
      auto coordinate = [&](double v, const char* axis) {
        return WithinMagnitude(v, limits::kMaxPositionMm, f + ".positionMm." + axis, " mm");
      };
      pp.p_WC = {coordinate(p.position_mm().x(), "x"), coordinate(p.position_mm().y(), "y"),
                 coordinate(p.position_mm().z(), "z")};
      auto angle = [&](double v, const std::string& name) {
        return WithinMagnitude(v, limits::kMaxAngleDeg, f + name, " degrees");
      };
      switch (p.rotation_case()) {
        case v1::PathPoint::kOrientation: {
          const auto& q = p.orientation();
          pp.q_WC = sim::CanonicalQuaternion(q.w(), q.x(), q.y(), q.z(), f + ".orientation");
          break;
        }
        case v1::PathPoint::kAbcDeg:
          pp.q_WC = sim::FromKukaAbcDeg(angle(p.abc_deg().a(), ".abcDeg.a"),
                                        angle(p.abc_deg().b(), ".abcDeg.b"),
                                        angle(p.abc_deg().c(), ".abcDeg.c"), f + ".abcDeg");
          break;
        case v1::PathPoint::kWprDeg:
          pp.q_WC = sim::FromFanucWprDeg(angle(p.wpr_deg().w(), ".wprDeg.w"),
                                         angle(p.wpr_deg().p(), ".wprDeg.p"),
                                         angle(p.wpr_deg().r(), ".wprDeg.r"), f + ".wprDeg");
          break;
        case v1::PathPoint::ROTATION_NOT_SET:
          ThrowInvalid(f + ".orientation", "is required (or abcDeg, or wprDeg)");
      }
      switch (p.control_case()) {
        case v1::PathPoint::kForceN:
          pp.force_control = true;
          pp.force_n = Finite(p.force_n(), f + ".forceN");
          if (pp.force_n < 0)
            ThrowInvalid(f + ".forceN", "is " + FormatNumber(pp.force_n) + ", expected >= 0");
          AtMost(pp.force_n, limits::kMaxForceN, f + ".forceN", " N");
          break;
        case v1::PathPoint::kInfeedMm:
          pp.force_control = false;
          pp.infeed_mm = Finite(p.infeed_mm(), f + ".infeedMm");
          if (pp.infeed_mm < 0) {
            ThrowInvalid(f + ".infeedMm", "is " + FormatNumber(pp.infeed_mm) + ", expected >= 0");
          }
          // No wheel has rubber this thick; CheckInfeed holds it to the cell's wheel.
          AtMost(pp.infeed_mm, limits::kMaxWheelRadiusMm, f + ".infeedMm", " mm");
          break;
        case v1::PathPoint::CONTROL_NOT_SET:
          ThrowInvalid(f, "gives neither forceN (force control) nor infeedMm (position control)");
      }
      pp.feed_mm_s = PositiveWithin(p.feed_mm_per_s(), limits::kMinFeedMmPerS,
                                    limits::kMaxFeedMmPerS, f + ".feedMmPerS", " mm/s");
      points.push_back(pp);
    }
    out.programmed_points += points.size();
    out.path_names.push_back(path.name().empty() ? "path " + std::to_string(k) : path.name());
    out.paths.push_back(std::move(points));
  }
  return out;
}

void CheckReach(const ProgramInputs& program, const sim::WheelSpec& wheel,
                const Eigen::Vector3d& lo_mm, const Eigen::Vector3d& hi_mm,
                const std::string& field) {
  // The wheel touches nothing farther from its contact origin than its face's half-diagonal.
  const double reach = std::hypot(wheel.radius_mm, 0.5 * wheel.width_mm);
  for (size_t k = 0; k < program.paths.size(); ++k) {
    for (size_t j = 0; j < program.paths[k].size(); ++j) {
      const Eigen::Vector3d& p = program.paths[k][j].p_WC;
      const double dist = (p - p.cwiseMax(lo_mm).cwiseMin(hi_mm)).norm();
      if (dist > reach) {
        ThrowInvalid(field + ".paths[" + std::to_string(k) + "].points[" + std::to_string(j) +
                         "].positionMm",
                     "is " + FormatNumber(dist) + " mm from the workpiece; the wheel reaches " +
                         FormatNumber(reach) + " mm");
      }
    }
  }
}

void CheckInfeed(const ProgramInputs& program, const sim::WheelSpec& wheel,
                 const std::string& field) {
  const bool layer = std::isfinite(wheel.rubber_thickness_mm);
  const double deepest = layer ? wheel.rubber_thickness_mm : wheel.radius_mm;
  for (size_t k = 0; k < program.paths.size(); ++k) {
    for (size_t j = 0; j < program.paths[k].size(); ++j) {
      const sim::PathPoint& p = program.paths[k][j];
      if (p.force_control || p.infeed_mm <= deepest) continue;
      ThrowInvalid(
          field + ".paths[" + std::to_string(k) + "].points[" + std::to_string(j) + "].infeedMm",
          "is " + FormatNumber(p.infeed_mm) + " mm, deeper than " +
              (layer ? "the wheel's rubber (cell.wheel.rubberThicknessMm = " +
                           FormatNumber(deepest) + " mm): it would drive the hub into the part"
                     : "the wheel's radius (cell.wheel.radiusMm = " + FormatNumber(deepest) +
                           " mm): the wheel's centre would reach the part"));
    }
  }
}

}  // namespace surfgrind::service
