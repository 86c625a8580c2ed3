#include "proto/requests.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <type_traits>

namespace revisit::proto {

namespace {

bool BadRequest(Error* error, std::string message) {
  *error = {errc::kBadRequest, std::move(message)};
  return false;
}

// Typed field access: returns false and names the field on a missing or mistyped value.
// Integers must be JSON integers within the type's range (never floats or booleans), booleans
// JSON booleans, floating-point fields finite numbers.
template <typename T>
bool Required(const nlohmann::json& h, const char* key, T* out, Error* error) {
  auto it = h.find(key);
  if (it == h.end()) return BadRequest(error, std::string("missing field '") + key + "'");
  const nlohmann::json& v = *it;
  auto wrong = [&](const char* what) { return BadRequest(error, std::string("field '") + key + "' must be " + what); };
  if constexpr (std::is_same_v<T, bool>) {
    if (!v.is_boolean()) return wrong("true or false");
  } else if constexpr (std::is_integral_v<T>) {
    if (!v.is_number_integer()) return wrong("an integer");
    const bool in_range = v.is_number_unsigned()
                              ? v.get<uint64_t>() <= static_cast<uint64_t>(std::numeric_limits<T>::max())
                              : std::is_signed_v<T> &&
                                    v.get<int64_t>() >= static_cast<int64_t>(std::numeric_limits<T>::min()) &&
                                    v.get<int64_t>() <= static_cast<int64_t>(std::numeric_limits<T>::max());
    if (!in_range) return wrong("an integer in range");
  } else if constexpr (std::is_floating_point_v<T>) {
    if (!v.is_number() || !std::isfinite(v.get<double>())) return wrong("a finite number");
  } else if constexpr (std::is_same_v<T, std::vector<double>>) {
    if (!v.is_array() || !std::all_of(v.begin(), v.end(), [](const nlohmann::json& x) {
          return x.is_number() && std::isfinite(x.get<double>());
        }))
      return wrong("an array of finite numbers");
  }
  try {
    *out = v.get<T>();
  } catch (const nlohmann::json::exception&) {
    return BadRequest(error, std::string("field '") + key + "' has the wrong type");
  }
  return true;
}

// Absent or null: *out is left as it is.
template <typename T>
bool Optional(const nlohmann::json& h, const char* key, T* out, Error* error) {
  auto it = h.find(key);
  if (it == h.end() || it->is_null()) return true;
  return Required(h, key, out, error);
}

// Absent or null: *out is left empty.
template <typename T>
bool Optional(const nlohmann::json& h, const char* key, std::optional<T>* out, Error* error) {
  auto it = h.find(key);
  if (it == h.end() || it->is_null()) return true;
  T v{};
  if (!Required(h, key, &v, error)) return false;
  *out = v;
  return true;
}

// "exclude_traversals", "traversals", "near" and "time" (shared by query and query_sequence).
bool ParseFilters(const nlohmann::json& h, PlaceFilters* f, Error* error) {
  if (!Optional(h, "exclude_traversals", &f->exclude_traversals, error) ||
      !Optional(h, "traversals", &f->traversals, error))
    return false;
  if (auto it = h.find("near"); it != h.end() && !it->is_null()) {
    const nlohmann::json& n = *it;
    if (!n.is_object()) return BadRequest(error, "field 'near' must be {x, y, radius} or {lat, lon, radius}");
    NearFilter near;
    near.lat_lon = n.contains("lat") || n.contains("lon");
    if (!Required(n, near.lat_lon ? "lat" : "x", &near.x, error) ||
        !Required(n, near.lat_lon ? "lon" : "y", &near.y, error) || !Required(n, "radius", &near.radius, error))
      return false;
    if (near.radius < 0 || (near.lat_lon && (std::abs(near.x) > 90 || std::abs(near.y) > 180)))
      return BadRequest(error, "field 'near': radius must be >= 0 metres, lat within ±90 and lon within ±180");
    f->near = near;
  }
  if (auto it = h.find("time"); it != h.end() && !it->is_null()) {
    if (!it->is_object())
      return BadRequest(error, "field 'time' must be {from, to} (Unix seconds; either may be left out)");
    // A bound given must be a number (null is not "no bound": leave the key out).
    for (auto [key, bound] : {std::pair{"from", &f->time_from}, std::pair{"to", &f->time_to}}) {
      if (!it->contains(key)) continue;
      double v = 0;
      if (!Required(*it, key, &v, error)) return false;
      *bound = v;
    }
  }
  return true;
}

bool CheckK(int k, const RequestLimits& limits, Error* error) {
  if (k >= 1 && k <= limits.max_k) return true;
  return BadRequest(error, "k must be between 1 and " + std::to_string(limits.max_k));
}

// A descriptor body: float32 values, all finite (`where` prefixes the message).
bool ParseDescriptor(const std::string& bytes, const std::string& where, bool allow_empty, std::vector<float>* out,
                     Error* error) {
  if (!DecodeDescriptor(bytes, out) || (!allow_empty && out->empty())) {
    *error = {errc::kBadDescriptor, where + (allow_empty ? "descriptor body length is not a multiple of 4 bytes"
                                                         : "descriptor length is not a positive multiple of 4 bytes")};
    return false;
  }
  for (float v : *out)
    if (!std::isfinite(v)) {
      *error = {errc::kBadDescriptor, where + "descriptor holds a non-finite value"};
      return false;
    }
  return true;
}

bool ReadHello(const nlohmann::json& h, HelloRequest* out, Error* error) {
  if (!Optional(h, "protocol", &out->protocol, error)) return false;
  if (out->protocol != kVersion) {
    *error = {errc::kUnsupportedProtocol, "protocol " + std::to_string(out->protocol) +
                                              " is not supported; this server speaks protocol " +
                                              std::to_string(kVersion)};
    return false;
  }
  return Optional(h, "token", &out->token, error);
}

bool ReadMapRequest(const nlohmann::json& h, MapRequest* out, Error* error) {
  return Required(h, "map", &out->map, error);
}

bool ReadCreateMap(const nlohmann::json& h, MapRequest* out, Error* error) {
  return Required(h, "map", &out->map, error) && Optional(h, "keep_images", &out->keep_images, error);
}

bool ReadDeletePlaces(const nlohmann::json& h, DeletePlacesRequest* out, Error* error) {
  if (!Required(h, "map", &out->map, error) || !Required(h, "traversal", &out->traversal, error) ||
      !Optional(h, "seq", &out->seq, error))
    return false;
  if (out->seq && *out->seq < 0) return BadRequest(error, "field 'seq' must be >= 0");
  return true;
}

bool ReadUpload(const nlohmann::json& h, const RequestLimits& limits, UploadRequest* out, Error* error) {
  if (!Required(h, "map", &out->map, error) || !Required(h, "traversal", &out->traversal, error) ||
      !Optional(h, "name", &out->name, error) || !Optional(h, "seq", &out->seq, error) ||
      !Optional(h, "timestamp", &out->timestamp, error))
    return false;
  auto meta = h.find("meta");
  if (meta != h.end() && !meta->is_null() && !meta->is_object())
    return BadRequest(error, "field 'meta' must be a JSON object");
  out->meta_json = meta == h.end() || meta->is_null() ? "{}" : meta->dump();
  if (out->meta_json.size() > limits.max_meta_bytes)
    return BadRequest(error, "field 'meta' is " + std::to_string(out->meta_json.size()) +
                                 " bytes as JSON; the limit is " + std::to_string(limits.max_meta_bytes));
  if (!IsValidName(out->traversal)) return BadRequest(error, "invalid traversal name (1-64 of A-Z a-z 0-9 _ . -)");
  if (!IsValidPlaceName(out->name))
    return BadRequest(error, "invalid place name: at most " + std::to_string(kMaxPlaceNameBytes) +
                                 " bytes of UTF-8 without control characters");
  if (out->seq && (*out->seq < 0 || *out->seq > kMaxSeq))
    return BadRequest(error, "field 'seq' must be between 0 and 2^53");
  return true;
}

bool ReadQuery(const nlohmann::json& h, const RequestLimits& limits, QueryRequest* out, Error* error) {
  if (!Required(h, "map", &out->map, error) || !Optional(h, "k", &out->k, error) ||
      !ParseFilters(h, &out->filters, error) || !Optional(h, "max_distance", &out->max_distance, error) ||
      !Optional(h, "descriptor", &out->by_descriptor, error) || !Optional(h, "rerank", &out->rerank, error) ||
      !Optional(h, "shortlist", &out->shortlist, error))
    return false;
  if (!CheckK(out->k, limits, error)) return false;
  if (out->shortlist && (*out->shortlist < 1 || *out->shortlist > limits.max_k))
    return BadRequest(error, "shortlist must be between 1 and " + std::to_string(limits.max_k));
  if (out->max_distance && *out->max_distance < 0)
    return BadRequest(error, "field 'max_distance' must be 0 or more (a descriptor distance)");
  if (out->max_distance && *out->max_distance > 1e30) out->max_distance.reset();  // farther than any distance
  return true;
}

bool ReadDescriptorBody(const std::string& body, std::vector<float>* out, Error* error) {
  return ParseDescriptor(body, "", true, out, error);
}

bool ReadQuerySequence(const nlohmann::json& h, const std::string& body, const RequestLimits& limits,
                        QuerySequenceRequest* out, Error* error) {
  std::vector<double> velocity{out->min_velocity, out->max_velocity};
  nlohmann::json frames;
  if (!Required(h, "map", &out->map, error) || !Optional(h, "k", &out->k, error) ||
      !ParseFilters(h, &out->filters, error) || !Optional(h, "velocity", &velocity, error) ||
      !Required(h, "frames", &frames, error) || !Optional(h, "second_stage", &out->second_stage, error))
    return false;
  if (!CheckK(out->k, limits, error)) return false;
  if (velocity.size() != 2 || velocity[0] < 0 || velocity[0] > velocity[1] || velocity[1] > kMaxVelocity)
    return BadRequest(error, "field 'velocity' must be [min, max] places per frame with 0 <= min <= max <= " +
                                 std::to_string(static_cast<int>(kMaxVelocity)));
  out->min_velocity = velocity[0];
  out->max_velocity = velocity[1];
  if (!frames.is_array() || frames.empty() || static_cast<int>(frames.size()) > limits.max_sequence)
    return BadRequest(error,
                      "field 'frames' must list 1 to " + std::to_string(limits.max_sequence) + " frames, oldest first");
  // The body holds the frames back to back.
  out->frames.clear();
  size_t offset = 0;
  for (size_t i = 0; i < frames.size(); ++i) {
    const auto& f = frames[i];
    const std::string where = "frame " + std::to_string(i) + ": ";
    if (!f.is_object()) return BadRequest(error, where + "must be an object {type, bytes}");
    std::string type;
    int64_t bytes = -1;
    if (!Required(f, "type", &type, error) || !Required(f, "bytes", &bytes, error)) {
      error->message = where + error->message;
      return false;
    }
    if (type != "image" && type != "descriptor" && type != "described")
      return BadRequest(error, where + "type must be \"image\", \"descriptor\" or \"described\"");
    if (bytes < 0 || static_cast<uint64_t>(bytes) > body.size() - offset)
      return BadRequest(error, where + "'bytes' runs past the body (" + std::to_string(body.size()) + " bytes)");
    // A described frame: its descriptor, then its second stage's `second_stage_bytes`.
    int64_t second = 0;
    if (type == "described") {
      if (!Required(f, "second_stage_bytes", &second, error)) {
        error->message = where + error->message;
        return false;
      }
      if (second <= 0 || second >= bytes)
        return BadRequest(error, where + "'second_stage_bytes' must be 1 .. bytes - 1");
    }
    SequenceFrame frame;
    frame.image = type == "image";
    frame.offset = offset;
    frame.size = static_cast<size_t>(bytes);
    offset += frame.size;
    const size_t own = frame.size - static_cast<size_t>(second);
    if (!frame.image && !ParseDescriptor(body.substr(frame.offset, own), where, false, &frame.descriptor, error))
      return false;
    if (second > 0) frame.second_stage = body.substr(frame.offset + own, static_cast<size_t>(second));
    out->frames.push_back(std::move(frame));
  }
  if (offset != body.size())
    return BadRequest(error, "the frames' bytes add up to " + std::to_string(offset) + ", the body has " +
                                 std::to_string(body.size()));
  return true;
}

}  // namespace

// Each parser reads into a request of its own, or says why it cannot.
template <typename Request, typename Read>
Parsed<Request> ParseInto(Read read) {
  Request out;
  Error error;
  if (!read(&out, &error)) return error;
  return out;
}

Parsed<HelloRequest> ParseHello(const nlohmann::json& h) {
  return ParseInto<HelloRequest>([&](HelloRequest* out, Error* e) { return ReadHello(h, out, e); });
}
Parsed<MapRequest> ParseMapRequest(const nlohmann::json& h) {
  return ParseInto<MapRequest>([&](MapRequest* out, Error* e) { return ReadMapRequest(h, out, e); });
}
Parsed<MapRequest> ParseCreateMap(const nlohmann::json& h) {
  return ParseInto<MapRequest>([&](MapRequest* out, Error* e) { return ReadCreateMap(h, out, e); });
}
Parsed<DeletePlacesRequest> ParseDeletePlaces(const nlohmann::json& h) {
  return ParseInto<DeletePlacesRequest>([&](DeletePlacesRequest* out, Error* e) { return ReadDeletePlaces(h, out, e); });
}
Parsed<UploadRequest> ParseUpload(const nlohmann::json& h, const RequestLimits& limits) {
  return ParseInto<UploadRequest>([&](UploadRequest* out, Error* e) { return ReadUpload(h, limits, out, e); });
}
Parsed<QueryRequest> ParseQuery(const nlohmann::json& h, const RequestLimits& limits) {
  return ParseInto<QueryRequest>([&](QueryRequest* out, Error* e) { return ReadQuery(h, limits, out, e); });
}
Parsed<std::vector<float>> ParseDescriptorBody(const std::string& body) {
  return ParseInto<std::vector<float>>([&](std::vector<float>* out, Error* e) { return ReadDescriptorBody(body, out, e); });
}
Parsed<QuerySequenceRequest> ParseQuerySequence(const nlohmann::json& h, const std::string& body,
                                                const RequestLimits& limits) {
  return ParseInto<QuerySequenceRequest>(
      [&](QuerySequenceRequest* out, Error* e) { return ReadQuerySequence(h, body, limits, out, e); });
}

}  // namespace revisit::proto
