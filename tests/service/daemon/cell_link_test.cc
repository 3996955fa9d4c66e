// The daemon's cell link (daemon/cell_link.h), opened by config name, against real far sides: a
// libmodbus server on 127.0.0.1 for modbus-tcp (registers written here, bit for bit, without
// surfgrind's codec), another endpoint of the in-process CAN bus for loopback (frames built here
// from docs/PROTOCOLS.md, with a CRC computed here), and a candump log for replay; and the
// daemon's health, /metrics and GetLinkStatus fed by a cell link whose state the test sets.
#include "daemon/cell_link.h"

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <spdlog/spdlog.h>
#include <unistd.h>

#include <cstring>
#include <filesystem>
#include <fstream>
#include <mutex>
#include <optional>

#include "../../drivers/modbus/modbus_test_support.h"
#include "daemon/server.h"
#include "health_check.h"
#include "surfgrind/config/config.h"
#include "surfgrind/drivers/can/loopback_bus.h"
#include "surfgrind/drivers/loopback_link.h"
#include "surfgrind/sim/error.h"
#include "surfgrind/v1/service.grpc.pb.h"

namespace surfgrind::daemon {
namespace {

namespace fs = std::filesystem;
using drivers::LinkState;
using drivers::modbus::testing::TestServer;
using drivers::modbus::testing::WaitUntil;

fs::path TempDir(const std::string& name) {
  const fs::path p = fs::temp_directory_path() /
                     ("surfgrind_cell_link_" + name + "_" + std::to_string(::getpid()));
  fs::remove_all(p);
  fs::create_directories(p);
  return p;
}

std::uint64_t Counter(const CellLinkHealth& h, const std::string& name) {
  for (const auto& [n, v] : h.counters) {
    if (n == name) return v;
  }
  ADD_FAILURE() << "no counter " << name;
  return 0;
}

std::vector<std::string> CounterNames(const CellLinkHealth& h) {
  std::vector<std::string> names;
  for (const auto& [n, v] : h.counters) names.push_back(n);
  return names;
}

// A float as two registers, high word first (ABCD), from its IEEE-754 bits.
std::vector<std::uint16_t> FloatAbcd(float v) {
  std::uint32_t bits = 0;
  std::memcpy(&bits, &v, sizeof bits);
  return {static_cast<std::uint16_t>(bits >> 16), static_cast<std::uint16_t>(bits & 0xFFFF)};
}

// The config of a modbus-tcp link to 127.0.0.1:`port`: the pose as float32 (ABCD) in holding
// registers 0..13, the normal force as an int32 in 0.01 N, low word first (CDAB), in input
// registers 100..101; 100 Hz, stale after 5 periods (50 ms).
config::DaemonConfig ModbusConfig(int port) {
  std::string toml = "[cell_link]\nkind = \"modbus-tcp\"\nport = " + std::to_string(port) +
                     "\nreconnect_min_ms = 20\nreconnect_max_ms = 100\n"
                     "[[cell_link.blocks]]\nstart_address = 0\ncount = 14\n";
  const char* names[] = {"x", "y", "z", "qw", "qx", "qy", "qz"};
  for (int i = 0; i < 7; ++i) {
    toml += std::string("[[cell_link.blocks.fields]]\nname = \"") + names[i] +
            "\"\noffset = " + std::to_string(2 * i) + "\ntype = \"float32\"\n" +
            (i < 3 ? "unit = \"mm\"\n" : "");
  }
  toml +=
      "[[cell_link.blocks]]\nstart_address = 100\ncount = 2\nfunction = \"input\"\n"
      "[[cell_link.blocks.fields]]\nname = \"fz\"\noffset = 0\ntype = \"int32\"\n"
      "word_order = \"CDAB\"\nscale = 0.01\nunit = \"N\"\n";
  config::DaemonConfig c = config::ParseConfig(toml, "cell.toml");
  config::Validate(c);
  return c;
}

// The robot controller's registers: x 100.5, y -20.25, z 3 mm, q = (0.6, 0, 0.8, 0), Fz 123.45 N
// (12345 = 0x00003039, low word first).
void LoadRegisters(TestServer& server) {
  const float pose[7] = {100.5f, -20.25f, 3.0f, 0.6f, 0.0f, 0.8f, 0.0f};
  std::vector<std::uint16_t> regs;
  for (float v : pose) {
    for (std::uint16_t r : FloatAbcd(v)) regs.push_back(r);
  }
  server.SetHolding(0, regs);
  server.SetInput(100, {0x3039, 0x0000});
}

class CellLinkTest : public ::testing::Test {
 protected:
  void SetUp() override { spdlog::set_level(spdlog::level::warn); }
};

TEST_F(CellLinkTest, ModbusTcpPollsThePoseAndForceAndGoesStaleAndBack) {
  auto server = std::make_unique<TestServer>();
  const int port = server->port();
  LoadRegisters(*server);
  const auto link = CellLinkRunner::Open(ModbusConfig(port));
  EXPECT_EQ(link->kind(), "modbus-tcp");
  EXPECT_EQ(link->port(), 0);
  ASSERT_NE(link->poses(), nullptr);
  ASSERT_NE(link->forces(), nullptr);
  ASSERT_TRUE(WaitUntil([&] { return link->health().state == LinkState::kMonitoring; }))
      << link->health().detail;
  CellLinkHealth h = link->health();
  EXPECT_EQ(h.kind, "modbus-tcp");
  EXPECT_EQ(h.detail, "");
  EXPECT_EQ(CounterNames(h),
            (std::vector<std::string>{"polls", "poll_errors", "missed_cycles", "reconnects"}));
  const std::uint64_t polls = Counter(h, "polls");
  EXPECT_GT(polls, 0u);
  ASSERT_TRUE(WaitUntil([&] { return Counter(link->health(), "polls") > polls + 3; }));

  const auto pose = link->poses()->LatestPose();
  ASSERT_TRUE(pose.has_value());
  EXPECT_EQ(pose->p_mm.x(), 100.5);
  EXPECT_EQ(pose->p_mm.y(), -20.25);
  EXPECT_EQ(pose->p_mm.z(), 3.0);
  // 0.6f and 0.8f are off unit norm by ~1e-8; the poller normalises.
  EXPECT_NEAR(pose->q.w(), 0.6, 1e-6);
  EXPECT_NEAR(pose->q.y(), 0.8, 1e-6);
  EXPECT_EQ(pose->frame, drivers::PoseFrame::kTool);
  const auto force = link->forces()->LatestForce();
  ASSERT_TRUE(force.has_value());
  EXPECT_NEAR(force->normal_n, 123.45, 1e-9);
  EXPECT_EQ(link->poses()->pose_state(), LinkState::kMonitoring);

  // The controller goes away: stale within 5 periods, the errors counted.
  server.reset();
  ASSERT_TRUE(WaitUntil([&] { return link->health().state == LinkState::kFault; }));
  h = link->health();
  EXPECT_EQ(h.detail.rfind("stale: no successful poll for ", 0), 0u) << h.detail;
  ASSERT_TRUE(WaitUntil([&] { return Counter(link->health(), "poll_errors") > 0; }));
  EXPECT_EQ(Counter(link->health(), "reconnects"), 0u);

  // It comes back on the same port: reconnected, fresh again.
  server = std::make_unique<TestServer>(port);
  LoadRegisters(*server);
  ASSERT_TRUE(WaitUntil([&] { return link->health().state == LinkState::kMonitoring; }))
      << link->health().detail;
  EXPECT_GE(Counter(link->health(), "reconnects"), 1u);
}

TEST_F(CellLinkTest, ModbusMapWithoutAForceHasNoForceSource) {
  config::DaemonConfig c = ModbusConfig(1502);
  c.cell_link_blocks.pop_back();  // the force block
  const auto link = CellLinkRunner::Open(c);
  EXPECT_NE(link->poses(), nullptr);
  EXPECT_EQ(link->forces(), nullptr);
  // Nobody listens on 127.0.0.1:1502 (or someone who is not a Modbus device): not monitoring.
  EXPECT_NE(link->health().state, LinkState::kMonitoring);
}

// CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF), as docs/PROTOCOLS.md defines it.
std::uint8_t Crc8J1850(const std::vector<std::uint8_t>& bytes) {
  std::uint8_t crc = 0xFF;
  for (std::uint8_t b : bytes) {
    crc ^= b;
    for (int i = 0; i < 8; ++i)
      crc = (crc & 0x80) ? static_cast<std::uint8_t>((crc << 1) ^ 0x1D)
                         : static_cast<std::uint8_t>(crc << 1);
  }
  return static_cast<std::uint8_t>(crc ^ 0xFF);
}

// `bytes` and their CRC as a classic frame.
drivers::can::CanFrame Frame(std::uint32_t id, std::vector<std::uint8_t> bytes) {
  bytes.push_back(Crc8J1850(bytes));
  return drivers::can::CanFrame::Data(id, bytes);
}

TEST_F(CellLinkTest, LoopbackCanLinkArmsOnTheHeartbeatAndCountsABadCounter) {
  EXPECT_EQ(Crc8J1850({'1', '2', '3', '4', '5', '6', '7', '8', '9'}), 0x4B);  // the check value
  config::DaemonConfig c;
  c.cell_link_kind = "loopback";
  c.cell_link_channel = "cell_link_test_" + std::to_string(::getpid());
  config::Validate(c);
  const auto link = CellLinkRunner::Open(c);
  drivers::can::LoopbackBus cell(c.cell_link_channel);
  EXPECT_EQ(link->kind(), "loopback");
  CellLinkHealth h = link->health();
  EXPECT_EQ(h.state, LinkState::kMonitoring);
  EXPECT_EQ(h.detail, "armed but no heartbeat from the cell yet");
  EXPECT_EQ(CounterNames(h),
            (std::vector<std::string>{
                "frames",      "tx_frames",     "error_frames",        "bus_off",
                "restarts",    "dropped",       "malformed",           "wrong_peer",
                "overflow",    "tx_dropped",    "no_kernel_timestamp", "poses",
                "forces",      "heartbeats",    "bad_length",          "bad_checksum",
                "bad_counter", "lost_messages", "bad_value",           "incomplete_poses"}));

  // Heartbeat (0x126: counter 0, status ok), then forces (0x120: counter, Fz in 0.01 N little
  // endian, Fx and Fy "not available" 0x8000): Fz 12.34 N, then 56.78 N.
  cell.Send(Frame(0x126, {0, 0}));
  cell.Send(Frame(0x120, {0, 0xD2, 0x04, 0x00, 0x80, 0x00, 0x80}));
  cell.Send(Frame(0x120, {1, 0x2E, 0x16, 0x00, 0x80, 0x00, 0x80}));
  ASSERT_TRUE(WaitUntil([&] { return Counter(link->health(), "forces") == 2; }));
  h = link->health();
  EXPECT_EQ(h.state, LinkState::kArmed);  // within 300 ms of the heartbeat
  EXPECT_EQ(h.detail, "");
  EXPECT_EQ(Counter(h, "frames"), 3u);
  EXPECT_EQ(Counter(h, "heartbeats"), 1u);
  EXPECT_NEAR(link->forces()->LatestForce()->normal_n, 56.78, 1e-9);

  // A repeated counter and a broken CRC: counted and dropped.
  cell.Send(Frame(0x120, {1, 0x2E, 0x16, 0x00, 0x80, 0x00, 0x80}));
  auto bad = Frame(0x120, {2, 0x2E, 0x16, 0x00, 0x80, 0x00, 0x80});
  bad.data[7] ^= 0x01;
  cell.Send(bad);
  ASSERT_TRUE(WaitUntil([&] { return Counter(link->health(), "frames") == 5; }));
  ASSERT_TRUE(WaitUntil([&] {
    const CellLinkHealth now = link->health();
    return Counter(now, "bad_counter") == 1 && Counter(now, "bad_checksum") == 1;
  }));
  EXPECT_EQ(Counter(link->health(), "forces"), 2u);

  // No more heartbeats: a fault after 300 ms.
  ASSERT_TRUE(WaitUntil([&] { return link->health().state == LinkState::kFault; }));
  EXPECT_EQ(link->health().detail.rfind("the cell's heartbeat is stale", 0), 0u);
}

// [cell_link] extended_ids and max_counter_step reach the link's frame layout: the block on 29-bit
// ids (an 11-bit frame is not the cell's), and a counter step past 3 is a broken stream where the
// default (15) would count lost messages.
TEST_F(CellLinkTest, LoopbackCanLinkTakesExtendedIdsAndTheCounterStepFromTheConfig) {
  config::DaemonConfig c;
  c.cell_link_kind = "loopback";
  c.cell_link_channel = "cell_link_test_ext_" + std::to_string(::getpid());
  c.cell_link_extended_ids = true;
  c.cell_link_base_id = 0x18FF0000;
  c.cell_link_max_counter_step = 3;
  config::Validate(c);
  const auto link = CellLinkRunner::Open(c);
  drivers::can::LoopbackBus cell(c.cell_link_channel);
  auto extended = [](std::uint32_t id, std::vector<std::uint8_t> bytes) {
    drivers::can::CanFrame f = Frame(id, std::move(bytes));
    f.extended = true;
    return f;
  };
  // Force frames (offset 0: counter, Fz in 0.01 N little endian, Fx and Fy not available).
  cell.Send(Frame(0x120, {0, 0xD2, 0x04, 0x00, 0x80, 0x00, 0x80}));  // 11-bit: not the block
  cell.Send(extended(0x18FF0000, {0, 0xD2, 0x04, 0x00, 0x80, 0x00, 0x80}));  // 12.34 N
  cell.Send(extended(0x18FF0000, {3, 0x2E, 0x16, 0x00, 0x80, 0x00, 0x80}));  // 56.78 N, 2 lost
  ASSERT_TRUE(WaitUntil([&] { return Counter(link->health(), "forces") == 2; }));
  EXPECT_EQ(Counter(link->health(), "lost_messages"), 2u);
  // The bus delivers all three; the decoder took the 11-bit one for nothing (had it been the
  // force, the extended counter 0 after it would be a repeat).
  EXPECT_EQ(Counter(link->health(), "frames"), 3u);
  EXPECT_EQ(Counter(link->health(), "bad_counter"), 0u);
  EXPECT_NEAR(link->forces()->LatestForce()->normal_n, 56.78, 1e-9);
  cell.Send(extended(0x18FF0000, {7, 0x64, 0x00, 0x00, 0x80, 0x00, 0x80}));  // a step of 4
  ASSERT_TRUE(WaitUntil([&] { return Counter(link->health(), "bad_counter") == 1; }));
  EXPECT_EQ(Counter(link->health(), "forces"), 2u);
  EXPECT_NEAR(link->forces()->LatestForce()->normal_n, 56.78, 1e-9);
}

TEST_F(CellLinkTest, ReplayPlaysTheCandumpLog) {
  const fs::path dir = TempDir("replay");
  const fs::path log = dir / "cell.log";
  std::ofstream(log) << "(1436509052.249713) vcan0 123#11223344\n"
                        "(1436509052.250713) vcan0 124#55\n"
                        "(1436509052.251713) vcan0 125#\n";
  config::DaemonConfig c;
  c.cell_link_kind = "replay";
  c.cell_link_file = log;
  config::Validate(c);
  const auto link = CellLinkRunner::Open(c);
  EXPECT_EQ(link->kind(), "replay");
  ASSERT_TRUE(WaitUntil([&] { return Counter(link->health(), "frames") == 3; }));
  fs::remove_all(dir);
}

TEST_F(CellLinkTest, OpenErrorsNameTheKey) {
  // A bus that cannot be opened: UNAVAILABLE, at cell_link.kind.
  config::DaemonConfig replay;
  replay.cell_link_kind = "replay";
  replay.cell_link_file = "/nonexistent/cell.log";
  try {
    CellLinkRunner::Open(replay);
    ADD_FAILURE() << "expected an error";
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), ErrorCode::kUnavailable);
    EXPECT_EQ(e.where(), "cell_link.kind");
    EXPECT_EQ(e.reason().rfind("cannot open the cell link: ", 0), 0u) << e.reason();
  }
  // A config the bus refuses (not validated here): INVALID_ARGUMENT.
  config::DaemonConfig cannelloni;
  cannelloni.cell_link_kind = "cannelloni";
  cannelloni.cell_link_remote_address = "not-an-address";
  cannelloni.cell_link_remote_port = 9;
  try {
    CellLinkRunner::Open(cannelloni);
    ADD_FAILURE() << "expected an error";
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument);
    EXPECT_EQ(e.where(), "cell_link.kind");
  }
  // A Modbus map the poller refuses names its key.
  config::DaemonConfig modbus;
  modbus.cell_link_kind = "modbus-tcp";
  try {
    CellLinkRunner::Open(modbus);
    ADD_FAILURE() << "expected an error";
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument);
    EXPECT_EQ(e.where(), "cell_link.blocks");
    EXPECT_EQ(e.reason(), "empty: nothing to poll");
  }
}

