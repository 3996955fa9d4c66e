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

// x <= limit, or an error that prints both: "is 1e+300 N, far beyond any sensible value (at most
// 10000 N)". `unit` is printed after each number (" N", " mm/s"; empty for none). x is finite.
inline double AtMost(double x, double limit, const std::string& field, const std::string& unit) {
  if (!(x <= limit)) {
    ThrowInvalid(field, "is " + FormatNumber(x) + unit +
                            ", far beyond any sensible value (at most " + FormatNumber(limit) +
                            unit + ")");
  }
  return x;
}

// x >= limit, the same way for values absurdly small ("at least 0.001 mm/s").
inline double AtLeast(double x, double limit, const std::string& field, const std::string& unit) {
  if (!(x >= limit)) {
    ThrowInvalid(field, "is " + FormatNumber(x) + unit +
                            ", far below any sensible value (at least " + FormatNumber(limit) +
                            unit + ")");
  }
  return x;
}

// |x| <= limit: finite and within +- limit.
inline double WithinMagnitude(double x, double limit, const std::string& field,
                              const std::string& unit) {
  Finite(x, field);
  if (!(std::abs(x) <= limit)) {
    ThrowInvalid(field, "is " + FormatNumber(x) + unit +
                            ", far beyond any sensible value (expected within +-" +
                            FormatNumber(limit) + unit + ")");
  }
  return x;
}

}  // namespace surfgrind::service::internal
