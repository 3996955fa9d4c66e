#include "surfel/stock_caster.h"

#include <embree3/rtcore.h>
#include <tbb/blocked_range.h>
#include <tbb/combinable.h>
#include <tbb/parallel_for.h>

#include <Eigen/Geometry>
#include <cmath>
#include <cstring>
#include <limits>
#include <string>

#include "surfgrind/sim/error.h"

namespace surfgrind::sim::internal {
namespace {

[[noreturn]] void EmbreeFailure(RTCDevice device, const char* what) {
  const RTCError err = device ? rtcGetDeviceError(device) : RTC_ERROR_UNKNOWN;
  throw Error(ErrorCode::kInternal, "stock mesh",
              std::string(what) + " failed (Embree error " + std::to_string(err) + ")");
}

}  // namespace

struct StockCaster::Impl {
  RTCDevice device = nullptr;
  RTCScene scene = nullptr;
};

StockCaster::StockCaster(const TriangleMesh& mesh) : impl_(new Impl) {
  try {
    impl_->device = rtcNewDevice(nullptr);
    if (impl_->device == nullptr) EmbreeFailure(nullptr, "rtcNewDevice");
    impl_->scene = rtcNewScene(impl_->device);
    rtcSetSceneBuildQuality(impl_->scene, RTC_BUILD_QUALITY_MEDIUM);
    RTCGeometry geom = rtcNewGeometry(impl_->device, RTC_GEOMETRY_TYPE_TRIANGLE);
    // Embree allocates these buffers itself, with the padding its SIMD loads need.
    auto* v = static_cast<float*>(rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_VERTEX, 0,
                                                          RTC_FORMAT_FLOAT3, 3 * sizeof(float),
                                                          mesh.vertices_mm.size()));
    auto* t = static_cast<uint32_t*>(rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_INDEX, 0,
                                                             RTC_FORMAT_UINT3, 3 * sizeof(uint32_t),
                                                             mesh.triangles.size()));
    if (v == nullptr || t == nullptr) {
      rtcReleaseGeometry(geom);
      EmbreeFailure(impl_->device, "allocating the stock mesh buffers");
    }
    for (size_t i = 0; i < mesh.vertices_mm.size(); ++i) {
      std::memcpy(v + 3 * i, mesh.vertices_mm[i].data(), 3 * sizeof(float));
    }
    std::memcpy(t, mesh.triangles.data(), mesh.triangles.size() * 3 * sizeof(uint32_t));
    rtcCommitGeometry(geom);
    rtcAttachGeometry(impl_->scene, geom);
    rtcReleaseGeometry(geom);
    rtcCommitScene(impl_->scene);
    if (rtcGetDeviceError(impl_->device) != RTC_ERROR_NONE) {
      EmbreeFailure(impl_->device, "building the stock BVH");
    }
  } catch (...) {
    if (impl_->scene) rtcReleaseScene(impl_->scene);
    if (impl_->device) rtcReleaseDevice(impl_->device);
    delete impl_;
    throw;
  }
}

StockCaster::~StockCaster() {
  rtcReleaseScene(impl_->scene);
  rtcReleaseDevice(impl_->device);
  delete impl_;
}

size_t StockCaster::Cast(std::span<const Eigen::Vector3f> p, std::span<const Eigen::Vector3f> n,
                         float max_allowance_mm, std::span<float> d_mm) const {
  tbb::combinable<size_t> misses([] { return size_t{0}; });
  RTCScene scene = impl_->scene;
  // Surfels are in spatial order, so consecutive rays are coherent; chunks keep them together.
  tbb::parallel_for(tbb::blocked_range<size_t>(0, p.size(), 1024), [&](const auto& r) {
    RTCIntersectContext ctx;
    rtcInitIntersectContext(&ctx);
    ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
    size_t local_misses = 0;
    for (size_t i = r.begin(); i < r.end(); ++i) {
      Eigen::Vector3f origin = p[i];
      auto cast = [&](float sign, float tfar) -> float {
        RTCRayHit rh;
        rh.ray.org_x = origin.x();
        rh.ray.org_y = origin.y();
        rh.ray.org_z = origin.z();
        rh.ray.dir_x = sign * n[i].x();
        rh.ray.dir_y = sign * n[i].y();
        rh.ray.dir_z = sign * n[i].z();
        rh.ray.tnear = 0.0f;
        rh.ray.tfar = tfar;
        rh.ray.mask = 0xFFFFFFFFu;
        rh.ray.time = 0.0f;
        rh.ray.flags = 0;
        rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
        rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
        rtcIntersect1(scene, &ctx, &rh);
        return rh.hit.geomID != RTC_INVALID_GEOMETRY_ID ? rh.ray.tfar : -1.0f;
      };
      float up = cast(1.0f, max_allowance_mm);
      // Embree's triangle test is not watertight: a ray exactly along a shared edge (common on
      // symmetric or axis-aligned meshes) can slip between two triangles. Try again from origins
      // moved sideways by a hair (far below any tolerance) before calling the +n side empty.
      for (int retry = 0; up < 0 && retry < 2; ++retry) {
        const Eigen::Vector3f a =
            std::abs(n[i].x()) < 0.6f ? Eigen::Vector3f::UnitX() : Eigen::Vector3f::UnitY();
        Eigen::Vector3f side = n[i].cross(a).normalized();
        if (retry == 1) side = n[i].cross(side);
        origin = p[i] + (1e-4f + 1e-6f * p[i].norm()) * side;
        up = cast(1.0f, max_allowance_mm);
      }
      // Only a strictly nearer hit below can win, so the second ray is short when the first hit.
      const float down = cast(-1.0f, up >= 0 ? up : max_allowance_mm);
      if (down >= 0 && (up < 0 || down < up)) {
        d_mm[i] = -down;
      } else if (up >= 0) {
        d_mm[i] = up;
      } else {
        d_mm[i] = std::numeric_limits<float>::quiet_NaN();
        ++local_misses;
      }
    }
    misses.local() += local_misses;
  });
  return misses.combine(std::plus<>());
}

}  // namespace surfgrind::sim::internal
