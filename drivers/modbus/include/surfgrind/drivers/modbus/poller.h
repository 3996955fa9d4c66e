// A Modbus client that polls a PLC or robot controller for its register map (register_map.h) at
// a fixed rate, over TCP or RTU, and publishes each cycle's decoded values as one timestamped,
// numbered snapshot. Each block is read in one request, so no value in it is ever torn; the
// blocks of one cycle are read back to back. It is a PoseSource when the map has the pose fields
// and a ForceSource when it has fz.
#pragma once

#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <string_view>
#include <thread>
#include <vector>

#include "surfgrind/drivers/controller_link.h"
#include "surfgrind/drivers/modbus/register_map.h"
#include "surfgrind/drivers/sources.h"

namespace surfgrind::drivers::modbus {

enum class Transport {
  kTcp,  // modbus_new_tcp(host, port)
  kRtu,  // modbus_new_rtu(device, baud, parity, data_bits, stop_bits); not testable without a port
};

struct PollerConfig {
  Transport transport = Transport::kTcp;
  // kTcp: the device's IPv4 address and port.
  std::string host = "127.0.0.1";
  int port = 502;
  // kRtu: the serial line ("/dev/ttyUSB0") and its settings; rs485 switches the line to RS-485
  // mode (modbus_rtu_set_serial_mode), for adapters that need it.
  std::string device;
  int baud = 115200;
  char parity = 'N';  // 'N', 'E' or 'O'
  int data_bits = 8;  // 5..8
  int stop_bits = 1;  // 1 or 2
  bool rs485 = false;
  // The unit (slave) id: 1..247 (TCP gateways also use 0 and 255).
  int unit_id = 1;
  // Poll cycles per second, (0, 250]: 250 Hz is the fastest robot interfaces (ABB EGM's 4 ms).
  double rate_hz = 100.0;
  // How long a request may wait for the whole response, and for each byte once it has started
  // (also the TCP connect timeout). Explicit, since libmodbus's 500 ms default is 125 cycles.
  std::chrono::milliseconds response_timeout{50};
  std::chrono::milliseconds byte_timeout{20};
  // After the link fails: the first retry waits reconnect_min, each failed retry doubles it, up to
  // reconnect_max, so a dead PLC is not hammered and a rebooted one is found again soon.
  std::chrono::milliseconds reconnect_min{50};
  std::chrono::milliseconds reconnect_max{2000};
  // Data is stale when no cycle has succeeded for this many periods (1..1000).
  int stale_periods = 5;
  // What the pose fields describe (flange or tool, in the robot base), passed on in
  // PoseSample::frame.
  PoseFrame pose_frame = PoseFrame::kTool;
  std::vector<BlockConfig> blocks;
  // 0 (the default): the polling thread runs at the normal priority. 1..99: it asks for
  // SCHED_FIFO at this priority when it starts, so a loaded host does not make it wake late. That
  // needs CAP_SYS_NICE or an RLIMIT_RTPRIO of at least this value (systemd: LimitRTPRIO=); when
  // refused, one warning is logged, polling goes on at normal priority and
  // PollerStatus::realtime says so.
  int realtime_priority = 0;

