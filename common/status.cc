#include "common/status.h"

namespace revisit {

const char* StatusCodeName(StatusCode code) {
  switch (code) {
    case StatusCode::kOk: return "ok";
    case StatusCode::kNotFound: return "not_found";
    case StatusCode::kExists: return "exists";
    case StatusCode::kSeqTaken: return "seq_taken";
    case StatusCode::kStorageError: return "storage_error";
    case StatusCode::kUnavailable: return "unavailable";
    case StatusCode::kCorrupt: return "corrupt";
    case StatusCode::kCancelled: return "cancelled";
    case StatusCode::kFailed: return "failed";
  }
  return "unknown";
}

}  // namespace revisit
