// The daemon's Modbus TCP server for the cell PLC: status, results and live data the PLC reads,
// and a command handshake it writes (docs/PROTOCOLS.md, "# Modbus", has the map and a sequence
// diagram). One I/O thread owns the libmodbus context and mapping and serves every client from a
// select() loop; commands run on a separate worker thread, so a long command never stalls the bus.
#pragma once

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>

#include "surfgrind/drivers/controller_link.h"
#include "surfgrind/drivers/modbus/codec.h"
#include "surfgrind/drivers/sources.h"

namespace surfgrind::drivers::modbus {

// Holding register addresses (0-based; PLC tools add 40001). D->P registers are read-only for
// clients: writing them is answered with ILLEGAL DATA ADDRESS. 32-bit values take two registers
// in the server's word order (ABCD unless configured).
namespace hreg {
inline constexpr int kHeartbeat = 0;          // u16, +1 every heartbeat period, wraps
inline constexpr int kStatus = 1;             // u16, StatusBit
inline constexpr int kJobState = 2;           // u16, JobState
inline constexpr int kAckSeq = 3;             // u16, req_seq of the last command handled
inline constexpr int kErrorCode = 4;          // u16, CommandError of that command
inline constexpr int kProgress = 5;           // u16, 0..1000 per mille
inline constexpr int kJobId = 6;              // u32
inline constexpr int kMaxErrorMm = 8;         // f32, predicted max |error|, mm
inline constexpr int kRmsErrorMm = 10;        // f32, mm
inline constexpr int kRemovedVolumeMm3 = 12;  // f32, mm^3
inline constexpr int kMaxUndercutUm = 14;     // i32, µm (material left over the tolerance)
inline constexpr int kMaxGougeUm = 16;        // i32, µm (material removed below the tolerance)
inline constexpr int kVerdict = 18;           // u16, Verdict
inline constexpr int kAckCommand = 19;        // u16, the Command that ack_seq acknowledges
inline constexpr int kPose = 20;              // 7 x f32: x, y, z mm; qw, qx, qy, qz
inline constexpr int kPoseStampMs = 34;       // u32, steady ms, wraps
inline constexpr int kProgramId = 36;         // u32, program of the job shown
inline constexpr int kForceTorque = 40;       // 6 x f32: Fx, Fy, Fz N; Tx, Ty, Tz Nm
inline constexpr int kForceCounter = 52;      // u32
inline constexpr int kReadOnlyEnd = 100;      // 54..99 reserved, read as 0
inline constexpr int kPlcHeartbeat = 100;     // u16, the PLC increments it every period
inline constexpr int kCommand = 101;          // u16, Command
inline constexpr int kReqSeq = 102;           // u16, the PLC increments it after the parameters
inline constexpr int kCmdProgramId = 103;     // u32, parameter of kValidate
inline constexpr int kCmdJobId = 105;         // u32, parameter of kRelease and kCancel
inline constexpr int kCount = 107;            // registers served: 0..106
}  // namespace hreg

// Bits of hreg::kStatus.
enum StatusBit : std::uint16_t {
  kStatusReady = 1u << 0,        // serving, no command running, no fault
  kStatusBusy = 1u << 1,         // a command is running (ack_seq != req_seq)
  kStatusResultValid = 1u << 2,  // the job shown has a verdict
  kStatusResultPass = 1u << 3,   // ... and it is PASS
  kStatusFault = 1u << 4,        // the daemon reports a fault (CellFlags::fault)
  kStatusCanOk = 1u << 5,
  kStatusRobotLinkOk = 1u << 6,
  kStatusReleaseArmed = 1u << 7,  // a release would be accepted now: PLC heartbeat fresh, no fault
  kStatusReleased = 1u << 8,      // the job shown was released to the controller
  kStatusPlcHeartbeatStale = 1u << 9,
};

enum class Command : std::uint16_t {
  kNone = 0,  // acknowledged, nothing done (lets a PLC test the handshake)
  kValidate = 1,
  kRelease = 2,
  kCancel = 3,
  kResetFault = 4,
};

// hreg::kErrorCode: why the last command failed; 0 is success.
enum class CommandError : std::uint16_t {
  kNone = 0,
  kUnknownCommand = 1,     // the command register held no known command
  kPlcHeartbeatStale = 2,  // release refused: the PLC heartbeat has not changed lately
  kRefused = 3,            // the daemon's state refuses it (releasing a REJECTED job)
  kNotFound = 4,           // no such program or job
  kInvalidArgument = 5,    // a parameter is wrong whatever the state
  kUnavailable = 6,        // the controller or a bus is down
  kInternal = 7,           // the handler failed unexpectedly (it threw)
};
const char* CommandErrorName(CommandError error);

// Fixed numbering of the daemon's job states (not PackML's: the PLC sees the job as the daemon
// has it). A job is first shown when Validate accepts it.
enum class JobState : std::uint16_t {
  kNone = 0,
  kQueued = 1,
  kParsing = 2,
  kSimulating = 3,
  kCancelling = 4,
  kSucceeded = 5,
  kFailed = 6,
  kCancelled = 7,
};

enum class Verdict : std::uint16_t { kNone = 0, kPass = 1, kRejected = 2 };

// The job shown in the result registers.
struct JobSnapshot {
  std::uint32_t job_id = 0;
  std::uint32_t program_id = 0;
  JobState state = JobState::kNone;
  Verdict verdict = Verdict::kNone;     // kNone until the job has SUCCEEDED
  std::uint16_t progress_permille = 0;  // 0..1000 (clamped)
  float max_abs_error_mm = 0.0f;
  float rms_error_mm = 0.0f;
  float removed_volume_mm3 = 0.0f;
  std::int32_t max_undercut_um = 0;
  std::int32_t max_gouge_um = 0;
  bool released = false;
};

// What a command handler returns. On kNone `job` is published; otherwise only the error code
// (the registers keep showing the previous job) and `detail` is logged.
struct CommandResult {
  CommandError error = CommandError::kNone;
  std::string detail;
  JobSnapshot job;
};

// What the daemon does for each command. Called on the server's worker thread, one call at a
// time, never on the I/O thread; a call may block (the next command waits), so Validate should
// return once the job is accepted (or finished, if that is quick) and later changes be published
// with PublishJob. Release is never called while the PLC heartbeat is stale. An exception is
// answered with kInternal.
class HandshakeHandler {
 public:
  virtual ~HandshakeHandler() = default;
  virtual CommandResult Validate(std::uint32_t program_id) = 0;
  virtual CommandResult Release(std::uint32_t job_id) = 0;
  virtual CommandResult Cancel(std::uint32_t job_id) = 0;
  virtual CommandResult ResetFault() = 0;
  // A release the server refused itself (the PLC heartbeat was stale), so that the daemon can
  // audit it as it audits every refusal. May throw (ignored).
  virtual void ReleaseRefused(std::uint32_t /*job_id*/, const std::string& /*why*/) {}
};

struct HandshakeServerConfig {
  // The address to listen on: "127.0.0.1", or "0.0.0.0" for every interface.
  std::string bind_address = "127.0.0.1";
  // 502 is the Modbus port (needs CAP_NET_BIND_SERVICE); 0 picks a free port (tests).
  int port = 502;
  // Clients served at once (1..64); one more is accepted and closed at once.
  int max_clients = 8;
  WordOrder word_order = WordOrder::kABCD;
  // The daemon heartbeat register is incremented every period (10..10000 ms).
  std::chrono::milliseconds heartbeat_period{100};
  // The PLC is expected to change its heartbeat every period; after `plc_stale_periods` periods
  // without a change it is stale (also before the first change) and releases are refused.
  std::chrono::milliseconds plc_heartbeat_period{100};
  int plc_stale_periods = 3;  // 1..100
  // A client that has sent part of a frame must send the rest within this (10..60000 ms), or it
  // is dropped: this is what keeps a trickling client from holding the others up.
  std::chrono::milliseconds frame_timeout{500};
  // A client that sends nothing for this long is dropped, freeing its slot (0: never).
  std::chrono::milliseconds idle_timeout{60000};

