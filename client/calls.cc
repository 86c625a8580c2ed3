// The typed calls: each request's header built from its options, sent (one at a time, or
// pipelined), and its reply read as proto/replies.h types it.
#include <map>
#include <tuple>

#include "client/client_impl.h"
#include "client/raw_call.h"
#include "client/replies.h"

namespace revisit::client {

using proto::MessageType;



namespace {

void AddFilter(nlohmann::json& h, const PlaceFilter& f) {
  if (!f.exclude_traversals.empty()) h["exclude_traversals"] = f.exclude_traversals;
  if (!f.traversals.empty()) h["traversals"] = f.traversals;
  if (f.near) {
    h["near"] = f.near->lat_lon ? nlohmann::json{{"lat", f.near->x}, {"lon", f.near->y}, {"radius", f.near->radius}}
                                : nlohmann::json{{"x", f.near->x}, {"y", f.near->y}, {"radius", f.near->radius}};
  }
  if (f.time_from || f.time_to) {
    h["time"] = nlohmann::json::object();
    if (f.time_from) h["time"]["from"] = *f.time_from;
    if (f.time_to) h["time"]["to"] = *f.time_to;
  }
}

nlohmann::json QueryHeader(const std::string& map, const QueryOptions& o) {
  nlohmann::json h = {{"map", map}, {"k", o.k}};
  AddFilter(h, o.filter);
  if (o.max_distance) h["max_distance"] = *o.max_distance;
  if (!o.rerank) h["rerank"] = false;
  if (o.shortlist) h["shortlist"] = *o.shortlist;
  return h;
}

nlohmann::json UploadHeader(const std::string& map, const PlaceUpload& p) {
  // Meta that is not JSON is sent as a string: the server's bad_request names the field, for that
  // upload alone (in UploadMany too). Empty text is no meta.
  nlohmann::json meta = p.meta.empty() ? nlohmann::json::object()
                                       : nlohmann::json::parse(p.meta, nullptr, /*allow_exceptions=*/false);
  if (meta.is_discarded()) meta = "(meta that is not JSON text)";  // not the text itself: it may not be UTF-8
  nlohmann::json h = {{"map", map}, {"traversal", p.traversal}, {"name", p.name}, {"meta", meta}};
  if (p.seq) h["seq"] = *p.seq;
  if (p.timestamp) h["timestamp"] = *p.timestamp;
  return h;
}

// Whether a request that may have reached the server may be sent again (to it or a replica):
// reads, and uploads with a seq (a repeat is recognised as a duplicate).
bool Resendable(uint8_t type, const nlohmann::json& header) {
  switch (static_cast<MessageType>(type)) {
    case MessageType::kHello:
    case MessageType::kListMaps:
    case MessageType::kMapInfo:
    case MessageType::kStats:
    case MessageType::kQuery:
    case MessageType::kDescribe:
    case MessageType::kQuerySequence: return true;
    case MessageType::kUpload: {
      auto seq = header.find("seq");
      return seq != header.end() && seq->is_number_integer() && seq->get<int64_t>() >= 0;
    }
    default: return false;
  }
}


// One call whose reply is read as `Reply`: {the reply, its body}.
template <typename Reply>
std::pair<Reply, std::string> Read(Connection& m, MessageType type, const nlohmann::json& header,
                                   const std::string& body = {}) {
  auto [h, reply_body] = Call(m, uint8_t(type), header, body);
  return {ReadReply<Reply>(h, uint8_t(type)), std::move(reply_body)};
}

}  // namespace

void Client::SetOverloadRetries(int retries) { impl_->overload_retries = std::max(0, retries); }

Client::Client(const std::string& host, uint16_t port, const TlsOptions& tls, const std::string& token,
               const ClientOptions& options)
    : Client(std::vector<ServerAddress>{{host, port}}, tls, token, options) {}

Client::Client(std::vector<ServerAddress> servers, const TlsOptions& tls, const std::string& token,
               const ClientOptions& options)
    : impl_(std::make_unique<Connection>()) {
  if (servers.empty()) throw ClientError("bad_request", "no server to connect to");
  if (!(options.timeout_s > 0 && options.timeout_s <= kMaxCallTimeoutS))  // NaN too
    throw ClientError("bad_request", "a call's deadline (timeout_s) must be more than 0 and at most " +
                                         std::to_string(static_cast<int>(kMaxCallTimeoutS)) + " s");
  if (options.max_reply_bytes < kMinReplyBytes || options.max_reply_bytes > kMaxReplyFrameBytes)
    throw ClientError("bad_request", "max_reply_bytes must be between " + std::to_string(kMinReplyBytes) + " and " +
                                         std::to_string(kMaxReplyFrameBytes));
  impl_->options = options;
  impl_->servers = std::move(servers);
  impl_->tls_options = tls;
  impl_->token = token;
  impl_->ConnectAny(0);
}

std::string Client::server() const { return impl_->Where(); }

Client::~Client() = default;
Client::Client(Client&&) noexcept = default;
Client& Client::operator=(Client&&) noexcept = default;

std::pair<nlohmann::json, std::string> RawCall(Client& client, uint8_t type, const nlohmann::json& header,
                                               const std::string& body) {
  return Call(ClientAccess::Of(client), type, header, body);
}

std::pair<nlohmann::json, std::string> Call(Connection& m, uint8_t type, const nlohmann::json& header,
                                            const std::string& body) {
  int drops = 0;
  m.Arm();  // one deadline for the whole call, resends after a failover included
  for (;;) {
    m.ReplaceIfClosed(&drops);
    bool sent = false;
    try {
      const uint32_t id = m.Send(type, header, body);
      sent = true;
      proto::Frame f;
      do f = m.Receive();
      while (f.request_id != id && !(IsError(f) && f.request_id == 0));  // skips stale answers
      if (IsError(f)) {
        auto [code, message] = ErrorOf(f);
        // The server is stopping and did nothing with the request: a replica takes it.
        if (m.failover() && f.request_id == id && code == proto::errc::kShuttingDown) {
          m.Failover(&drops);
          continue;
        }
        throw ClientError(code, message);
      }
      return {ReplyHeader(f, type), std::move(f.body)};
    } catch (const ClientError& e) {
      if (!m.failover() || e.code() != kConnectionLost) throw;
      const std::string where = m.Where();
      m.Failover(&drops);
      if (sent && !Resendable(type, header))
        throw ClientError(kConnectionFailed, where + " dropped the connection before answering a " +
                                                 proto::MessageName(type) +
                                                 " request; it is not resent, as it may have been done (now "
                                                 "connected to " +
                                                 m.Where() + ")");
    }
  }
}

ServerHello Client::Hello(const std::string& client_name) {
  nlohmann::json h = {{"client", client_name}, {"protocol", proto::kVersion}};
  if (!impl_->token.empty()) h["token"] = impl_->token;
  ServerHello hello = Read<proto::HelloReply>(*impl_, MessageType::kHello, h).first;
  impl_->LearnLimits(hello.max_frame_bytes);
  return hello;
}
void Client::CreateMap(const std::string& map, bool keep_images) {
  nlohmann::json h = {{"map", map}};
  if (keep_images) h["keep_images"] = true;
  Read<proto::CreateMapReply>(*impl_, MessageType::kCreateMap, h);
}
int64_t Client::RedescribeMap(const std::string& map) {
  return Read<proto::RedescribeMapReply>(*impl_, MessageType::kRedescribeMap, {{"map", map}}).first.total;
}
void Client::DeleteMap(const std::string& map) { Read<proto::DeleteMapReply>(*impl_, MessageType::kDeleteMap, {{"map", map}}); }
std::vector<MapListing> Client::ListMaps() {
  return Read<proto::ListMapsReply>(*impl_, MessageType::kListMaps, nlohmann::json::object()).first.maps;
}
MapDetails Client::MapInfo(const std::string& map) {
  return Read<proto::MapInfoReply>(*impl_, MessageType::kMapInfo, {{"map", map}}).first;
}
ServerStats Client::Stats() {
  return Read<proto::StatsReply>(*impl_, MessageType::kStats, nlohmann::json::object()).first;
}

int64_t Client::DeletePlaces(const std::string& map, const std::string& traversal, std::optional<int64_t> seq) {
  nlohmann::json h = {{"map", map}, {"traversal", traversal}};
  if (seq) h["seq"] = *seq;
  return Read<proto::DeletePlacesReply>(*impl_, MessageType::kDeletePlaces, h).first.deleted;
}

UploadedPlace Client::Upload(const std::string& map, const PlaceUpload& p) {
  return UploadedOf(Read<proto::UploadReply>(*impl_, MessageType::kUpload, UploadHeader(map, p), p.image).first);
}

void Client::UploadMany(const std::string& map, size_t count, const std::function<PlaceUpload(size_t)>& next,
                        const std::function<void(size_t, const UploadResult&)>& done, int window) {
  std::map<size_t, PlaceUpload> unanswered;  // kept for resends
  impl_->Pipeline(
      count, window,
      [&](size_t i) {
        auto it = unanswered.find(i);
        if (it == unanswered.end()) it = unanswered.emplace(i, next(i)).first;
        const PlaceUpload& p = it->second;
        return impl_->Send(uint8_t(MessageType::kUpload), UploadHeader(map, p), p.image);
      },
      [&](size_t i, const proto::Frame& f) {
        unanswered.erase(i);
        UploadResult r;
        if (IsError(f)) {
          std::tie(r.error_code, r.error_message) = ErrorOf(f);
        } else {
          try {
            static_cast<UploadedPlace&>(r) = UploadedOf(ReadReply<proto::UploadReply>(
                ReplyHeader(f, uint8_t(MessageType::kUpload)), uint8_t(MessageType::kUpload)));
            r.ok = true;
          } catch (const ClientError& e) {  // a malformed reply: this place's outcome is unknown
            r.error_code = e.code();
            r.error_message = e.what();
          }
        }
        done(i, r);
      },
      [&](size_t i) { return unanswered.at(i).seq.has_value(); });
}

std::vector<Candidate> Client::Query(const std::string& map, const std::string& image, const QueryOptions& o) {
  return CandidatesOf(Read<proto::QueryReply>(*impl_, MessageType::kQuery, QueryHeader(map, o), image).first);
}

std::vector<Candidate> Client::QueryDescriptor(const std::string& map, const std::vector<float>& d,
                                               const QueryOptions& o) {
  nlohmann::json h = QueryHeader(map, o);
  h["descriptor"] = true;
  return CandidatesOf(Read<proto::QueryReply>(*impl_, MessageType::kQuery, h, proto::EncodeDescriptor(d)).first);
}

std::vector<QueryResult> Client::QueryMany(const std::string& map, size_t count,
                                           const std::function<std::string(size_t)>& image, const QueryOptions& o,
                                           int window) {
  std::vector<QueryResult> out(count);
  const nlohmann::json h = QueryHeader(map, o);
  impl_->Pipeline(
      count, window, [&](size_t i) { return impl_->Send(uint8_t(MessageType::kQuery), h, image(i)); },
      [&](size_t i, const proto::Frame& f) {
        QueryResult& r = out[i];
        if (IsError(f)) {
          std::tie(r.error_code, r.error_message) = ErrorOf(f);
          return;
        }
        try {
          r.candidates = CandidatesOf(
              ReadReply<proto::QueryReply>(ReplyHeader(f, uint8_t(MessageType::kQuery)), uint8_t(MessageType::kQuery)));
          r.ok = true;
        } catch (const ClientError& e) {  // a malformed reply: this query's failure alone
          r.error_code = e.code();
          r.error_message = e.what();
        }
      },
      [](size_t) { return true; });
  return out;
}

std::vector<float> Client::Describe(const std::string& image) {
  auto [reply, body] = Read<proto::DescribeReply>(*impl_, MessageType::kDescribe, nlohmann::json::object(), image);
  return DescriptorOf(reply, body);
}

SequenceResult Client::QuerySequence(const std::string& map, const std::vector<SequenceFrame>& frames,
                                     const SequenceOptions& o) {
  nlohmann::json list = nlohmann::json::array();
  std::string body;
  for (const auto& f : frames) {
    if (f.descriptor.empty()) {
      list.push_back({{"type", "image"}, {"bytes", f.image.size()}});
      body += f.image;
      continue;
    }
    const std::string d = proto::EncodeDescriptor(f.descriptor);
    if (f.second_stage.empty())
      list.push_back({{"type", "descriptor"}, {"bytes", d.size()}});
    else
      list.push_back({{"type", "described"},
                      {"bytes", d.size() + f.second_stage.size()},
                      {"second_stage_bytes", f.second_stage.size()}});
    body += d;
    body += f.second_stage;
  }
  // Every frame comes back with its second stage, for the next window.
  nlohmann::json h = {{"map", map},
                      {"k", o.k},
                      {"velocity", {o.min_velocity, o.max_velocity}},
                      {"frames", list},
                      {"second_stage", true}};
  AddFilter(h, o.filter);
  SequenceResult r;
  impl_->Pipeline(
      1, 1, [&](size_t) { return impl_->Send(uint8_t(MessageType::kQuerySequence), h, body); },
      [&](size_t, const proto::Frame& f) {
        if (IsError(f)) {
          auto [code, message] = ErrorOf(f);
          throw ClientError(code, message);
        }
        const uint8_t type = uint8_t(MessageType::kQuerySequence);
        r = SequenceResultOf(ReadReply<proto::QuerySequenceReply>(ReplyHeader(f, type), type), f.body, frames.size());
      },
      [](size_t) { return true; });
  return r;
}

SequenceWindow::SequenceWindow(Client& client, std::string map, int frames, SequenceOptions options)
    : client_(client), map_(std::move(map)), frames_(std::max(1, frames)), options_(std::move(options)) {}

std::vector<Candidate> SequenceWindow::Push(const std::string& image) {
  SequenceFrame f;
  f.image = image;
  return PushFrame(std::move(f));
}

std::vector<Candidate> SequenceWindow::PushDescriptor(const std::vector<float>& descriptor,
                                                      const std::string& second_stage) {
  SequenceFrame f;
  f.descriptor = descriptor;
  f.second_stage = second_stage;
  return PushFrame(std::move(f));
}

std::vector<Candidate> SequenceWindow::PushFrame(SequenceFrame frame) {
  std::vector<SequenceFrame> window = past_;
  window.push_back(std::move(frame));
  SequenceResult r = client_.QuerySequence(map_, window, options_);
  // The new frame joins the window as the server returned it: descriptor and second stage.
  SequenceFrame kept;
  kept.descriptor = r.descriptors.back();
  kept.second_stage = r.second_stages.back();
  past_.push_back(std::move(kept));
  if (static_cast<int>(past_.size()) > frames_ - 1) past_.erase(past_.begin());
  last_ = std::move(r);
  return last_.candidates;
}

}  // namespace revisit::client
