// The exception type of surfgrind::drivers::can: the field buses' one BusError
// (surfgrind/drivers/bus_error.h), under its old name in this namespace. A CAN bus throws
// kInvalidConfig, kInvalidFrame, kMalformed, kRefused, kWouldBlock and kIo.
#pragma once

#include "surfgrind/drivers/bus_error.h"

namespace surfgrind::drivers::can {

using BusError = drivers::BusError;
using BusErrorCode = drivers::BusErrorCode;
using drivers::BusErrorCodeName;

}  // namespace surfgrind::drivers::can