  // Throws BusError(kInvalidConfig) naming "modbus_server.<field>", the value and the limit.
  void Validate() const;
};

struct CellFlags {
  bool fault = false;
  bool can_ok = false;
  bool robot_link_ok = false;
};

struct HandshakeStatus {
  // kUnconfigured: not started; kMonitoring: serving, releases refused (the PLC heartbeat is
  // stale); kArmed: serving and a release would be accepted; kFault: the daemon reports a fault.
  LinkState state = LinkState::kUnconfigured;
  std::string detail;
  int port = 0;  // the port listened on (the chosen one for port 0)
  int clients = 0;
  bool plc_heartbeat_stale = true;
  std::uint64_t requests = 0;  // frames answered (exceptions included)
  // Frames the server itself answered with an exception: malformed ones and writes outside
  // 100..106. libmodbus's own answers (an unknown function, a read past 106) are not counted.
  std::uint64_t exceptions = 0;
  std::uint64_t read_only_rejects = 0;  // writes into D->P registers
  std::uint64_t clients_accepted = 0;
  std::uint64_t clients_dropped = 0;  // frame deadline, idle, malformed or over max_clients
  std::uint64_t commands = 0;         // commands acknowledged
};

class HandshakeServer {
 public:
  // `handler` must outlive the server.
  HandshakeServer(HandshakeServerConfig config, HandshakeHandler& handler);
  ~HandshakeServer();  // Stop()s
  HandshakeServer(const HandshakeServer&) = delete;
  HandshakeServer& operator=(const HandshakeServer&) = delete;

  // Validates the config (BusError kInvalidConfig), listens (kUnavailable, naming the address)
  // and starts the threads. kRefused when already started.
  void Start();
  // Closes every connection and joins the threads; a command in progress is finished first.
  // Idempotent. The registers keep their values for a later Start().
  void Stop();

  HandshakeStatus status() const;
  // The port listened on, once started.
  int port() const;

  // From any thread; the I/O thread copies them into the map between two requests, so a client
  // never reads half an update.
  void PublishJob(const JobSnapshot& job);
  void PublishCellFlags(const CellFlags& flags);
  void PublishPose(const PoseSample& pose);
  // Fx, Fy, Fz are `xyz_n`, or (0, 0, normal_n) when the sensor gives the normal force only;
  // `torque_nm` (Tx, Ty, Tz) is zero when it has no torques.
  void PublishForce(const ForceSample& force, const Eigen::Vector3d& torque_nm,
                    std::uint32_t sample_counter);

 private:
  class Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace surfgrind::drivers::modbus
