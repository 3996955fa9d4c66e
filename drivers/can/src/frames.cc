#include "surfgrind/drivers/can/frames.h"

#include <cmath>
#include <cstring>
#include <limits>
#include <string>

#include "surfgrind/drivers/can/bus_error.h"

namespace surfgrind::drivers::can {
namespace {

constexpr std::array<std::uint8_t, 256> MakeCrcTable() {
  std::array<std::uint8_t, 256> table{};
  for (int i = 0; i < 256; ++i) {
    std::uint8_t crc = static_cast<std::uint8_t>(i);
    for (int bit = 0; bit < 8; ++bit) {
      crc = static_cast<std::uint8_t>((crc & 0x80) ? (crc << 1) ^ 0x1D : crc << 1);
    }
    table[static_cast<std::size_t>(i)] = crc;
  }
  return table;
}
constexpr std::array<std::uint8_t, 256> kCrcTable = MakeCrcTable();

// A quaternion that has drifted this far from unit length was not a rotation when it was sent
// (quantisation moves the norm by at most 4 * 0.5 / 32767 = 6e-5).
constexpr double kQuatNormTolerance = 1e-3;

[[noreturn]] void BadValue(const std::string& what) {
  throw BusError(BusErrorCode::kInvalidFrame, "cannot encode " + what);
}

// Rounds `value / lsb` into T, or throws naming `what`.
template <typename T>
T Quantise(double value, double scale, const std::string& what) {
  const double scaled = std::round(value * scale);
  if (!std::isfinite(value) || scaled < static_cast<double>(std::numeric_limits<T>::min()) ||
      scaled > static_cast<double>(std::numeric_limits<T>::max())) {
    BadValue(what + " = " + std::to_string(value) + ": outside the range of the layout (" +
             std::to_string(std::numeric_limits<T>::min() / scale) + " .. " +
             std::to_string(std::numeric_limits<T>::max() / scale) + ")");
  }
  return static_cast<T>(scaled);
}

// Little-endian (Intel) byte order, as CANopen and most F/T sensors use.
void PutLe(std::uint8_t* out, std::uint32_t value, int bytes) {
  for (int i = 0; i < bytes; ++i) out[i] = static_cast<std::uint8_t>(value >> (8 * i));
}
std::int32_t GetI32(const std::uint8_t* in) {
  return static_cast<std::int32_t>(std::uint32_t{in[0]} | (std::uint32_t{in[1]} << 8) |
                                   (std::uint32_t{in[2]} << 16) | (std::uint32_t{in[3]} << 24));
}
std::int16_t GetI16(const std::uint8_t* in) {
  return static_cast<std::int16_t>(std::uint16_t{in[0]} | (std::uint16_t{in[1]} << 8));
}

void Seal(CanFrame& frame) {
  frame.data[frame.len - 1u] = Crc8SaeJ1850({frame.data.data(), frame.len - 1u});
}

CanFrame Blank(const FrameLayout& layout, std::uint32_t offset, std::uint8_t len, bool fd) {
  layout.Validate();
  CanFrame frame;
  frame.id = layout.id(offset);
  frame.extended = layout.extended;
  frame.fd = fd;
  frame.len = len;
  return frame;
}

// Unit and w >= 0 (q and -q are the same rotation; one sign makes the bytes unique).
Eigen::Quaterniond Canonical(const Eigen::Quaterniond& q) {
  const double norm = q.norm();
  if (!std::isfinite(norm) || norm < 1e-9) {
    BadValue("pose quaternion with norm " + std::to_string(norm));
  }
  Eigen::Quaterniond u(q.coeffs() / norm);
  if (u.w() < 0) u.coeffs() = -u.coeffs();
  return u;
}

std::uint8_t FrameNumber(PoseFrame frame) { return frame == PoseFrame::kFlange ? 0 : 1; }

}  // namespace

std::uint8_t Crc8SaeJ1850(std::span<const std::uint8_t> bytes) {
  std::uint8_t crc = 0xFF;
  for (std::uint8_t b : bytes) crc = kCrcTable[crc ^ b];
  return static_cast<std::uint8_t>(crc ^ 0xFF);
}

void FrameLayout::Validate() const {
  const std::uint32_t max = extended ? kEffMask : kSffMask;
  if (base_id % 8 != 0 || base_id > max - 7) {
    char buf[96];
    std::snprintf(buf, sizeof buf,
                  "frame layout: base_id 0x%X must be a multiple of 8 and at most 0x%X", base_id,
                  max - 7);
    throw BusError(BusErrorCode::kInvalidConfig, buf);
  }
  if (max_counter_step < 1 || max_counter_step > 127) {
    throw BusError(BusErrorCode::kInvalidConfig, "frame layout: max_counter_step " +
                                                     std::to_string(max_counter_step) +
                                                     " is outside 1..127");
  }
}

CanFilter FrameLayout::Filter() const {
  CanFilter filter;
  filter.id = base_id | (extended ? kEffFlag : 0);
  filter.mask = ((extended ? kEffMask : kSffMask) & ~7U) | kEffFlag | kRtrFlag;
  return filter;
}

const char* CellStatusName(CellStatus status) {
  switch (status) {
    case CellStatus::kOk:
      return "ok";
    case CellStatus::kNotReady:
      return "not-ready";
    case CellStatus::kFault:
      return "fault";
  }
  return "unknown";
}

std::array<CanFrame, kPoseParts> EncodePoseClassic(const FrameLayout& layout,
                                                   const PoseMessage& pose) {
  const Eigen::Quaterniond q = Canonical(pose.q);
  const double quat[4] = {q.w(), q.x(), q.y(), q.z()};
  const char* axis[3] = {"x", "y", "z"};
  const char* comp[4] = {"qw", "qx", "qy", "qz"};
  std::array<CanFrame, kPoseParts> frames;
  for (int k = 0; k < kPoseParts; ++k) {
    CanFrame& f = frames[static_cast<std::size_t>(k)];
    f = Blank(layout, kPosePart0Offset + static_cast<std::uint32_t>(k), kClassicPoseLen, false);
    f.data[0] = pose.counter;
    if (k < 3) {
      const auto p = Quantise<std::int32_t>(pose.p_mm[k], 1.0 / kPositionLsbMm,
                                            std::string("pose ") + axis[k] + " mm");
      PutLe(&f.data[1], static_cast<std::uint32_t>(p), 4);
      const auto c = Quantise<std::int16_t>(quat[k], kQuatClassicScale, comp[k]);
      PutLe(&f.data[5], static_cast<std::uint16_t>(c), 2);
    } else {
      const auto c = Quantise<std::int16_t>(quat[3], kQuatClassicScale, comp[3]);
      PutLe(&f.data[1], static_cast<std::uint16_t>(c), 2);
      f.data[3] = FrameNumber(pose.frame);
    }
    Seal(f);
  }
  return frames;
}

CanFrame EncodePoseFd(const FrameLayout& layout, const PoseMessage& pose) {
  const Eigen::Quaterniond q = Canonical(pose.q);
  CanFrame f = Blank(layout, kPoseFdOffset, kFdPoseLen, true);
  f.brs = true;  // the data phase at the fast rate is what FD is for
  f.data[0] = pose.counter;
  f.data[1] = FrameNumber(pose.frame);
  const char* axis[3] = {"x", "y", "z"};
  for (int k = 0; k < 3; ++k) {
    const auto p = Quantise<std::int32_t>(pose.p_mm[k], 1.0 / kPositionLsbMm,
                                          std::string("pose ") + axis[k] + " mm");
    PutLe(&f.data[2 + 4 * static_cast<std::size_t>(k)], static_cast<std::uint32_t>(p), 4);
  }
  const double quat[4] = {q.w(), q.x(), q.y(), q.z()};
  for (int k = 0; k < 4; ++k) {
    const auto c = Quantise<std::int32_t>(quat[k], kQuatFdScale, "quaternion component");
    PutLe(&f.data[14 + 4 * static_cast<std::size_t>(k)], static_cast<std::uint32_t>(c), 4);
  }
  Seal(f);
  return f;
}

CanFrame EncodeForce(const FrameLayout& layout, const ForceMessage& force) {
  if (force.fx_n.has_value() != force.fy_n.has_value()) {
    BadValue("force: Fx and Fy go together (both or neither)");
  }
  CanFrame f = Blank(layout, kForceOffset, kForceLen, false);
  f.data[0] = force.counter;
  // INT16_MIN is the "not available" marker, so a measured value must stay above it.
  auto put = [&](std::size_t at, double value, const char* what) {
    const auto v = Quantise<std::int16_t>(value, 1.0 / kForceLsbN, what);
    if (v == kForceNotAvailable) BadValue(std::string(what) + ": -327.68 N is the n/a marker");
    PutLe(&f.data[at], static_cast<std::uint16_t>(v), 2);
  };
  put(1, force.fz_n, "force Fz N");
  if (force.fx_n) {
    put(3, *force.fx_n, "force Fx N");
    put(5, *force.fy_n, "force Fy N");
  } else {
    PutLe(&f.data[3], static_cast<std::uint16_t>(kForceNotAvailable), 2);
    PutLe(&f.data[5], static_cast<std::uint16_t>(kForceNotAvailable), 2);
  }
  Seal(f);
  return f;
}

CanFrame EncodeHeartbeat(const FrameLayout& layout, const HeartbeatMessage& heartbeat) {
  CanFrame f = Blank(layout, kHeartbeatOffset, kHeartbeatLen, false);
  f.data[0] = heartbeat.counter;
  f.data[1] = static_cast<std::uint8_t>(heartbeat.status);
  Seal(f);
  return f;
}

// ---------------------------------------------------------------------------------------------
// FrameDecoder.

FrameDecoder::FrameDecoder(FrameLayout layout) : layout_(layout) { layout_.Validate(); }

bool FrameDecoder::Advance(Sequence& seq, std::uint8_t counter) {
  if (!seq.started) {
    seq.started = true;
    seq.last = counter;
    seq.sequence = counter;
    return true;
  }
  const auto delta = static_cast<std::uint8_t>(counter - seq.last);
  if (delta == 0) return false;  // a repeat: the reference stays
  seq.last = counter;
  seq.sequence += delta;  // lost messages show as a gap in the sequence numbers
  if (delta > layout_.max_counter_step) return false;  // a broken stream: resynchronise
  counters_.lost_messages += delta - 1u;
  return true;
}

FrameDecoder::Result FrameDecoder::Drop(std::uint64_t FrameCounters::*reason) {
  ++(counters_.*reason);
  return Result::kDropped;
}

FrameDecoder::Result FrameDecoder::Feed(const CanFrame& frame, SampleClock::time_point received) {
  if (frame.error || frame.extended != layout_.extended || frame.id < layout_.base_id ||
      frame.id > layout_.base_id + 7) {
    return Result::kIgnored;
  }
  const std::uint32_t offset = frame.id - layout_.base_id;
  if (offset == 7) return Result::kIgnored;  // reserved
  const std::lock_guard lock(mu_);
  std::uint8_t want_len = kClassicPoseLen;
  if (offset == kForceOffset) want_len = kForceLen;
  if (offset == kPoseFdOffset) want_len = kFdPoseLen;
  if (offset == kHeartbeatOffset) want_len = kHeartbeatLen;
  // A classic-sized message may come in an FD frame (an FD bus carries both), the FD pose only in
  // an FD frame.
  if (frame.rtr || frame.len != want_len || (offset == kPoseFdOffset && !frame.fd)) {
    return Drop(&FrameCounters::bad_length);
  }
  const std::uint8_t* d = frame.data.data();
  if (Crc8SaeJ1850({d, frame.len - 1u}) != d[frame.len - 1u]) return Drop(&FrameCounters::bad_crc);
  const std::uint8_t counter = d[0];

  if (offset == kForceOffset) {
    if (!Advance(force_seq_, counter)) return Drop(&FrameCounters::bad_counter);
    const std::int16_t fz = GetI16(d + 1), fx = GetI16(d + 3), fy = GetI16(d + 5);
    if (fz == kForceNotAvailable || (fx == kForceNotAvailable) != (fy == kForceNotAvailable)) {
      return Drop(&FrameCounters::bad_value);
    }
    ForceSample s;
    s.sequence = force_seq_.sequence;
    s.received = received;
    s.normal_n = fz * kForceLsbN;
    if (fx != kForceNotAvailable) s.xyz_n = Eigen::Vector3d(fx, fy, fz) * kForceLsbN;
    force_ = s;
    ++counters_.forces;
    return Result::kForce;
  }
  if (offset == kHeartbeatOffset) {
    if (!Advance(heartbeat_seq_, counter)) return Drop(&FrameCounters::bad_counter);
    if (d[1] > static_cast<std::uint8_t>(CellStatus::kFault)) {
      return Drop(&FrameCounters::bad_value);
    }
    heartbeat_ = HeartbeatSample{heartbeat_seq_.sequence, received, static_cast<CellStatus>(d[1])};
    ++counters_.heartbeats;
    return Result::kHeartbeat;
  }
  if (offset == kPoseFdOffset) {
    const Eigen::Vector3d p(GetI32(d + 2), GetI32(d + 6), GetI32(d + 10));
    const Eigen::Quaterniond q(GetI32(d + 14) / kQuatFdScale, GetI32(d + 18) / kQuatFdScale,
                               GetI32(d + 22) / kQuatFdScale, GetI32(d + 26) / kQuatFdScale);
    return AcceptPose(counter, d[1], p * kPositionLsbMm, q, received);
  }
  return FeedPosePart(static_cast<int>(offset - kPosePart0Offset), frame, received);
}

FrameDecoder::Result FrameDecoder::FeedPosePart(int part, const CanFrame& frame,
                                                SampleClock::time_point received) {
  const std::uint8_t counter = frame.data[0];
  const unsigned bit = 1U << part;
  if (assembling_ && counter == assembly_counter_ && (assembly_parts_ & bit)) {
    return Drop(&FrameCounters::bad_counter);  // the same part twice under one counter
  }
  if (assembling_ && counter != assembly_counter_) {
    ++counters_.incomplete_poses;  // its missing parts will not come any more
    assembly_parts_ = 0;
  }
  assembling_ = true;
  assembly_counter_ = counter;
  assembly_parts_ |= bit;
  std::memcpy(assembly_[static_cast<std::size_t>(part)].data(), frame.data.data() + 1, 6);
  if (assembly_parts_ != (1U << kPoseParts) - 1) return Result::kPosePart;

  assembling_ = false;
  assembly_parts_ = 0;
  const auto& a = assembly_;
  const Eigen::Vector3d p(GetI32(&a[0][0]), GetI32(&a[1][0]), GetI32(&a[2][0]));
  const Eigen::Quaterniond q(
      GetI16(&a[0][4]) / kQuatClassicScale, GetI16(&a[1][4]) / kQuatClassicScale,
      GetI16(&a[2][4]) / kQuatClassicScale, GetI16(&a[3][0]) / kQuatClassicScale);
  return AcceptPose(counter, a[3][2], p * kPositionLsbMm, q, received);
}

FrameDecoder::Result FrameDecoder::AcceptPose(std::uint8_t counter, int frame_number,
                                              const Eigen::Vector3d& p_mm,
                                              const Eigen::Quaterniond& q,
                                              SampleClock::time_point received) {
  if (!Advance(pose_seq_, counter)) return Drop(&FrameCounters::bad_counter);
  const double norm = q.norm();
  if (frame_number > 1 || std::abs(norm - 1.0) > kQuatNormTolerance) {
    return Drop(&FrameCounters::bad_value);
  }
  PoseSample s;
  s.sequence = pose_seq_.sequence;
  s.received = received;
  s.frame = frame_number == 0 ? PoseFrame::kFlange : PoseFrame::kTool;
  s.p_mm = p_mm;
  s.q = Eigen::Quaterniond(q.coeffs() / norm);
  if (s.q.w() < 0) s.q.coeffs() = -s.q.coeffs();
  pose_ = s;
  ++counters_.poses;
  return Result::kPose;
}

std::optional<PoseSample> FrameDecoder::LatestPose() const {
  const std::lock_guard lock(mu_);
  return pose_;
}

std::optional<ForceSample> FrameDecoder::LatestForce() const {
  const std::lock_guard lock(mu_);
  return force_;
}

std::optional<HeartbeatSample> FrameDecoder::LatestHeartbeat() const {
  const std::lock_guard lock(mu_);
  return heartbeat_;
}

FrameCounters FrameDecoder::counters() const {
  const std::lock_guard lock(mu_);
  return counters_;
}

void FrameDecoder::Reset() {
  const std::lock_guard lock(mu_);
  pose_seq_ = force_seq_ = heartbeat_seq_ = Sequence{};
  assembling_ = false;
  assembly_parts_ = 0;
  pose_.reset();
  force_.reset();
  heartbeat_.reset();
}

}  // namespace surfgrind::drivers::can
