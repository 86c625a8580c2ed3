// Status: the outcome of an operation that can fail in normal running (the database, a saved
// index, the map registry and its maps): a code from one list, and a message for people. These
// return it instead of throwing (STYLE.md); the server turns codes into protocol error codes in
// one table (server/errors.h, ProtoErrorCode), per request.
#pragma once

#include <optional>
#include <stdexcept>
#include <string>
#include <utility>

namespace revisit {

enum class StatusCode {
  kOk = 0,
  kInvalidArgument,     // an argument the operation cannot take: a name, a size, a setting
  kNotFound,            // what the call names does not exist (a map, a place, a saved index, a file)
  kAlreadyExists,       // what the call would create exists already (a map's name, a traversal's seq)
  kFailedPrecondition,  // the state does not allow it (a map made by another model than the running one)
  kStorageError,        // the database failed; nothing was half-written
  kUnavailable,         // the database cannot be reached (a PostgreSQL server down); nothing was written
  kCorrupt,             // stored data failed its checks (an index blob stale, foreign or damaged)
  kCancelled,           // stopped before it finished (shutdown, the map deleted)
  kResourceExhausted,   // a quota would be passed (a map's kept image bytes); nothing was written
  kFailed,              // another failure, which the message describes
};

// Generic codes, as LevelDB's and absl's: what a code means to a client is the caller's to say
// (the server's table is server/errors.h). "ok", "invalid_argument", "not_found",
// "already_exists", "failed_precondition", "storage_error", "unavailable", "corrupt",
// "cancelled", "resource_exhausted", "failed".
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
