// CAN over UDP in the cannelloni v2 format (config name `cannelloni`): test rigs in different
// processes or on different hosts share a virtual bus without vcan, and reach a real cannelloni
// gateway (`cannelloni -I can0 -R <us> -r <our port> -l <its port>`) and through it real hardware.
#pragma once

#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <mutex>
#include <optional>
#include <span>
#include <string>
#include <thread>
#include <vector>

#include "surfgrind/drivers/can/can_bus.h"

namespace surfgrind::drivers::can {

// The v2 packet (mguentner/cannelloni doc/udp_format.md), all fields big-endian:
//   u8 version = 2, u8 op_code = 0 (DATA), u8 seq_no, u16 count, then `count` frames of
//   u32 can_id (canid_t with EFF/RTR/ERR), u8 len (| 0x80 for FD), u8 flags (FD only),
//   data[len & 0x7F] (none for RTR).
inline constexpr std::uint8_t kCannelloniVersion = 2;
inline constexpr std::uint8_t kCannelloniOpData = 0;
inline constexpr std::size_t kCannelloniHeaderSize = 5;
// cannelloni's UDP_PAYLOAD_SIZE: a 1500-byte Ethernet MTU less the IPv4 and UDP headers.
inline constexpr std::size_t kCannelloniMaxDatagram = 1472;
inline constexpr std::uint8_t kCannelloniFdFlag = 0x80;

// The bytes one frame takes in a packet.
std::size_t CannelloniFrameSize(const CanFrame& frame);
// One packet with `frames` (ValidateFrame on each: BusError(kInvalidFrame)). Throws
// kInvalidFrame if there are more than 65535 frames; the size is not limited here.
std::vector<std::uint8_t> EncodeCannelloniPacket(std::uint8_t seq_no,
                                                 std::span<const CanFrame> frames);

struct CannelloniPacket {
  std::uint8_t seq_no = 0;
  std::vector<CanFrame> frames;  // timestamps zero
};
// Decodes a whole datagram or throws BusError(kMalformed) saying what is wrong and at which byte
// offset: a short header, a version other than 2, an op_code other than DATA, a frame cut short,
// a length over 8 (classic) or not an FD length, RTR with FD, bytes left after `count` frames.
// Nothing is half-delivered: a datagram is taken whole or not at all.
CannelloniPacket DecodeCannelloniPacket(std::span<const std::uint8_t> datagram);

class CannelloniBus final : public CanBus {
 public:
  // Binds the UDP socket (kIo naming the address when it cannot) and resolves the remote
  // (numeric IPv4 only: kInvalidConfig otherwise). With a flush timeout, a thread sends a batch
  // once it is that old.
  explicit CannelloniBus(const CanBusConfig& config);
  ~CannelloniBus() override;

  std::string kind() const override { return "cannelloni"; }
  std::string name() const override;
  // Adds the frame to the batch; sends the batch first if the frame would not fit into it, and
  // at once when the flush timeout is zero. A datagram the system refuses is counted as
  // tx_dropped (UDP: the far side cannot tell either), after throwing kIo for that frame's call.
  void Send(const CanFrame& frame) override;
  // poll() + recvmsg(), non-blocking. Each frame's timestamp is its datagram's kernel receive
  // time (SO_TIMESTAMPNS), so it does not depend on when this is called; the frames of one
  // datagram share it.
  std::optional<CanFrame> Receive(std::chrono::milliseconds timeout) override;
  void SetFilters(std::vector<CanFilter> filters) override;
  BusState state() const override;
  CanBusCounters counters() const override;
  void Close() override;

  // Sends the batch now (nothing if empty).
  void Flush();
  // The port this end is bound to (the one chosen when the config said 0).
  std::uint16_t local_port() const { return local_port_; }

 private:
  void FlushLocked();  // tx_mu_ held
  void FlusherLoop(std::stop_token stop);
  // Decodes one datagram into the receive queue (mu_ held). Its frames all get `kernel_time`,
  // the kernel's receive time (CLOCK_REALTIME since the epoch), or the time of this call when the
  // kernel gave none (counted as no_kernel_timestamp).
  void TakeDatagram(std::span<const std::uint8_t> bytes,
                    std::optional<std::chrono::nanoseconds> kernel_time);

  const CanBusConfig config_;
  int fd_ = -1;
  std::uint16_t local_port_ = 0;
  std::uint32_t remote_ip_ = 0;    // network byte order
  std::uint16_t remote_port_ = 0;  // network byte order

  std::mutex tx_mu_;  // guards the batch and seq_no_; never held with mu_
  std::condition_variable_any tx_cv_;
  std::vector<CanFrame> batch_;
  std::size_t batch_bytes_ = kCannelloniHeaderSize;
  std::chrono::steady_clock::time_point batch_started_;
  std::uint8_t seq_no_ = 0;
  std::atomic<std::uint64_t> tx_frames_{0};
  std::atomic<std::uint64_t> tx_dropped_{0};

  mutable std::mutex mu_;  // guards the members below
  std::deque<CanFrame> rx_;
  std::vector<CanFilter> filters_;
  BusState state_ = BusState::kErrorActive;
  bool closed_ = false;
  CanBusCounters counters_;

  std::jthread flusher_;  // last: stopped and joined before the members above go
};

}  // namespace surfgrind::drivers::can
