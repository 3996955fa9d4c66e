// The surfgrind frame layout on CAN: the robot pose, the wheel force and the cell's heartbeat,
// each with a rolling counter and a CRC-8, in a block of 8 ids from a configurable base.
// docs/PROTOCOLS.md "# CAN" has the byte tables; the encoders and the decoder here are the
// reference implementation of them.
#pragma once

#include <Eigen/Geometry>
#include <array>
#include <cstdint>
#include <mutex>
#include <optional>
#include <span>

#include "surfgrind/drivers/can/can_frame.h"
#include "surfgrind/drivers/sources.h"

namespace surfgrind::drivers::can {

// CRC-8/SAE-J1850: width 8, poly 0x1D, init 0xFF, not reflected, xorout 0xFF; check value
// ("123456789") 0x4B. The CRC of AUTOSAR E2E profile 1 and of J1850 itself: a real CRC that
// catches every 1- and 2-bit error up to 247 data bits and every burst up to 8 bits, where a sum
// or XOR misses swapped bytes.
std::uint8_t Crc8SaeJ1850(std::span<const std::uint8_t> bytes);

// Offsets from the base id. Lower ids win arbitration, so force (the control loop's input) comes
// first and the heartbeat last.
inline constexpr std::uint32_t kForceOffset = 0;
inline constexpr std::uint32_t kPosePart0Offset = 1;  // classic pose: parts 0..3 at offsets 1..4
inline constexpr int kPoseParts = 4;
inline constexpr std::uint32_t kPoseFdOffset = 5;
inline constexpr std::uint32_t kHeartbeatOffset = 6;
// Offset 7 is reserved.

// Scaling (why: docs/PROTOCOLS.md).
inline constexpr double kPositionLsbMm = 0.001;       // int32: +-2147 m, finer than any robot
inline constexpr double kQuatClassicScale = 32767.0;  // int16 per component (classic)
inline constexpr double kQuatFdScale = 1073741824.0;  // int32, 2^30 per component (FD)
inline constexpr double kForceLsbN = 0.01;            // int16: +-327.67 N
inline constexpr std::int16_t kForceNotAvailable = INT16_MIN;  // Fx / Fy not measured
inline constexpr std::uint8_t kClassicPoseLen = 8;
inline constexpr std::uint8_t kFdPoseLen = 32;
inline constexpr std::uint8_t kForceLen = 8;
inline constexpr std::uint8_t kHeartbeatLen = 3;

struct FrameLayout {
  // The first id of the block of 8. A multiple of 8, so that one filter (mask ~7) takes the
  // block; base + 7 must fit in 11 bits, or in 29 with `extended`. The default 0x120 lies between
  // CANopen's TIME (0x100) and TPDO1 (0x181...), ids its predefined connection set leaves
  // unassigned, so the block can share a bus with CANopen devices.
  std::uint32_t base_id = 0x120;
  bool extended = false;
  // The largest counter step a receiver takes as the same stream after lost messages (AUTOSAR
  // E2E's MaxDeltaCounter): a step of 2..max_counter_step is accepted, its step - 1 messages
  // counted as lost; a larger one is a broken stream (dropped, and the new reference). 15 is
  // 60 ms at 250 Hz. 1..127 (beyond half the counter's range, forward and back blur).
  int max_counter_step = 15;

