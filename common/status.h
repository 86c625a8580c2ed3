// Status: the outcome of an operation that can fail in normal running (the database, a saved
// index, the map registry and its maps): a code from one list, and a message for people. These
// return it instead of throwing (STYLE.md); the server turns codes into protocol error codes in
// one table (server/errors.h, ToProtoError).
#pragma once

#include <string>

namespace revisit {

enum class StatusCode {
  kOk = 0,
  kInvalidArgument,  // a name, size or setting the operation cannot take
  kNotFound,         // no such map (in storage also: place, traversal or saved index)
  kPlaceNotFound,    // no such traversal or seq in a map (the registry's delete of places)
  kExists,           // a map of that name exists
  kSeqTaken,         // the traversal already has a place at that seq (from another image, above storage)
  kWrongModel,       // the map was made by another model than the running one
  kWrongSize,        // a descriptor whose length is not the map's
  kStorageError,  // the database failed; nothing was half-written
  kUnavailable,   // the database cannot be reached (a PostgreSQL server down); nothing was written
  kCorrupt,       // stored data failed its checks (an index blob stale, foreign or damaged)
  kCancelled,     // stopped before it finished (shutdown, the map deleted)
  kQuotaExceeded,  // a map's kept images would pass their byte quota; nothing was written
  kFailed,        // another failure, which the message describes
};

// "ok", "invalid_argument", "not_found", "place_not_found", "exists", "seq_taken", "wrong_model", "wrong_size",
// "storage_error", "unavailable", "corrupt", "cancelled", "quota_exceeded", "failed".
const char* StatusCodeName(StatusCode code);

// [[nodiscard]]: a call whose Status is dropped is a compiler warning (tests: status_is_nodiscard).
struct [[nodiscard]] Status {
  bool ok = true;
  StatusCode code = StatusCode::kOk;
  std::string message;
  static Status Ok() { return {}; }
  static Status Error(StatusCode code, std::string message) { return {false, code, std::move(message)}; }
  // Says at the call that a failure is deliberately not handled there (e.g. one retried later).
  void IgnoreError() const {}
};

}  // namespace revisit
