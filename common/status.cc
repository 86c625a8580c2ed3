#include "common/status.h"

namespace revisit {

const char* StatusCodeName(StatusCode code) {
  switch (code) {
    case StatusCode::kOk: return "ok";
    case StatusCode::kInvalidArgument: return "invalid_argument";
    case StatusCode::kNotFound: return "not_found";
    case StatusCode::kAlreadyExists: return "already_exists";
    case StatusCode::kFailedPrecondition: return "failed_precondition";
    case StatusCode::kStorageError: return "storage_error";
    case StatusCode::kUnavailable: return "unavailable";
    case StatusCode::kCorrupt: return "corrupt";
    case StatusCode::kCancelled: return "cancelled";
    case StatusCode::kResourceExhausted: return "resource_exhausted";
    case StatusCode::kFailed: return "failed";
  }
  return "unknown";
}

std::string Status::ToString() const {
  return code_ == StatusCode::kOk ? "ok" : std::string(StatusCodeName(code_)) + ": " + message_;
}

}  // namespace revisit
