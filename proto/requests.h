// Typed requests: each message's JSON header (and, where the body's layout depends on it, the
// body) read and checked once, into a struct the server's handler for that message works from.
// A Parse function returns the request, or the Error (proto::Parsed) when a field is missing,
// mistyped or out of range: bad_request naming the field, or bad_descriptor for a descriptor body
// that does not decode. Fields and limits are documented in proto/PROTOCOL.md.
#pragma once

#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "proto/filters.h"
#include "proto/messages.h"

namespace revisit::proto {

// The server's bounds on what a request may ask for (revisitd's options of the same names).
struct RequestLimits {
  int max_k = 1000;              // candidates per query, and the largest shortlist
  int max_sequence = 32;         // frames per query_sequence
  size_t max_meta_bytes = 4096;  // an upload's meta, as JSON text
};

// Fastest sequence velocity a query may ask for, in places per frame.
inline constexpr double kMaxVelocity = 4;

struct HelloRequest {
  int protocol = kVersion;  // the protocol the client speaks
  std::string token;        // empty: none given
};

// create_map, delete_map, map_info, redescribe_map: a map's name (checked by the registry).
struct MapRequest {
  std::string map;
  bool keep_images = false;  // create_map only (ParseCreateMap)
};

struct DeletePlacesRequest {
  std::string map, traversal;
  std::optional<int64_t> seq;  // none: the whole traversal
};

struct UploadRequest {
  std::string map;
  std::string traversal;            // a valid name (IsValidName)
  std::string name;                 // a valid place name (IsValidPlaceName); may be empty
  std::optional<int64_t> seq;       // 0 .. kMaxSeq; none: the next of the traversal
  std::optional<double> timestamp;  // Unix seconds
  std::string meta_json = "{}";     // a JSON object, at most max_meta_bytes as text
};

struct QueryRequest {
  std::string map;
  int k = 10;  // 1 .. max_k
  PlaceFilters filters;
  std::optional<double> max_distance;  // none (or beyond 1e30): no cut-off
  bool rerank = true;
  std::optional<int> shortlist;  // 1 .. max_k; none: the server's
  bool by_descriptor = false;    // the body is a descriptor (ParseDescriptorBody), not an image
};

// One frame of a query_sequence body: an encoded image, or a descriptor returned earlier.
struct SequenceFrame {
  bool image = true;
  size_t offset = 0, size = 0;    // its bytes in the body
  std::vector<float> descriptor;  // !image: decoded, non-empty and finite
  // A "described" frame's second stage, as a reply returned it (index/rerank.h's stored form);
  // the server checks it against its model. Empty for other frames.
  std::string second_stage;
};

struct QuerySequenceRequest {
  std::string map;
  int k = 10;  // 1 .. max_k
  PlaceFilters filters;
  double min_velocity = 0.5, max_velocity = 2.0;  // places per frame, 0 <= min <= max <= kMaxVelocity
  std::vector<SequenceFrame> frames;              // 1 .. max_sequence, oldest first, covering the body
  bool second_stage = false;  // the reply returns each frame with its second stage ("described")
};

// Each returns the request, or the Error that refuses it. ParseHello: unsupported_protocol when
// the client speaks another protocol than kVersion.
Parsed<HelloRequest> ParseHello(const nlohmann::json& header);
Parsed<MapRequest> ParseMapRequest(const nlohmann::json& header);
Parsed<MapRequest> ParseCreateMap(const nlohmann::json& header);
Parsed<DeletePlacesRequest> ParseDeletePlaces(const nlohmann::json& header);
Parsed<UploadRequest> ParseUpload(const nlohmann::json& header, const RequestLimits& limits);
// The body is not read: a query by descriptor decodes it with ParseDescriptorBody (after the
// server has checked the map, so that an unknown map is reported first).
Parsed<QueryRequest> ParseQuery(const nlohmann::json& header, const RequestLimits& limits);
// A query's descriptor body: float32 values, all finite (bad_descriptor otherwise).
Parsed<std::vector<float>> ParseDescriptorBody(const std::string& body);
Parsed<QuerySequenceRequest> ParseQuerySequence(const nlohmann::json& header, const std::string& body,
                                                const RequestLimits& limits);

}  // namespace revisit::proto