// ---- The daemon's health, /metrics and GetLinkStatus for the cell link ------------------------

TEST_F(CellLinkTest, DaemonShowsTheCellLinkInHealthMetricsAndLinkStatus) {
  const fs::path dir = TempDir("daemon");
  std::mutex mu;
  CellLinkHealth current;
  current.kind = "modbus-tcp";
  current.state = LinkState::kMonitoring;
  current.counters = {{"polls", 10}, {"poll_errors", 0}};
  ServerSettings s;
  s.store_dir = dir / "store";
  s.jobs.workers = 1;
  s.shutdown_grace_s = 1;
  s.cell_link_health = [&] {
    std::lock_guard lock(mu);
    return current;
  };
  auto daemon = std::make_unique<Daemon>(s, std::make_unique<drivers::LoopbackLink>());
  daemon->Start();
  const auto channel = grpc::CreateChannel("127.0.0.1:" + std::to_string(daemon->port()),
                                           grpc::InsecureChannelCredentials());
  auto releases = v1::ReleaseService::NewStub(channel);
  const auto link_status = [&] {
    grpc::ClientContext ctx;
    v1::LinkStatus out;
    EXPECT_TRUE(releases->GetLinkStatus(&ctx, v1::GetLinkStatusRequest(), &out).ok());
    return out;
  };

  EXPECT_EQ(HealthStatus(channel, "surfgrind.cell_link"), 1);
  v1::LinkStatus ls = link_status();
  ASSERT_TRUE(ls.has_cell_link());
  EXPECT_EQ(ls.cell_link().link(), "modbus-tcp");
  EXPECT_EQ(ls.cell_link().state(), "monitoring");
  EXPECT_EQ(ls.cell_link().counters().at("polls"), 10u);
  EXPECT_EQ(ls.cell_link().counters().at("poll_errors"), 0u);
  std::string page = daemon->registry().Render();
  EXPECT_NE(page.find("surfgrind_cell_link_state{link=\"modbus-tcp\",state=\"monitoring\"} 1"),
            std::string::npos)
      << page;
  EXPECT_NE(page.find("surfgrind_cell_link_state{link=\"modbus-tcp\",state=\"fault\"} 0"),
            std::string::npos);
  EXPECT_NE(page.find("surfgrind_cell_link_events_total{link=\"modbus-tcp\",event=\"polls\"} 10"),
            std::string::npos);
  EXPECT_NE(
      page.find("surfgrind_cell_link_events_total{link=\"modbus-tcp\",event=\"poll_errors\"} 0"),
      std::string::npos);

  // Stale: NOT_SERVING, fault; the counters advance by what they grew.
  {
    std::lock_guard lock(mu);
    current.state = LinkState::kFault;
    current.detail = "stale: no successful poll for 812 ms (limit 50 ms)";
    current.counters = {{"polls", 25}, {"poll_errors", 4}};
  }
  ASSERT_TRUE(WaitUntil([&] { return HealthStatus(channel, "surfgrind.cell_link") == 2; },
                        std::chrono::seconds(5)));
  ls = link_status();
  EXPECT_EQ(ls.cell_link().state(), "fault");
  EXPECT_EQ(ls.cell_link().detail(), "stale: no successful poll for 812 ms (limit 50 ms)");
  EXPECT_EQ(ls.cell_link().counters().at("poll_errors"), 4u);
  ASSERT_TRUE(WaitUntil(
      [&] {
        return daemon->registry().Render().find(
                   "surfgrind_cell_link_events_total{link=\"modbus-tcp\",event=\"polls\"} 25") !=
               std::string::npos;
      },
      std::chrono::seconds(5)));
  page = daemon->registry().Render();
  EXPECT_NE(page.find("surfgrind_cell_link_state{link=\"modbus-tcp\",state=\"fault\"} 1"),
            std::string::npos);
  EXPECT_NE(page.find("surfgrind_cell_link_state{link=\"modbus-tcp\",state=\"monitoring\"} 0"),
            std::string::npos);
  EXPECT_NE(
      page.find("surfgrind_cell_link_events_total{link=\"modbus-tcp\",event=\"poll_errors\"} 4"),
      std::string::npos);

  // Armed is serving too.
  {
    std::lock_guard lock(mu);
    current.state = LinkState::kArmed;
    current.detail.clear();
  }
  EXPECT_TRUE(WaitUntil([&] { return HealthStatus(channel, "surfgrind.cell_link") == 1; },
                        std::chrono::seconds(5)));
  daemon->Shutdown();
  daemon.reset();
  fs::remove_all(dir);
}

