// The rig as the cell PLC: the Modbus TCP client side of surfgrindd's handshake
// (docs/PROTOCOLS.md, "# Modbus"). It keeps the PLC heartbeat going on a connection of its own,
// validates a stored PLC program, waits for the verdict, and releases the job when it passed,
// as a PLC's sequence would before it starts the robot.
#pragma once

#include <chrono>
#include <cstdint>
#include <string>

namespace surfgrind::rig {

struct PlcOptions {
  std::string server;    // the daemon's handshake server, HOST:PORT (numeric IPv4)
  uint32_t program = 0;  // the stored PLC program to validate (1 ..)
  bool release = true;   // release the job when its verdict is PASS
  std::chrono::milliseconds heartbeat_period{50};
  std::chrono::seconds result_timeout{600};  // how long the simulation may take
  bool quiet = false;
};

// What the registers said at the end.
struct PlcOutcome {
  uint32_t job_number = 0;
  uint16_t job_state = 0;  // 5 succeeded, 6 failed, 7 cancelled
  uint16_t verdict = 0;    // 1 PASS, 2 REJECTED
  int32_t max_undercut_um = 0, max_gouge_um = 0;
  float removed_volume_mm3 = 0, max_abs_error_mm = 0;
  bool released = false;
  uint16_t error_code = 0;  // of the last command; 0: none
  std::string error;        // what went wrong, for people
};

// Runs the handshake. Throws surfgrind::Error: kUnavailable when the server cannot be reached or
// stops answering, kInvalidArgument for a malformed --plc-server; a refused command is not an
// exception but outcome.error_code / error.
PlcOutcome RunPlcHandshake(const PlcOptions& options);

}  // namespace surfgrind::rig
