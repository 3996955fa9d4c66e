#include <cmath>
#include <limits>
#include <string>

#include "job/field_checks.h"
#include "surfgrind/service/job.h"
#include "surfgrind/sim/error.h"
#include "surfgrind/sim/geometry/nurbs.h"
#include "surfgrind/sim/geometry/step_import.h"

namespace surfgrind::service {
namespace {

std::filesystem::path Resolve(const std::string& file, const std::filesystem::path& base_dir) {
  const std::filesystem::path p(file);
  return p.is_absolute() ? p : base_dir / p;
}

void RequireFinite(double x, const std::string& field) { internal::Finite(x, field); }

int ToInt(uint32_t x, const std::string& field) {
  if (x > static_cast<uint32_t>(std::numeric_limits<int>::max())) {
    ThrowInvalid(field, "is " + std::to_string(x) + ", far beyond any sensible value");
  }
  return static_cast<int>(x);
}

sim::NurbsSurface NurbsFromProto(const v1::NurbsPatch& p, const std::string& where) {
  sim::NurbsSurface s;
  s.degree_u = ToInt(p.degree_u(), where + ".degreeU");
  s.degree_v = ToInt(p.degree_v(), where + ".degreeV");
  s.count_u = ToInt(p.count_u(), where + ".countU");
  s.count_v = ToInt(p.count_v(), where + ".countV");
  s.knots_u.assign(p.knots_u().begin(), p.knots_u().end());
  s.knots_v.assign(p.knots_v().begin(), p.knots_v().end());
  s.control_points.reserve(p.control_points_mm_size());
  for (const v1::Vec3& c : p.control_points_mm())
    s.control_points.emplace_back(c.x(), c.y(), c.z());
  s.weights.assign(p.weights().begin(), p.weights().end());
  s.reverse_normal = p.reverse_normal();
  sim::ValidateNurbs(s, where);
  return s;
}

// Re-labels a file reader's error with the job field that named the file.
[[noreturn]] void Rethrow(const Error& e, const std::string& field) {
  throw Error(e.code(), field + ": " + e.where(), e.reason());
}

}  // namespace

WorkpieceInputs WorkpieceFromProto(const v1::Workpiece& w, const std::filesystem::path& base_dir,
                                   const std::string& field) {
  WorkpieceInputs in;
  // Sampling first: it is cheap to check and says how fine everything else will be.
  const std::string sampling = field + ".sampling";
  if (!w.has_sampling()) ThrowInvalid(sampling, "is required (give spacingMm)");
  const double h = w.sampling().spacing_mm();
  RequireFinite(h, sampling + ".spacingMm");
  if (!(h > 0)) {
    ThrowInvalid(sampling + ".spacingMm",
                 "is " + FormatNumber(h) + (h == 0 ? " (or missing)" : "") + ", expected > 0");
  }
  in.sampling.spacing_mm = h;
  in.sampling.boundary_interval_mm = h / 2;
  if (w.sampling().has_boundary_interval_mm()) {
    const double e = w.sampling().boundary_interval_mm();
    RequireFinite(e, sampling + ".boundaryIntervalMm");
    if (!(e > 0))
      ThrowInvalid(sampling + ".boundaryIntervalMm", "is " + FormatNumber(e) + ", expected > 0");
    in.sampling.boundary_interval_mm = e;
  }

  // Design: inline NURBS patches or a STEP file, exactly one.
  const std::string design = field + ".design";
  if (!w.has_design()) ThrowInvalid(design, "is required (give patches or stepFile)");
  const v1::Design& d = w.design();
  const bool has_patches = d.patches_size() > 0, has_step = !d.step_file().empty();
  if (has_patches == has_step) {
    ThrowInvalid(design, has_patches ? "gives both patches and stepFile; give one"
                                     : "is empty: give patches or stepFile");
  }
  if (has_patches) {
    for (int k = 0; k < d.patches_size(); ++k) {
      const std::string where = design + ".patches[" + std::to_string(k) + "]";
      in.patches.push_back(
          std::make_unique<sim::NurbsPatch>(NurbsFromProto(d.patches(k), where), where));
    }
    in.design_source =
        std::to_string(d.patches_size()) + " NURBS patch" + (d.patches_size() == 1 ? "" : "es");
  } else {
    const auto path = Resolve(d.step_file(), base_dir);
    try {
      in.patches = sim::LoadStepPatches(path);
    } catch (const Error& e) {
      Rethrow(e, design + ".stepFile");
    }
    in.design_source = path.string();
  }
  for (const auto& p : in.patches) in.patch_ptrs.push_back(p.get());

  // Stock: a uniform allowance or a mesh file.
  const std::string stock = field + ".stock";
  if (!w.has_stock()) ThrowInvalid(stock, "is required (give uniformAllowanceMm or meshFile)");
  const v1::Stock& s = w.stock();
  if (s.has_max_allowance_mm()) {
    RequireFinite(s.max_allowance_mm(), stock + ".maxAllowanceMm");
    if (!(s.max_allowance_mm() > 0)) {
      ThrowInvalid(stock + ".maxAllowanceMm",
                   "is " + FormatNumber(s.max_allowance_mm()) + ", expected > 0");
    }
    in.stock.max_allowance_mm = s.max_allowance_mm();
  }
  switch (s.source_case()) {
    case v1::Stock::kUniformAllowanceMm:
      RequireFinite(s.uniform_allowance_mm(), stock + ".uniformAllowanceMm");
      in.stock.kind = sim::StockSpec::Kind::kUniformAllowance;
      in.stock.uniform_allowance_mm = s.uniform_allowance_mm();
      in.stock_source = "uniform allowance " + FormatNumber(s.uniform_allowance_mm()) + " mm";
      break;
    case v1::Stock::kMeshFile: {
      if (s.mesh_file().empty()) ThrowInvalid(stock + ".meshFile", "is empty");
      const auto path = Resolve(s.mesh_file(), base_dir);
      try {
        in.stock_mesh = std::make_unique<sim::TriangleMesh>(sim::LoadMesh(path));
      } catch (const Error& e) {
        Rethrow(e, stock + ".meshFile");
      }
      in.stock.kind = sim::StockSpec::Kind::kMesh;
      in.stock.mesh = in.stock_mesh.get();
      in.stock_source = path.string();
      break;
    }
    case v1::Stock::SOURCE_NOT_SET:
      ThrowInvalid(stock, "is empty: give uniformAllowanceMm or meshFile");
  }
  return in;
}

std::shared_ptr<const sim::WorkpieceModel> BuildModel(const WorkpieceInputs& in,
                                                      const std::string& field) {
  try {
    return sim::BuildWorkpieceModel(in.patch_ptrs, in.sampling, in.stock);
  } catch (const Error& e) {
    // sim_core names its spec's fields (sampling.spacingMm, design, stock.meshFile); patch
    // names are already full paths.
    const bool spec_field = e.where().rfind("sampling", 0) == 0 ||
                            e.where().rfind("design", 0) == 0 || e.where().rfind("stock", 0) == 0;
    if (!spec_field) throw;
    throw Error(e.code(), field + "." + e.where(), e.reason());
  }
}

sim::ToleranceBand ToleranceFromProto(const v1::Job& job, const std::string& field) {
  if (!job.has_tolerance()) ThrowInvalid(field, "is required (give lowerMm and upperMm)");
  const v1::Tolerance& t = job.tolerance();
  RequireFinite(t.lower_mm(), field + ".lowerMm");
  RequireFinite(t.upper_mm(), field + ".upperMm");
  if (t.lower_mm() > t.upper_mm()) {
    ThrowInvalid(field, "lowerMm (" + FormatNumber(t.lower_mm()) + ") is above upperMm (" +
                            FormatNumber(t.upper_mm()) + ")");
  }
  return {t.lower_mm(), t.upper_mm()};
}

std::vector<uint8_t> TolerancedPatches(const v1::Job& job, size_t patch_count,
                                       const std::string& field) {
  const auto& ids = job.tolerance().patch_ids();
  std::vector<uint8_t> on(patch_count, ids.empty() ? 1 : 0);
  for (int k = 0; k < ids.size(); ++k) {
    if (ids[k] >= patch_count) {
      ThrowInvalid(field + ".patchIds[" + std::to_string(k) + "]",
                   "is " + std::to_string(ids[k]) + ", but the design has " +
                       std::to_string(patch_count) + " patches (ids 0 to " +
                       std::to_string(patch_count - 1) + ")");
    }
    on[ids[k]] = 1;
  }
  return on;
}

}  // namespace surfgrind::service