TEST_F(CellLinkTest, WithoutACellLinkTheDaemonShowsNone) {
  const fs::path dir = TempDir("none");
  ServerSettings s;
  s.store_dir = dir / "store";
  s.jobs.workers = 1;
  s.shutdown_grace_s = 1;
  auto daemon = std::make_unique<Daemon>(s, std::make_unique<drivers::LoopbackLink>());
  daemon->Start();
  const auto channel = grpc::CreateChannel("127.0.0.1:" + std::to_string(daemon->port()),
                                           grpc::InsecureChannelCredentials());
  // The health service does not know the name (NOT_FOUND), and GetLinkStatus has no cell_link.
  EXPECT_EQ(HealthStatus(channel, "surfgrind.cell_link"), -grpc::StatusCode::NOT_FOUND);
  auto releases = v1::ReleaseService::NewStub(channel);
  grpc::ClientContext ctx;
  v1::LinkStatus ls;
  ASSERT_TRUE(releases->GetLinkStatus(&ctx, v1::GetLinkStatusRequest(), &ls).ok());
  EXPECT_FALSE(ls.has_cell_link());
  EXPECT_EQ(daemon->registry().Render().find("surfgrind_cell_link_state{"), std::string::npos);
  daemon->Shutdown();
  daemon.reset();
  fs::remove_all(dir);
}

}  // namespace
}  // namespace surfgrind::daemon
