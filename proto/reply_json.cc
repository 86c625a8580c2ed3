#include "proto/reply_json.h"

#include <cmath>
#include <limits>
#include <string>
#include <utility>

namespace revisit::proto {

namespace {

using nlohmann::json;

// ---- Writing ----

json PlaceFields(const Place& p) {
  // Meta is stored as text the server checked at upload; text that is not JSON reads as {}.
  json meta = json::parse(p.meta, nullptr, /*allow_exceptions=*/false);
  if (meta.is_discarded()) meta = json::object();
  json j = {{"place_id", p.place_id}, {"traversal", p.traversal}, {"seq", p.seq}, {"name", p.name}, {"meta", meta}};
  if (p.timestamp) j["timestamp"] = *p.timestamp;
  return j;
}

void AddConfidence(const std::optional<Confidence>& c, json* reply) {
  if (!c) return;
  (*reply)["confidence"] = c->probability;
  (*reply)["accept"] = c->accept;
}

// ---- Reading ----

// Thrown inside this file only, caught by FromJson: the message names the field.
struct BadReply {
  std::string message;
};

// One JSON object of a reply, read field by field: each accessor throws BadReply naming the
// field by its path in the reply when it is missing (or null) or of another type.
class Reader {
 public:
  explicit Reader(const json& j, std::string path = {}) : j_(j), path_(std::move(path)) {
    if (!j_.is_object()) Bad(path_.empty() ? "the reply" : "'" + path_ + "'", "is not an object");
  }
  bool Has(const char* key) const {
    auto it = j_.find(key);
    return it != j_.end() && !it->is_null();
  }
  std::string String(const char* key) const {
    const json& v = At(key);
    if (!v.is_string()) Fail(key, "is not a string");
    return v.get<std::string>();
  }
  bool Bool(const char* key) const {
    const json& v = At(key);
    if (!v.is_boolean()) Fail(key, "is not a boolean");
    return v.get<bool>();
  }
  double Number(const char* key) const { return NumberOf(At(key), Name(key)); }
  // A finite number that a float holds (distances, scores).
  float Float(const char* key) const {
    const double v = Number(key);
    if (!std::isfinite(v) || std::abs(v) > std::numeric_limits<float>::max()) Fail(key, "is out of range");
    return static_cast<float>(v);
  }
  float Probability(const char* key) const {
    const double v = Number(key);
    if (!(v >= 0 && v <= 1)) Fail(key, "is not a probability (0..1)");
    return static_cast<float>(v);
  }
  int64_t Int(const char* key) const { return IntOf(At(key), Name(key)); }
  int SmallInt(const char* key) const {
    const int64_t v = Int(key);
    if (v < std::numeric_limits<int>::min() || v > std::numeric_limits<int>::max()) Fail(key, "is out of range");
    return static_cast<int>(v);
  }
  // Any JSON object, as compact text (a place's meta).
  std::string ObjectText(const char* key) const {
    const json& v = At(key);
    if (!v.is_object()) Fail(key, "is not an object");
    return v.dump();
  }
  Reader Object(const char* key) const { return Reader(At(key), Name(key)); }
  // Each element of an array of objects.
  std::vector<Reader> Objects(const char* key) const {
    std::vector<Reader> out;
    const json& v = Array(key);
    for (size_t i = 0; i < v.size(); ++i) out.emplace_back(v[i], Name(key) + "[" + std::to_string(i) + "]");
    return out;
  }
  // An array of `n` numbers.
  std::vector<double> Numbers(const char* key, size_t n) const {
    const json& v = Array(key);
    if (v.size() != n) Fail(key, "does not hold " + std::to_string(n) + " numbers");
    std::vector<double> out;
    for (size_t i = 0; i < n; ++i) out.push_back(NumberOf(v[i], Name(key) + "[" + std::to_string(i) + "]"));
    return out;
  }
  // An object of counters: name -> integer >= 0.
  std::map<std::string, uint64_t> Counters(const char* key) const {
    const json& v = At(key);
    if (!v.is_object()) Fail(key, "is not an object");
    std::map<std::string, uint64_t> out;
    for (const auto& [name, n] : v.items()) {
      if (!n.is_number_integer() || (!n.is_number_unsigned() && n.get<int64_t>() < 0))
        Bad("'" + Name(key) + "." + name + "'", "is not an integer >= 0");
      out[name] = n.get<uint64_t>();
    }
    return out;
  }
  // A field that is there and well typed but does not fit the rest of the reply.
  [[noreturn]] void Fail(const char* key, const std::string& why) const { Bad("'" + Name(key) + "'", why); }

