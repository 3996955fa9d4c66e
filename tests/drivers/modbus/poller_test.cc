// The poller against a real libmodbus server on 127.0.0.1 (modbus_test_support.h). Register
// contents are the golden vectors of codec_test.cc written out by hand; the server changes them
// between polls to show a block is never torn, goes mute to show stale detection, and is
// restarted on the same port to show the reconnect.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdint>
#include <iostream>
#include <string>
#include <vector>

#include "modbus/modbus_test_support.h"
#include "surfgrind/drivers/modbus/bus_error.h"
#include "surfgrind/drivers/modbus/poller.h"

namespace surfgrind::drivers::modbus {
namespace {

using std::chrono::milliseconds;
using testing::TestServer;
using testing::WaitUntil;

FieldConfig Field(std::string name, int offset, ValueType type, WordOrder order,
                  std::string unit = "") {
  FieldConfig f;
  f.name = std::move(name);
  f.offset = offset;
  f.type = type;
  f.word_order = order;
  f.unit = std::move(unit);
  return f;
}

PollerConfig BaseConfig(int port) {
  PollerConfig c;
  c.port = port;
  c.rate_hz = 200;
  // Generous, so a loaded machine neither times out a request nor goes stale by accident; the
  // stale test tightens stale_periods itself.
  c.response_timeout = milliseconds(300);
  c.reconnect_min = milliseconds(10);
  c.reconnect_max = milliseconds(100);
  c.stale_periods = 100;  // 0.5 s at 200 Hz
  return c;
}

TEST(ModbusPoller, DecodesEveryTypeAndWordOrderFromARealServer) {
  TestServer server;
  // 123456.0f in ABCD, CDAB, BADC, DCBA; -123456789 CDAB; -1234 (int16, tenths); 65536 (uint32).
  server.SetHolding(10, {0x47F1, 0x2000, 0x2000, 0x47F1, 0xF147, 0x0020, 0x0020, 0xF147, 0x32EB,
                         0xF8A4, 0xFB2E, 0x0001, 0x0000});
  // The force block, input registers: fz = -1.5f ABCD, fx = 123456.0f DCBA, fy = 0.
  server.SetInput(40, {0xBFC0, 0x0000, 0x0020, 0xF147, 0x0000, 0x0000});

  PollerConfig c = BaseConfig(server.port());
  BlockConfig values;
  values.start_address = 10;
  values.count = 13;
  values.fields = {Field("f_abcd", 0, ValueType::kFloat32, WordOrder::kABCD),
                   Field("f_cdab", 2, ValueType::kFloat32, WordOrder::kCDAB),
                   Field("f_badc", 4, ValueType::kFloat32, WordOrder::kBADC),
                   Field("f_dcba", 6, ValueType::kFloat32, WordOrder::kDCBA),
                   Field("i_cdab", 8, ValueType::kInt32, WordOrder::kCDAB),
                   Field("tenths", 10, ValueType::kInt16, WordOrder::kABCD, "mm"),
                   Field("u", 11, ValueType::kUint32, WordOrder::kABCD)};
  values.fields[5].scale = 0.1;
  BlockConfig force;
  force.start_address = 40;
  force.count = 6;
  force.function = RegisterFunction::kInput;
  force.fields = {Field("fz", 0, ValueType::kFloat32, WordOrder::kABCD, "N"),
                  Field("fx", 2, ValueType::kFloat32, WordOrder::kDCBA, "N"),
                  Field("fy", 4, ValueType::kFloat32, WordOrder::kABCD, "N")};
  c.blocks = {values, force};
  ModbusPoller poller(c);
  poller.Start();
  const auto snap = poller.WaitForNewer(0, milliseconds(5000));
  ASSERT_TRUE(snap.has_value()) << poller.status().detail;
  const auto get = [&](const char* name) { return snap->values.at(*poller.FieldIndex(name)); };
  EXPECT_EQ(get("f_abcd"), 123456.0);
  EXPECT_EQ(get("f_cdab"), 123456.0);
  EXPECT_EQ(get("f_badc"), 123456.0);
  EXPECT_EQ(get("f_dcba"), 123456.0);
  EXPECT_EQ(get("i_cdab"), -123456789.0);
  EXPECT_DOUBLE_EQ(get("tenths"), -123.4);
  EXPECT_EQ(get("u"), 65536.0);
  EXPECT_GE(snap->sequence, 1u);  // the newest when the wait returned

  const auto f = poller.LatestForce();
  ASSERT_TRUE(f.has_value());
  EXPECT_EQ(f->normal_n, -1.5);
  ASSERT_TRUE(f->xyz_n.has_value());
  EXPECT_EQ(f->xyz_n->x(), 123456.0);
  EXPECT_EQ(f->xyz_n->z(), -1.5);
  EXPECT_EQ(poller.pose_source(), nullptr);
  EXPECT_EQ(poller.force_state(), LinkState::kMonitoring);
  const PollerStatus s = poller.status();
  EXPECT_TRUE(s.connected);
  EXPECT_FALSE(s.stale);
  EXPECT_EQ(s.errors, 0u);
}

// Four float32 values whose high words and low words are all different, so any value made of the
// words of two of them is none of them: 123456.0f 0x47F12000, -1.5f 0xBFC00000,
// 3.14159274f 0x40490FDB, -10000.5f 0xC61C4200.
constexpr float kValues[4] = {123456.0f, -1.5f, 3.14159274f, -10000.5f};
constexpr std::uint16_t kWords[4][2] = {
    {0x47F1, 0x2000}, {0xBFC0, 0x0000}, {0x4049, 0x0FDB}, {0xC61C, 0x4200}};

PollerConfig PoseConfig(int port) {
  PollerConfig c = BaseConfig(port);
  BlockConfig pose;
  pose.count = 14;
  const char* names[] = {"x", "y", "z", "qw", "qx", "qy", "qz"};
  for (int i = 0; i < 7; ++i) {
    pose.fields.push_back(
        Field(names[i], 2 * i, ValueType::kFloat32, WordOrder::kABCD, i < 3 ? "mm" : ""));
  }
  c.blocks = {pose};
  return c;
}

// Generation g of the pose block: x, y, z are kValues[g], kValues[g+1], kValues[g+2] (mod 4) and
// the quaternion is the unit (1, 0, 0, 0) or (0, 1, 0, 0), alternating.
void WriteGeneration(std::uint16_t* regs, int g) {
  for (int i = 0; i < 3; ++i) {
    regs[2 * i] = kWords[(g + i) % 4][0];
    regs[2 * i + 1] = kWords[(g + i) % 4][1];
  }
  for (int i = 0; i < 8; ++i) regs[6 + i] = 0;
  regs[g % 2 == 0 ? 6 : 8] = 0x3F80;  // 1.0f = 0x3F800000
}

TEST(ModbusPoller, NeverPublishesATornBlock) {
  TestServer server;
  int generation = 0;
  server.SetAfterReply([&](modbus_mapping_t* mb) {
    WriteGeneration(mb->tab_registers, ++generation);  // changes every value after every request
  });
  {
    std::vector<std::uint16_t> regs(14);
    WriteGeneration(regs.data(), 0);
    server.SetHolding(0, regs);
  }
  ModbusPoller poller(PoseConfig(server.port()));
  poller.Start();
  std::uint64_t seq = 0;
  int checked = 0;
  for (int i = 0; i < 60; ++i) {
    const auto snap = poller.WaitForNewer(seq, milliseconds(5000));
    ASSERT_TRUE(snap.has_value()) << poller.status().detail;
    EXPECT_GT(snap->sequence, seq);
    seq = snap->sequence;
    const auto pose = poller.LatestPose();
    ASSERT_TRUE(pose.has_value());
    int g = -1;
    for (int k = 0; k < 4; ++k) {
      if (pose->p_mm.x() == kValues[k]) g = k;
    }
    ASSERT_GE(g, 0) << "x = " << pose->p_mm.x() << " is none of the values written";
    EXPECT_EQ(pose->p_mm.y(), kValues[(g + 1) % 4]) << "y from another generation than x";
    EXPECT_EQ(pose->p_mm.z(), kValues[(g + 2) % 4]) << "z from another generation than x";
    const double qw = pose->q.w(), qx = pose->q.x();
    EXPECT_TRUE((qw == 1.0 && qx == 0.0) || (qw == 0.0 && qx == 1.0)) << qw << " " << qx;
    ++checked;
  }
  EXPECT_EQ(checked, 60);
  EXPECT_GE(server.requests(), 60);
  EXPECT_EQ(poller.status().errors, 0u);
}

TEST(ModbusPoller, CountsABadQuaternionAsAnErrorAndPublishesNothing) {
  TestServer server;
  // qw = qx = ... = 0: no rotation at all.
  server.SetHolding(0, {0x47F1, 0x2000, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0});
  ModbusPoller poller(PoseConfig(server.port()));
  poller.Start();
  ASSERT_TRUE(WaitUntil([&] { return poller.status().errors >= 3; }));
  EXPECT_FALSE(poller.LatestPose().has_value());
  EXPECT_EQ(poller.status().last_error, "pose quaternion has norm 0, expected 1 +- 0.001");
  EXPECT_EQ(poller.pose_state(), LinkState::kFault);
}

TEST(ModbusPoller, GoesStaleWhenTheServerStopsAnsweringAndRecovers) {
  TestServer server;
  std::vector<std::uint16_t> regs(14);
  WriteGeneration(regs.data(), 0);
  server.SetHolding(0, regs);
  PollerConfig config = PoseConfig(server.port());
  config.stale_periods = 5;  // 25 ms
  ModbusPoller poller(config);
  poller.Start();
  ASSERT_TRUE(WaitUntil([&] { return poller.status().state == LinkState::kMonitoring; }))
      << poller.status().detail;

  server.SetMute(true);
  // Stale after 5 periods (25 ms), before the 300 ms response timeout counts the first error.
  ASSERT_TRUE(WaitUntil([&] { return poller.status().stale && poller.status().errors > 0; }));
  PollerStatus s = poller.status();
  EXPECT_EQ(s.state, LinkState::kFault);
  EXPECT_NE(s.detail.find("stale: no successful poll for"), std::string::npos) << s.detail;
  EXPECT_NE(s.detail.find("Connection timed out"), std::string::npos) << s.detail;
  EXPECT_EQ(poller.pose_state(), LinkState::kFault);
  const std::uint64_t seq_when_stale = s.sequence;

  server.SetMute(false);
  ASSERT_TRUE(WaitUntil([&] { return !poller.status().stale; })) << poller.status().detail;
  EXPECT_GT(poller.status().sequence, seq_when_stale);
  EXPECT_EQ(poller.status().state, LinkState::kMonitoring);
}

TEST(ModbusPoller, ReconnectsAfterTheServerIsRestarted) {
  auto server = std::make_unique<TestServer>();
  const int port = server->port();
  std::vector<std::uint16_t> regs(14);
  WriteGeneration(regs.data(), 0);
  server->SetHolding(0, regs);
  ModbusPoller poller(PoseConfig(port));
  poller.Start();
  ASSERT_TRUE(WaitUntil([&] {
    const auto p = poller.LatestPose();
    return p && p->p_mm.x() == kValues[0];
  }));

  server.reset();  // the PLC goes away
  ASSERT_TRUE(WaitUntil([&] { return !poller.status().connected && poller.status().stale; }));

  server = std::make_unique<TestServer>(port);  // and comes back with other values
  WriteGeneration(regs.data(), 1);
  server->SetHolding(0, regs);
  ASSERT_TRUE(WaitUntil([&] {
    const auto p = poller.LatestPose();
    return p && p->p_mm.x() == kValues[1];
  })) << poller.status().detail;
  const PollerStatus s = poller.status();
  EXPECT_GE(s.reconnects, 1u);
  EXPECT_TRUE(s.connected);
  EXPECT_FALSE(s.stale);
  EXPECT_GT(s.errors, 0u);
}

TEST(ModbusPoller, RefusesARealtimePriorityOutside0To99) {
  for (const int priority : {-1, 100}) {
    SCOPED_TRACE(priority);
    PollerConfig config = PoseConfig(502);
    config.realtime_priority = priority;
    try {
      ModbusPoller poller(config);
      ADD_FAILURE() << "accepted";
    } catch (const BusError& e) {
      EXPECT_EQ(e.code(), BusErrorCode::kInvalidConfig);
      EXPECT_EQ(std::string(e.what()),
                "modbus.realtime_priority: " + std::to_string(priority) +
                    " is outside 0..99 (0: normal priority, 1..99: SCHED_FIFO)");
    }
  }
  for (const int priority : {0, 1, 99}) {
    PollerConfig config = PoseConfig(502);
    config.realtime_priority = priority;
    EXPECT_NO_THROW(config.Validate()) << priority;
  }
}

// With the privilege (root, CAP_SYS_NICE or RLIMIT_RTPRIO) the thread gets SCHED_FIFO; without
// it the poller says so and polls all the same.
TEST(ModbusPoller, PollsWithARealtimePriorityWhetherOrNotItIsGranted) {
  TestServer server;
  std::vector<std::uint16_t> regs(14);
  WriteGeneration(regs.data(), 0);
  server.SetHolding(0, regs);
  PollerConfig config = PoseConfig(server.port());
  config.realtime_priority = 1;
  ModbusPoller poller(config);
  EXPECT_FALSE(poller.status().realtime);
  poller.Start();
  std::uint64_t seq = 0;
  for (int i = 0; i < 10; ++i) {
    const auto snap = poller.WaitForNewer(seq, milliseconds(5000));
    ASSERT_TRUE(snap.has_value()) << poller.status().detail;
    seq = snap->sequence;
  }
  const PollerStatus s = poller.status();
  EXPECT_EQ(s.state, LinkState::kMonitoring);
  EXPECT_EQ(s.errors, 0u);
  if (s.realtime) {
    EXPECT_EQ(s.detail, "");
  } else {
    EXPECT_NE(s.detail.find("SCHED_FIFO priority 1 refused"), std::string::npos) << s.detail;
  }
  std::cout << "[          ] realtime " << (s.realtime ? "granted" : "refused: " + s.detail)
            << "\n";
}

}  // namespace
}  // namespace surfgrind::drivers::modbus
