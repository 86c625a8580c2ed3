#include "server/request_handler.h"

#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <fstream>
#include <future>
#include <limits>
#include <optional>
#include <thread>
#include <type_traits>

#include <fmt/format.h>
#include <spdlog/spdlog.h>
#include <boost/asio/post.hpp>
#include <opencv2/imgcodecs.hpp>

#include "common/sha256.h"
#include "common/version.h"
#include "inference/image_header.h"
#include "inference/model_spec.h"
#include "server/errors.h"

namespace revisit::server {

using proto::Frame;
using proto::MessageType;
namespace errc = proto::errc;

namespace {

// Fastest sequence velocity a query may ask for, in places per frame.
constexpr double kMaxVelocity = 4;
// A request with several images (a sequence) may decode this many times --max-image-pixels.
constexpr int64_t kMaxRequestPixelsFactor = 4;

// Typed field access: returns false and names the field on a missing or mistyped value.
// Integers must be JSON integers within the type's range (never floats or booleans), booleans
// JSON booleans, floating-point fields finite numbers.
template <typename T>
bool Required(const nlohmann::json& h, const char* key, T* out, std::string* why) {
  auto it = h.find(key);
  if (it == h.end()) {
    *why = std::string("missing field '") + key + "'";
    return false;
  }
  const nlohmann::json& v = *it;
  auto wrong = [&](const char* what) {
    *why = std::string("field '") + key + "' must be " + what;
    return false;
  };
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
    *why = std::string("field '") + key + "' has the wrong type";
    return false;
  }
  return true;
}

template <typename T>
bool Optional(const nlohmann::json& h, const char* key, T* out, std::string* why) {
  auto it = h.find(key);
  if (it == h.end() || it->is_null()) return true;
  return Required(h, key, out, why);
}

// "near": {"x", "y", "radius"} or {"lat", "lon", "radius"}; "time": {"from", "to"} (either
// bound may be left out). Shared by query and query_sequence.
template <class Spec>
bool ParseFilters(const nlohmann::json& h, Spec* spec, std::string* why) {
  if (auto it = h.find("near"); it != h.end() && !it->is_null()) {
    const nlohmann::json& n = *it;
    NearFilter f;
    if (!n.is_object()) {
      *why = "field 'near' must be {x, y, radius} or {lat, lon, radius}";
      return false;
    }
    f.geographic = n.contains("lat") || n.contains("lon");
    if (!Required(n, f.geographic ? "lat" : "x", &f.a, why) || !Required(n, f.geographic ? "lon" : "y", &f.b, why) ||
        !Required(n, "radius", &f.radius, why))
      return false;
    if (f.radius < 0 || (f.geographic && (std::abs(f.a) > 90 || std::abs(f.b) > 180))) {
      *why = "field 'near': radius must be >= 0 metres, lat within ±90 and lon within ±180";
      return false;
    }
    spec->near = f;
  }
  if (auto it = h.find("time"); it != h.end() && !it->is_null()) {
    if (!it->is_object()) {
      *why = "field 'time' must be {from, to} (Unix seconds; either may be left out)";
      return false;
    }
    double v = 0;
    if (it->contains("from")) {
      if (!Required(*it, "from", &v, why)) return false;
      spec->time_from = v;
    }
    if (it->contains("to")) {
      if (!Required(*it, "to", &v, why)) return false;
      spec->time_to = v;
    }
  }
  return true;
}

}  // namespace

RequestHandler::RequestHandler(const ServerOptions& options, MapRegistry* registry, inference::BatchPool* pool,
                               std::string model_identity)
    : options_(options),
      registry_(registry),
      pool_(pool),
      model_identity_(std::move(model_identity)),
      work_(static_cast<size_t>(std::max(1, options.work_threads))) {}

RequestHandler::~RequestHandler() { StopWorkers(); }

void RequestHandler::StopWorkers() { work_.join(); }

void RequestHandler::CountConnection(int delta) {
  connections_ += delta;
  if (delta > 0) connections_total_ += delta;
}

void RequestHandler::CountFramingError(const std::string& code) {
  std::lock_guard<std::mutex> lock(stats_mu_);
  ++errors_[code];
}

void RequestHandler::Finish(const Frame& request, Reply& reply, Frame response) {
  if (response.type == static_cast<uint8_t>(MessageType::kError)) {
    auto h = nlohmann::json::parse(response.header, nullptr, false);
    std::lock_guard<std::mutex> lock(stats_mu_);
    ++errors_[h.is_object() ? h.value("code", "?") : "?"];
  }
  reply(std::move(response));
  reply = nullptr;  // answered: a later failure must not answer again
  --inflight_;
}

void RequestHandler::Fail(const Frame& request, Reply& reply, const std::string& code, const std::string& message) {
  Finish(request, reply, proto::MakeError(request.request_id, code, message));
}

void RequestHandler::Fail(const Frame& request, Reply& reply, const Status& status) {
  Fail(request, reply, ProtoErrorCode(status.code), status.message);
}

void RequestHandler::OnWorkPool(Frame request, Reply reply, std::function<void(Frame&, Reply&)> task) {
  boost::asio::post(work_,
                    [this, request = std::move(request), reply = std::move(reply), task = std::move(task)]() mutable {
                      try {
                        task(request, reply);
                      } catch (const std::exception& e) {
                        // Whatever threw (allocation, a library), the request is answered and the pool lives on.
                        if (reply) Fail(request, reply, errc::kInternal, std::string("internal error: ") + e.what());
                      }
                    });
}

