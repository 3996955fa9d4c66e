// The exception of surfgrind::drivers::modbus: the field buses' one BusError
// (surfgrind/drivers/bus_error.h), under its old name in this namespace. The Modbus code throws
// kInvalidConfig (the message names the field, `modbus.fields[3].offset`, the value and the
// limit), kUnavailable (the bus cannot be opened) and kRefused (Start() twice).
#pragma once

#include "surfgrind/drivers/bus_error.h"

namespace surfgrind::drivers::modbus {

using BusError = drivers::BusError;
using BusErrorCode = drivers::BusErrorCode;
using drivers::BusErrorCodeName;

}  // namespace surfgrind::drivers::modbus
