// The one table from Status codes (common/status.h) to the protocol's error codes
// (proto/messages.h, errc): what a client is told when the registry, a map or storage fails.
#pragma once

#include "common/status.h"
#include "proto/messages.h"

namespace revisit::server {

// kInvalidArgument -> bad_request, kNotFound -> unknown_map, kPlaceNotFound -> unknown_place,
// kExists -> map_exists, kSeqTaken -> place_exists, kWrongModel -> model_mismatch,
// kWrongSize -> bad_descriptor, kCancelled -> shutting_down, kStorageError -> storage_error,
// kUnavailable -> unavailable; kCorrupt, kFailed (and kOk, which is no error) -> internal.
const char* ProtoErrorCode(StatusCode code);

}  // namespace revisit::server
