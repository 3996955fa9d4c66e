// A CAN bus endpoint: send frames, receive them without blocking past a timeout, filter them, and
// watch the bus state and counters. The implementation is chosen by config name (`socketcan`,
// `cannelloni`, `loopback`, `replay`), never by #ifdef; docs/PROTOCOLS.md "# CAN" describes them.
#pragma once

#include <chrono>
#include <cstdint>
#include <filesystem>
#include <memory>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include "surfgrind/drivers/can/bus_error.h"
#include "surfgrind/drivers/can/can_frame.h"

namespace surfgrind::drivers::can {

// The ISO 11898 fault confinement states of this node's controller, plus `stopped` (closed, or
// the interface is down). Sends are refused in bus-off and stopped.
enum class BusState {
  kErrorActive,   // normal
  kErrorWarning,  // an error counter passed 96: still sending, but something is wrong
  kErrorPassive,  // an error counter passed 127: sends only passive error flags
  kBusOff,        // the transmit error counter passed 255: off the bus until restarted
  kStopped,       // closed or the interface is down
};

// "error-active", "error-warning", "error-passive", "bus-off", "stopped": for health and metrics.
const char* BusStateName(BusState state);

// The state after `error_frame` (a frame with `error` set; any other frame leaves it unchanged),
// following the controller classes of <linux/can/error.h>: BUSOFF -> bus-off; RESTARTED -> error
// active; CRTL with ACTIVE -> error-active, with RX/TX_PASSIVE -> error-passive, with RX/TX_WARNING
// -> error-warning. A stopped bus stays stopped, and only a restart leaves bus-off.
BusState NextBusState(BusState current, const CanFrame& error_frame);

// Since the endpoint was opened. `dropped` is every frame or datagram lost or rejected on receipt,
// the sum of the reasons after it; frames that a filter does not pass are not counted anywhere.
struct CanBusCounters {
  std::uint64_t rx_frames = 0;     // delivered by Receive (error frames included)
  std::uint64_t tx_frames = 0;     // accepted by Send
  std::uint64_t error_frames = 0;  // error frames received
  std::uint64_t bus_off = 0;       // times the state went to bus-off
  std::uint64_t restarts = 0;      // times it came back from bus-off
  std::uint64_t dropped = 0;       // the sum of the next four
  std::uint64_t malformed = 0;     // datagrams or log lines that could not be decoded
  std::uint64_t wrong_peer = 0;    // datagrams from a sender other than the configured remote
  std::uint64_t overflow = 0;      // frames lost to a full receive queue (or kernel drops)
  std::uint64_t tx_dropped = 0;    // sends that failed after being accepted (a datagram lost)
  // cannelloni: datagrams, socketcan: frames the kernel gave no receive timestamp for, so their
  // frames were stamped when read (later than they arrived if the reader woke late). Not a loss:
  // not in `dropped`.
  std::uint64_t no_kernel_timestamp = 0;
};

// The bookkeeping every bus does for a received frame that is an error frame (any other frame
// changes nothing): error_frames, the state by NextBusState, bus_off and restarts on the way in
// and out of bus-off.
void TrackErrorFrame(const CanFrame& frame, BusState& state, CanBusCounters& counters);

class CanBus {
 public:
  virtual ~CanBus() = default;
  CanBus(const CanBus&) = delete;
  CanBus& operator=(const CanBus&) = delete;

  // The config name of the implementation: "socketcan", "cannelloni", "loopback", "replay".
  virtual std::string kind() const = 0;
  // Names the endpoint in messages: "socketcan can0", "cannelloni 127.0.0.1:20000", ...
  virtual std::string name() const = 0;

  // Sends `frame` (ValidateFrame first: BusError(kInvalidFrame)). Throws kRefused when the state is
  // bus-off or stopped or the bus cannot send (replay), kWouldBlock when the transmit queue stayed
  // full, kIo when the system refused. The frame's timestamp is ignored.
  virtual void Send(const CanFrame& frame) = 0;

  // The next frame that passes the filters, waiting up to `timeout` (zero: only what is already
  // there). nullopt on timeout or once closed. Error frames are delivered too, after updating the
  // state. Malformed input is counted and skipped, never thrown.
  virtual std::optional<CanFrame> Receive(std::chrono::milliseconds timeout) = 0;

  // Replaces the receive filters; an empty list receives everything (the default).
  virtual void SetFilters(std::vector<CanFilter> filters) = 0;

  virtual BusState state() const = 0;
  virtual CanBusCounters counters() const = 0;

  // Flushes what is pending, releases the socket or queue; the state becomes stopped. Idempotent.
  virtual void Close() = 0;

 protected:
  CanBus() = default;
};

// Everything a bus kind needs from the daemon's config. Fields a kind does not use must keep
// their defaults (an error otherwise, so a typo in the kind does not silently ignore them).
struct CanBusConfig {
  std::string kind;     // "socketcan", "cannelloni", "loopback" or "replay"
  std::string channel;  // socketcan: the interface ("can0", "vcan0"); loopback: the bus name
  // socketcan: ask for CAN FD frames (CAN_RAW_FD_FRAMES); the interface's MTU must be 72.
  bool fd = false;
  // socketcan and cannelloni: how long Send waits for room in a full transmit queue before it
  // throws kWouldBlock. 10 ms is 2.5 pose periods at 250 Hz: long enough to ride out a burst,
  // short enough that the caller learns of a dead bus within a cycle or two.
  std::chrono::milliseconds send_timeout{10};

  // cannelloni: where this end listens (port 0: any free port, see CannelloniBus::local_port())
  // and where the peer listens; datagrams from any other address and port are dropped.
  std::string local_address = "0.0.0.0";
  std::uint16_t local_port = 0;
  std::string remote_address;
  std::uint16_t remote_port = 0;
  // cannelloni: a datagram is sent once the next frame would not fit into 1472 bytes, or this long
  // after its first frame. cannelloni's own default is 100 ms; a 4 ms pose stream wants 1 ms (the
  // gateway's -t should match). Zero sends each frame in its own datagram.
  std::chrono::microseconds flush_timeout{1000};

  // replay: the candump -L log, and how fast to play it: 1 keeps the recorded gaps, 2 halves them,
  // 0 plays every frame as soon as it is asked for.
  std::filesystem::path log_file;
  double speed = 1.0;
  bool loop = false;  // replay: start again from the first frame after the last

  std::vector<CanFilter> filters;  // initial receive filters (empty: all)
};

// The kinds MakeCanBus knows, sorted: {"cannelloni", "loopback", "replay", "socketcan"}.
std::vector<std::string> KnownCanBusKinds();

// The open bus `config.kind` names. Throws BusError(kInvalidConfig) for an unknown kind (the
// message lists the known ones), a missing or bad field or a field the kind does not use, and
// kIo when the socket, interface or file cannot be opened (naming it and why).
std::unique_ptr<CanBus> MakeCanBus(const CanBusConfig& config);

}  // namespace surfgrind::drivers::can
