// The one table from Status codes (common/status.h) to the protocol's error codes
// (proto/messages.h, errc): what a client is told when the registry, a map or storage fails.
// The codes are generic; the request gives them their protocol meaning.
#pragma once

#include <cstdint>

#include "common/status.h"
#include "proto/messages.h"

namespace revisit::server {

// The error code answering a request of `message` (proto::MessageType) that failed with `code`:
//   kInvalidArgument   -> bad_descriptor for query and query_sequence (the one argument their
//                         search can refuse: a descriptor whose length is not the map's),
//                         bad_request for every other request
//   kNotFound          -> unknown_map (no such map; delete_places' unknown_place for a traversal
//                         or seq is the handler's, MapRegistry::DeletePlaces)
//   kAlreadyExists     -> place_exists for upload (the traversal holds that seq), map_exists for
//                         every other request (create_map: the name is taken)
//   kFailedPrecondition -> model_mismatch (the map was made by another model)
//   kResourceExhausted -> quota_exceeded, kCancelled -> shutting_down,
//   kStorageError -> storage_error, kUnavailable -> unavailable;
//   kCorrupt, kFailed (and kOk, which is no error) -> internal.
const char* ProtoErrorCode(StatusCode code, uint8_t message);

}  // namespace revisit::server