  // Throws BusError(kInvalidConfig) naming the field and the limit.
  void Validate() const;
  std::uint32_t id(std::uint32_t offset) const { return base_id + offset; }
  // The filter that passes the block's data frames (and nothing else).
  CanFilter Filter() const;
};

// The sender's view of its own state, in the heartbeat.
enum class CellStatus : std::uint8_t { kOk = 0, kNotReady = 1, kFault = 2 };
// "ok", "not-ready", "fault".
const char* CellStatusName(CellStatus status);

struct PoseMessage {
  std::uint8_t counter = 0;
  PoseFrame frame = PoseFrame::kTool;  // on the wire: 0 flange, 1 tool
  Eigen::Vector3d p_mm = Eigen::Vector3d::Zero();
  Eigen::Quaterniond q = Eigen::Quaterniond::Identity();  // normalised and made w >= 0 on encode
};

struct ForceMessage {
  std::uint8_t counter = 0;
  double fz_n = 0.0;           // the normal force
  std::optional<double> fx_n;  // both or neither of Fx, Fy
  std::optional<double> fy_n;
};

struct HeartbeatMessage {
  std::uint8_t counter = 0;
  CellStatus status = CellStatus::kOk;
};

// Encoders. They throw BusError(kInvalidFrame) for a value that does not fit the layout (a
// non-finite or out-of-range position or force, a zero quaternion, Fx without Fy) rather than
// saturate: a clipped force would be a lie the control loop cannot see.
std::array<CanFrame, kPoseParts> EncodePoseClassic(const FrameLayout& layout,
                                                   const PoseMessage& pose);
CanFrame EncodePoseFd(const FrameLayout& layout, const PoseMessage& pose);
CanFrame EncodeForce(const FrameLayout& layout, const ForceMessage& force);
CanFrame EncodeHeartbeat(const FrameLayout& layout, const HeartbeatMessage& heartbeat);

struct HeartbeatSample {
  std::uint64_t sequence = 0;
  SampleClock::time_point received;
  CellStatus status = CellStatus::kOk;
};

// Since construction (or Reset). Every frame of the block that is not accepted is counted once,
// under the first reason that applies, in this order.
struct FrameCounters {
  std::uint64_t poses = 0;       // pose samples delivered
  std::uint64_t forces = 0;      // force samples delivered
  std::uint64_t heartbeats = 0;  // heartbeats delivered
  std::uint64_t bad_length = 0;  // wrong DLC for its id, an FD pose on a classic id, or RTR
  std::uint64_t bad_crc = 0;     // checksum mismatch
  // A repeated counter, or a step beyond max_counter_step (the stream resynchronises).
  std::uint64_t bad_counter = 0;
  // Messages missing in the counter sequence: a step of n (2..max_counter_step) lost n - 1.
  std::uint64_t lost_messages = 0;
  std::uint64_t bad_value = 0;  // an unknown frame number, a quaternion far from unit, ...
  // Pose parts thrown away because a part with another counter came before the pose was whole.
  std::uint64_t incomplete_poses = 0;
};

// Turns the block's frames into samples. Frames outside the block are ignored. The counter of
// each message kind (pose, force, heartbeat) steps by one: a step of up to max_counter_step is
// taken (the messages in between were lost, and counted); a repeat, or a larger jump, drops that
// message and takes its counter as the new reference, so a stuck sender (repeating itself) is
// never taken as alive. The first message after
// construction or Reset() is accepted as it is. A classic pose is assembled only from four parts
// that carry the same counter, in any order. Thread-safe.
class FrameDecoder {
 public:
  enum class Result {
    kIgnored,   // not a frame of this block (or an error frame)
    kPosePart,  // a valid pose part, kept until the pose is whole
    kPose,
    kForce,
    kHeartbeat,
    kDropped,  // counted in FrameCounters
  };

  explicit FrameDecoder(FrameLayout layout);  // layout.Validate()

  // `received`: when the frame arrived, on the steady clock (CanLink maps the kernel's timestamp
  // onto it); it becomes the sample's time.
  Result Feed(const CanFrame& frame, SampleClock::time_point received);

  std::optional<PoseSample> LatestPose() const;
  std::optional<ForceSample> LatestForce() const;
  std::optional<HeartbeatSample> LatestHeartbeat() const;
  FrameCounters counters() const;
  const FrameLayout& layout() const { return layout_; }
  // Forgets the samples, the counters' references and a pose in assembly (the counts stay).
  void Reset();

 private:
  struct Sequence {  // one message kind's rolling counter, unwrapped into a sequence number
    bool started = false;
    std::uint8_t last = 0;
    std::uint64_t sequence = 0;
  };
  // Whether `counter` is the next one; updates the reference either way.
  bool Advance(Sequence& seq, std::uint8_t counter);  // with mu_ held

  Result FeedPosePart(int part, const CanFrame& frame, SampleClock::time_point received);
  Result AcceptPose(std::uint8_t counter, int frame_number, const Eigen::Vector3d& p_mm,
                    const Eigen::Quaterniond& q, SampleClock::time_point received);
  Result Drop(std::uint64_t FrameCounters::*reason);

  const FrameLayout layout_;
  mutable std::mutex mu_;  // guards the members below
  FrameCounters counters_;
  Sequence pose_seq_, force_seq_, heartbeat_seq_;
  // The classic pose in assembly.
  bool assembling_ = false;
  std::uint8_t assembly_counter_ = 0;
  unsigned assembly_parts_ = 0;  // bit k: part k is in
  std::array<std::array<std::uint8_t, 6>, kPoseParts> assembly_{};
  std::optional<PoseSample> pose_;
  std::optional<ForceSample> force_;
  std::optional<HeartbeatSample> heartbeat_;
};

}  // namespace surfgrind::drivers::can
