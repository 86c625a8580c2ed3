#include "server/errors.h"

namespace revisit::server {

const char* ProtoErrorCode(StatusCode code) {
  namespace errc = proto::errc;
  switch (code) {
    case StatusCode::kInvalidArgument: return errc::kBadRequest;
    case StatusCode::kNotFound: return errc::kUnknownMap;
    case StatusCode::kPlaceNotFound: return errc::kUnknownPlace;
    case StatusCode::kExists: return errc::kMapExists;
    case StatusCode::kSeqTaken: return errc::kPlaceExists;
    case StatusCode::kWrongModel: return errc::kModelMismatch;
    case StatusCode::kWrongSize: return errc::kBadDescriptor;
    case StatusCode::kCancelled: return errc::kShuttingDown;
    case StatusCode::kStorageError: return errc::kStorage;
    case StatusCode::kUnavailable: return errc::kUnavailable;
    case StatusCode::kQuotaExceeded: return errc::kQuotaExceeded;
    case StatusCode::kOk:
    case StatusCode::kCorrupt:
    case StatusCode::kFailed: break;
  }
  return errc::kInternal;
}


}  // namespace revisit::server
