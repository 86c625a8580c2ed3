// Status: the outcome of an operation that can fail in normal running (the database, a saved
// index, the map registry's jobs): a code from one list, and a message for people. Storage returns it instead
// of throwing (STYLE.md); the server turns codes into protocol error codes in one table
// (server/map_registry.cc, FromStatus).
#pragma once

#include <string>

namespace revisit {

enum class StatusCode {
  kOk = 0,
  kNotFound,      // no such map, place, traversal or saved index
  kExists,        // a map of that name exists
  kSeqTaken,      // the traversal already has a place at that seq
  kStorageError,  // the database failed; nothing was half-written
  kUnavailable,   // the database cannot be reached (a PostgreSQL server down); nothing was written
  kCorrupt,       // stored data failed its checks (an index blob stale, foreign or damaged)
  kCancelled,     // stopped before it finished (shutdown, the map deleted)
  kFailed,        // another failure, which the message describes
};

// "ok", "not_found", "exists", "seq_taken", "storage_error", "unavailable", "corrupt", "cancelled", "failed".
const char* StatusCodeName(StatusCode code);

struct Status {
  bool ok = true;
  StatusCode code = StatusCode::kOk;
  std::string message;
  static Status Ok() { return {}; }
  static Status Error(StatusCode code, std::string message) { return {false, code, std::move(message)}; }
};

}  // namespace revisit