 private:
  const json& At(const char* key) const {
    auto it = j_.find(key);
    if (it == j_.end() || it->is_null()) Fail(key, "is missing");
    return *it;
  }
  const json& Array(const char* key) const {
    const json& v = At(key);
    if (!v.is_array()) Fail(key, "is not an array");
    return v;
  }
  std::string Name(const char* key) const { return path_.empty() ? key : path_ + "." + key; }
  static double NumberOf(const json& v, const std::string& name) {
    if (!v.is_number()) Bad("'" + name + "'", "is not a number");
    return v.get<double>();
  }
  static int64_t IntOf(const json& v, const std::string& name) {
    if (!v.is_number_integer()) Bad("'" + name + "'", "is not an integer");
    if (v.is_number_unsigned() && v.get<uint64_t>() > uint64_t(std::numeric_limits<int64_t>::max()))
      Bad("'" + name + "'", "is out of range");
    return v.get<int64_t>();
  }
  [[noreturn]] static void Bad(const std::string& what, const std::string& why) { throw BadReply{what + " " + why}; }

  const json& j_;
  std::string path_;  // of this object in the reply; empty at the top
};

Place ReadPlace(const Reader& r) {
  Place p;
  p.place_id = r.Int("place_id");
  p.traversal = r.String("traversal");
  p.seq = r.Int("seq");
  p.name = r.String("name");
  p.meta = r.Has("meta") ? r.ObjectText("meta") : "{}";
  if (r.Has("timestamp")) p.timestamp = r.Number("timestamp");
  return p;
}

// "confidence" and "accept": both or neither.
std::optional<Confidence> ReadConfidence(const Reader& r) {
  if (!r.Has("confidence") && !r.Has("accept")) return std::nullopt;
  return Confidence{r.Probability("confidence"), r.Bool("accept")};
}

// One Read per reply type, each throwing BadReply; FromJson catches.
HelloReply Read(const Reader& r, HelloReply*) {
  const Reader m = r.Object("model");
  return {r.String("server"),
          r.String("server_version"),
          r.SmallInt("protocol"),
          r.String("auth"),
          r.Int("max_frame_bytes"),
          {m.String("identity"), m.String("architecture"), m.SmallInt("dim"), m.SmallInt("input_width"),
           m.SmallInt("input_height")}};
}

CreateMapReply Read(const Reader& r, CreateMapReply*) { return {r.String("map")}; }
DeleteMapReply Read(const Reader& r, DeleteMapReply*) { return {r.String("map")}; }
RedescribeMapReply Read(const Reader& r, RedescribeMapReply*) { return {r.String("map"), r.Int("total")}; }

ListMapsReply Read(const Reader& r, ListMapsReply*) {
  ListMapsReply out;
  for (const Reader& m : r.Objects("maps"))
    out.maps.push_back({m.String("name"), m.Int("places"), m.Int("traversals"), m.Bool("model_compatible")});
  return out;
}

MapInfoReply Read(const Reader& r, MapInfoReply*) {
  MapInfoReply d;
  d.name = r.String("name");
  d.places = r.Int("places");
  d.created_at = r.Number("created_at");
  for (const Reader& t : r.Objects("traversals"))
    d.traversals.push_back({t.String("name"), t.Int("places"), t.Int("first_seq"), t.Int("last_seq")});
  const Reader model = r.Object("model");
  d.model = {model.String("identity"), model.SmallInt("dim"), model.Bool("compatible")};
  if (r.Has("images")) {
    const Reader i = r.Object("images");
    d.images = {i.Bool("kept"), i.Int("count"), i.Int("bytes")};
  }
  if (r.Has("redescribe")) {
    const Reader x = r.Object("redescribe");
    d.redescribe = RedescribeProgress{x.String("state"), x.Int("done"), x.Int("total")};
  }
  if (r.Has("rerank")) {
    const Reader x = r.Object("rerank");
    d.rerank = {x.Int("places"), x.SmallInt("dim"), x.SmallInt("bytes_per_place")};
  }
  const Reader i = r.Object("index");
  d.index = {i.String("type"), i.SmallInt("trees"), i.SmallInt("checks"),
             i.Int("points"),  i.String("state"),   i.Bool("unsaved_changes")};
  return d;
}

StatsReply Read(const Reader& r, StatsReply*) {
  StatsReply s;
  s.requests = r.Counters("requests");
  s.errors = r.Counters("errors");
  s.uptime_s = r.Number("uptime_s");
  const Reader c = r.Object("connections");
  s.connections = {c.Int("open"), c.Int("total")};
  s.inflight = r.Int("inflight");
  s.buffered_request_bytes = r.Int("buffered_request_bytes");
  s.queued_reply_bytes = r.Int("queued_reply_bytes");
  if (r.Has("rss_bytes")) s.rss_bytes = r.Int("rss_bytes");
  const Reader i = r.Object("inference");
  s.inference = {i.Int("images"),
                 i.Int("batches"),
                 i.Number("mean_batch"),
                 i.Int("queued"),
                 i.Int("rejected_overloaded"),
                 i.Int("failures"),
                 i.SmallInt("workers"),
                 i.String("engine"),
                 i.SmallInt("max_batch")};
  s.maps = r.Int("maps");
  s.model_identity = r.String("model");
  return s;
}

UploadReply Read(const Reader& r, UploadReply*) { return {ReadPlace(r), r.Bool("duplicate")}; }

DeletePlacesReply Read(const Reader& r, DeletePlacesReply*) {
  return {r.String("map"), r.String("traversal"), r.Int("deleted")};
}

QueryReply Read(const Reader& r, QueryReply*) {
  QueryReply q;
  q.map = r.String("map");
  q.reranked = r.Has("reranked") && r.Bool("reranked");
  for (const Reader& c : r.Objects("candidates")) {
    const float distance = c.Float("distance");
    q.candidates.push_back({ReadPlace(c), distance, c.Has("score") ? c.Float("score") : distance});
  }
  q.confidence = ReadConfidence(r);
  return q;
}

DescribeReply Read(const Reader& r, DescribeReply*) {
  const int dim = r.SmallInt("dim");
  if (dim <= 0) r.Fail("dim", "is not a positive number of floats");
  return {dim};
}

QuerySequenceReply Read(const Reader& r, QuerySequenceReply*) {
  QuerySequenceReply q;
  q.map = r.String("map");
  q.frames = r.Int("frames");
  if (q.frames < 1) r.Fail("frames", "is not 1 or more");
  q.dim = r.SmallInt("dim");
  if (q.dim <= 0) r.Fail("dim", "is not a positive number of floats");
  const std::vector<double> velocity = r.Numbers("velocity", 2);
  q.min_velocity = velocity[0];
  q.max_velocity = velocity[1];
  if (r.Has("fused_frames")) {
    q.fused_frames = r.SmallInt("fused_frames");
    if (q.fused_frames < 0 || q.fused_frames > q.frames)
      r.Fail("fused_frames", "is not 0 .. " + std::to_string(q.frames) + " (the frames sent)");
  }
  for (const Reader& c : r.Objects("candidates"))
    q.candidates.push_back(
        {ReadPlace(c), c.Float("distance"), c.Float("sequence_score"), c.Float("velocity"), c.SmallInt("frames_matched")});
  if (r.Has("returned")) {
    const std::vector<Reader> returned = r.Objects("returned");
    if (static_cast<int64_t>(returned.size()) != q.frames)
      r.Fail("returned", "lists " + std::to_string(returned.size()) + " frames, not the " + std::to_string(q.frames) +
                             " of 'frames'");
    const int64_t own = 4 * static_cast<int64_t>(q.dim);  // a descriptor's bytes
    for (const Reader& x : returned) {
      const std::string type = x.String("type");
      ReturnedFrame f;
      f.bytes = x.Int("bytes");
      if (type == "described") {
        f.second_stage_bytes = x.Int("second_stage_bytes");
        if (f.second_stage_bytes < 1) x.Fail("second_stage_bytes", "is not 1 or more");
      } else if (type != "descriptor") {
        x.Fail("type", "is \"" + type + "\", not \"descriptor\" or \"described\"");
      }
      // Compared without forming a sum that could overflow (a hostile server's values).
      if (f.bytes < own || f.second_stage_bytes > std::numeric_limits<int64_t>::max() - own ||
          f.bytes != own + f.second_stage_bytes)
        x.Fail("bytes", "is " + std::to_string(f.bytes) + ", not 4 x dim (" + std::to_string(own) + ")" +
                            (f.second_stage_bytes ? " + second_stage_bytes" : ""));
      q.returned.push_back(f);
    }
  }
  q.confidence = ReadConfidence(r);
  return q;
}

ErrorReply Read(const Reader& r, ErrorReply*) { return {r.String("code"), r.String("message")}; }

}  // namespace

// ---- ToJson ----

json ToJson(const HelloReply& r) {
  return {{"server", r.server},
          {"server_version", r.server_version},
          {"protocol", r.protocol},
          {"auth", r.auth},
          {"max_frame_bytes", r.max_frame_bytes},
          {"model",
           {{"identity", r.model.identity},
            {"architecture", r.model.architecture},
            {"dim", r.model.dim},
            {"input_width", r.model.input_width},
            {"input_height", r.model.input_height}}}};
}

json ToJson(const CreateMapReply& r) { return {{"map", r.map}, {"created", true}}; }
json ToJson(const DeleteMapReply& r) { return {{"map", r.map}, {"deleted", true}}; }
json ToJson(const RedescribeMapReply& r) { return {{"map", r.map}, {"started", true}, {"total", r.total}}; }

json ToJson(const ListMapsReply& r) {
  json maps = json::array();
  for (const MapListing& m : r.maps)
    maps.push_back(
        {{"name", m.name}, {"places", m.places}, {"traversals", m.traversals}, {"model_compatible", m.model_compatible}});
  return {{"maps", maps}};
}

json ToJson(const MapInfoReply& r) {
  json traversals = json::array();
  for (const TraversalInfo& t : r.traversals)
    traversals.push_back({{"name", t.name}, {"places", t.places}, {"first_seq", t.first_seq}, {"last_seq", t.last_seq}});
  json j = {{"name", r.name},
            {"places", r.places},
            {"traversals", traversals},
            {"created_at", r.created_at},
            {"model", {{"identity", r.model.identity}, {"dim", r.model.dim}, {"compatible", r.model.compatible}}},
            {"images", {{"kept", r.images.kept}, {"count", r.images.count}, {"bytes", r.images.bytes}}},
            {"rerank",
             {{"places", r.rerank.places}, {"dim", r.rerank.dim}, {"bytes_per_place", r.rerank.bytes_per_place}}},
            {"index",
             {{"type", r.index.type},
              {"trees", r.index.trees},
              {"checks", r.index.checks},
              {"points", r.index.points},
              {"state", r.index.state},
              {"unsaved_changes", r.index.unsaved_changes}}}};
  if (r.redescribe)
    j["redescribe"] = {{"state", r.redescribe->state}, {"done", r.redescribe->done}, {"total", r.redescribe->total}};
  return j;
}

json ToJson(const StatsReply& r) {
  const InferenceStats& i = r.inference;
  json j = {{"requests", r.requests},
            {"errors", r.errors},
            {"uptime_s", r.uptime_s},
            {"connections", {{"open", r.connections.open}, {"total", r.connections.total}}},
            {"inflight", r.inflight},
            {"buffered_request_bytes", r.buffered_request_bytes},
            {"queued_reply_bytes", r.queued_reply_bytes},
            {"inference",
             {{"images", i.images},
              {"batches", i.batches},
              {"mean_batch", i.mean_batch},
              {"queued", i.queued},
              {"rejected_overloaded", i.rejected_overloaded},
              {"failures", i.failures},
              {"workers", i.workers},
              {"engine", i.engine},
              {"max_batch", i.max_batch}}},
            {"maps", r.maps},
            {"model", r.model_identity}};
  if (r.rss_bytes) j["rss_bytes"] = *r.rss_bytes;
  return j;
}

json ToJson(const UploadReply& r) {
  json j = PlaceFields(r.place);
  j["duplicate"] = r.duplicate;
  return j;
}

json ToJson(const DeletePlacesReply& r) {
  return {{"map", r.map}, {"traversal", r.traversal}, {"deleted", r.deleted}};
}

json ToJson(const QueryReply& r) {
  json candidates = json::array();
  for (const QueryCandidate& c : r.candidates) {
    json j = PlaceFields(c.place);
    j["distance"] = c.distance;
    j["score"] = c.score;
    candidates.push_back(std::move(j));
  }
  json j = {{"map", r.map}, {"reranked", r.reranked}, {"candidates", candidates}};
  AddConfidence(r.confidence, &j);
  return j;
}

json ToJson(const DescribeReply& r) { return {{"dim", r.dim}}; }

json ToJson(const QuerySequenceReply& r) {
  json candidates = json::array();
  for (const SequenceCandidate& c : r.candidates) {
    json j = PlaceFields(c.place);
    j["distance"] = c.distance;
    j["sequence_score"] = c.sequence_score;
    j["velocity"] = c.velocity;
    j["frames_matched"] = c.frames_matched;
    candidates.push_back(std::move(j));
  }
  json returned = json::array();
  for (const ReturnedFrame& f : r.returned) {
    if (f.second_stage_bytes > 0)
      returned.push_back({{"type", "described"}, {"bytes", f.bytes}, {"second_stage_bytes", f.second_stage_bytes}});
    else
      returned.push_back({{"type", "descriptor"}, {"bytes", f.bytes}});
  }
  json j = {{"map", r.map},
            {"frames", r.frames},
            {"dim", r.dim},
            {"velocity", {r.min_velocity, r.max_velocity}},
            {"fused_frames", r.fused_frames},
            {"candidates", candidates},
            {"returned", returned}};
  AddConfidence(r.confidence, &j);
  return j;
}

json ToJson(const ErrorReply& e) { return {{"code", e.code}, {"message", e.message}}; }

// ---- FromJson ----

template <typename Reply>
Parsed<Reply> FromJson(const json& header) {
  try {
    return Read(Reader(header), static_cast<Reply*>(nullptr));
  } catch (const BadReply& bad) {
    return Error{errc::kProtocolError, bad.message};
  }
}

template Parsed<HelloReply> FromJson<HelloReply>(const json&);
template Parsed<CreateMapReply> FromJson<CreateMapReply>(const json&);
template Parsed<DeleteMapReply> FromJson<DeleteMapReply>(const json&);
template Parsed<RedescribeMapReply> FromJson<RedescribeMapReply>(const json&);
template Parsed<ListMapsReply> FromJson<ListMapsReply>(const json&);
template Parsed<MapInfoReply> FromJson<MapInfoReply>(const json&);
template Parsed<StatsReply> FromJson<StatsReply>(const json&);
template Parsed<UploadReply> FromJson<UploadReply>(const json&);
template Parsed<DeletePlacesReply> FromJson<DeletePlacesReply>(const json&);
template Parsed<QueryReply> FromJson<QueryReply>(const json&);
template Parsed<DescribeReply> FromJson<DescribeReply>(const json&);
template Parsed<QuerySequenceReply> FromJson<QuerySequenceReply>(const json&);
template Parsed<ErrorReply> FromJson<ErrorReply>(const json&);

}  // namespace revisit::proto
