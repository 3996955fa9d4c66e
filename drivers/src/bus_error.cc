#include "surfgrind/drivers/bus_error.h"

namespace surfgrind::drivers {

const char* BusErrorCodeName(BusErrorCode code) {
  switch (code) {
    case BusErrorCode::kInvalidConfig:
      return "invalid-config";
    case BusErrorCode::kInvalidFrame:
      return "invalid-frame";
    case BusErrorCode::kMalformed:
      return "malformed";
    case BusErrorCode::kRefused:
      return "refused";
    case BusErrorCode::kWouldBlock:
      return "would-block";
    case BusErrorCode::kUnavailable:
      return "unavailable";
    case BusErrorCode::kIo:
      return "io";
  }
  return "unknown";
}

}  // namespace surfgrind::drivers
