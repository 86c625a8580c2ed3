// Status: the outcome of an operation that can fail in normal running (the database, a saved
// index, the map registry and its maps): a code from one list, and a message for people. These
// return it instead of throwing (STYLE.md); the server turns codes into protocol error codes in
// one table (server/errors.h, ProtoErrorCode).
#pragma once

#include <optional>
#include <stdexcept>
#include <string>
#include <utility>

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
// As LevelDB's: the code and message are private, ok() is derived from the code.
class [[nodiscard]] Status {
 public:
  Status() = default;  // ok
  static Status Ok() { return {}; }
  static Status Error(StatusCode code, std::string message) { return Status(code, std::move(message)); }
  bool ok() const { return code_ == StatusCode::kOk; }
  StatusCode code() const { return code_; }
  const std::string& message() const { return message_; }
  // "ok", or "CODE: MESSAGE" (CODE as StatusCodeName gives it).
  std::string ToString() const;
  // Says at the call that a failure is deliberately not handled there (e.g. one retried later).
  void IgnoreError() const {}

 private:
  Status(StatusCode code, std::string message) : code_(code), message_(std::move(message)) {}
  StatusCode code_ = StatusCode::kOk;
  std::string message_;
};

// A value, or the Status that says why there is none (LevelDB returns a Status and fills an
// out-parameter; this keeps the two together, as absl::StatusOr does). [[nodiscard]] as Status.
//   StatusOr<std::unique_ptr<Recording>> r = Recording::Open(...);
//   if (!r.ok()) return r.status();
//   Use(**r);
template <typename T>
class [[nodiscard]] StatusOr {
 public:
  StatusOr(T value) : value_(std::move(value)) {}  // NOLINT: implicit, as a return value
  // An error. An OK Status carries no value, so it becomes kFailed (a bug at the caller).
  StatusOr(Status status)  // NOLINT: implicit, as a return value
      : status_(status.ok() ? Status::Error(StatusCode::kFailed, "StatusOr made from an OK Status, without a value")
                            : std::move(status)) {}
  bool ok() const { return value_.has_value(); }
  const Status& status() const { return status_; }  // Ok() when there is a value
  // The value; std::logic_error when there is none (check ok() first).
  T& value() & { return Checked(), *value_; }
  const T& value() const& { return Checked(), *value_; }
  T&& value() && { return Checked(), std::move(*value_); }
  T& operator*() & { return value(); }
  const T& operator*() const& { return value(); }
  T* operator->() { return &value(); }
  const T* operator->() const { return &value(); }
  void IgnoreError() const {}

 private:
  void Checked() const {
    if (!value_) throw std::logic_error("StatusOr has no value: " + status_.ToString());
  }
  Status status_;
  std::optional<T> value_;
};

}  // namespace revisit