int RequestHandler::Drain(int grace_ms) {
  draining_ = true;
  auto deadline = std::chrono::steady_clock::now() + std::chrono::milliseconds(grace_ms);
  while (inflight_ > 0 && std::chrono::steady_clock::now() < deadline)
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  return inflight_;
}

void RequestHandler::SetAuth(std::shared_ptr<const AuthTable> table) {
  std::lock_guard<std::mutex> lock(auth_mu_);
  auth_ = std::move(table);
}

bool RequestHandler::auth_enabled() {
  std::lock_guard<std::mutex> lock(auth_mu_);
  return auth_ != nullptr;
}

bool RequestHandler::Authorize(const Frame& request, Session* session, const nlohmann::json& h, Reply& reply,
                               std::string* who) {
  std::shared_ptr<const AuthTable> table;
  {
    std::lock_guard<std::mutex> lock(auth_mu_);
    table = auth_;
  }
  if (!table) {
    *who = "(no auth)";
    return true;
  }
  const auto type = static_cast<MessageType>(request.type);
  if (type == MessageType::kHello) return true;  // hello authenticates (below)
  // A reloaded table: the session's token is looked up again (it may have been revoked).
  if (session->table != table) {
    session->principal = session->token.empty() ? nullptr : table->Find(session->token);
    session->table = table;
  }
  if (!session->principal) {
    spdlog::warn("unauthorized {} (no valid token on this connection)", proto::MessageName(request.type));
    Fail(request, reply, errc::kUnauthorized, "this server needs a token: send hello with \"token\" first");
    return false;
  }
  const Principal& p = *session->principal;
  *who = p.name;
  Role needed = Role::kRead;
  switch (type) {
    case MessageType::kCreateMap:
    case MessageType::kDeleteMap:
    case MessageType::kRedescribeMap: needed = Role::kAdmin; break;
    case MessageType::kUpload:
    case MessageType::kDeletePlaces: needed = Role::kWrite; break;
    default: break;
  }
  std::string map;
  auto it = h.find("map");
  if (it != h.end() && it->is_string()) map = it->get<std::string>();
  const bool map_request =
      type != MessageType::kListMaps && type != MessageType::kStats && type != MessageType::kDescribe;
  // The role always; the map when the request names one (a map request without one is refused
  // by its handler, bad_request).
  if (Allows(p, needed, map_request ? map : std::string())) return true;
  // Only valid names reach the log and the message (no forged log lines).
  const std::string where = map_request && !map.empty()
                                ? " on map '" + (proto::IsValidName(map) ? map : std::string("(invalid name)")) + "'"
                                : "";
  spdlog::warn("forbidden: token '{}' ({}) may not send {}{}", p.name, RoleName(p.role),
               proto::MessageName(request.type), where);
  Fail(request, reply, errc::kForbidden,
       std::string("token '") + p.name + "' (" + RoleName(p.role) + ") may not send " +
           proto::MessageName(request.type) + where);
  return false;
}

namespace {
constexpr double kLatencyBounds[] = {0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10};
}  // namespace

void RequestHandler::Observe(const std::string& type, double seconds) {
  std::lock_guard<std::mutex> lock(stats_mu_);
  Latency& l = latency_[type];
  if (l.buckets.empty()) l.buckets.assign(std::size(kLatencyBounds), 0);
  for (size_t i = 0; i < std::size(kLatencyBounds); ++i)
    if (seconds <= kLatencyBounds[i]) {
      ++l.buckets[i];
      break;
    }
  l.sum += seconds;
  ++l.count;
}

bool RequestHandler::Ready(std::string* why) const {
  if (draining_) {
    *why = "shutting down";
    return false;
  }
  return true;
}

