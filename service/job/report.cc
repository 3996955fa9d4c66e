#include "surfgrind/service/report.h"

#include <google/protobuf/util/json_util.h>

#include <cmath>

#include "surfgrind/sim/error.h"
#include "surfgrind/sim/io/atomic_file.h"

namespace surfgrind::service {

void FillAssessment(const sim::Assessment& a, v1::ErrorStatistics* e, v1::ClassSummary* c) {
  using sim::ErrorClass;
  e->set_min_mm(a.min_mm);
  e->set_max_mm(a.max_mm);
  e->set_mean_mm(a.mean_mm);
  e->set_rms_mm(a.rms_mm);
  c->set_ok_count(a.count[static_cast<int>(ErrorClass::kOk)]);
  c->set_undercut_count(a.count[static_cast<int>(ErrorClass::kUndercut)]);
  c->set_gouge_count(a.count[static_cast<int>(ErrorClass::kGouge)]);
  c->set_no_stock_count(a.count[static_cast<int>(ErrorClass::kNoStock)]);
  c->set_ok_area_share(a.area_share(ErrorClass::kOk));
  c->set_undercut_area_share(a.area_share(ErrorClass::kUndercut));
  c->set_gouge_area_share(a.area_share(ErrorClass::kGouge));
  c->set_no_stock_area_share(a.area_share(ErrorClass::kNoStock));
  c->set_total_area_mm2(a.total_area_mm2());
}

void FillHistogram(const sim::ErrorHistogram& h, v1::Histogram* hist) {
  hist->set_min_mm(h.min_mm);
  hist->set_max_mm(h.max_mm);
  hist->set_bin_width_mm(h.bin_width_mm);
  for (uint64_t n : h.counts) hist->add_counts(n);
}

// A part fewer surfel spacings across than this is warned about.
constexpr double kFewSpacings = 20;

v1::ModelReport MakeModelReport(const sim::WorkpieceModel& model, const sim::Assessment& a,
                                const sim::ErrorHistogram& h, const sim::ToleranceBand& band) {
  v1::ModelReport r;
  r.set_surfel_count(model.size());
  r.set_grid_surfel_count(model.grid_surfel_count);
  r.set_boundary_surfel_count(model.size() - model.grid_surfel_count);
  r.set_no_hit_count(model.no_hit_count);
  r.set_patch_count(static_cast<uint32_t>(model.patches.size()));
  r.set_lower_mm(band.lower_mm);
  r.set_upper_mm(band.upper_mm);
  FillAssessment(a, r.mutable_error(), r.mutable_classes());
  if (a.with_stock() == 0) r.clear_error();  // there are no statistics to give (left unset)
  FillHistogram(h, r.mutable_histogram());
  for (const std::string& skipped : model.skipped_patches) r.add_skipped_patches(skipped);
  // A part a few spacings across is most likely a unit mix-up (a STEP file in metres or inches
  // read as mm, or a spacing in micrometres): say so, with the figures.
  if (model.grid_surfel_count > 0) {
    Eigen::Vector3f lo = Eigen::Vector3f::Constant(INFINITY), hi = -lo;
    for (const Eigen::Vector3f& p : model.p_WB) {
      lo = lo.cwiseMin(p);
      hi = hi.cwiseMax(p);
    }
    const double spacing_mm = sim::TypicalSpacingMm(model);
    const double across_mm = (hi - lo).norm();
    if (spacing_mm > 0 && across_mm < kFewSpacings * spacing_mm) {
      r.add_warnings("the part is only " + FormatNumber(std::round(across_mm * 1000) / 1000) +
                     " mm across, " + FormatNumber(std::round(across_mm / spacing_mm)) +
                     " surfel spacings: check the design's units (mm are expected) and the "
                     "sampling spacing");
    }
  }
  r.set_hot_bytes_per_surfel(sim::kHotBytesPerSurfel);
  r.set_total_bytes_per_surfel(sim::kTotalBytesPerSurfel);
  return r;
}

std::string ToJson(const google::protobuf::Message& message) {
  google::protobuf::util::JsonPrintOptions options;
  options.add_whitespace = true;
  options.always_print_primitive_fields = true;
  std::string out;
  const auto status = google::protobuf::util::MessageToJsonString(message, &out, options);
  if (!status.ok()) {
    throw Error(ErrorCode::kInternal, message.GetTypeName(),
                "cannot be written as JSON: " + std::string(status.message()));
  }
  return out;
}

void WriteJsonFile(const std::filesystem::path& path, const google::protobuf::Message& message) {
  sim::AtomicFile out(path);
  out.Write(ToJson(message));
  out.Commit();
}

}  // namespace surfgrind::service
