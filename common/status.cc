#include "common/status.h"

namespace revisit {

const char* StatusCodeName(StatusCode code) {
  switch (code) {
    case StatusCode::kOk: return "ok";
    case StatusCode::kInvalidArgument: return "invalid_argument";
    case StatusCode::kNotFound: return "not_found";
    case StatusCode::kPlaceNotFound: return "place_not_found";
    case StatusCode::kExists: return "exists";
    case StatusCode::kSeqTaken: return "seq_taken";
    case StatusCode::kWrongModel: return "wrong_model";
    case StatusCode::kWrongSize: return "wrong_size";
    case StatusCode::kStorageError: return "storage_error";
    case StatusCode::kUnavailable: return "unavailable";
    case StatusCode::kCorrupt: return "corrupt";
    case StatusCode::kCancelled: return "cancelled";
    case StatusCode::kQuotaExceeded: return "quota_exceeded";
    case StatusCode::kFailed: return "failed";
  }
  return "unknown";
}

std::string Status::ToString() const {
  return code_ == StatusCode::kOk ? "ok" : std::string(StatusCodeName(code_)) + ": " + message_;
}

}  // namespace revisit