std::string RequestHandler::PrometheusText() {
  std::string out;
  auto family = [&](const char* name, const char* type, const char* help) {
    out += std::string("# HELP ") + name + " " + help + "\n# TYPE " + name + " " + type + "\n";
  };
  auto sample = [&](const std::string& name, const std::string& labels, double v) {
    out += name + (labels.empty() ? "" : "{" + labels + "}") + " " + fmt::format("{}", v) + "\n";
  };
  auto label = [](const char* key, const std::string& value) {
    std::string v;
    for (char c : value) {
      if (c == '\\' || c == '"') v += '\\';
      if (c == '\n') {
        v += "\\n";
        continue;
      }
      v += c;
    }
    return std::string(key) + "=\"" + v + "\"";
  };
  {
    std::lock_guard<std::mutex> lock(stats_mu_);
    family("revisit_requests_total", "counter", "Requests received, by message type.");
    for (const auto& [type, n] : requests_) sample("revisit_requests_total", label("type", type), double(n));
    family("revisit_errors_total", "counter", "Error replies (and framing errors), by error code.");
    for (const auto& [code, n] : errors_) sample("revisit_errors_total", label("code", code), double(n));
    family("revisit_request_duration_seconds", "histogram",
           "Time from a request's arrival to its reply, by message type.");
    for (const auto& [type, l] : latency_) {
      uint64_t cumulative = 0;
      for (size_t i = 0; i < l.buckets.size(); ++i) {
        cumulative += l.buckets[i];
        sample("revisit_request_duration_seconds_bucket",
               label("type", type) + "," + label("le", fmt::format("{}", kLatencyBounds[i])), double(cumulative));
      }
      sample("revisit_request_duration_seconds_bucket", label("type", type) + ",le=\"+Inf\"", double(l.count));
      sample("revisit_request_duration_seconds_sum", label("type", type), l.sum);
      sample("revisit_request_duration_seconds_count", label("type", type), double(l.count));
    }
  }
  const auto ps = pool_->stats();
  family("revisit_inference_images_total", "counter", "Images described by the network.");
  sample("revisit_inference_images_total", "", double(ps.images));
  family("revisit_inference_batch_size", "histogram", "Images per forward pass.");
  uint64_t cumulative = 0;
  double images_in_batches = 0;
  for (size_t n = 1; n < ps.batch_sizes.size(); ++n) {
    cumulative += ps.batch_sizes[n];
    images_in_batches += double(n) * ps.batch_sizes[n];
    sample("revisit_inference_batch_size_bucket", "le=\"" + std::to_string(n) + "\"", double(cumulative));
  }
  sample("revisit_inference_batch_size_bucket", "le=\"+Inf\"", double(ps.batches));
  sample("revisit_inference_batch_size_sum", "", images_in_batches);
  sample("revisit_inference_batch_size_count", "", double(ps.batches));
  family("revisit_inference_queue_depth", "gauge", "Images waiting for inference.");
  sample("revisit_inference_queue_depth", "", double(ps.queued));
  family("revisit_inference_rejected_total", "counter",
         "Images refused because the inference queue was full (overloaded).");
  sample("revisit_inference_rejected_total", "", double(ps.rejected));
  family("revisit_inference_failures_total", "counter", "Images whose forward pass failed.");
  sample("revisit_inference_failures_total", "", double(ps.failures));
  family("revisit_connections_open", "gauge", "Open client connections.");
  sample("revisit_connections_open", "", double(connections_.load()));
  family("revisit_connections_total", "counter", "Client connections accepted.");
  sample("revisit_connections_total", "", double(connections_total_.load()));
  family("revisit_inflight_requests", "gauge", "Requests being handled.");
  sample("revisit_inflight_requests", "", double(inflight_.load()));
  family("revisit_buffered_request_bytes", "gauge",
         "Request bytes held by connections (partial frames and requests in flight).");
  sample("revisit_buffered_request_bytes", "", double(buffered_bytes_.load()));
  family("revisit_queued_reply_bytes", "gauge", "Reply bytes queued and not yet written.");
  sample("revisit_queued_reply_bytes", "", double(queued_reply_bytes_.load()));
  family("revisit_uptime_seconds", "gauge", "Seconds since the server started.");
  sample("revisit_uptime_seconds", "",
         std::chrono::duration<double>(std::chrono::steady_clock::now() - started_).count());
  const auto maps = registry_->Summaries();
  family("revisit_maps", "gauge", "Maps held.");
  sample("revisit_maps", "", double(maps.size()));
  family("revisit_map_places", "gauge", "Places stored, by map.");
  for (const auto& m : maps) sample("revisit_map_places", label("map", m.name), double(m.places));
  family("revisit_map_index_points", "gauge",
         "Places in the map's search index (equal to its places when the index is current).");
  for (const auto& m : maps) sample("revisit_map_index_points", label("map", m.name), double(m.index_points));
  family("revisit_map_index_unsaved", "gauge", "1 when the map's index has changes not yet saved.");
  for (const auto& m : maps) sample("revisit_map_index_unsaved", label("map", m.name), m.unsaved_changes ? 1 : 0);
  family("revisit_map_model_compatible", "gauge", "1 when the map was made by the running model.");
  for (const auto& m : maps) sample("revisit_map_model_compatible", label("map", m.name), m.compatible ? 1 : 0);
  return out;
}

