// The exception of the field buses (drivers/can, drivers/modbus): one type with one set of codes,
// so the daemon maps a bus failure onto a config error or a gRPC status in one place, whichever
// bus it came from. Like LinkError it carries a code, so the daemon can tell a config mistake (fix
// the file) from a refused request (the bus is off) from an I/O failure, and a message that names
// the bus, the field or the line. drivers::can and drivers::modbus keep `BusError` and
// `BusErrorCode` as aliases of these.
#pragma once

#include <stdexcept>
#include <string>

namespace surfgrind::drivers {

enum class BusErrorCode {
  // A bus, register-map or frame-layout config value is wrong; the message names the field
  // (`modbus.blocks[0].fields[3].offset`), the value and the limit. Fix the config.
  // INVALID_ARGUMENT.
  kInvalidConfig,
  // CAN: a frame handed to Send or to an encoder breaks the CAN rules (id, length).
  kInvalidFrame,
  // Bytes or text from outside (a datagram, a candump log line) cannot be decoded.
  kMalformed,
  // A valid request that the object's state refuses: bus-off, stopped, closed, read-only (a
  // replay), Start() twice. FAILED_PRECONDITION.
  kRefused,
  // CAN: the transmit queue stayed full for the whole send timeout.
  kWouldBlock,
  // The bus cannot be opened (the port is taken, the serial device is missing). UNAVAILABLE.
  kUnavailable,
  // A system call failed; the message has the call and strerror. UNAVAILABLE.
  kIo,
};

// "invalid-config", "invalid-frame", "malformed", "refused", "would-block", "unavailable", "io".
const char* BusErrorCodeName(BusErrorCode code);

class BusError : public std::runtime_error {
 public:
  BusError(BusErrorCode code, const std::string& reason)
      : std::runtime_error(reason), code_(code) {}

  BusErrorCode code() const { return code_; }

 private:
  BusErrorCode code_;
};

}  // namespace surfgrind::drivers
