// The cell link ([cell_link] in the daemon's config): the bus the cell reports measured poses and
// wheel forces on, opened by its config name and never by #ifdef. The CAN kinds ("socketcan",
// "cannelloni", "loopback", "replay") are a drivers::can::CanLink read by a thread of its own; the
// Modbus kinds ("modbus-tcp", "modbus-rtu") are a drivers::modbus::ModbusPoller, which polls on its
// own thread. Either is the PoseSource / ForceSource live mode reads, and reports its state and
// event counts for health, /metrics and GetLinkStatus (CellLinkHealth, server.h).
#pragma once

#include <memory>
#include <string>

#include "daemon/server.h"
#include "surfgrind/config/config.h"
#include "surfgrind/drivers/sources.h"

namespace surfgrind::daemon {

class CellLinkRunner {
 public:
  virtual ~CellLinkRunner() = default;
  CellLinkRunner(const CellLinkRunner&) = delete;
  CellLinkRunner& operator=(const CellLinkRunner&) = delete;

  // Opens the link config.cell_link_kind names (a validated config; the kind must not be empty)
  // and starts it: a CAN link is started and armed and its reader thread runs; a Modbus poller
  // starts polling and connects in the background (a device that is not there yet is a fault in
  // health(), not an error here). Throws surfgrind::Error: kInvalidArgument at cell_link.kind (or
  // the key) for a config the bus refuses, kUnavailable when the bus cannot be opened (a socket
  // that cannot be bound, an unreadable log).
  static std::unique_ptr<CellLinkRunner> Open(const config::DaemonConfig& config);

  // The config name of the implementation ("cannelloni", "modbus-tcp", ...).
  virtual std::string kind() const = 0;
  // The sources live mode reads; null when the link does not carry that quantity (a Modbus map
  // without the pose fields, or without fz). They live as long as the runner.
  virtual drivers::PoseSource* poses() = 0;
  virtual drivers::ForceSource* forces() = 0;
  // The UDP port a cannelloni link is bound to (the chosen one for local_port 0), else 0.
  virtual int port() const { return 0; }
  // The state now, with its detail and event counters (thread-safe; cheap enough for every
  // health refresh and GetLinkStatus). Counters, by name:
  //   CAN: frames, tx_frames, error_frames, bus_off, restarts, dropped, malformed, wrong_peer,
  //        overflow, tx_dropped (the bus's); poses, forces, heartbeats, bad_length,
  //        bad_checksum, bad_counter, bad_value, incomplete_poses (the frame decoder's)
  //   Modbus: polls, poll_errors, missed_cycles, reconnects
  virtual CellLinkHealth health() const = 0;

 protected:
  CellLinkRunner() = default;
};

}  // namespace surfgrind::daemon