void RequestHandler::Handle(Frame request, Session* session, Reply reply) {
  ++inflight_;
  // The reply also records the request's latency.
  reply = [this, inner = std::move(reply), type = std::string(proto::MessageName(request.type)),
           t0 = std::chrono::steady_clock::now()](Frame response) {
    Observe(type, std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
    inner(std::move(response));
  };
  const Frame header_only{request.type, request.flags, request.request_id, {}, {}};
  try {
    Dispatch(std::move(request), session, reply);
  } catch (const std::exception& e) {
    // Nothing a request does may take an I/O thread down with it.
    if (reply) Fail(header_only, reply, errc::kInternal, std::string("internal error: ") + e.what());
  }
}

void RequestHandler::Dispatch(Frame request, Session* session, Reply& reply) {
  {
    std::lock_guard<std::mutex> lock(stats_mu_);
    ++requests_[proto::MessageName(request.type)];
  }
  if (draining_) return Fail(request, reply, errc::kShuttingDown, "server is shutting down");
  proto::Error perr;
  auto parsed = proto::ParseHeader(request, &perr, {options_.max_header_bytes, options_.max_json_depth});
  if (!parsed) return Fail(request, reply, perr.code, perr.message);
  nlohmann::json h = std::move(*parsed);
  std::string why, who;
  if (!Authorize(request, session, h, reply, &who)) return;
  const auto type = static_cast<MessageType>(request.type);
  switch (type) {
    case MessageType::kHello: {
      int version = proto::kVersion;
      if (!Optional(h, "protocol", &version, &why)) return Fail(request, reply, errc::kBadRequest, why);
      if (version != proto::kVersion)
        return Fail(request, reply, errc::kUnsupportedProtocol,
                    "protocol " + std::to_string(version) + " is not supported; this server speaks protocol " +
                        std::to_string(proto::kVersion));
      std::shared_ptr<const AuthTable> table;
      {
        std::lock_guard<std::mutex> lock(auth_mu_);
        table = auth_;
      }
      std::string token;
      if (!Optional(h, "token", &token, &why)) return Fail(request, reply, errc::kBadRequest, why);
      nlohmann::json auth_info = "none";
      if (table) {
        // Without an auth file a token is accepted and ignored.
        auto p = token.empty() ? nullptr : table->Find(token);
        if (!p) {
          spdlog::warn("unauthorized hello: {}", token.empty() ? "no token" : "unknown token");
          return Fail(request, reply, errc::kUnauthorized,
                      token.empty() ? "this server needs a token in hello" : "the token is not valid here");
        }
        session->token = token;
        session->table = table;
        session->principal = p;
        auth_info = "token";
      }
      const auto& spec = pool_->spec();
      return Finish(request, reply,
                    proto::MakeResponse(request, {{"server", "revisitd"},
                                                  {"server_version", REVISIT_VERSION},
                                                  {"protocol", proto::kVersion},
                                                  {"auth", auth_info},
                                                  {"max_frame_bytes", options_.max_frame_bytes},
                                                  {"model",
                                                   {{"identity", model_identity_},
                                                    {"architecture", spec.architecture},
                                                    {"dim", spec.descriptor_dim},
                                                    {"input_width", spec.input_width},
                                                    {"input_height", spec.input_height}}}}));
    }
    case MessageType::kRedescribeMap: {
      std::string map;
      if (!Required(h, "map", &map, &why)) return Fail(request, reply, errc::kBadRequest, why);
      OnWorkPool(std::move(request), std::move(reply), [this, map, who](Frame& request, Reply& reply) {
        int64_t total = 0;
        const Status s = registry_->Redescribe(
            map,
            [this](const std::string& image, std::vector<float>* out, std::vector<float>* rerank, std::string* why) {
              return DescribeBlocking(image, out, rerank, why);
            },
            &total);
        if (!s.ok) return Fail(request, reply, s);
        spdlog::info("map '{}': re-describe started (token {})", map, who);
        Finish(request, reply, proto::MakeResponse(request, {{"map", map}, {"started", true}, {"total", total}}));
      });
      return;
    }
    case MessageType::kCreateMap:
    case MessageType::kDeleteMap:
    case MessageType::kMapInfo: {
      std::string map;
      bool keep_images = false;
      if (!Required(h, "map", &map, &why) || !Optional(h, "keep_images", &keep_images, &why))
        return Fail(request, reply, errc::kBadRequest, why);
      OnWorkPool(
          std::move(request), std::move(reply), [this, map, type, who, keep_images](Frame& request, Reply& reply) {
            nlohmann::json info;
            const Status s = type == MessageType::kCreateMap   ? registry_->Create(map, keep_images)
                             : type == MessageType::kDeleteMap ? registry_->Delete(map)
                                                               : registry_->Info(map, &info);
            if (!s.ok) return Fail(request, reply, s);
            if (type != MessageType::kMapInfo)
              spdlog::info("map '{}' {} (token {})", map, type == MessageType::kCreateMap ? "created" : "deleted", who);
            if (type == MessageType::kCreateMap) info = {{"map", map}, {"created", true}};
            if (type == MessageType::kDeleteMap) info = {{"map", map}, {"deleted", true}};
            Finish(request, reply, proto::MakeResponse(request, info));
          });
      return;
    }
    case MessageType::kDeletePlaces: {
      std::string map, traversal;
      int64_t seq = -1;
      if (!Required(h, "map", &map, &why) || !Required(h, "traversal", &traversal, &why) ||
          !Optional(h, "seq", &seq, &why))
        return Fail(request, reply, errc::kBadRequest, why);
      const bool has_seq = h.contains("seq") && !h["seq"].is_null();
      if (has_seq && seq < 0) return Fail(request, reply, errc::kBadRequest, "field 'seq' must be >= 0");
      std::optional<int64_t> which;
      if (has_seq) which = seq;
      OnWorkPool(std::move(request), std::move(reply),
                 [this, map, traversal, which, who](Frame& request, Reply& reply) {
                   int64_t deleted = 0;
                   const Status s = registry_->DeletePlaces(map, traversal, which, &deleted);
                   if (!s.ok) return Fail(request, reply, s);
                   spdlog::info("map '{}': delete_places of traversal '{}'{} by token {}", map, traversal,
                                which ? " seq " + std::to_string(*which) : std::string(), who);
                   Finish(request, reply,
                          proto::MakeResponse(request, {{"map", map}, {"traversal", traversal}, {"deleted", deleted}}));
                 });
      return;
    }
    case MessageType::kListMaps:
      OnWorkPool(std::move(request), std::move(reply),
                 [this, principal = session->principal](Frame& request, Reply& reply) {
                   nlohmann::json maps = nlohmann::json::array();
                   for (const auto& m : registry_->Summaries())
                     if (!principal || principal->CanSee(m.name))  // with authentication: the token's maps only
                       maps.push_back({{"name", m.name},
                                       {"places", m.places},
                                       {"traversals", m.traversals},
                                       {"model_compatible", m.compatible}});
                   Finish(request, reply, proto::MakeResponse(request, {{"maps", maps}}));
                 });
      return;
    case MessageType::kStats: return Finish(request, reply, proto::MakeResponse(request, Stats()));
    case MessageType::kUpload: return HandleUpload(std::move(request), std::move(h), std::move(reply));
    case MessageType::kQuery: return HandleQuery(std::move(request), std::move(h), std::move(reply));
    case MessageType::kDescribe: return HandleDescribe(std::move(request), std::move(reply));
    case MessageType::kQuerySequence: return HandleQuerySequence(std::move(request), std::move(h), std::move(reply));
    default:
      return Fail(
          request, reply, errc::kUnknownMessage, "unknown message type 0x" + [&] {
            char b[8];
            std::snprintf(b, sizeof b, "%02x", request.type);
            return std::string(b);
          }());
  }
}

void RequestHandler::DescribeImages(Frame request, Reply reply, std::vector<Slice> slices, DescribedThen then) {
  for (const auto& sl : slices)
    if (sl.size == 0) return Fail(request, reply, errc::kBadImage, "body is empty: send the encoded image bytes");
  OnWorkPool(
      std::move(request), std::move(reply),
      [this, slices = std::move(slices), then = std::move(then)](Frame& request, Reply& reply) {
        const bool one = slices.size() == 1;
        // A full queue would refuse these anyway: say so before decoding anything.
        if (pool_->queued() + slices.size() > options_.inference.queue_capacity)
          return Fail(request, reply, errc::kOverloaded, "inference queue is full; retry later");
        std::vector<std::vector<float>> inputs;
        int64_t pixels = 0;  // decoded by this request so far
        for (size_t i = 0; i < slices.size(); ++i) {
          const std::string frame = one ? std::string() : "frame " + std::to_string(i) + ": ";
          const char* data = request.body.data() + slices[i].offset;
          inference::ImageHeader header;
          std::string why;
          if (!InspectWithinLimits(data, slices[i].size, &header, &why))
            return Fail(request, reply, errc::kBadImage, frame + why);
          pixels += header.width * header.height;
          if (pixels > kMaxRequestPixelsFactor * options_.max_image_pixels)
            return Fail(request, reply, errc::kBadImage,
                        frame + "the request's images add up to more than " + std::to_string(kMaxRequestPixelsFactor) +
                            " x --max-image-pixels; send smaller frames");
          inputs.emplace_back();
          if (!DecodeForModel(data, slices[i].size, header, &inputs.back(), &why))
            return Fail(request, reply, errc::kBadImage, frame + why);
        }
        // Every image is submitted; the last answer (or refusal) finishes the request.
        struct Gather {
          Frame header_only;
          Reply reply;
          DescribedThen then;
          std::mutex mu;
          std::vector<inference::Description> out;
          size_t left = 0;
          std::string code, message;  // the first failure
        };
        auto g = std::make_shared<Gather>();
        g->header_only = Frame{request.type, request.flags, request.request_id, {}, {}};
        g->reply = std::move(reply);
        g->then = std::move(then);
        g->out.resize(inputs.size());
        g->left = inputs.size();
        auto done = [this, g](size_t i, const char* code, const std::string& message, inference::Description d) {
          bool last = false;
          {
            std::lock_guard<std::mutex> lock(g->mu);
            if (code && g->code.empty()) g->code = code, g->message = message;
            if (!code) g->out[i] = std::move(d);
            last = --g->left == 0;
          }
          if (!last) return;
          boost::asio::post(work_, [this, g]() {
            try {
              if (!g->code.empty()) return Fail(g->header_only, g->reply, g->code, g->message);
              g->then(std::move(g->out), g->reply);
            } catch (const std::exception& e) {
              if (g->reply) Fail(g->header_only, g->reply, errc::kInternal, std::string("internal error: ") + e.what());
            }
          });
        };
        for (size_t i = 0; i < inputs.size(); ++i) {
          bool queued =
              pool_->Submit(std::move(inputs[i]), [done, i](bool ok, inference::Description d, const std::string& err) {
                done(i, ok ? nullptr : errc::kInternal, err, std::move(d));
              });
          if (!queued) done(i, errc::kOverloaded, "inference queue is full; retry later", {});
        }
      });
}

bool RequestHandler::InspectWithinLimits(const char* data, size_t size, inference::ImageHeader* header,
                                         std::string* why) const {
  // Format and size from the header first: nothing is allocated for an image too large.
  if (!inference::InspectImage(data, size, header, why)) {
    *why = "body is " + *why;
    return false;
  }
  // Each side is checked first, so that the product cannot overflow.
  if (header->width > options_.max_image_pixels || header->height > options_.max_image_pixels ||
      header->width * header->height > options_.max_image_pixels) {
    *why = "image is " + std::to_string(header->width) + "x" + std::to_string(header->height) +
           " pixels; the limit is " + std::to_string(options_.max_image_pixels) + " (--max-image-pixels)";
    return false;
  }
  return true;
}

bool RequestHandler::DecodeForModel(const char* data, size_t size, const inference::ImageHeader& header,
                                    std::vector<float>* input, std::string* why) const {
  // A JPEG much larger than the network's input is decoded at 1/2, 1/4 or 1/8 scale by
  // libjpeg itself (DCT scaling), never below twice the input size: far cheaper than a full
  // decode, with the same Recall@1 (docs/benchmarks.md). Below 2x, Recall@1 dropped.
  const auto& spec = pool_->spec();
  int flags = cv::IMREAD_COLOR;
  if (options_.reduced_decode && header.format == "jpeg") {
    for (auto [f, flag] : {std::pair{8, cv::IMREAD_REDUCED_COLOR_8}, std::pair{4, cv::IMREAD_REDUCED_COLOR_4},
                           std::pair{2, cv::IMREAD_REDUCED_COLOR_2}})
      if (header.width / f >= 2 * spec.input_width && header.height / f >= 2 * spec.input_height) {
        flags = flag;
        break;
      }
  }
  cv::Mat image;
  try {
    image = cv::imdecode(cv::Mat(1, static_cast<int>(size), CV_8U, const_cast<char*>(data)), flags);
  } catch (const cv::Exception&) {
  }
  if (image.empty() || image.cols < 8 || image.rows < 8) {
    *why = image.empty() ? std::string("body does not decode as an image (") + inference::kAcceptedImageFormats + ")"
                         : std::string("image is smaller than 8x8 pixels");
    return false;
  }
  input->assign(spec.InputFloats(), 0.0f);
  inference::Preprocess(image, spec, input->data());
  return true;
}

bool RequestHandler::DescribeBlocking(const std::string& bytes, std::vector<float>* out, std::vector<float>* rerank,
                                      std::string* why) {
  // The same checks and decoding as an upload's, so re-described descriptors match new uploads'.
  inference::ImageHeader header;
  std::vector<float> input;
  if (!InspectWithinLimits(bytes.data(), bytes.size(), &header, why) ||
      !DecodeForModel(bytes.data(), bytes.size(), header, &input, why)) {
    *why = "kept image: " + *why;
    return false;
  }
  // Background work: wait for room in the queue rather than fail.
  for (;;) {
    if (draining_) {
      *why = "server is shutting down";
      return false;
    }
    auto result = std::make_shared<std::promise<std::pair<bool, inference::Description>>>();
    auto done = result->get_future();
    if (!pool_->Submit(input, [result](bool ok, inference::Description d, const std::string&) {
          result->set_value({ok, std::move(d)});
        })) {
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
      continue;
    }
    auto [ok, d] = done.get();
    if (!ok) {
      *why = "inference failed";
      return false;
    }
    *out = std::move(d.descriptor);
    *rerank = std::move(d.rerank);
    return true;
  }
}

void RequestHandler::DescribeThen(Frame request, Reply reply,
                                  std::function<void(inference::Description, Reply&)> then) {
  std::vector<Slice> whole{{0, request.body.size()}};
  DescribeImages(std::move(request), std::move(reply), std::move(whole),
                 [then = std::move(then)](std::vector<inference::Description> d, Reply& reply) {
                   then(std::move(d.front()), reply);
                 });
}

void RequestHandler::HandleUpload(Frame request, nlohmann::json h, Reply reply) {
  std::string why, map, traversal, name;
  int64_t seq = -1;
  double timestamp = NAN;
  if (!Required(h, "map", &map, &why) || !Required(h, "traversal", &traversal, &why) ||
      !Optional(h, "name", &name, &why) || !Optional(h, "seq", &seq, &why) ||
      !Optional(h, "timestamp", &timestamp, &why))
    return Fail(request, reply, errc::kBadRequest, why);
  auto meta_it = h.find("meta");
  if (meta_it != h.end() && !meta_it->is_null() && !meta_it->is_object())
    return Fail(request, reply, errc::kBadRequest, "field 'meta' must be a JSON object");
  const std::string meta_json = meta_it == h.end() || meta_it->is_null() ? "{}" : meta_it->dump();
  if (meta_json.size() > options_.max_meta_bytes)
    return Fail(request, reply, errc::kBadRequest,
                "field 'meta' is " + std::to_string(meta_json.size()) + " bytes as JSON; the limit is " +
                    std::to_string(options_.max_meta_bytes));
  if (!proto::IsValidName(traversal))
    return Fail(request, reply, errc::kBadRequest, "invalid traversal name (1-64 of A-Z a-z 0-9 _ . -)");
  if (!proto::IsValidPlaceName(name))
    return Fail(request, reply, errc::kBadRequest,
                "invalid place name: at most " + std::to_string(proto::kMaxPlaceNameBytes) +
                    " bytes of UTF-8 without control characters");
  const bool has_seq = h.contains("seq") && !h["seq"].is_null();
  if (has_seq && (seq < 0 || seq > proto::kMaxSeq))
    return Fail(request, reply, errc::kBadRequest, "field 'seq' must be between 0 and 2^53");
  Status s = registry_->CheckUsable(map);
  if (!s.ok) return Fail(request, reply, s);
  storage::PlaceRow place;
  place.traversal = traversal;
  place.seq = seq;
  place.name = name;
  if (!std::isnan(timestamp)) place.timestamp = timestamp;
  place.meta_json = meta_json;
  place.image_sha256 = Sha256Hex(request.body);
  auto respond = [this](const Frame& req, Reply& reply, const storage::PlaceRow& stored, bool duplicate) {
    nlohmann::json j = PlaceJson(stored);
    j["duplicate"] = duplicate;
    Finish(req, reply, proto::MakeResponse(req, j));
  };
  // A retry of a stored place is answered without inference.
  storage::PlaceRow stored;
  bool duplicate = false;
  s = registry_->CheckRetry(map, place, &stored, &duplicate);
  if (!s.ok) return Fail(request, reply, s);
  if (duplicate) return respond(request, reply, stored, true);
  const Frame req_copy_header{request.type, request.flags, request.request_id, {}, {}};
  // A map that keeps images stores the bytes with the place (one copy, only for such maps).
  std::shared_ptr<const std::string> image;
  if (registry_->KeepsImages(map)) image = std::make_shared<const std::string>(request.body);
  DescribeThen(std::move(request), std::move(reply),
               [this, req_copy_header, map, place, respond, image](inference::Description d, Reply& reply) mutable {
                 storage::PlaceRow stored;
                 bool duplicate = false;
                 const Status s =
                     registry_->AddPlace(map, place, d.descriptor, &stored, &duplicate, image.get(), &d.rerank);
                 if (!s.ok) return Fail(req_copy_header, reply, s);
                 respond(req_copy_header, reply, stored, duplicate);
               });
}

void RequestHandler::HandleQuery(Frame request, nlohmann::json h, Reply reply) {
  std::string why, map;
  QuerySpec spec;
  bool by_descriptor = false;
  double max_distance = -1;
  if (!Required(h, "map", &map, &why) || !Optional(h, "k", &spec.k, &why) ||
      !Optional(h, "exclude_traversals", &spec.exclude_traversals, &why) ||
      !Optional(h, "traversals", &spec.traversals, &why) || !Optional(h, "max_distance", &max_distance, &why) ||
      !Optional(h, "descriptor", &by_descriptor, &why) || !Optional(h, "rerank", &spec.rerank, &why) ||
      !Optional(h, "shortlist", &spec.shortlist, &why) || !ParseFilters(h, &spec, &why))
    return Fail(request, reply, errc::kBadRequest, why);
  if (spec.k < 1 || spec.k > options_.max_k)
    return Fail(request, reply, errc::kBadRequest, "k must be between 1 and " + std::to_string(options_.max_k));
  const bool shortlist_given = h.contains("shortlist") && !h["shortlist"].is_null();
  if (shortlist_given && (spec.shortlist < 1 || spec.shortlist > options_.max_k))
    return Fail(request, reply, errc::kBadRequest, "shortlist must be between 1 and " + std::to_string(options_.max_k));
  if (max_distance > 1e30) max_distance = -1;  // farther than any distance: no cut-off
  spec.max_distance = static_cast<float>(max_distance);
  const Status usable = registry_->CheckUsable(map);
  if (!usable.ok) return Fail(request, reply, usable);
  auto search = [this, map, spec](const Frame& req, inference::Description d, Reply& reply) {
    std::vector<Candidate> found;
    bool reranked = false;
    const Status s = registry_->Query(map, d.descriptor, spec, &found, &d.rerank, &reranked);
    if (!s.ok) return Fail(req, reply, s);
    nlohmann::json cands = nlohmann::json::array();
    for (const auto& c : found) {
      nlohmann::json j = PlaceJson(c.place);
      j["distance"] = c.distance;
      j["score"] = c.score;
      cands.push_back(std::move(j));
    }
    Finish(req, reply, proto::MakeResponse(req, {{"map", map}, {"reranked", reranked}, {"candidates", cands}}));
  };
  if (by_descriptor) {
    std::vector<float> d;
    if (!proto::DecodeDescriptor(request.body, &d))
      return Fail(request, reply, errc::kBadDescriptor, "descriptor body length is not a multiple of 4 bytes");
    for (float v : d)
      if (!std::isfinite(v)) return Fail(request, reply, errc::kBadDescriptor, "descriptor holds a non-finite value");
    OnWorkPool(std::move(request), std::move(reply), [d = std::move(d), search](Frame& request, Reply& reply) mutable {
      search(request, inference::Description{std::move(d), {}}, reply);
    });
    return;
  }
  const Frame header_only{request.type, request.flags, request.request_id, {}, {}};
  DescribeThen(std::move(request), std::move(reply), [header_only, search](inference::Description d, Reply& reply) {
    search(header_only, std::move(d), reply);
  });
}

void RequestHandler::HandleDescribe(Frame request, Reply reply) {
  const Frame header_only{request.type, request.flags, request.request_id, {}, {}};
  DescribeThen(std::move(request), std::move(reply), [this, header_only](inference::Description d, Reply& reply) {
    const int dim = static_cast<int>(d.descriptor.size());
    Finish(header_only, reply, proto::MakeResponse(header_only, {{"dim", dim}}, proto::EncodeDescriptor(d.descriptor)));
  });
}

void RequestHandler::HandleQuerySequence(Frame request, nlohmann::json h, Reply reply) {
  std::string why, map;
  SequenceSpec spec;
  spec.shortlist = options_.sequence_shortlist;
  std::vector<double> velocity{spec.min_velocity, spec.max_velocity};
  nlohmann::json frames;
  if (!Required(h, "map", &map, &why) || !Optional(h, "k", &spec.k, &why) ||
      !Optional(h, "exclude_traversals", &spec.exclude_traversals, &why) ||
      !Optional(h, "traversals", &spec.traversals, &why) || !Optional(h, "velocity", &velocity, &why) ||
      !Required(h, "frames", &frames, &why) || !ParseFilters(h, &spec, &why))
    return Fail(request, reply, errc::kBadRequest, why);
  if (spec.k < 1 || spec.k > options_.max_k)
    return Fail(request, reply, errc::kBadRequest, "k must be between 1 and " + std::to_string(options_.max_k));
  if (velocity.size() != 2 || velocity[0] < 0 || velocity[0] > velocity[1] || velocity[1] > kMaxVelocity)
    return Fail(request, reply, errc::kBadRequest,
                "field 'velocity' must be [min, max] places per frame with 0 <= min <= max <= " +
                    std::to_string(static_cast<int>(kMaxVelocity)));
  spec.min_velocity = velocity[0];
  spec.max_velocity = velocity[1];
  if (!frames.is_array() || frames.empty() || static_cast<int>(frames.size()) > options_.max_sequence)
    return Fail(request, reply, errc::kBadRequest,
                "field 'frames' must list 1 to " + std::to_string(options_.max_sequence) + " frames, oldest first");
  // The body holds the frames back to back: encoded images, or descriptors returned earlier.
  std::vector<Slice> images;
  std::vector<std::optional<std::vector<float>>> given(frames.size());
  size_t offset = 0;
  for (size_t i = 0; i < frames.size(); ++i) {
    const auto& f = frames[i];
    const std::string where = "frame " + std::to_string(i) + ": ";
    std::string type;
    int64_t bytes = -1;
    if (!f.is_object() || !Required(f, "type", &type, &why) || !Required(f, "bytes", &bytes, &why))
      return Fail(request, reply, errc::kBadRequest, where + (f.is_object() ? why : "must be an object {type, bytes}"));
    if (type != "image" && type != "descriptor")
      return Fail(request, reply, errc::kBadRequest, where + "type must be \"image\" or \"descriptor\"");
    if (bytes < 0 || static_cast<uint64_t>(bytes) > request.body.size() - offset)
      return Fail(request, reply, errc::kBadRequest,
                  where + "'bytes' runs past the body (" + std::to_string(request.body.size()) + " bytes)");
    const Slice slice{offset, static_cast<size_t>(bytes)};
    offset += slice.size;
    if (type == "image") {
      images.push_back(slice);
      continue;
    }
    std::vector<float> d;
    if (!proto::DecodeDescriptor(request.body.substr(slice.offset, slice.size), &d) || d.empty())
      return Fail(request, reply, errc::kBadDescriptor,
                  where + "descriptor length is not a positive multiple of 4 bytes");
    for (float v : d)
      if (!std::isfinite(v))
        return Fail(request, reply, errc::kBadDescriptor, where + "descriptor holds a non-finite value");
    given[i] = std::move(d);
  }
  if (offset != request.body.size())
    return Fail(request, reply, errc::kBadRequest,
                "the frames' bytes add up to " + std::to_string(offset) + ", the body has " +
                    std::to_string(request.body.size()));
  const Status usable = registry_->CheckUsable(map);
  if (!usable.ok) return Fail(request, reply, usable);
  auto search = [this, map, spec, given = std::move(given)](
                    const Frame& req, std::vector<inference::Description> described, Reply& reply) {
    std::vector<std::vector<float>> window;
    size_t next_described = 0;
    for (const auto& g : given) window.push_back(g ? *g : std::move(described[next_described++].descriptor));
    std::vector<SequenceCandidate> found;
    const Status s = registry_->QuerySequence(map, window, spec, &found);
    if (!s.ok) return Fail(req, reply, s);
    nlohmann::json cands = nlohmann::json::array();
    for (const auto& c : found) {
      nlohmann::json j = PlaceJson(c.place);
      j["distance"] = c.distance;
      j["sequence_score"] = c.score;
      j["velocity"] = c.velocity;
      j["frames_matched"] = c.frames_matched;
      cands.push_back(std::move(j));
    }
    std::vector<float> all;
    for (const auto& d : window) all.insert(all.end(), d.begin(), d.end());
    const int dim = static_cast<int>(window.front().size());
    Finish(req, reply,
           proto::MakeResponse(req,
                               {{"map", map},
                                {"frames", window.size()},
                                {"dim", dim},
                                {"velocity", {spec.min_velocity, spec.max_velocity}},
                                {"candidates", cands}},
                               proto::EncodeDescriptor(all)));
  };
  if (images.empty()) {
    OnWorkPool(std::move(request), std::move(reply),
               [search](Frame& request, Reply& reply) { search(request, {}, reply); });
    return;
  }
  const Frame header_only{request.type, request.flags, request.request_id, {}, {}};
  DescribeImages(std::move(request), std::move(reply), std::move(images),
                 [header_only, search](std::vector<inference::Description> d, Reply& reply) {
                   search(header_only, std::move(d), reply);
                 });
}

nlohmann::json RequestHandler::Stats() {
  auto ps = pool_->stats();
  nlohmann::json j;
  {
    std::lock_guard<std::mutex> lock(stats_mu_);
    j["requests"] = requests_;
    j["errors"] = errors_;
  }
  j["uptime_s"] = std::chrono::duration<double>(std::chrono::steady_clock::now() - started_).count();
  j["connections"] = {{"open", connections_.load()}, {"total", connections_total_.load()}};
  j["buffered_request_bytes"] = buffered_bytes_.load();
  j["queued_reply_bytes"] = queued_reply_bytes_.load();
  {
    // Resident memory of the process (Linux /proc), for load tests and operators.
    std::ifstream statm("/proc/self/statm");
    long pages_total = 0, pages_resident = 0;
    if (statm >> pages_total >> pages_resident) j["rss_bytes"] = int64_t(pages_resident) * sysconf(_SC_PAGESIZE);
  }
  j["inflight"] = inflight_.load() - 1;  // not counting this stats request
  j["inference"] = {{"images", ps.images},
                    {"batches", ps.batches},
                    {"mean_batch", ps.batches ? double(ps.images) / ps.batches : 0.0},
                    {"queued", ps.queued},
                    {"rejected_overloaded", ps.rejected},
                    {"failures", ps.failures},
                    {"workers", pool_->workers()},
                    {"engine", inference::EngineName(pool_->describer().engine())},
                    {"max_batch", options_.inference.max_batch}};
  j["maps"] = registry_->map_count();
  j["model"] = model_identity_;
  return j;
}

}  // namespace revisit::server
