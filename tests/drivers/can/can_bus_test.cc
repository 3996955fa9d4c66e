// Tests of the CAN buses: the cannelloni v2 wire format against golden bytes written out by hand
// from mguentner/cannelloni doc/udp_format.md, cannelloni endpoints over real UDP sockets on
// 127.0.0.1 (plain sockets stand in for a gateway and for a stranger), the in-process loopback
// bus with injected bus-off, the error-frame state machine, SocketCAN where the kernel has AF_CAN
// and a vcan0 (skipped otherwise), and the link lifecycle.
#include <arpa/inet.h>
#include <linux/can.h>
#include <linux/can/error.h>
#include <net/if.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <unistd.h>

#include <gtest/gtest.h>

#include <atomic>
#include <cstdint>
#include <cstring>
#include <string>
#include <thread>
#include <vector>

#include "surfgrind/drivers/can/bus_error.h"
#include "surfgrind/drivers/can/can_bus.h"
#include "surfgrind/drivers/can/can_link.h"
#include "surfgrind/drivers/can/cannelloni_bus.h"
#include "surfgrind/drivers/can/frames.h"
#include "surfgrind/drivers/can/loopback_bus.h"
#include "surfgrind/drivers/can/socketcan_bus.h"
#include "surfgrind/drivers/link_error.h"

