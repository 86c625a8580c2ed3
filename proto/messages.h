// Message types, error codes and the JSON/body conventions of the Revisit protocol.
// Shared by server and client; every message and field is documented in proto/PROTOCOL.md.
#pragma once

#include <cstdint>
#include <optional>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

#include "proto/frame.h"

namespace revisit::proto {

enum class MessageType : uint8_t {
  kHello = 0x01,
  kCreateMap = 0x02,
  kListMaps = 0x03,
  kMapInfo = 0x04,
  kDeleteMap = 0x05,
  kUpload = 0x06,
  kQuery = 0x07,
  kDescribe = 0x08,
  kStats = 0x09,
  kDeletePlaces = 0x0A,
  kQuerySequence = 0x0B,
  kRedescribeMap = 0x0C,
  kError = 0x7F,  // only ever sent by the server
};

// A successful response has the request's type with this bit set; failures are kError.
inline constexpr uint8_t kResponseBit = 0x80;

const char* MessageName(uint8_t type);  // "query", ...; "unknown" for others

// Stable error code strings (the "code" field of an error frame).
namespace errc {
inline constexpr const char* kBadMagic = "bad_magic";                        // framing: connection closed
inline constexpr const char* kUnsupportedVersion = "unsupported_version";    // framing: closed
inline constexpr const char* kFrameTooLarge = "frame_too_large";             // framing: closed
inline constexpr const char* kBadRequest = "bad_request";                    // bad JSON, missing/invalid field
inline constexpr const char* kUnknownMessage = "unknown_message";            // unknown message type
inline constexpr const char* kUnsupportedProtocol = "unsupported_protocol";  // hello asks for another protocol
inline constexpr const char* kUnknownMap = "unknown_map";
inline constexpr const char* kMapExists = "map_exists";
inline constexpr const char* kPlaceExists = "place_exists";      // upload: seq taken by another image
inline constexpr const char* kUnknownPlace = "unknown_place";    // delete_places: no such traversal / seq
inline constexpr const char* kBadImage = "bad_image";            // body does not decode as an image
inline constexpr const char* kBadDescriptor = "bad_descriptor";  // wrong length or non-finite
inline constexpr const char* kModelMismatch = "model_mismatch";  // map made by another model
inline constexpr const char* kOverloaded = "overloaded";         // inference queue full: retry later
inline constexpr const char* kShuttingDown = "shutting_down";
inline constexpr const char* kUnauthorized = "unauthorized";  // reserved: missing/bad token
inline constexpr const char* kForbidden = "forbidden";        // reserved: no right on this map
inline constexpr const char* kStorage = "storage_error";      // database failure; nothing half-written
inline constexpr const char* kUnavailable = "unavailable";    // the database cannot be reached: retry later
inline constexpr const char* kQuotaExceeded = "quota_exceeded";  // a map's kept images would pass its byte quota
inline constexpr const char* kInternal = "internal";
// Never sent: what a client reports for a reply it cannot read (proto/reply_json.h's FromJson).
inline constexpr const char* kProtocolError = "protocol_error";
}  // namespace errc

// A request-level failure, carried as an error frame.
struct Error {
  std::string code;
  std::string message;
};

// A value, or the Error that says why there is none: what proto's parsers return (as
// common/status.h's StatusOr, with the protocol's error codes). [[nodiscard]]: a parse whose
// outcome is dropped is a compiler warning.
//   Parsed<QueryReply> r = FromJson<QueryReply>(header);
//   if (!r.ok()) return Fail(r.error());
template <typename T>
class [[nodiscard]] Parsed {
 public:
  Parsed(T value) : value_(std::move(value)) {}      // NOLINT: implicit, as a return value
  Parsed(Error error) : error_(std::move(error)) {}  // NOLINT: implicit, as a return value
  bool ok() const { return value_.has_value(); }
  const Error& error() const { return error_; }  // empty when there is a value
  // The value; std::logic_error when there is none (check ok() first).
  T& value() & { return Checked(), *value_; }
  const T& value() const& { return Checked(), *value_; }
  T&& value() && { return Checked(), std::move(*value_); }
  T& operator*() & { return value(); }
  const T& operator*() const& { return value(); }
  T&& operator*() && { return std::move(*this).value(); }
  T* operator->() { return &value(); }
  const T* operator->() const { return &value(); }

 private:
  void Checked() const {
    if (!value_) throw std::logic_error("Parsed has no value: " + error_.code + ": " + error_.message);
  }
  Error error_;
  std::optional<T> value_;
};

// The response to request `request_id` of type `request_type`.
Frame MakeResponse(uint8_t request_type, uint32_t request_id, const nlohmann::json& header, std::string body = {});
Frame MakeError(uint32_t request_id, const std::string& code, const std::string& message);

// Bounds on a request's JSON header, checked before it is parsed (nothing deep is ever built,
// copied or printed).
struct HeaderLimits {
  size_t max_bytes = 64u << 10;  // header length
  int max_depth = 32;            // nesting of objects and arrays
};

// Parses a frame's JSON header; an empty header is {}. bad_request when it is longer or nests
// deeper than `limits`, is not JSON, or is not an object.
Parsed<nlohmann::json> ParseHeader(const Frame& frame, const HeaderLimits& limits = {});

// Nesting depth of the arrays and objects in JSON text (strings skipped), scanning no further
// than `stop_above`: returns a value > stop_above as soon as it is exceeded.
int JsonDepth(const std::string& text, int stop_above);

// Descriptor bodies: little-endian IEEE-754 float32, tightly packed.
std::string EncodeDescriptor(const std::vector<float>& d);
// Returns false when the size is not a multiple of 4.
bool DecodeDescriptor(const std::string& body, std::vector<float>* out);

// Valid map and traversal names: 1..64 chars of [A-Za-z0-9_.-], not starting with '.' or '-'.
bool IsValidName(const std::string& name);

// Valid place names (the uploaded image's file name): at most kMaxPlaceNameBytes bytes of
// UTF-8 without control characters (C0, DEL, C1), so that they print safely.
inline constexpr size_t kMaxPlaceNameBytes = 256;
bool IsValidPlaceName(const std::string& name);

// Largest seq a client may name: 2^53, exact in a double (JSON readers in other languages), and
// far from overflowing when the server counts on from it.
inline constexpr int64_t kMaxSeq = int64_t(1) << 53;

inline constexpr uint16_t kDefaultPort = 7878;

}  // namespace revisit::proto
