#include "server/request_handler.h"

#include <algorithm>
#include <cmath>
#include <future>
#include <optional>
#include <thread>

#include <spdlog/spdlog.h>
#include <boost/asio/post.hpp>

#include "common/sha256.h"
#include "common/version.h"
#include "inference/image_decoder.h"
#include "inference/model_spec.h"
#include "proto/reply_json.h"
#include "server/errors.h"

namespace revisit::server {

using proto::Frame;
using proto::MessageType;
namespace errc = proto::errc;

namespace {

// A request with several images (a sequence) may decode this many times --max-image-pixels: 32
// frames of 1 megapixel, and about 2 s of decoding for the costliest accepted JPEGs (at 4, an
// attacker's four 16-megapixel 55-scan JPEGs in one sequence cost 4.5 s).
constexpr int64_t kMaxRequestPixelsFactor = 2;

}  // namespace

RequestHandler::RequestHandler(const ServerOptions& options, MapRegistry* registry, inference::BatchPool* pool,
                               std::string model_identity)
    : options_(options),
      registry_(registry),
      pool_(pool),
      model_identity_(std::move(model_identity)),
      limits_{options.max_k, options.max_sequence, options.max_meta_bytes},
      work_(static_cast<size_t>(std::max(1, options.work_threads))),
      decode_(static_cast<size_t>(std::max(1, options.work_threads))),
      store_(static_cast<size_t>(std::max(1, options.work_threads))) {}

RequestHandler::~RequestHandler() { StopWorkers(); }

void RequestHandler::StopWorkers() {
  {
    // From here on OnPool answers shutting_down instead of posting: work flows both ways between
    // the pools (an upload is hashed on the work pool, then decoded), so whichever is joined
    // first, the other could post into it once it has stopped, and that request would never be
    // answered.
    std::unique_lock<std::shared_mutex> lock(pools_mu_);
    pools_stopped_ = true;
  }
  decode_.join();
  work_.join();
  store_.join();
}

void RequestHandler::CountConnection(int delta) {
  connections_ += delta;
  if (delta > 0) connections_total_ += delta;
}

void RequestHandler::CountFramingError(const std::string& code) {
  std::lock_guard<std::mutex> lock(stats_mu_);
  ++errors_[code];
}

int RequestHandler::Drain(int grace_ms) {
  draining_ = true;
  auto deadline = std::chrono::steady_clock::now() + std::chrono::milliseconds(grace_ms);
  while (inflight_ > 0 && std::chrono::steady_clock::now() < deadline)
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  return inflight_;
}

bool RequestHandler::Ready(std::string* why) const {
  if (draining_) {
    *why = "shutting down";
    return false;
  }
  return true;
}

void RequestHandler::SetAuth(std::shared_ptr<const AuthTable> table) {
  std::lock_guard<std::mutex> lock(auth_mu_);
  auth_ = std::move(table);
}

bool RequestHandler::auth_enabled() {
  std::lock_guard<std::mutex> lock(auth_mu_);
  return auth_ != nullptr;
}

// ---- From a frame to its handler ----

void RequestHandler::Handle(Frame request, Session* session, Reply reply) {
  ++inflight_;
  Call call;
  call.type = request.type;
  call.id = request.request_id;
  // The reply also records the request's latency.
  call.reply = [this, inner = std::move(reply), type = std::string(proto::MessageName(request.type)),
                t0 = std::chrono::steady_clock::now()](Frame response) {
    Observe(type, std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
    inner(std::move(response));
  };
  try {
    Dispatch(std::move(request), session, call);
  } catch (const std::exception& e) {
    // Nothing a request does may take an I/O thread down with it.
    if (call.reply) Fail(call, errc::kInternal, std::string("internal error: ") + e.what());
  }
}

void RequestHandler::Dispatch(Frame request, Session* session, Call& call) {
  {
    std::lock_guard<std::mutex> lock(stats_mu_);
    ++requests_[proto::MessageName(request.type)];
  }
  if (draining_) return Fail(call, errc::kShuttingDown, "server is shutting down");
  const proto::Parsed<nlohmann::json> parsed =
      proto::ParseHeader(request, {options_.max_header_bytes, options_.max_json_depth});
  if (!parsed.ok()) return Fail(call, parsed.error());
  const nlohmann::json& h = *parsed;
  if (!Authorize(call, session, h)) return;
  auto body = [&] { return std::make_shared<const std::string>(std::move(request.body)); };
  switch (static_cast<MessageType>(request.type)) {
    case MessageType::kHello: return HandleHello(call, h, session);
    case MessageType::kCreateMap: return HandleCreateMap(call, h);
    case MessageType::kListMaps: return HandleListMaps(call, session->principal);
    case MessageType::kMapInfo: return HandleMapInfo(call, h);
    case MessageType::kDeleteMap: return HandleDeleteMap(call, h);
    case MessageType::kUpload: return HandleUpload(call, h, body());
    case MessageType::kQuery: return HandleQuery(call, h, body());
    case MessageType::kDescribe: return HandleDescribe(call, body());
    case MessageType::kStats: return HandleStats(call, session->principal.get());
    case MessageType::kDeletePlaces: return HandleDeletePlaces(call, h);
    case MessageType::kQuerySequence: return HandleQuerySequence(call, h, body());
    case MessageType::kRedescribeMap: return HandleRedescribeMap(call, h);
    case MessageType::kError: break;
  }
  char hex[8];
  std::snprintf(hex, sizeof hex, "%02x", request.type);
  Fail(call, errc::kUnknownMessage, std::string("unknown message type 0x") + hex);
}

void RequestHandler::Answer(Call& call, const nlohmann::json& header, std::string body) {
  call.reply(proto::MakeResponse(call.type, call.id, header, std::move(body)));
  call.reply = nullptr;  // answered: a later failure must not answer again
  --inflight_;
}

void RequestHandler::Fail(Call& call, const std::string& code, const std::string& message) {
  {
    std::lock_guard<std::mutex> lock(stats_mu_);
    ++errors_[code];
  }
  call.reply(proto::MakeError(call.id, code, message));
  call.reply = nullptr;
  --inflight_;
}

void RequestHandler::Fail(Call& call, const Status& status) {
  // The database's own words (its host, port, user, file) stay in the server's log.
  if (status.code() == StatusCode::kUnavailable || status.code() == StatusCode::kStorageError) {
    spdlog::error("{}: {}", proto::MessageName(call.type), status.message());
    return Fail(call, ProtoErrorCode(status.code(), call.type),
                status.code() == StatusCode::kUnavailable
                    ? "the server's database cannot be reached; retry later (the server's log says why)"
                    : "the server's database failed; nothing was changed (the server's log says why)");
  }
  Fail(call, ProtoErrorCode(status.code(), call.type), status.message());
}

void RequestHandler::OnWorkPool(Call call, std::function<void(Call&)> task) { OnPool(work_, std::move(call), std::move(task)); }
void RequestHandler::OnStorePool(Call call, std::function<void(Call&)> task) {
  OnPool(store_, std::move(call), std::move(task));
}

void RequestHandler::OnPool(boost::asio::thread_pool& pool, Call call, std::function<void(Call&)> task) {
  std::shared_lock<std::shared_mutex> lock(pools_mu_);
  if (pools_stopped_) {
    lock.unlock();
    return Fail(call, errc::kShuttingDown, "server is shutting down");
  }
  boost::asio::post(pool, [this, call = std::move(call), task = std::move(task)]() mutable {
    try {
      task(call);
    } catch (const std::exception& e) {
      // Whatever threw (allocation, a library), the request is answered and the pool lives on.
      if (call.reply) Fail(call, errc::kInternal, std::string("internal error: ") + e.what());
    }
  });
}

bool RequestHandler::Authorize(Call& call, Session* session, const nlohmann::json& h) {
  std::shared_ptr<const AuthTable> table;
  {
    std::lock_guard<std::mutex> lock(auth_mu_);
    table = auth_;
  }
  if (!table) {
    call.who = "(no auth)";
    return true;
  }
  const auto type = static_cast<MessageType>(call.type);
  if (type == MessageType::kHello) return true;  // hello authenticates (below)
  // A reloaded table: the session's token is looked up again (it may have been revoked).
  if (session->table != table) {
    session->principal = session->token.empty() ? nullptr : table->Find(session->token);
    session->table = table;
  }
  if (!session->principal) {
    ++session->auth_failures;
    WarnAuthFailure(std::string("unauthorized ") + proto::MessageName(call.type) + " (no valid token on this connection)");
    Fail(call, errc::kUnauthorized, "this server needs a token: send hello with \"token\" first");
    return false;
  }
  const Principal& p = *session->principal;
  call.who = p.name;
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
  spdlog::warn("forbidden: token '{}' ({}) may not send {}{}", p.name, RoleName(p.role), proto::MessageName(call.type),
               where);
  Fail(call, errc::kForbidden,
       std::string("token '") + p.name + "' (" + RoleName(p.role) + ") may not send " + proto::MessageName(call.type) +
           where);
  return false;
}

void RequestHandler::WarnAuthFailure(const std::string& line) {
  // A flood of failed hellos must not flood the log: at most kAuthWarningsPerWindow lines a
  // window, then one line that counts the rest.
  constexpr int kAuthWarningsPerWindow = 20;
  constexpr auto kWindow = std::chrono::seconds(10);
  std::lock_guard<std::mutex> lock(auth_log_mu_);
  const auto now = std::chrono::steady_clock::now();
  if (now - auth_log_window_ >= kWindow) {
    if (auth_log_suppressed_ > 0)
      spdlog::warn("{} more authentication failures in the last {} s were not logged", auth_log_suppressed_,
                   std::chrono::duration_cast<std::chrono::seconds>(now - auth_log_window_).count());
    auth_log_window_ = now;
    auth_log_lines_ = 0;
    auth_log_suppressed_ = 0;
  }
  if (auth_log_lines_++ < kAuthWarningsPerWindow)
    spdlog::warn("{}", line);
  else
    ++auth_log_suppressed_;
}

// ---- One function per message ----

void RequestHandler::HandleHello(Call& call, const nlohmann::json& h, Session* session) {
  proto::Parsed<proto::HelloRequest> parsed = proto::ParseHello(h);
  if (!parsed.ok()) return Fail(call, parsed.error());
  proto::HelloRequest req = std::move(parsed).value();
  std::shared_ptr<const AuthTable> table;
  {
    std::lock_guard<std::mutex> lock(auth_mu_);
    table = auth_;
  }
  std::string auth_info = "none";
  if (table) {
    // Without an auth file a token is accepted and ignored.
    auto p = req.token.empty() ? nullptr : table->Find(req.token);
    if (!p) {
      // A failed hello ends whatever an earlier one granted on this connection.
      session->token.clear();
      session->principal = nullptr;
      session->table = table;
      ++session->auth_failures;
      WarnAuthFailure(std::string("unauthorized hello: ") + (req.token.empty() ? "no token" : "unknown token"));
      return Fail(call, errc::kUnauthorized,
                  req.token.empty() ? "this server needs a token in hello" : "the token is not valid here");
    }
    session->token = req.token;
    session->table = table;
    session->principal = p;
    auth_info = "token";
  }
  const auto& spec = pool_->spec();
  Answer(call, proto::ToJson(proto::HelloReply{
                   "revisitd",
                   REVISIT_VERSION,
                   proto::kVersion,
                   auth_info,
                   static_cast<int64_t>(options_.max_frame_bytes),
                   {model_identity_, spec.architecture, spec.descriptor_dim, spec.input_width, spec.input_height}}));
}

void RequestHandler::HandleCreateMap(Call& call, const nlohmann::json& h) {
  proto::Parsed<proto::MapRequest> parsed = proto::ParseCreateMap(h);
  if (!parsed.ok()) return Fail(call, parsed.error());
  proto::MapRequest req = std::move(parsed).value();
  OnStorePool(std::move(call), [this, req](Call& call) {
    if (const Status s = registry_->Create(req.map, req.keep_images); !s.ok()) return Fail(call, s);
    spdlog::info("map '{}' created (token {})", req.map, call.who);
    Answer(call, proto::ToJson(proto::CreateMapReply{req.map}));
  });
}

void RequestHandler::HandleDeleteMap(Call& call, const nlohmann::json& h) {
  proto::Parsed<proto::MapRequest> parsed = proto::ParseMapRequest(h);
  if (!parsed.ok()) return Fail(call, parsed.error());
  proto::MapRequest req = std::move(parsed).value();
  OnStorePool(std::move(call), [this, req](Call& call) {
    if (const Status s = registry_->Delete(req.map); !s.ok()) return Fail(call, s);
    spdlog::info("map '{}' deleted (token {})", req.map, call.who);
    Answer(call, proto::ToJson(proto::DeleteMapReply{req.map}));
  });
}

void RequestHandler::HandleMapInfo(Call& call, const nlohmann::json& h) {
  proto::Parsed<proto::MapRequest> parsed = proto::ParseMapRequest(h);
  if (!parsed.ok()) return Fail(call, parsed.error());
  proto::MapRequest req = std::move(parsed).value();
  OnStorePool(std::move(call), [this, req](Call& call) {
    proto::MapInfoReply info;
    if (const Status s = registry_->Info(req.map, &info); !s.ok()) return Fail(call, s);
    Answer(call, proto::ToJson(info));
  });
}

void RequestHandler::HandleRedescribeMap(Call& call, const nlohmann::json& h) {
  proto::Parsed<proto::MapRequest> parsed = proto::ParseMapRequest(h);
  if (!parsed.ok()) return Fail(call, parsed.error());
  proto::MapRequest req = std::move(parsed).value();
  OnStorePool(std::move(call), [this, req](Call& call) {
    int64_t total = 0;
    const Status s = registry_->Redescribe(
        req.map,
        [this](const std::string& image, std::vector<float>* out, std::vector<float>* rerank, std::string* why) {
          return DescribeBlocking(image, out, rerank, why);
        },
        &total);
    if (!s.ok()) return Fail(call, s);
    spdlog::info("map '{}': re-describe started (token {})", req.map, call.who);
    Answer(call, proto::ToJson(proto::RedescribeMapReply{req.map, total}));
  });
}

void RequestHandler::HandleListMaps(Call& call, std::shared_ptr<const Principal> principal) {
  OnWorkPool(std::move(call), [this, principal](Call& call) {
    proto::ListMapsReply reply;
    for (const auto& m : registry_->Summaries())
      if (!principal || principal->CanSee(m.name))  // with authentication: the token's maps only
        reply.maps.push_back({m.name, static_cast<int64_t>(m.places), static_cast<int64_t>(m.traversals), m.compatible});
    Answer(call, proto::ToJson(reply));
  });
}

void RequestHandler::HandleStats(Call& call, const Principal* principal) { Answer(call, proto::ToJson(Stats(principal))); }

void RequestHandler::HandleDeletePlaces(Call& call, const nlohmann::json& h) {
  proto::Parsed<proto::DeletePlacesRequest> parsed = proto::ParseDeletePlaces(h);
  if (!parsed.ok()) return Fail(call, parsed.error());
  proto::DeletePlacesRequest req = std::move(parsed).value();
  OnStorePool(std::move(call), [this, req](Call& call) {
    int64_t deleted = 0;
    std::optional<std::string> unmatched;  // no such traversal or seq in the map
    if (const Status s = registry_->DeletePlaces(req.map, req.traversal, req.seq, &deleted, &unmatched); !s.ok())
      return Fail(call, s);
    if (unmatched) return Fail(call, errc::kUnknownPlace, *unmatched);
    spdlog::info("map '{}': delete_places of traversal '{}'{} by token {}", req.map, req.traversal,
                 req.seq ? " seq " + std::to_string(*req.seq) : std::string(), call.who);
    Answer(call, proto::ToJson(proto::DeletePlacesReply{req.map, req.traversal, deleted}));
  });
}

// upload, in order: parse and check the map (on the strand: cheap); hash the image and look for a
// retry of a stored place (on the work pool: a hash of up to --max-frame-bytes, and the map's
// places in memory); describe; store (on the store pool, with the image itself where the map
// keeps images); reply.
void RequestHandler::HandleUpload(Call& call, const nlohmann::json& h, Body body) {
  proto::Parsed<proto::UploadRequest> parsed = proto::ParseUpload(h, limits_);
  if (!parsed.ok()) return Fail(call, parsed.error());
  if (const Status s = registry_->CheckUsable(parsed->map); !s.ok()) return Fail(call, s);
  OnWorkPool(std::move(call), [this, req = std::move(parsed).value(), body](Call& call) {
    UploadUnlessRetry(call, req, body);
  });
}

void RequestHandler::UploadUnlessRetry(Call& call, const proto::UploadRequest& req, Body body) {
  storage::PlaceRow place;
  place.traversal = req.traversal;
  place.seq = req.seq.value_or(-1);
  place.name = req.name;
  place.timestamp = req.timestamp;
  place.meta_json = req.meta_json;
  place.image_sha256 = Sha256Hex(*body);
  // A retry of a stored place is answered without inference.
  storage::PlaceRow stored;
  bool duplicate = false;
  if (const Status s = registry_->CheckRetry(req.map, place, &stored, &duplicate); !s.ok()) return Fail(call, s);
  if (duplicate) return AnswerUpload(call, stored, true);
  // Only a map that keeps images holds on to the bytes until the place is stored.
  const Body image = registry_->KeepsImages(req.map) ? body : nullptr;
  DescribeImages(
      std::move(call), body, {{0, body->size()}},
      [this, map = req.map, place = std::move(place), image](std::vector<inference::Description> d, Call& call) {
        StoreUpload(call, map, place, image, d.front());
      },
      &store_);
}

void RequestHandler::StoreUpload(Call& call, const std::string& map, const storage::PlaceRow& place, const Body& image,
                                 const inference::Description& described) {
  // A kept image is the image's own bytes, not whatever was appended to it.
  std::string kept;
  if (image) {
    inference::DecodedImage extent;
    if (Status s =
            inference::InspectEncodedImage(image->data(), image->size(), DecodeOptionsForModel().limits, &extent);
        !s.ok())
      return Fail(call, errc::kBadImage, ForClient(s).message());
    kept.assign(image->data(), extent.encoded_size);
  }
  storage::PlaceRow stored;
  bool duplicate = false;
  const Status s = registry_->AddPlace(map, place, described.descriptor, &stored, &duplicate, image ? &kept : nullptr,
                                       &described.rerank);
  if (!s.ok()) return Fail(call, s);
  AnswerUpload(call, stored, duplicate);
}

void RequestHandler::AnswerUpload(Call& call, const storage::PlaceRow& stored, bool duplicate) {
  Answer(call, proto::ToJson(proto::UploadReply{PlaceOf(stored), duplicate}));
}

namespace {
// A reply's confidence in its best candidate, where the model is calibrated for the answer.
std::optional<proto::Confidence> ConfidenceOf(const std::optional<Confidence>& c) {
  if (!c) return std::nullopt;
  return proto::Confidence{c->probability, c->accept};
}
}  // namespace

// query, in order: parse and check the map (on the strand); describe the image (or take the
// descriptor the body holds); search; reply.
void RequestHandler::HandleQuery(Call& call, const nlohmann::json& h, Body body) {
  proto::Parsed<proto::QueryRequest> parsed = proto::ParseQuery(h, limits_);
  if (!parsed.ok()) return Fail(call, parsed.error());
  proto::QueryRequest req = std::move(parsed).value();
  if (const Status s = registry_->CheckUsable(req.map); !s.ok()) return Fail(call, s);
  QuerySpec spec;
  spec.k = req.k;
  spec.filters = std::move(req.filters);
  spec.max_distance = req.max_distance ? static_cast<float>(*req.max_distance) : -1.0f;
  spec.rerank = req.rerank;
  spec.shortlist = req.shortlist.value_or(0);
  if (req.by_descriptor) {
    proto::Parsed<std::vector<float>> d = proto::ParseDescriptorBody(*body);
    if (!d.ok()) return Fail(call, d.error());
    return OnWorkPool(std::move(call), [this, map = req.map, spec, d = std::move(d).value()](Call& call) mutable {
      SearchAndAnswer(call, map, spec, inference::Description{std::move(d), {}});
    });
  }
  DescribeImages(std::move(call), body, {{0, body->size()}},
                 [this, map = req.map, spec](std::vector<inference::Description> d, Call& call) {
                   SearchAndAnswer(call, map, spec, std::move(d.front()));
                 });
}

void RequestHandler::SearchAndAnswer(Call& call, const std::string& map, const QuerySpec& spec,
                                     inference::Description d) {
  std::vector<Candidate> found;
  bool reranked = false;
  std::optional<Confidence> confidence;
  if (const Status s = registry_->Query(map, d.descriptor, spec, &found, &d.rerank, &reranked, &confidence); !s.ok())
    return Fail(call, s);
  proto::QueryReply reply{map, reranked, {}, ConfidenceOf(confidence)};
  for (const auto& c : found) reply.candidates.push_back({PlaceOf(c.place), c.distance, c.score});
  Answer(call, proto::ToJson(reply));
}

void RequestHandler::HandleDescribe(Call& call, Body body) {
  DescribeImages(std::move(call), body, {{0, body->size()}}, [this](std::vector<inference::Description> d, Call& call) {
    const int dim = static_cast<int>(d.front().descriptor.size());
    Answer(call, proto::ToJson(proto::DescribeReply{dim}), proto::EncodeDescriptor(d.front().descriptor));
  });
}

// query_sequence, in order: parse and check the map (on the strand); describe the frames sent as
// images; build the window (the other frames came as descriptors, with their second stages);
// search; reply with every frame's descriptor (and second stage, when asked) for the client's
// next window.
void RequestHandler::HandleQuerySequence(Call& call, const nlohmann::json& h, Body body) {
  proto::Parsed<proto::QuerySequenceRequest> parsed = proto::ParseQuerySequence(h, *body, limits_);
  if (!parsed.ok()) return Fail(call, parsed.error());
  auto req = std::make_shared<proto::QuerySequenceRequest>(std::move(parsed).value());
  if (const Status s = registry_->CheckUsable(req->map); !s.ok()) return Fail(call, s);
  std::vector<Slice> images;
  for (const auto& f : req->frames)
    if (f.image) images.push_back({f.offset, f.size});
  if (images.empty())
    return OnWorkPool(std::move(call), [this, req](Call& call) { SequenceSearchAndAnswer(call, *req, {}); });
  DescribeImages(std::move(call), body, std::move(images),
                 [this, req](std::vector<inference::Description> described, Call& call) {
                   SequenceSearchAndAnswer(call, *req, std::move(described));
                 });
}

void RequestHandler::SequenceSearchAndAnswer(Call& call, proto::QuerySequenceRequest& req,
                                             std::vector<inference::Description> described) {
  std::vector<SequenceFrame> window;
  size_t next_described = 0;
  for (size_t i = 0; i < req.frames.size(); ++i) {
    proto::SequenceFrame& frame = req.frames[i];
    SequenceFrame w;
    if (frame.image) {
      inference::Description& d = described[next_described++];
      w.descriptor = std::move(d.descriptor);
      if (!d.rerank.empty()) w.second = index::Quantize(d.rerank.data(), d.rerank.size());
    } else {
      w.descriptor = std::move(frame.descriptor);
      if (!frame.second_stage.empty()) {
        index::QuantizedVector q;
        if (!registry_->DecodeSecondStage(frame.second_stage, &q))
          return Fail(call, errc::kBadDescriptor,
                      "frame " + std::to_string(i) +
                          ": its second stage is not one of the running model's (send the frame back as the "
                          "reply returned it, or as an image)");
        w.second = std::move(q);
      }
    }
    window.push_back(std::move(w));
  }
  SequenceSpec spec;
  spec.k = req.k;
  spec.filters = req.filters;
  spec.min_velocity = req.min_velocity;
  spec.max_velocity = req.max_velocity;
  spec.shortlist = options_.sequence_shortlist;
  SequenceAnswer found;
  if (const Status s = registry_->QuerySequence(req.map, window, spec, &found); !s.ok()) return Fail(call, s);
  proto::QuerySequenceReply reply;
  reply.map = req.map;
  reply.frames = static_cast<int64_t>(window.size());
  reply.dim = static_cast<int>(window.front().descriptor.size());
  reply.min_velocity = spec.min_velocity;
  reply.max_velocity = spec.max_velocity;
  reply.fused_frames = found.fused_frames;
  for (const auto& c : found.candidates)
    reply.candidates.push_back({PlaceOf(c.place), c.distance, c.score, c.velocity, c.frames_matched});
  reply.confidence = ConfidenceOf(found.confidence);
  // The body: each frame as the client sends it back next time, listed in "returned".
  std::string body;
  for (const auto& w : window) {
    const std::string d = proto::EncodeDescriptor(w.descriptor);
    body += d;
    std::string second;
    if (req.second_stage && w.second) second = registry_->EncodeSecondStage(*w.second);
    body += second;
    reply.returned.push_back({static_cast<int64_t>(d.size() + second.size()), static_cast<int64_t>(second.size())});
  }
  Answer(call, proto::ToJson(reply), std::move(body));
}

// ---- Images: decoding within limits, then inference ----

void RequestHandler::DescribeImages(Call call, Body body, std::vector<Slice> slices, DescribedThen then,
                                    boost::asio::thread_pool* then_pool) {
  for (const auto& sl : slices)
    if (sl.size == 0) return Fail(call, errc::kBadImage, "body is empty: send the encoded image bytes");
  // Decoding has threads of its own: requests that decode nothing (map_info, list_maps, queries by
  // descriptor) never wait behind another client's images.
  OnPool(
      decode_, std::move(call),
      [this, body = std::move(body), slices = std::move(slices), then = std::move(then), then_pool](Call& call) {
        const bool one = slices.size() == 1;
        // A full queue would refuse these anyway: say so before decoding anything.
        if (pool_->queued() + slices.size() > options_.inference.queue_capacity)
          return Fail(call, errc::kOverloaded, "inference queue is full; retry later");
        auto frame = [one](size_t i) { return one ? std::string() : "frame " + std::to_string(i) + ": "; };
        // Every header (and JPEG marker walk) first, cheap: a request over its limits costs no decoding.
        const inference::DecodeLimits limits = DecodeOptionsForModel().limits;
        int64_t pixels = 0;
        for (size_t i = 0; i < slices.size(); ++i) {
          inference::DecodedImage inspected;
          if (Status s = inference::InspectEncodedImage(body->data() + slices[i].offset, slices[i].size, limits,
                                                        &inspected);
              !s.ok())
            return Fail(call, errc::kBadImage, frame(i) + ForClient(s).message());
          pixels += inspected.header.width * inspected.header.height;
          if (pixels > kMaxRequestPixelsFactor * options_.max_image_pixels)
            return Fail(call, errc::kBadImage,
                        frame(i) + "the request's images add up to more than " +
                            std::to_string(kMaxRequestPixelsFactor) + " x --max-image-pixels; send smaller frames");
        }
        std::vector<std::vector<float>> inputs(slices.size());
        for (size_t i = 0; i < slices.size(); ++i) {
          if (Status s = DecodeForModel(body->data() + slices[i].offset, slices[i].size, &inputs[i]); !s.ok())
            return Fail(call, errc::kBadImage, frame(i) + s.message());
        }
        // Every image is submitted; the last answer (or refusal) finishes the request.
        struct Gather {
          Call call;
          DescribedThen then;
          std::mutex mu;
          std::vector<inference::Description> out;
          size_t left = 0;
          std::string code, message;  // the first failure
        };
        auto g = std::make_shared<Gather>();
        g->call = std::move(call);
        g->then = std::move(then);
        g->out.resize(inputs.size());
        g->left = inputs.size();
        auto done = [this, g, then_pool](size_t i, const char* code, const std::string& message,
                                         inference::Description d) {
          bool last = false;
          {
            std::lock_guard<std::mutex> lock(g->mu);
            if (code && g->code.empty()) g->code = code, g->message = message;
            if (!code) g->out[i] = std::move(d);
            last = --g->left == 0;
          }
          if (!last) return;
          // On to the worker pool (or `then_pool`), whose one catch answers whatever `then` throws.
          OnPool(then_pool ? *then_pool : work_, std::move(g->call), [this, g](Call& call) {
            if (!g->code.empty()) return Fail(call, g->code, g->message);
            g->then(std::move(g->out), call);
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

inference::DecodeOptions RequestHandler::DecodeOptionsForModel() const {
  inference::DecodeOptions o;
  o.limits.max_pixels = options_.max_image_pixels;
  o.limits.max_jpeg_scans = options_.max_jpeg_scans;
  o.limits.max_pixels_name = "--max-image-pixels";
  o.limits.max_jpeg_scans_name = "--max-jpeg-scans";
  // A JPEG much larger than the network's input is decoded at 1/2, 1/4 or 1/8 scale by
  // libjpeg itself (DCT scaling), never below twice the input size: far cheaper than a full
  // decode, with the same Recall@1 (docs/benchmarks.md). Below 2x, Recall@1 dropped.
  if (options_.reduced_decode) {
    o.reduce_to_width = pool_->spec().input_width;
    o.reduce_to_height = pool_->spec().input_height;
  }
  return o;
}

Status RequestHandler::ForClient(Status s) {
  s = Status::Error(s.code(), "body is " + s.message());  // the decoder's refusals name the image ("an image of ...")
  return s;
}

Status RequestHandler::DecodeForModel(const char* data, size_t size, std::vector<float>* input) const {
  inference::DecodedImage image;
  if (Status s = inference::DecodeImage(data, size, DecodeOptionsForModel(), &image); !s.ok()) return ForClient(s);
  input->assign(pool_->spec().InputFloats(), 0.0f);
  inference::Preprocess(image.bgr, pool_->spec(), input->data());
  return Status::Ok();
}

bool RequestHandler::DescribeBlocking(const std::string& bytes, std::vector<float>* out, std::vector<float>* rerank,
                                      std::string* why) {
  // The same checks and decoding as an upload's, so re-described descriptors match new uploads'.
  std::vector<float> input;
  if (Status s = DecodeForModel(bytes.data(), bytes.size(), &input); !s.ok()) {
    *why = "kept image: " + s.message();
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

}  // namespace revisit::server
