// The CLI's exit codes: the one place where error codes become process exit statuses.
#pragma once

#include "surfgrind/sim/error.h"

namespace surfgrind::service {

enum ExitCode : int {
  kExitOk = 0,
  kExitInternal = 1,            // a bug or an unexpected failure
  kExitUsage = 2,               // bad command line
  kExitInvalidInput = 3,        // the job or a file it names is malformed (INVALID_ARGUMENT)
  kExitNotFound = 4,            // a file does not exist (NOT_FOUND)
  kExitResourceExhausted = 5,   // over a size limit (RESOURCE_EXHAUSTED)
  kExitFailedPrecondition = 6,  // valid, but refused in the current state (FAILED_PRECONDITION)
};

inline int ExitCodeFor(ErrorCode code) {
  switch (code) {
    case ErrorCode::kInvalidArgument:
      return kExitInvalidInput;
    case ErrorCode::kNotFound:
      return kExitNotFound;
    case ErrorCode::kResourceExhausted:
      return kExitResourceExhausted;
    case ErrorCode::kFailedPrecondition:
      return kExitFailedPrecondition;
    case ErrorCode::kInternal:
      return kExitInternal;
  }
  return kExitInternal;
}

}  // namespace surfgrind::service