namespace surfgrind::drivers::can {
namespace {

using Bytes = std::vector<std::uint8_t>;
using std::chrono::milliseconds;
// Long enough for a datagram on loopback on a loaded machine; only ever waited for in full when
// a test fails.
constexpr milliseconds kWait{5000};

CanFrame Classic(std::uint32_t id, const Bytes& bytes) { return CanFrame::Data(id, bytes); }

CanFrame Fd(std::uint32_t id, const Bytes& bytes, bool brs) {
  CanFrame f = CanFrame::Data(id, bytes, false, true);
  f.brs = brs;
  return f;
}

CanFrame Rtr(std::uint32_t id, std::uint8_t len) {
  CanFrame f;
  f.id = id;
  f.rtr = true;
  f.len = len;
  return f;
}

CanFrame ErrorFrame(std::uint32_t classes, std::uint8_t ctrl = 0) {
  CanFrame f;
  f.error = true;
  f.id = classes;
  f.len = CAN_ERR_DLC;
  f.data[1] = ctrl;
  return f;
}

CanFrame NoTime(CanFrame f) {
  f.timestamp = {};
  return f;
}

// ---------------------------------------------------------------------------------------------
// cannelloni wire format.

struct Golden {
  const char* name;
  CanFrame frame;
  std::uint8_t seq;
  Bytes bytes;
};

std::vector<Golden> GoldenPackets() {
  Bytes fd_data;
  for (std::uint8_t i = 1; i <= 12; ++i) fd_data.push_back(i);
  return {
      // The example of cell-protocols.md §4.4.
      {"classic",
       Classic(0x123, {0x11, 0x22, 0x33}),
       7,
       {0x02, 0x00, 0x07, 0x00, 0x01, 0x00, 0x00, 0x01, 0x23, 0x03, 0x11, 0x22, 0x33}},
      // FD, 12 bytes, BRS: len 0x80 | 12 = 0x8C, then the flags byte 0x01.
      {"fd", Fd(0x456, fd_data, true), 8, {0x02, 0x00, 0x08, 0x00, 0x01, 0x00, 0x00, 0x04,
                                           0x56, 0x8C, 0x01, 0x01, 0x02, 0x03, 0x04, 0x05,
                                           0x06, 0x07, 0x08, 0x09, 0x0A, 0x0B, 0x0C}},
      // RTR: CAN_RTR_FLAG 0x40000000 in the id, len 4, no data bytes.
      {"rtr", Rtr(0x7FF, 4), 9, {0x02, 0x00, 0x09, 0x00, 0x01, 0x40, 0x00, 0x07, 0xFF, 0x04}},
      // Extended: CAN_EFF_FLAG 0x80000000 | 0x1ABCDEF0 = 0x9ABCDEF0.
      {"extended",
       CanFrame::Data(0x1ABCDEF0, Bytes{0xAA}, true),
       10,
       {0x02, 0x00, 0x0A, 0x00, 0x01, 0x9A, 0xBC, 0xDE, 0xF0, 0x01, 0xAA}},
      // An error frame (bus-off): CAN_ERR_FLAG 0x20000000 | CAN_ERR_BUSOFF 0x40, 8 zero bytes.
      {"error",
       ErrorFrame(CAN_ERR_BUSOFF),
       255,
       {0x02, 0x00, 0xFF, 0x00, 0x01, 0x20, 0x00, 0x00, 0x40, 0x08, 0, 0, 0, 0, 0, 0, 0, 0}},
  };
}

TEST(CannelloniFormat, EncodesTheGoldenPackets) {
  for (const Golden& g : GoldenPackets()) {
    SCOPED_TRACE(g.name);
    const CanFrame frames[] = {g.frame};
    EXPECT_EQ(EncodeCannelloniPacket(g.seq, frames), g.bytes);
  }
}

TEST(CannelloniFormat, DecodesTheGoldenPackets) {
  for (const Golden& g : GoldenPackets()) {
    SCOPED_TRACE(g.name);
    const CannelloniPacket packet = DecodeCannelloniPacket(g.bytes);
    EXPECT_EQ(packet.seq_no, g.seq);
    ASSERT_EQ(packet.frames.size(), 1U);
    EXPECT_EQ(packet.frames[0], g.frame);
  }
}

TEST(CannelloniFormat, PacksSeveralFramesAfterOneHeader) {
  const CanFrame frames[] = {Classic(0x001, {}), Classic(0x7FF, {0xDE, 0xAD})};
  const Bytes expected = {0x02, 0x00, 0x00, 0x00, 0x02,               // header, count 2
                          0x00, 0x00, 0x00, 0x01, 0x00,               // 0x001, len 0
                          0x00, 0x00, 0x07, 0xFF, 0x02, 0xDE, 0xAD};  // 0x7FF, len 2
  EXPECT_EQ(EncodeCannelloniPacket(0, frames), expected);
  EXPECT_EQ(DecodeCannelloniPacket(expected).frames.size(), 2U);
  // count == 0 is a valid, empty packet (cannelloni ignores it).
  EXPECT_TRUE(DecodeCannelloniPacket(Bytes{0x02, 0x00, 0x05, 0x00, 0x00}).frames.empty());
}

TEST(CannelloniFormat, RejectsMalformedDatagramsSayingWhy) {
  const std::vector<std::pair<Bytes, std::string>> cases = {
      {{0x02, 0x00, 0x07, 0x00}, "header cut short"},
      {{0x03, 0x00, 0x07, 0x00, 0x00}, "version 3"},
      {{0x02, 0x01, 0x07, 0x00, 0x00}, "op_code 1"},
      {{0x02, 0x00, 0x07, 0x00, 0x02, 0x00, 0x00, 0x01, 0x23, 0x01, 0x11}, "frame 2 of 2"},
      {{0x02, 0x00, 0x07, 0x00, 0x01, 0x00, 0x00, 0x01, 0x23, 0x03, 0x11, 0x22}, "cut short"},
      {{0x02, 0x00, 0x07, 0x00, 0x01, 0x00, 0x00, 0x01, 0x23, 0x09, 1, 2, 3, 4, 5, 6, 7, 8, 9},
       "over 8"},
      {{0x02, 0x00, 0x07, 0x00, 0x01, 0x00, 0x00, 0x01, 0x23, 0x8D, 0x00}, "not a CAN FD length"},
      {{0x02, 0x00, 0x07, 0x00, 0x01, 0x40, 0x00, 0x01, 0x23, 0x80, 0x00}, "RTR"},
      {{0x02, 0x00, 0x07, 0x00, 0x01, 0x00, 0x00, 0x08, 0x00, 0x00}, "11 bits"},
      {{0x02, 0x00, 0x07, 0x00, 0x01, 0x00, 0x00, 0x01, 0x23, 0x00, 0xEE}, "1 bytes left"},
  };
  for (const auto& [bytes, why] : cases) {
    SCOPED_TRACE(why);
    try {
      DecodeCannelloniPacket(bytes);
      ADD_FAILURE() << "decoded";
    } catch (const BusError& e) {
      EXPECT_EQ(e.code(), BusErrorCode::kMalformed);
      EXPECT_NE(std::string(e.what()).find(why), std::string::npos) << e.what();
    }
  }
}

// ---------------------------------------------------------------------------------------------
// cannelloni over UDP.

// A plain UDP socket on 127.0.0.1: the far end as a gateway or a stranger would be.
class UdpPeer {
 public:
  UdpPeer() {
    fd_ = socket(AF_INET, SOCK_DGRAM, 0);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    EXPECT_EQ(bind(fd_, reinterpret_cast<sockaddr*>(&a), sizeof a), 0);
    socklen_t len = sizeof a;
    getsockname(fd_, reinterpret_cast<sockaddr*>(&a), &len);
    port_ = ntohs(a.sin_port);
    timeval tv{5, 0};  // a failing test must not hang
    setsockopt(fd_, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
  }
  ~UdpPeer() { close(fd_); }
  std::uint16_t port() const { return port_; }
  void SendTo(std::uint16_t port, const Bytes& bytes) {
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    a.sin_port = htons(port);
    ASSERT_EQ(sendto(fd_, bytes.data(), bytes.size(), 0, reinterpret_cast<sockaddr*>(&a), sizeof a),
              static_cast<ssize_t>(bytes.size()));
  }
  Bytes ReceiveDatagram() {
    Bytes buf(65536);
    const ssize_t n = recv(fd_, buf.data(), buf.size(), 0);
    buf.resize(n < 0 ? 0 : static_cast<std::size_t>(n));
    return buf;
  }

 private:
  int fd_ = -1;
  std::uint16_t port_ = 0;
};

CanBusConfig CannelloniConfig(std::uint16_t local_port, std::uint16_t remote_port) {
  CanBusConfig config;
  config.kind = "cannelloni";
  config.local_address = "127.0.0.1";
  config.local_port = local_port;
  config.remote_address = "127.0.0.1";
  config.remote_port = remote_port;
  return config;
}

// A port that was free a moment ago, for the second of two endpoints that must name each other.
std::uint16_t FreePort() {
  UdpPeer probe;
  return probe.port();
}

TEST(CannelloniBus, TwoEndpointsExchangeFramesOverUdp) {
  const std::uint16_t port_b = FreePort();
  CanBusConfig config_a = CannelloniConfig(0, port_b);
  config_a.flush_timeout = std::chrono::microseconds(0);  // a datagram per frame
  auto a = std::make_unique<CannelloniBus>(config_a);
  CanBusConfig config_b = CannelloniConfig(port_b, a->local_port());
  auto b = MakeCanBus(config_b);  // through the factory, with the default 1 ms batching
  EXPECT_EQ(b->kind(), "cannelloni");

  std::vector<CanFrame> frames;
  for (const Golden& g : GoldenPackets()) {
    if (!g.frame.error) frames.push_back(g.frame);
  }
  for (const CanFrame& f : frames) a->Send(f);
  for (const CanFrame& f : frames) {
    const auto got = b->Receive(kWait);
    ASSERT_TRUE(got);
    EXPECT_NE(got->timestamp.count(), 0);
    EXPECT_EQ(NoTime(*got), f);
  }
  // And back, batched by b's flusher.
  for (const CanFrame& f : frames) b->Send(f);
  for (const CanFrame& f : frames) {
    const auto got = a->Receive(kWait);
    ASSERT_TRUE(got);
    EXPECT_EQ(NoTime(*got), f);
  }
  EXPECT_FALSE(a->Receive(milliseconds(0)));
  EXPECT_EQ(a->counters().rx_frames, frames.size());
  EXPECT_EQ(b->counters().tx_frames, frames.size());
  EXPECT_EQ(a->state(), BusState::kErrorActive);
  a->Close();
  EXPECT_EQ(a->state(), BusState::kStopped);
  EXPECT_THROW(a->Send(frames[0]), BusError);
}

TEST(CannelloniBus, BatchesUpTo1472BytesAndCountsSequenceNumbers) {
  UdpPeer gateway;
  CanBusConfig config = CannelloniConfig(0, gateway.port());
  config.flush_timeout = std::chrono::hours(1);  // only size and Flush() send
  CannelloniBus bus(config);
  // Each classic 8-byte frame takes 13 bytes: (1472 - 5) / 13 = 112 fit in a datagram.
  for (int i = 0; i < 200; ++i) {
    bus.Send(Classic(static_cast<std::uint32_t>(i), {1, 2, 3, 4, 5, 6, 7, 8}));
  }
  const Bytes first = gateway.ReceiveDatagram();
  EXPECT_EQ(first.size(), 5U + 112U * 13U);
  bus.Flush();
  const Bytes second = gateway.ReceiveDatagram();
  EXPECT_EQ(second.size(), 5U + 88U * 13U);
  ASSERT_GE(second.size(), 5U);
  EXPECT_EQ(first[2], 0);   // seq_no
  EXPECT_EQ(second[2], 1);  // seq_no
  const CannelloniPacket packet = DecodeCannelloniPacket(second);
  ASSERT_EQ(packet.frames.size(), 88U);
  EXPECT_EQ(packet.frames[0].id, 112U);
}

TEST(CannelloniBus, CountsAndDropsMalformedDatagramsAndStrangers) {
  UdpPeer gateway, stranger;
  CannelloniBus bus(CannelloniConfig(0, gateway.port()));
  const Bytes golden = GoldenPackets()[0].bytes;
  stranger.SendTo(bus.local_port(), golden);                   // right format, wrong peer
  gateway.SendTo(bus.local_port(), {0x02, 0x00, 0x07, 0x00});  // truncated header
  gateway.SendTo(bus.local_port(), Bytes(golden.begin(), golden.end() - 1));  // cut-off data
  gateway.SendTo(bus.local_port(), golden);  // sent last, so the others have been read by then
  const auto got = bus.Receive(kWait);
  ASSERT_TRUE(got);
  EXPECT_EQ(NoTime(*got), GoldenPackets()[0].frame);
  const CanBusCounters c = bus.counters();
  EXPECT_EQ(c.wrong_peer, 1U);
  EXPECT_EQ(c.malformed, 2U);
  EXPECT_EQ(c.dropped, 3U);
  EXPECT_EQ(c.rx_frames, 1U);
}

// The kernel turns its receive timestamps on for the whole stack from a work item once the
// first socket asks (net_enable_timestamp), and stamps a datagram that came before that when it
// is read. A daemon's socket lives long; a test's new one waits a moment first.
void LetTheKernelStartTimestamping() { std::this_thread::sleep_for(milliseconds(100)); }

// A reader that wakes late must not make the frames look late: live mode takes each update's
// dwell from these stamps. The datagram is read 50 ms after it was sent; its stamp must be the
// kernel's receive time, near the send, and not the time of the read.
TEST(CannelloniBus, StampsFramesWithTheKernelsReceiveTimeNotTheReadTime) {
  using std::chrono::system_clock;
  UdpPeer gateway;
  CannelloniBus bus(CannelloniConfig(0, gateway.port()));
  LetTheKernelStartTimestamping();
  const std::vector<CanFrame> frames = {Classic(0x120, {1, 2, 3}), Classic(0x121, {4}),
                                        Classic(0x122, {})};
  const auto sent = system_clock::now().time_since_epoch();
  gateway.SendTo(bus.local_port(), EncodeCannelloniPacket(0, frames));
  std::this_thread::sleep_for(milliseconds(50));
  std::vector<CanFrame> got;
  for (std::size_t i = 0; i < frames.size(); ++i) {
    const auto f = bus.Receive(kWait);
    ASSERT_TRUE(f);
    got.push_back(*f);
  }
  const auto read = system_clock::now().time_since_epoch();
  const auto ms = [](auto d) { return std::chrono::duration<double, std::milli>(d).count(); };
  EXPECT_GE(read - got[0].timestamp, milliseconds(40))
      << "stamped " << ms(read - got[0].timestamp) << " ms before the read, "
      << ms(got[0].timestamp - sent) << " ms after the send";
  EXPECT_GE(got[0].timestamp, sent);
  EXPECT_LT(got[0].timestamp - sent, milliseconds(10)) << ms(got[0].timestamp - sent) << " ms";
  for (const CanFrame& f : got) EXPECT_EQ(f.timestamp, got[0].timestamp) << "one datagram";
  EXPECT_EQ(bus.counters().no_kernel_timestamp, 0U);
  EXPECT_EQ(bus.counters().rx_frames, frames.size());
}

// The same through the link, on the steady clock: the force sample's `received` is when the
// datagram came, not when Poll read it.
TEST(CannelloniBus, ALateReadDoesNotDelayTheLinksSampleTime) {
  UdpPeer gateway;
  CanLinkConfig config;
  config.bus = CannelloniConfig(0, gateway.port());
  CanLink link(MakeCanBus(config.bus), config);
  link.Start();
  LetTheKernelStartTimestamping();
  const auto port = dynamic_cast<CannelloniBus&>(link.bus()).local_port();
  ForceMessage force;
  force.fz_n = 12.5;
  const CanFrame frames[] = {EncodeForce(config.layout, force)};
  const auto sent = SampleClock::now();
  gateway.SendTo(port, EncodeCannelloniPacket(0, frames));
  std::this_thread::sleep_for(milliseconds(50));
  ASSERT_EQ(link.Poll(kWait), 1U);
  const auto read = SampleClock::now();
  const auto sample = link.LatestForce();
  ASSERT_TRUE(sample);
  const auto ms = [](auto d) { return std::chrono::duration<double, std::milli>(d).count(); };
  EXPECT_GE(read - sample->received, milliseconds(40))
      << "received " << ms(read - sample->received) << " ms before the read";
  EXPECT_LT(sample->received - sent, milliseconds(10)) << ms(sample->received - sent) << " ms";
  // The steady clock's offset from the system clock is read at Poll: a little slack for that.
  EXPECT_GE(sample->received, sent - milliseconds(5));
}

TEST(CannelloniBus, ABusOffFromTheGatewayStopsSendsUntilTheRestart) {
  UdpPeer gateway;
  CanBusConfig config = CannelloniConfig(0, gateway.port());
  config.flush_timeout = std::chrono::microseconds(0);
  CannelloniBus bus(config);
  const CanFrame off[] = {ErrorFrame(CAN_ERR_BUSOFF)};
  gateway.SendTo(bus.local_port(), EncodeCannelloniPacket(0, off));
  ASSERT_TRUE(bus.Receive(kWait));
  EXPECT_EQ(bus.state(), BusState::kBusOff);
  try {
    bus.Send(Classic(0x10, {}));
    FAIL() << "sent while bus-off";
  } catch (const BusError& e) {
    EXPECT_EQ(e.code(), BusErrorCode::kRefused);
  }
  const CanFrame restarted[] = {ErrorFrame(CAN_ERR_RESTARTED)};
  gateway.SendTo(bus.local_port(), EncodeCannelloniPacket(1, restarted));
  ASSERT_TRUE(bus.Receive(kWait));
  EXPECT_EQ(bus.state(), BusState::kErrorActive);
  bus.Send(Classic(0x10, {0x01}));
  EXPECT_EQ(gateway.ReceiveDatagram(), (Bytes{2, 0, 0, 0, 1, 0, 0, 0, 0x10, 1, 0x01}));
  EXPECT_EQ(bus.counters().bus_off, 1U);
  EXPECT_EQ(bus.counters().restarts, 1U);
}

TEST(CannelloniBus, RejectsABadConfig) {
  CanBusConfig config = CannelloniConfig(0, 0);
  EXPECT_THROW(MakeCanBus(config), BusError);  // no remote port
  config = CannelloniConfig(0, 20000);
  config.remote_address = "gateway.local";  // not numeric
  try {
    MakeCanBus(config);
    FAIL() << "no error";
  } catch (const BusError& e) {
    EXPECT_EQ(e.code(), BusErrorCode::kInvalidConfig);
    EXPECT_NE(std::string(e.what()).find("remote_address"), std::string::npos) << e.what();
  }
}

// ---------------------------------------------------------------------------------------------
// Loopback.

TEST(LoopbackBus, DeliversToTheOthersNotToItself) {
  LoopbackBus a("test-deliver"), b("test-deliver"), c("test-deliver");
  LoopbackBus elsewhere("test-deliver-other");
  const CanFrame frame = Classic(0x321, {0xCA, 0xFE});
  a.Send(frame);
  for (LoopbackBus* bus : {&b, &c}) {
    const auto got = bus->Receive(milliseconds(0));
    ASSERT_TRUE(got);
    EXPECT_EQ(NoTime(*got), frame);
  }
  EXPECT_FALSE(a.Receive(milliseconds(0)));
  EXPECT_FALSE(elsewhere.Receive(milliseconds(0)));
  EXPECT_EQ(a.counters().tx_frames, 1U);
  EXPECT_EQ(b.counters().rx_frames, 1U);
}

TEST(LoopbackBus, AppliesFilters) {
  LoopbackBus a("test-filter"), b("test-filter");
  b.SetFilters({CanFilter::Exact(0x100), CanFilter::Exact(0x1000, true)});
  a.Send(Classic(0x100, {1}));
  a.Send(Classic(0x101, {2}));
  a.Send(CanFrame::Data(0x100, Bytes{3}, true));  // extended 0x100: not the standard one
  a.Send(CanFrame::Data(0x1000, Bytes{4}, true));
  a.Send(Rtr(0x100, 1));  // the RTR flag is in the mask
  std::vector<std::uint8_t> got;
  while (auto f = b.Receive(milliseconds(0))) got.push_back(f->data[0]);
  EXPECT_EQ(got, (Bytes{1, 4}));
  // An inverted filter passes everything else.
  CanFilter not_0x100 = CanFilter::Exact(0x100);
  not_0x100.invert = true;
  b.SetFilters({not_0x100});
  a.Send(Classic(0x100, {5}));
  a.Send(Classic(0x101, {6}));
  EXPECT_EQ(b.Receive(milliseconds(0))->data[0], 6);
}

TEST(LoopbackBus, BusOffIsVisibleAndStopsSendsUntilARestart) {
  LoopbackBus a("test-busoff"), b("test-busoff");
  b.InjectBusOff();
  EXPECT_EQ(b.state(), BusState::kBusOff);
  try {
    b.Send(Classic(0x10, {}));
    FAIL() << "sent while bus-off";
  } catch (const BusError& e) {
    EXPECT_EQ(e.code(), BusErrorCode::kRefused);
    EXPECT_NE(std::string(e.what()).find("bus-off"), std::string::npos) << e.what();
  }
  a.Send(Classic(0x20, {}));  // does not reach a node that is off the bus
  const auto error = b.Receive(milliseconds(0));
  ASSERT_TRUE(error);
  EXPECT_TRUE(error->error);
  EXPECT_EQ(error->id & CAN_ERR_BUSOFF, static_cast<unsigned>(CAN_ERR_BUSOFF));
  EXPECT_FALSE(b.Receive(milliseconds(0)));
  b.InjectRestart();
  EXPECT_EQ(b.state(), BusState::kErrorActive);
  EXPECT_TRUE(b.Receive(milliseconds(0))->error);  // the restarted frame
  b.Send(Classic(0x10, {}));
  EXPECT_TRUE(a.Receive(milliseconds(0)));
  const CanBusCounters c = b.counters();
  EXPECT_EQ(c.bus_off, 1U);
  EXPECT_EQ(c.restarts, 1U);
  EXPECT_EQ(c.error_frames, 2U);
  b.Close();
  EXPECT_EQ(b.state(), BusState::kStopped);
}

TEST(LoopbackBus, CountsOverflowWhenTheQueueIsFull) {
  LoopbackBus a("test-overflow"), b("test-overflow", 2);
  for (int i = 0; i < 5; ++i) a.Send(Classic(0x1, {}));
  EXPECT_EQ(b.counters().overflow, 3U);
  EXPECT_EQ(b.counters().dropped, 3U);
}

TEST(CanFrame, SendRefusesFramesThatBreakTheRules) {
  LoopbackBus a("test-invalid");
  const std::vector<CanFrame> bad = {
      Classic(0x800, {}),                         // past 11 bits
      CanFrame::Data(0x20000000, Bytes{}, true),  // past 29 bits
      Fd(0x1, Bytes(9, 0), false),                // 9 is not an FD length
      [] {
        CanFrame f = Rtr(0x1, 1);
        f.fd = true;
        return f;
      }(),
      [] {
        CanFrame f = Classic(0x1, {});
        f.brs = true;
        return f;
      }(),
      [] {
        CanFrame f = Classic(0x1, {1});
        f.data[3] = 1;
        return f;
      }(),  // data past len
  };
  for (const CanFrame& f : bad) {
    SCOPED_TRACE(FormatFrame(f));
    EXPECT_THROW(a.Send(f), BusError);
  }
  EXPECT_EQ(FdPaddedLength(9), 12U);
  EXPECT_EQ(FdPaddedLength(33), 48U);
}

TEST(BusState, FollowsTheControllerErrorFrames) {
  EXPECT_EQ(NextBusState(BusState::kErrorActive, ErrorFrame(CAN_ERR_CRTL, CAN_ERR_CRTL_RX_WARNING)),
            BusState::kErrorWarning);
  EXPECT_EQ(
      NextBusState(BusState::kErrorWarning, ErrorFrame(CAN_ERR_CRTL, CAN_ERR_CRTL_TX_PASSIVE)),
      BusState::kErrorPassive);
  EXPECT_EQ(NextBusState(BusState::kErrorPassive, ErrorFrame(CAN_ERR_CRTL, CAN_ERR_CRTL_ACTIVE)),
            BusState::kErrorActive);
  EXPECT_EQ(NextBusState(BusState::kErrorPassive, ErrorFrame(CAN_ERR_BUSOFF)), BusState::kBusOff);
  // Only a restart leaves bus-off; a controller report does not.
  EXPECT_EQ(NextBusState(BusState::kBusOff, ErrorFrame(CAN_ERR_CRTL, CAN_ERR_CRTL_ACTIVE)),
            BusState::kBusOff);
  EXPECT_EQ(NextBusState(BusState::kBusOff, ErrorFrame(CAN_ERR_RESTARTED)), BusState::kErrorActive);
  EXPECT_EQ(NextBusState(BusState::kErrorActive, ErrorFrame(CAN_ERR_PROT | CAN_ERR_ACK)),
            BusState::kErrorActive);
  EXPECT_EQ(NextBusState(BusState::kStopped, ErrorFrame(CAN_ERR_RESTARTED)), BusState::kStopped);
  EXPECT_EQ(NextBusState(BusState::kErrorActive, Classic(CAN_ERR_BUSOFF, {})),
            BusState::kErrorActive);
  EXPECT_STREQ(BusStateName(BusState::kBusOff), "bus-off");
}

TEST(MakeCanBus, RejectsUnknownKindsMissingAndStrayFields) {
  CanBusConfig config;
  config.kind = "vcan";
  try {
    MakeCanBus(config);
    FAIL() << "no error";
  } catch (const BusError& e) {
    EXPECT_EQ(e.code(), BusErrorCode::kInvalidConfig);
    EXPECT_NE(std::string(e.what()).find("known: cannelloni, loopback, replay, socketcan"),
              std::string::npos)
        << e.what();
  }
  config.kind = "loopback";
  EXPECT_THROW(MakeCanBus(config), BusError);  // no channel
  config.channel = "cell";
  config.log_file = "x.log";  // a replay field on a loopback bus
  EXPECT_THROW(MakeCanBus(config), BusError);
  config.log_file.clear();
  EXPECT_EQ(MakeCanBus(config)->kind(), "loopback");
  config.kind = "socketcan";
  config.channel = "";
  EXPECT_THROW(MakeCanBus(config), BusError);
  config.kind = "replay";
  config.channel = "";
  config.log_file = "/nonexistent/x.log";
  try {
    MakeCanBus(config);
    FAIL() << "no error";
  } catch (const BusError& e) {
    EXPECT_EQ(e.code(), BusErrorCode::kIo);
    EXPECT_NE(std::string(e.what()).find("/nonexistent/x.log"), std::string::npos) << e.what();
  }
}

// ---------------------------------------------------------------------------------------------
// SocketCAN.

TEST(SocketCanFrames, ConvertToAndFromTheKernelLayout) {
  canfd_frame k;
  EXPECT_EQ(ToKernelFrame(Classic(0x123, {0x11, 0x22}), &k), CAN_MTU);
  EXPECT_EQ(k.can_id, 0x123U);
  EXPECT_EQ(k.len, 2);
  EXPECT_EQ(k.data[1], 0x22);
  EXPECT_EQ(NoTime(FromKernelFrame(k, CAN_MTU)), Classic(0x123, {0x11, 0x22}));

  EXPECT_EQ(ToKernelFrame(Fd(0x1, Bytes(12, 0xAB), true), &k), CANFD_MTU);
  EXPECT_EQ(k.flags, CANFD_BRS);
  EXPECT_EQ(FromKernelFrame(k, CANFD_MTU), Fd(0x1, Bytes(12, 0xAB), true));

  ToKernelFrame(CanFrame::Data(0x1ABCDEF0, Bytes{1}, true), &k);
  EXPECT_EQ(k.can_id, 0x1ABCDEF0U | CAN_EFF_FLAG);
  ToKernelFrame(Rtr(0x7FF, 3), &k);
  EXPECT_EQ(k.can_id, 0x7FFU | CAN_RTR_FLAG);
  EXPECT_EQ(FromKernelFrame(k, CAN_MTU), Rtr(0x7FF, 3));

  can_frame err{};
  err.can_id = CAN_ERR_FLAG | CAN_ERR_CRTL;
  err.len = CAN_ERR_DLC;
  err.data[1] = CAN_ERR_CRTL_TX_PASSIVE;
  std::memcpy(&k, &err, sizeof err);
  const CanFrame e = FromKernelFrame(k, CAN_MTU);
  EXPECT_TRUE(e.error);
  EXPECT_EQ(e.id, static_cast<unsigned>(CAN_ERR_CRTL));
  EXPECT_EQ(NextBusState(BusState::kErrorActive, e), BusState::kErrorPassive);
  EXPECT_THROW(FromKernelFrame(k, 20), BusError);
}

// Skips unless this kernel has AF_CAN and a vcan0 that is up.
#define SKIP_WITHOUT_VCAN0()                                                            \
  do {                                                                                  \
    std::string why;                                                                    \
    if (!SocketCanAvailable(&why)) GTEST_SKIP() << "no AF_CAN in this kernel: " << why; \
    if (if_nametoindex("vcan0") == 0) {                                                 \
      GTEST_SKIP() << "no vcan0 interface: ip link add dev vcan0 type vcan mtu 72; "    \
                      "ip link set vcan0 up";                                           \
    }                                                                                   \
  } while (0)

TEST(SocketCanBus, WithoutAfCanOpeningFailsWithAClearError) {
  std::string why;
  if (SocketCanAvailable(&why)) GTEST_SKIP() << "this kernel has AF_CAN";
  CanBusConfig config;
  config.kind = "socketcan";
  config.channel = "vcan0";
  try {
    MakeCanBus(config);
    FAIL() << "opened";
  } catch (const BusError& e) {
    EXPECT_EQ(e.code(), BusErrorCode::kIo);
    EXPECT_NE(std::string(e.what()).find("socketcan vcan0: socket(PF_CAN"), std::string::npos)
        << e.what();
  }
}

TEST(SocketCanBus, TwoSocketsOnVcan0ExchangeFramesWithKernelTimestamps) {
  SKIP_WITHOUT_VCAN0();
  CanBusConfig config;
  config.kind = "socketcan";
  config.channel = "vcan0";
  auto a = MakeCanBus(config);
  auto b = MakeCanBus(config);
  b->SetFilters({CanFilter::Exact(0x123), CanFilter::Exact(0x1ABCDEF0, true)});
  a->Send(Classic(0x124, {0x00}));  // filtered out by the kernel
  a->Send(Classic(0x123, {0x11, 0x22, 0x33}));
  a->Send(CanFrame::Data(0x1ABCDEF0, Bytes{0xAA}, true));
  auto got = b->Receive(kWait);
  ASSERT_TRUE(got);
  EXPECT_GT(got->timestamp.count(), 0);
  EXPECT_EQ(NoTime(*got), Classic(0x123, {0x11, 0x22, 0x33}));
  got = b->Receive(kWait);
  ASSERT_TRUE(got);
  EXPECT_TRUE(got->extended);
  EXPECT_FALSE(a->Receive(milliseconds(0)));  // not its own
  EXPECT_EQ(b->state(), BusState::kErrorActive);
  EXPECT_EQ(b->counters().no_kernel_timestamp, 0u);  // each frame had the kernel's stamp
}

TEST(SocketCanBus, CarriesFdFramesOnAnFdVcan0) {
  SKIP_WITHOUT_VCAN0();
  CanBusConfig config;
  config.kind = "socketcan";
  config.channel = "vcan0";
  config.fd = true;
  std::unique_ptr<CanBus> a, b;
  try {
    a = MakeCanBus(config);
    b = MakeCanBus(config);
  } catch (const BusError& e) {
    if (e.code() == BusErrorCode::kInvalidConfig) GTEST_SKIP() << e.what();
    throw;
  }
  const CanFrame frame = Fd(0x55, Bytes(64, 0x5A), true);
  a->Send(frame);
  const auto got = b->Receive(kWait);
  ASSERT_TRUE(got);
  EXPECT_EQ(NoTime(*got), frame);
}

// ---------------------------------------------------------------------------------------------
// The link.

class CanLinkTest : public ::testing::Test {
 protected:
  CanLinkTest() {
    auto bus = std::make_unique<LoopbackBus>(
        "test-link-" +
        std::string(::testing::UnitTest::GetInstance()->current_test_info()->name()));
    link_bus_ = bus.get();
    cell_ = std::make_unique<LoopbackBus>(link_bus_->name().substr(9));
    link_ =
        std::make_unique<CanLink>(std::move(bus), CanLinkConfig{}, [this] { return now_.load(); });
  }
  void Heartbeat(CellStatus status = CellStatus::kOk) {
    cell_->Send(EncodeHeartbeat(layout_, {heartbeat_counter_++, status}));
  }
  void Advance(milliseconds d) { now_ = now_.load() + d; }