  // Throws BusError(kInvalidConfig) naming "modbus.<field>" (blocks as "modbus.blocks[i]").
  // Besides each block's rules: field names are unique over all blocks; the pose fields
  // (x, y, z in mm; qw, qx, qy, qz) come all seven or not at all and lie in one block, as do the
  // force fields (fz alone, or fx, fy, fz; in N), so a pose or force is never mixed from two
  // reads.
  void Validate() const;
};

// One poll cycle's values, in the order of PollerConfig's fields (block by block): look a name
// up once with ModbusPoller::FieldIndex.
struct PollSnapshot {
  std::uint64_t sequence = 0;                   // 1 for the first snapshot, +1 for each
  std::chrono::steady_clock::time_point stamp;  // when the cycle's last response came
  std::vector<double> values;                   // engineering values (raw * scale)
};

struct PollerStatus {
  // kUnconfigured: not started; kMonitoring: polling with fresh data (a source gates nothing, so
  // it is never armed); kFault: stale (no successful cycle within stale_periods), detail says why.
  LinkState state = LinkState::kUnconfigured;
  std::string detail;
  bool connected = false;
  bool stale = true;
  std::uint64_t sequence = 0;    // of the newest snapshot
  std::uint64_t polls = 0;       // cycles attempted while connected
  std::uint64_t errors = 0;      // failed requests and failed connects
  std::uint64_t reconnects = 0;  // successful connects after the first
  // Poll deadlines skipped: after each cycle, the deadlines after its own that had already passed
  // when its last response came. They are skipped, never run in a burst. A cycle that woke late
  // (or took long) but ended before the next deadline misses nothing and is not counted, though
  // its snapshot came late; the time spent reconnecting is not counted either.
  std::uint64_t missed_cycles = 0;
  std::string last_error;  // of the latest failure, empty before one
  // Whether the polling thread runs SCHED_FIFO: true once it has that; false with
  // realtime_priority 0, and when it was refused (then `detail` also says so while monitoring).
  bool realtime = false;
};

class ModbusPoller : public PoseSource, public ForceSource {
 public:
  // Validates `config` (BusError kInvalidConfig).
  explicit ModbusPoller(PollerConfig config);
  ~ModbusPoller() override;  // Stop()s
  ModbusPoller(const ModbusPoller&) = delete;
  ModbusPoller& operator=(const ModbusPoller&) = delete;

  // Starts the polling thread; it connects in the background. BusError(kUnavailable) when the
  // context cannot be made (a bad serial device name), kRefused when already started.
  void Start();
  // Joins the thread and closes the connection. Idempotent.
  void Stop();

  PollerStatus status() const;
  std::optional<PollSnapshot> Latest() const;
  // Waits until a snapshot newer than `after_sequence` exists or `timeout` passes.
  std::optional<PollSnapshot> WaitForNewer(std::uint64_t after_sequence,
                                           std::chrono::milliseconds timeout) const;
  // The index of a field in PollSnapshot::values; nullopt for a name not in the map.
  std::optional<std::size_t> FieldIndex(std::string_view name) const;

  // "modbus-tcp" or "modbus-rtu".
  std::string name() const override;

  // Non-null when the map has the fields of a pose / a force.
  const PoseSource* pose_source() const { return has_pose_ ? this : nullptr; }
  const ForceSource* force_source() const { return has_force_ ? this : nullptr; }
  // nullopt before the first snapshot and when the map has no pose (force) fields. The
  // quaternion is normalised: a cycle whose quaternion is not within 1e-3 of unit norm (or any
  // pose value that is not finite) is counted as an error and publishes nothing.
  std::optional<PoseSample> LatestPose() const override;
  std::optional<ForceSample> LatestForce() const override;
  // kUnconfigured (not started), kMonitoring (fresh) or kFault (stale), as status().state; a map
  // without pose (force) fields reports kUnconfigured.
  LinkState pose_state() const override;
  LinkState force_state() const override;

 private:
  void Run();
  bool StaleLocked(std::chrono::steady_clock::time_point now) const;

  const PollerConfig config_;
  const std::chrono::nanoseconds period_;
  std::vector<std::string> names_;  // all fields, in snapshot order
  bool has_pose_ = false;
  bool has_force_ = false;
  std::size_t pose_index_[7] = {};  // x y z qw qx qy qz
  std::optional<std::size_t> fx_index_, fy_index_, fz_index_;
  // Why the decoded values of a cycle are unusable (a bad quaternion); nullopt when they are fine.
  std::optional<std::string> CheckValues(const std::vector<double>& values) const;

  struct Context;  // the libmodbus context, owned by the polling thread
  std::unique_ptr<Context> ctx_;
  std::thread thread_;

  mutable std::mutex mu_;
  mutable std::condition_variable cv_;  // snapshots published; stop requested
  bool started_ = false;
  bool stop_ = false;
  std::optional<PollSnapshot> latest_;
  std::optional<std::chrono::steady_clock::time_point> last_success_;
  std::chrono::steady_clock::time_point started_at_;
  PollerStatus counters_;
  std::string realtime_refused_;  // why SCHED_FIFO was refused; empty when not asked or granted
};

}  // namespace surfgrind::drivers::modbus
