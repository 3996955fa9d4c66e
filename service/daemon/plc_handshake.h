// The cell PLC's Modbus handshake over the daemon: the HandshakeServer's commands validate
// stored PLC programs (PlcProgramService), release and cancel jobs, and reset faults; the job
// last validated, the cell's flags and the cell link's live pose and force are republished to the
// registers as they change. docs/PROTOCOLS.md ("# Modbus") has the map and the sequence.
#pragma once

#include <atomic>
#include <cstdint>
#include <functional>
#include <mutex>
#include <string>
#include <thread>

#include "daemon/job_manager.h"
#include "surfgrind/drivers/modbus/handshake_server.h"
#include "surfgrind/drivers/sources.h"
#include "surfgrind/v1/service.pb.h"

namespace surfgrind::daemon {

// What the handshake needs of the rest of the daemon.
struct PlcHooks {
  // Releases a job through the daemon's release gate and audit (as ReleaseProgram), as `who`
  // from `peer`; throws surfgrind::Error with the gate's reason.
  std::function<void(const std::string& job_id, const std::string& who, const std::string& peer)>
      release;
  // Audits a release that the Modbus server refused before the gate was asked (the PLC
  // heartbeat was stale). `job_id` is empty when the number names no job.
  std::function<void(const std::string& job_id, const std::string& who, const std::string& peer,
                     const std::string& reason)>
      audit_refusal;
  // Clears the faults that can be cleared (the controller link's); returns what is left, empty
  // when nothing is.
  std::function<std::string()> reset_fault;
  // The cell's state for the status bits.
  std::function<drivers::modbus::CellFlags()> cell_flags;
  // The cell link's samples, mirrored into the pose and force registers (null: none).
  const drivers::PoseSource* poses = nullptr;
  const drivers::ForceSource* forces = nullptr;
};

// The registers' view of a job (exposed for the tests, which check the mapping on its own).
// Undercut and gouge are the largest distances outside the band [lower_mm, upper_mm], in µm,
// rounded; 0 when inside.
drivers::modbus::JobSnapshot PlcViewOf(const v1::JobSnapshot& job, double lower_mm,
                                       double upper_mm);

class PlcHandshake final : public drivers::modbus::HandshakeHandler {
 public:
  PlcHandshake(JobManager& jobs, drivers::modbus::HandshakeServerConfig config, PlcHooks hooks);
  ~PlcHandshake() override;  // Stop()s

  // Listens and starts publishing. Throws drivers::BusError (kUnavailable: the port is taken).
  void Start();
  void Stop();  // idempotent
  drivers::modbus::HandshakeStatus status() const { return server_.status(); }
  int port() const { return server_.port(); }

  // HandshakeHandler: on the server's command thread.
  drivers::modbus::CommandResult Validate(std::uint32_t program_number) override;
  drivers::modbus::CommandResult Release(std::uint32_t job_number) override;
  drivers::modbus::CommandResult Cancel(std::uint32_t job_number) override;
  drivers::modbus::CommandResult ResetFault() override;
  void ReleaseRefused(std::uint32_t job_number, const std::string& why) override;

 private:
  void PublishLoop();
  // The shown job's registers, from the job manager (and its result once finished).
  drivers::modbus::JobSnapshot ViewOf(const std::string& job_id);
  void Show(const std::string& job_id);

  JobManager& jobs_;
  const PlcHooks hooks_;
  const std::string bind_address_;
  std::string peer_;  // how the audit names the PLC: modbus-tcp:<address>:<port>, set by Start
  drivers::modbus::HandshakeServer server_;

  std::mutex mu_;      // guards shown_
  std::string shown_;  // the job in the result registers ("" before the first Validate)
  uint64_t shown_version_ = 0;
  bool shown_final_ = false;
  std::atomic<bool> stop_{false};
  std::thread publisher_;
};

}  // namespace surfgrind::daemon