  const FrameLayout layout_;
  std::atomic<SampleClock::time_point> now_{SampleClock::time_point(std::chrono::hours(1))};
  LoopbackBus* link_bus_ = nullptr;
  std::unique_ptr<LoopbackBus> cell_;
  std::unique_ptr<CanLink> link_;
  std::uint8_t heartbeat_counter_ = 0;
};

TEST_F(CanLinkTest, GoesThroughTheLifecycle) {
  EXPECT_EQ(link_->status().state, LinkState::kUnconfigured);
  EXPECT_THROW(link_->Arm(), LinkError);
  Heartbeat();
  EXPECT_EQ(link_->Poll(milliseconds(0)), 0U);  // not started: reads nothing
  link_->Start();
  EXPECT_EQ(link_->status().state, LinkState::kMonitoring);
  link_->Arm();
  // Armed, but no heartbeat read yet.
  EXPECT_EQ(link_->status().state, LinkState::kMonitoring);
  EXPECT_NE(link_->status().detail.find("no heartbeat"), std::string::npos);
  EXPECT_EQ(link_->Poll(milliseconds(0)), 1U);
  EXPECT_EQ(link_->status().state, LinkState::kArmed) << link_->status().detail;

  Advance(milliseconds(301));  // past the 300 ms heartbeat timeout
  CanLinkStatus s = link_->status();
  EXPECT_EQ(s.state, LinkState::kFault);
  EXPECT_NE(s.detail.find("stale"), std::string::npos) << s.detail;
  Heartbeat();
  link_->Poll(milliseconds(0));
  EXPECT_EQ(link_->status().state, LinkState::kArmed);

  Heartbeat(CellStatus::kNotReady);
  link_->Poll(milliseconds(0));
  EXPECT_EQ(link_->status().state, LinkState::kMonitoring);
  Heartbeat(CellStatus::kFault);
  link_->Poll(milliseconds(0));
  EXPECT_EQ(link_->status().state, LinkState::kFault);
  Heartbeat();
  link_->Poll(milliseconds(0));
  EXPECT_EQ(link_->status().state, LinkState::kArmed);

  link_bus_->InjectBusOff();
  s = link_->status();
  EXPECT_EQ(s.state, LinkState::kFault);
  EXPECT_EQ(s.bus_state, BusState::kBusOff);
  EXPECT_NE(s.detail.find("bus-off"), std::string::npos) << s.detail;
  link_bus_->InjectRestart();
  link_->Poll(milliseconds(0));
  EXPECT_EQ(link_->status().state, LinkState::kArmed);
  EXPECT_EQ(link_->status().bus.bus_off, 1U);

  link_->Disarm();
  EXPECT_EQ(link_->status().state, LinkState::kMonitoring);
  link_->Stop();
  EXPECT_EQ(link_->status().state, LinkState::kUnconfigured);
}

TEST_F(CanLinkTest, IsThePoseAndForceSource) {
  link_->Start();
  EXPECT_EQ(link_->name(), "loopback");
  EXPECT_EQ(link_->pose_state(), LinkState::kFault);  // nothing yet
  PoseMessage pose;
  pose.counter = 9;
  pose.p_mm = {1, 2, 3};
  for (const CanFrame& f : EncodePoseClassic(layout_, pose)) cell_->Send(f);
  ForceMessage force;
  force.fz_n = 25;
  cell_->Send(EncodeForce(layout_, force));
  cell_->Send(Classic(0x7FF, {}));  // someone else's frame
  link_->Poll(milliseconds(0));
  ASSERT_TRUE(link_->LatestPose());
  EXPECT_EQ(link_->LatestPose()->sequence, 9U);
  EXPECT_NEAR(link_->LatestPose()->p_mm.y(), 2.0, 1e-9);
  EXPECT_NEAR(link_->LatestForce()->normal_n, 25.0, 1e-9);
  EXPECT_EQ(link_->pose_state(), LinkState::kMonitoring);
  EXPECT_EQ(link_->force_state(), LinkState::kMonitoring);
  Advance(milliseconds(21));  // past the 20 ms sample timeouts
  EXPECT_EQ(link_->pose_state(), LinkState::kFault);
  EXPECT_EQ(link_->force_state(), LinkState::kFault);
  EXPECT_EQ(link_->status().frames.poses, 1U);
}

}  // namespace
}  // namespace surfgrind::drivers::can
