// Checks of proto fields shared by the conversion module (internal to service/job).
#pragma once

#include <cmath>
#include <string>

#include "surfgrind/sim/error.h"

namespace surfgrind::service::internal {

inline double Finite(double x, const std::string& field) {
  if (!std::isfinite(x)) ThrowInvalid(field, "is not finite (" + FormatNumber(x) + ")");
  return x;
}

inline double Positive(double x, const std::string& field) {
  Finite(x, field);
  if (!(x > 0)) {
    ThrowInvalid(field,
                 "is " + FormatNumber(x) + (x == 0 ? " (or missing)" : "") + ", expected > 0");
  }
  return x;
}

}  // namespace surfgrind::service::internal
