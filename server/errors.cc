#include "server/errors.h"

namespace revisit::server {

const char* ProtoErrorCode(StatusCode code, uint8_t message) {
  namespace errc = proto::errc;
  using proto::MessageType;
  const auto type = static_cast<MessageType>(message);
  switch (code) {
    case StatusCode::kInvalidArgument:
      return type == MessageType::kQuery || type == MessageType::kQuerySequence ? errc::kBadDescriptor
                                                                                : errc::kBadRequest;
    case StatusCode::kNotFound: return errc::kUnknownMap;
    case StatusCode::kAlreadyExists: return type == MessageType::kUpload ? errc::kPlaceExists : errc::kMapExists;
    case StatusCode::kFailedPrecondition: return errc::kModelMismatch;
    case StatusCode::kResourceExhausted: return errc::kQuotaExceeded;
    case StatusCode::kCancelled: return errc::kShuttingDown;
    case StatusCode::kStorageError: return errc::kStorage;
    case StatusCode::kUnavailable: return errc::kUnavailable;
    case StatusCode::kOk:
    case StatusCode::kCorrupt:
    case StatusCode::kFailed: break;
  }
  return errc::kInternal;
}

}  // namespace revisit::server
