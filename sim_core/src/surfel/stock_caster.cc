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
    rtcSetSceneBuildQuality(impl_->scene, RTC_BUILD_QUALITY_LOW);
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
  // Surfels are in spatial order, so consecutive rays are coherent: they go to Embree as streams
  // of kStream rays (rtcIntersect1M), which it traces as packets, about twice as fast as one by
  // one for coherent rays (docs/PERFORMANCE.md).
  constexpr size_t kStream = 256;
  tbb::parallel_for(tbb::blocked_range<size_t>(0, p.size(), 4 * kStream), [&](const auto& r) {
    RTCIntersectContext ctx;
    rtcInitIntersectContext(&ctx);
    ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
    RTCRayHit rays[kStream];
    float up[kStream];
    size_t local_misses = 0;
    auto setup = [&](RTCRayHit& rh, const Eigen::Vector3f& o, const Eigen::Vector3f& dir,
                     float tfar) {
      rh.ray.org_x = o.x();
      rh.ray.org_y = o.y();
      rh.ray.org_z = o.z();
      rh.ray.dir_x = dir.x();
      rh.ray.dir_y = dir.y();
      rh.ray.dir_z = dir.z();
      rh.ray.tnear = 0.0f;
      rh.ray.tfar = tfar;
      rh.ray.mask = 0xFFFFFFFFu;
      rh.ray.time = 0.0f;
      rh.ray.flags = 0;
      rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
      rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
    };
    auto hit_t = [](const RTCRayHit& rh) {
      return rh.hit.geomID != RTC_INVALID_GEOMETRY_ID ? rh.ray.tfar : -1.0f;
    };
    for (size_t begin = r.begin(); begin < r.end(); begin += kStream) {
      const size_t m = std::min(kStream, r.end() - begin);
      for (size_t k = 0; k < m; ++k) setup(rays[k], p[begin + k], n[begin + k], max_allowance_mm);
      rtcIntersect1M(scene, &ctx, rays, static_cast<unsigned>(m), sizeof(RTCRayHit));
      for (size_t k = 0; k < m; ++k) {
        const size_t i = begin + k;
        up[k] = hit_t(rays[k]);
        // Embree's triangle test is not watertight: a ray exactly along a shared edge (common on
        // symmetric or axis-aligned meshes) can slip between two triangles. Try again from
        // origins moved sideways by a hair (far below any tolerance) before calling the +n side
        // empty.
        for (int retry = 0; up[k] < 0 && retry < 2; ++retry) {
          const Eigen::Vector3f a =
              std::abs(n[i].x()) < 0.6f ? Eigen::Vector3f::UnitX() : Eigen::Vector3f::UnitY();
          Eigen::Vector3f side = n[i].cross(a).normalized();
          if (retry == 1) side = n[i].cross(side);
          RTCRayHit one;
          setup(one, p[i] + (1e-4f + 1e-6f * p[i].norm()) * side, n[i], max_allowance_mm);
          rtcIntersect1(scene, &ctx, &one);
          up[k] = hit_t(one);
        }
        // Only a strictly nearer hit below can win, so the second ray is short when the first hit.
        setup(rays[k], p[i], -n[i], up[k] >= 0 ? up[k] : max_allowance_mm);
      }
      rtcIntersect1M(scene, &ctx, rays, static_cast<unsigned>(m), sizeof(RTCRayHit));
      for (size_t k = 0; k < m; ++k) {
        const float down = hit_t(rays[k]);
        float& d = d_mm[begin + k];
        if (down >= 0 && (up[k] < 0 || down < up[k])) {
          d = -down;
        } else if (up[k] >= 0) {
          d = up[k];
        } else {
          d = std::numeric_limits<float>::quiet_NaN();
          ++local_misses;
        }
      }
    }
    misses.local() += local_misses;
  });
  return misses.combine(std::plus<>());
}

}  // namespace surfgrind::sim::internal
