// Tests of the surfgrind CAN frame layout. The expected bytes are worked out by hand in the
// comments from docs/PROTOCOLS.md (little-endian, the scalings, CRC-8/SAE-J1850 over every byte
// but the last); the CRC itself is checked against published vectors and against a bit-by-bit
// implementation written here.
#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <array>
#include <cstdint>
#include <string>
#include <vector>

#include "surfgrind/drivers/can/bus_error.h"
#include "surfgrind/drivers/can/frames.h"

namespace surfgrind::drivers::can {
namespace {

using Bytes = std::vector<std::uint8_t>;
const SampleClock::time_point kT0{std::chrono::seconds(100)};

// The tables are written for base 0x100 (the default is 0x120: the offsets are what matter).
FrameLayout Base100() {
  FrameLayout layout;
  layout.base_id = 0x100;
  return layout;
}

// CRC-8/SAE-J1850 one bit at a time, straight from its parameters (poly 0x1D, init 0xFF, no
// reflection, xorout 0xFF).
std::uint8_t BitwiseCrc(const Bytes& bytes) {
  std::uint8_t crc = 0xFF;
  for (std::uint8_t b : bytes) {
    crc ^= b;
    for (int i = 0; i < 8; ++i) {
      crc = static_cast<std::uint8_t>((crc & 0x80) ? (crc << 1) ^ 0x1D : (crc << 1));
    }
  }
  return static_cast<std::uint8_t>(crc ^ 0xFF);
}

// `body` plus its CRC byte.
Bytes Sealed(Bytes body) {
  body.push_back(BitwiseCrc(body));
  return body;
}

Bytes PayloadOf(const CanFrame& f) { return Bytes(f.payload().begin(), f.payload().end()); }

CanFrame Frame(std::uint32_t id, const Bytes& bytes, bool fd = false) {
  return CanFrame::Data(id, bytes, false, fd);
}

TEST(Crc8SaeJ1850, MatchesTheCheckValueAndTheAutosarVectors) {
  const std::string check = "123456789";
  EXPECT_EQ(Crc8SaeJ1850({reinterpret_cast<const std::uint8_t*>(check.data()), check.size()}),
            0x4B);
  // AUTOSAR SWS CRC Library, Crc_CalculateCRC8 examples.
  const std::vector<std::pair<Bytes, std::uint8_t>> cases = {
      {{0x00, 0x00, 0x00, 0x00}, 0x59},
      {{0xF2, 0x01, 0x83}, 0x37},
      {{0x0F, 0xAA, 0x00, 0x55}, 0x79},
      {{0x00, 0xFF, 0x55, 0x11}, 0xB8},
      {{0x33, 0x22, 0x55, 0xAA, 0xBB, 0xCC, 0xDD, 0xEE, 0xFF}, 0xCB},
      {{0x92, 0x6B, 0x55}, 0x8C},
      {{0xFF, 0xFF, 0xFF, 0xFF}, 0x74},
  };
  for (const auto& [bytes, crc] : cases) {
    EXPECT_EQ(Crc8SaeJ1850(bytes), crc);
    EXPECT_EQ(BitwiseCrc(bytes), crc);
  }
}

TEST(FrameLayout, RejectsAnUnalignedOrTooHighBaseId) {
  FrameLayout layout;
  layout.base_id = 0x104;
  EXPECT_THROW(layout.Validate(), BusError);
  layout.base_id = 0x7F8;  // 0x7F8 + 7 = 0x7FF still fits
  EXPECT_NO_THROW(layout.Validate());
  layout.base_id = 0x800;
  try {
    layout.Validate();
    FAIL() << "no error";
  } catch (const BusError& e) {
    EXPECT_EQ(e.code(), BusErrorCode::kInvalidConfig);
    EXPECT_NE(std::string(e.what()).find("base_id 0x800"), std::string::npos) << e.what();
  }
  layout.extended = true;
  EXPECT_NO_THROW(layout.Validate());
}

TEST(FrameLayout, FilterPassesTheBlockOnly) {
  const CanFilter filter = Base100().Filter();
  const std::array<CanFilter, 1> filters = {filter};
  EXPECT_TRUE(PassesFilters(Frame(0x100, {}), filters));
  EXPECT_TRUE(PassesFilters(Frame(0x107, {}), filters));
  EXPECT_FALSE(PassesFilters(Frame(0x0FF, {}), filters));
  EXPECT_FALSE(PassesFilters(Frame(0x108, {}), filters));
  EXPECT_FALSE(PassesFilters(CanFrame::Data(0x100, {}, true), filters));  // extended 0x100
}

// The pose of the byte tables: x 100.5 mm, y -20.25 mm, z 3.001 mm, q = (w 0.6, x 0, y 0.8,
// z 0), in the tool frame, counter 7.
PoseMessage TablePose() {
  PoseMessage pose;
  pose.counter = 7;
  pose.frame = PoseFrame::kTool;
  pose.p_mm = {100.5, -20.25, 3.001};
  pose.q = Eigen::Quaterniond(0.6, 0.0, 0.8, 0.0);
  return pose;
}

// x = 100500 = 0x00018894, y = -20250 = 0xFFFFB0E6, z = 3001 = 0x00000BB9 (0.001 mm);
// qw = round(0.6 * 32767) = 19660 = 0x4CCC, qy = round(0.8 * 32767) = 26214 = 0x6666.
const std::array<Bytes, 4> kClassicPose = {
    Sealed({0x07, 0x94, 0x88, 0x01, 0x00, 0xCC, 0x4C}),  // 0x101: counter, x, qw
    Sealed({0x07, 0xE6, 0xB0, 0xFF, 0xFF, 0x00, 0x00}),  // 0x102: counter, y, qx
    Sealed({0x07, 0xB9, 0x0B, 0x00, 0x00, 0x66, 0x66}),  // 0x103: counter, z, qy
    Sealed({0x07, 0x00, 0x00, 0x01, 0x00, 0x00, 0x00}),  // 0x104: counter, qz, frame 1, 0 0 0
};

TEST(PoseFrames, ClassicEncodingMatchesTheHandDerivedBytes) {
  const auto frames = EncodePoseClassic(Base100(), TablePose());
  for (int k = 0; k < 4; ++k) {
    SCOPED_TRACE(k);
    EXPECT_EQ(frames[k].id, 0x101U + static_cast<unsigned>(k));
    EXPECT_FALSE(frames[k].extended);
    EXPECT_FALSE(frames[k].fd);
    EXPECT_EQ(PayloadOf(frames[k]), kClassicPose[k]);
  }
}

TEST(PoseFrames, ClassicDecodingOfTheHandDerivedBytesGivesThePose) {
  FrameDecoder decoder{Base100()};
  // Parts in an order other than the ids': assembly must not depend on it.
  for (int k : {2, 0, 3}) {
    EXPECT_EQ(decoder.Feed(Frame(0x101 + k, kClassicPose[k]), kT0),
              FrameDecoder::Result::kPosePart);
  }
  EXPECT_FALSE(decoder.LatestPose());
  EXPECT_EQ(decoder.Feed(Frame(0x102, kClassicPose[1]), kT0 + std::chrono::milliseconds(1)),
            FrameDecoder::Result::kPose);
  const auto pose = decoder.LatestPose();
  ASSERT_TRUE(pose);
  EXPECT_EQ(pose->sequence, 7U);
  EXPECT_EQ(pose->frame, PoseFrame::kTool);
  EXPECT_EQ(pose->received, kT0 + std::chrono::milliseconds(1));
  EXPECT_NEAR(pose->p_mm.x(), 100.5, 1e-9);
  EXPECT_NEAR(pose->p_mm.y(), -20.25, 1e-9);
  EXPECT_NEAR(pose->p_mm.z(), 3.001, 1e-9);
  // int16 quantisation: half an LSB of 1/32767 per component, then normalised.
  EXPECT_NEAR(pose->q.w(), 0.6, 1e-4);
  EXPECT_NEAR(pose->q.x(), 0.0, 1e-4);
  EXPECT_NEAR(pose->q.y(), 0.8, 1e-4);
  EXPECT_NEAR(pose->q.z(), 0.0, 1e-4);
  EXPECT_NEAR(pose->q.norm(), 1.0, 1e-12);
}

TEST(PoseFrames, FdEncodingMatchesTheHandDerivedBytesAndDecodes) {
  // 32 bytes: counter, frame, x y z int32, qw qx qy qz int32 (x 2^30), reserved 0, CRC.
  // qw = round(0.6 * 2^30) = 644245094 = 0x26666666, qy = round(0.8 * 2^30) = 0x33333333.
  const Bytes expected = Sealed({0x07, 0x01,                                      //
                                 0x94, 0x88, 0x01, 0x00, 0xE6, 0xB0, 0xFF, 0xFF,  //
                                 0xB9, 0x0B, 0x00, 0x00,                          //
                                 0x66, 0x66, 0x66, 0x26, 0x00, 0x00, 0x00, 0x00,  //
                                 0x33, 0x33, 0x33, 0x33, 0x00, 0x00, 0x00, 0x00,  //
                                 0x00});
  ASSERT_EQ(expected.size(), 32U);
  const CanFrame frame = EncodePoseFd(Base100(), TablePose());
  EXPECT_EQ(frame.id, 0x105U);
  EXPECT_TRUE(frame.fd);
  EXPECT_EQ(PayloadOf(frame), expected);

  FrameDecoder decoder{Base100()};
  EXPECT_EQ(decoder.Feed(Frame(0x105, expected, true), kT0), FrameDecoder::Result::kPose);
  const auto pose = decoder.LatestPose();
  ASSERT_TRUE(pose);
  EXPECT_NEAR(pose->p_mm.x(), 100.5, 1e-9);
  EXPECT_NEAR(pose->q.w(), 0.6, 1e-9);
  EXPECT_NEAR(pose->q.y(), 0.8, 1e-9);
  // The same bytes in a classic frame cannot be: 32 bytes. A classic-length FD pose is refused.
  EXPECT_EQ(decoder.Feed(Frame(0x105, kClassicPose[0], true), kT0), FrameDecoder::Result::kDropped);
  EXPECT_EQ(decoder.counters().bad_length, 1U);
}

TEST(PoseFrames, EncoderMakesTheQuaternionUnitWithNonNegativeW) {
  PoseMessage pose = TablePose();
  pose.q = Eigen::Quaterniond(-1.2, 0.0, -1.6, 0.0);  // -2 x the table's
  EXPECT_EQ(PayloadOf(EncodePoseClassic(Base100(), pose)[0]), kClassicPose[0]);
}

TEST(PoseFrames, EncoderRejectsValuesThatDoNotFit) {
  PoseMessage pose = TablePose();
  pose.p_mm.x() = 3e6;  // past int32 at 0.001 mm (2147483.647 mm)
  EXPECT_THROW(EncodePoseClassic(Base100(), pose), BusError);
  pose = TablePose();
  pose.p_mm.z() = std::nan("");
  EXPECT_THROW(EncodePoseFd(Base100(), pose), BusError);
  pose = TablePose();
  pose.q = Eigen::Quaterniond(0, 0, 0, 0);
  try {
    EncodePoseFd(Base100(), pose);
    FAIL() << "no error";
  } catch (const BusError& e) {
    EXPECT_EQ(e.code(), BusErrorCode::kInvalidFrame);
    EXPECT_NE(std::string(e.what()).find("quaternion"), std::string::npos) << e.what();
  }
}

TEST(ForceFrames, EncodingMatchesTheHandDerivedBytesAndDecodes) {
  ForceMessage force;
  force.counter = 0xFF;
  force.fz_n = 12.34;  // 1234 = 0x04D2
  force.fx_n = -1.5;   // -150 = 0xFF6A
  force.fy_n = 0.25;   // 25 = 0x0019
  const Bytes expected = Sealed({0xFF, 0xD2, 0x04, 0x6A, 0xFF, 0x19, 0x00});
  const CanFrame frame = EncodeForce(Base100(), force);
  EXPECT_EQ(frame.id, 0x100U);
  EXPECT_EQ(PayloadOf(frame), expected);

  FrameDecoder decoder{Base100()};
  EXPECT_EQ(decoder.Feed(Frame(0x100, expected), kT0), FrameDecoder::Result::kForce);
  const auto sample = decoder.LatestForce();
  ASSERT_TRUE(sample);
  EXPECT_EQ(sample->sequence, 0xFFU);
  EXPECT_NEAR(sample->normal_n, 12.34, 1e-9);
  ASSERT_TRUE(sample->xyz_n);
  EXPECT_NEAR(sample->xyz_n->x(), -1.5, 1e-9);
  EXPECT_NEAR(sample->xyz_n->y(), 0.25, 1e-9);
  EXPECT_NEAR(sample->xyz_n->z(), 12.34, 1e-9);
}

TEST(ForceFrames, WithoutComponentsCarriesTheNotAvailableMarker) {
  ForceMessage force;
  force.counter = 1;
  force.fz_n = -0.01;  // -1 = 0xFFFF
  const Bytes expected = Sealed({0x01, 0xFF, 0xFF, 0x00, 0x80, 0x00, 0x80});
  EXPECT_EQ(PayloadOf(EncodeForce(Base100(), force)), expected);
  FrameDecoder decoder{Base100()};
  EXPECT_EQ(decoder.Feed(Frame(0x100, expected), kT0), FrameDecoder::Result::kForce);
  EXPECT_FALSE(decoder.LatestForce()->xyz_n);

  force.fz_n = 400;  // past +-327.67 N
  EXPECT_THROW(EncodeForce(Base100(), force), BusError);
  force.fz_n = 1;
  force.fx_n = 1;  // Fx without Fy
  EXPECT_THROW(EncodeForce(Base100(), force), BusError);
}

TEST(HeartbeatFrames, EncodingMatchesTheHandDerivedBytes) {
  const Bytes expected = Sealed({0x2A, 0x01});
  EXPECT_EQ(BitwiseCrc({0x2A, 0x01}), expected[2]);
  const CanFrame frame = EncodeHeartbeat(Base100(), {0x2A, CellStatus::kNotReady});
  EXPECT_EQ(frame.id, 0x106U);
  EXPECT_EQ(PayloadOf(frame), expected);
  FrameDecoder decoder{Base100()};
  EXPECT_EQ(decoder.Feed(frame, kT0), FrameDecoder::Result::kHeartbeat);
  EXPECT_EQ(decoder.LatestHeartbeat()->status, CellStatus::kNotReady);
}

TEST(FrameDecoder, CountsAndDropsABadChecksum) {
  FrameDecoder decoder{Base100()};
  Bytes bytes = Sealed({0x01, 0x10, 0x00, 0x00, 0x80, 0x00, 0x80});
  bytes[1] ^= 0x01;  // one flipped bit
  EXPECT_EQ(decoder.Feed(Frame(0x100, bytes), kT0), FrameDecoder::Result::kDropped);
  EXPECT_EQ(decoder.counters().bad_crc, 1U);
  EXPECT_FALSE(decoder.LatestForce());
}

TEST(FrameDecoder, TakesAStepOverLostMessagesAndDropsARepeatOrALargeJump) {
  FrameLayout layout = Base100();
  layout.max_counter_step = 15;
  FrameDecoder decoder{layout};
  auto force = [&](std::uint8_t counter) {
    ForceMessage m;
    m.counter = counter;
    m.fz_n = counter;  // so the sample shows which one was taken
    return decoder.Feed(EncodeForce(layout, m), kT0);
  };
  using R = FrameDecoder::Result;
  EXPECT_EQ(force(254), R::kForce);  // the first is taken as it is
  EXPECT_EQ(force(255), R::kForce);
  EXPECT_EQ(force(0), R::kForce);    // wraps
  EXPECT_EQ(force(0), R::kDropped);  // repeat
  EXPECT_EQ(force(3), R::kForce);    // 1 and 2 were lost: taken, the two counted
  EXPECT_EQ(force(4), R::kForce);
  EXPECT_EQ(force(20), R::kDropped);  // a step of 16 is beyond 15: dropped, the new reference
  EXPECT_EQ(force(21), R::kForce);
  const FrameCounters c = decoder.counters();
  EXPECT_EQ(c.forces, 6U);
  EXPECT_EQ(c.bad_counter, 2U);  // the repeat and the large jump
  EXPECT_EQ(c.lost_messages, 2U);
  EXPECT_DOUBLE_EQ(decoder.LatestForce()->normal_n, 21.0);
  // 254, 255, 256, 259, 260, then 276 (dropped), 277: the sequence unwraps across all of them.
  EXPECT_EQ(decoder.LatestForce()->sequence, 277U);
}

TEST(FrameDecoder, AssemblesAPoseOnlyFromPartsWithOneCounter) {
  const FrameLayout layout = Base100();
  FrameDecoder decoder{layout};
  PoseMessage first = TablePose();
  first.counter = 1;
  PoseMessage second = TablePose();
  second.counter = 2;
  second.p_mm.x() = -5;
  const auto a = EncodePoseClassic(layout, first);
  const auto b = EncodePoseClassic(layout, second);
  using R = FrameDecoder::Result;
  // Parts 0..2 of pose 1, then pose 2 in full: pose 1 is incomplete and never delivered; pose 2
  // is not mixed with pose 1's parts.
  EXPECT_EQ(decoder.Feed(a[0], kT0), R::kPosePart);
  EXPECT_EQ(decoder.Feed(a[1], kT0), R::kPosePart);
  EXPECT_EQ(decoder.Feed(a[2], kT0), R::kPosePart);
  EXPECT_EQ(decoder.Feed(b[0], kT0), R::kPosePart);
  EXPECT_EQ(decoder.Feed(b[1], kT0), R::kPosePart);
  EXPECT_EQ(decoder.Feed(b[2], kT0), R::kPosePart);
  EXPECT_EQ(decoder.Feed(a[3], kT0), R::kPosePart);  // late part of pose 1: starts over again
  EXPECT_EQ(decoder.Feed(b[3], kT0), R::kPosePart);
  EXPECT_FALSE(decoder.LatestPose());
  EXPECT_EQ(decoder.counters().incomplete_poses, 3U);

  // A part sent twice under one counter is a repeat.
  PoseMessage third = TablePose();
  third.counter = 3;
  const auto c = EncodePoseClassic(layout, third);
  EXPECT_EQ(decoder.Feed(c[0], kT0), R::kPosePart);
  EXPECT_EQ(decoder.Feed(c[0], kT0), R::kDropped);
  EXPECT_EQ(decoder.Feed(c[1], kT0), R::kPosePart);
  EXPECT_EQ(decoder.Feed(c[2], kT0), R::kPosePart);
  EXPECT_EQ(decoder.Feed(c[3], kT0), R::kPose);
  EXPECT_EQ(decoder.LatestPose()->sequence, 3U);
  EXPECT_EQ(decoder.counters().bad_counter, 1U);
}

TEST(FrameDecoder, DropsWrongLengthsRtrAndBadValuesAndIgnoresOtherIds) {
  const FrameLayout layout = Base100();
  FrameDecoder decoder{layout};
  using R = FrameDecoder::Result;
  EXPECT_EQ(decoder.Feed(Frame(0x0FF, {1, 2, 3}), kT0), R::kIgnored);
  EXPECT_EQ(decoder.Feed(Frame(0x107, {1, 2, 3}), kT0), R::kIgnored);  // reserved offset
  EXPECT_EQ(decoder.Feed(Frame(0x106, Sealed({0x01, 0x00, 0x00})), kT0), R::kDropped);  // DLC 4
  CanFrame rtr;
  rtr.id = 0x100;
  rtr.rtr = true;
  rtr.len = 8;
  EXPECT_EQ(decoder.Feed(rtr, kT0), R::kDropped);
  EXPECT_EQ(decoder.counters().bad_length, 2U);
  // Status 7 is not a CellStatus; frame number 9 is not a frame.
  EXPECT_EQ(decoder.Feed(Frame(0x106, Sealed({0x01, 0x07})), kT0), R::kDropped);
  Bytes part3 = kClassicPose[3];
  part3[3] = 9;
  part3[7] = BitwiseCrc(Bytes(part3.begin(), part3.begin() + 7));
  for (int k = 0; k < 3; ++k) decoder.Feed(Frame(0x101 + k, kClassicPose[k]), kT0);
  EXPECT_EQ(decoder.Feed(Frame(0x104, part3), kT0), R::kDropped);
  // A quaternion far from unit length: qw = qx = qy = qz = 0.
  FrameDecoder zero{layout};
  std::array<Bytes, 4> parts = kClassicPose;
  for (int k = 0; k < 3; ++k) parts[k][5] = parts[k][6] = 0;
  parts[3][1] = parts[3][2] = 0;
  for (auto& p : parts) p[7] = BitwiseCrc(Bytes(p.begin(), p.begin() + 7));
  for (int k = 0; k < 4; ++k) zero.Feed(Frame(0x101 + k, parts[k]), kT0);
  EXPECT_FALSE(zero.LatestPose());
  EXPECT_EQ(zero.counters().bad_value, 1U);
  EXPECT_EQ(decoder.counters().bad_value, 2U);
}

TEST(FrameDecoder, RoundTripsOnAnExtendedBase) {
  FrameLayout layout;
  layout.base_id = 0x18FF0000;
  layout.extended = true;
  FrameDecoder decoder{layout};
  PoseMessage pose = TablePose();
  pose.frame = PoseFrame::kFlange;
  for (const CanFrame& f : EncodePoseClassic(layout, pose)) {
    EXPECT_TRUE(f.extended);
    decoder.Feed(f, kT0);
  }
  ASSERT_TRUE(decoder.LatestPose());
  EXPECT_EQ(decoder.LatestPose()->frame, PoseFrame::kFlange);
  // The same ids as standard frames are someone else's.
  FrameDecoder standard{Base100()};
  EXPECT_EQ(standard.Feed(EncodeHeartbeat(layout, {}), kT0), FrameDecoder::Result::kIgnored);
}

}  // namespace
}  // namespace surfgrind::drivers::can
