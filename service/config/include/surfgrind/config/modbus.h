// The Modbus parts of the daemon's configuration as the drivers' own configs: the poller of a
// [cell_link] of kind "modbus-tcp" or "modbus-rtu" (its register map in [[cell_link.blocks]]),
// and the PLC's handshake server of [modbus_server]. Validate (config.h) runs these, so a config
// that passed it converts without an error; the drivers' own checks (PollerConfig::Validate,
// HandshakeServerConfig::Validate) are the rules, and their errors come out as config errors that
// name the key ("surfgrindd.toml: cell_link.blocks[0].fields[2].offset").
#pragma once

#include "surfgrind/config/config.h"
#include "surfgrind/drivers/modbus/handshake_server.h"
#include "surfgrind/drivers/modbus/poller.h"

namespace surfgrind::config {

// The poller config of c's [cell_link]. Throws Error{kInvalidArgument, "<file>: <key>", reason}:
// cell_link.kind when the kind is not a Modbus one; the key of a value the driver refuses (an
// enumeration it cannot parse, a limit of PollerConfig::Validate); cell_link.blocks for a map
// with neither a pose (x, y, z, qw, qx, qy, qz) nor a force (fz), which live mode cannot use.
drivers::modbus::PollerConfig ModbusPollerConfigOf(const DaemonConfig& config);

// The handshake server config of c's [modbus_server] (whether or not it is enabled). Throws as
// above, naming the modbus_server key.
drivers::modbus::HandshakeServerConfig ModbusServerConfigOf(const DaemonConfig& config);

}  // namespace surfgrind::config
