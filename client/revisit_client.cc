#include "client/revisit_client.h"

#include <chrono>
#include <random>
#include <thread>

#include <map>

#include <boost/asio.hpp>
#include <boost/asio/ssl.hpp>

#include "client/raw_call.h"
#include "proto/address.h"
#include "proto/frame.h"
#include "proto/messages.h"

namespace revisit::client {

namespace asio = boost::asio;
using proto::MessageType;

struct Client::Impl {
  asio::io_context io;
  asio::ip::tcp::socket socket{io};
  std::unique_ptr<asio::ssl::context> tls_context;
  std::unique_ptr<asio::ssl::stream<asio::ip::tcp::socket&>> tls;  // over `socket`, when TLS
  template <class F>
  auto WithStream(F&& f) {
    return tls ? f(*tls) : f(socket);
  }
  proto::FrameDecoder decoder{1u << 30};  // the server bounds what it sends
  uint32_t next_id = 1;
  int overload_retries = 8;  // resends of a request answered "overloaded", with backoff
  std::string token;         // sent in every hello
  std::minstd_rand jitter{std::random_device{}()};

  uint32_t Send(uint8_t type, const nlohmann::json& header, const std::string& body) {
    proto::Frame f;
    f.type = type;
    f.request_id = next_id++;
    f.header = header.dump();
    f.body = body;
    std::string bytes = proto::EncodeFrame(f);
    boost::system::error_code ec;
    WithStream([&](auto& stream) { return asio::write(stream, asio::buffer(bytes), ec); });
    if (ec) throw ClientError("connection_lost", "cannot send to server: " + ec.message());
    return f.request_id;
  }

  // Keeps up to `window` requests in flight: send(i) sends item i and returns its request id;
  // answer(i, frame) receives its response. An error frame that answers no pending request
  // (e.g. a framing error, id 0) ends the pipeline with a throw.
  void Pipeline(size_t count, int window, const std::function<uint32_t(size_t)>& send,
                const std::function<void(size_t, const proto::Frame&)>& answer);

  proto::Frame Receive() {
    for (;;) {
      proto::DecodeResult r = decoder.Next();
      if (r.status == proto::DecodeStatus::kFrame) return std::move(r.frame);
      if (r.status == proto::DecodeStatus::kError)
        throw ClientError("protocol_error", "bad frame from server: " + r.error_message);
      char buf[65536];
      boost::system::error_code ec;
      size_t n = WithStream([&](auto& stream) { return stream.read_some(asio::buffer(buf), ec); });
      if (ec)
        throw ClientError("connection_lost",
                          "server closed the connection: " + ec.message() +
                              (tls ? "" : " (a server that serves TLS closes plain connections: connect with TLS)"));
      decoder.Append(buf, n);
    }
  }
};

namespace {

bool IsError(const proto::Frame& f) { return f.type == static_cast<uint8_t>(MessageType::kError); }

nlohmann::json HeaderOf(const proto::Frame& f) {
  if (f.header.empty()) return nlohmann::json::object();
  auto j = nlohmann::json::parse(f.header, nullptr, false);
  if (j.is_discarded()) throw ClientError("protocol_error", "server sent a header that is not JSON");
  return j;
}

std::pair<std::string, std::string> ErrorOf(const proto::Frame& f) {
  auto h = HeaderOf(f);
  return {h.value("code", "internal"), h.value("message", "unknown error")};
}

template <class Options>
void AddFilters(nlohmann::json& h, const Options& o) {
  if (o.near) {
    h["near"] = o.near->lat_lon ? nlohmann::json{{"lat", o.near->x}, {"lon", o.near->y}, {"radius", o.near->radius}}
                                : nlohmann::json{{"x", o.near->x}, {"y", o.near->y}, {"radius", o.near->radius}};
  }
  if (o.time_from || o.time_to) {
    h["time"] = nlohmann::json::object();
    if (o.time_from) h["time"]["from"] = *o.time_from;
    if (o.time_to) h["time"]["to"] = *o.time_to;
  }
}

nlohmann::json QueryHeader(const std::string& map, const QueryOptions& o) {
  nlohmann::json h = {{"map", map}, {"k", o.k}};
  AddFilters(h, o);
  if (!o.exclude_traversals.empty()) h["exclude_traversals"] = o.exclude_traversals;
  if (!o.traversals.empty()) h["traversals"] = o.traversals;
  if (o.max_distance >= 0) h["max_distance"] = o.max_distance;
  if (!o.rerank) h["rerank"] = false;
  if (o.shortlist > 0) h["shortlist"] = o.shortlist;
  return h;
}

std::vector<Candidate> Candidates(const nlohmann::json& h) {
  std::vector<Candidate> out;
  const bool reranked = h.value("reranked", false);
  for (const auto& c : h.value("candidates", nlohmann::json::array())) {
    Candidate x;
    x.place_id = c.value("place_id", int64_t(0));
    x.name = c.value("name", "");
    x.traversal = c.value("traversal", "");
    x.seq = c.value("seq", int64_t(0));
    x.distance = c.value("distance", 0.0f);
    x.score = c.value("score", x.distance);
    x.reranked = reranked;
    if (c.contains("timestamp")) x.timestamp = c["timestamp"].get<double>();
    x.meta = c.value("meta", nlohmann::json::object());
    if (c.contains("sequence_score")) x.sequence_score = c["sequence_score"].get<float>();
    if (c.contains("velocity")) x.velocity = c["velocity"].get<float>();
    x.frames_matched = c.value("frames_matched", 0);
    out.push_back(std::move(x));
  }
  return out;
}

nlohmann::json UploadHeader(const std::string& map, const PlaceUpload& p) {
  nlohmann::json h = {{"map", map}, {"traversal", p.traversal}, {"name", p.name}, {"meta", p.meta}};
  if (p.seq >= 0) h["seq"] = p.seq;
  if (p.timestamp) h["timestamp"] = *p.timestamp;
  return h;
}

UploadResult UploadResultOf(const nlohmann::json& h) {
  UploadResult r;
  r.ok = true;
  r.place_id = h.value("place_id", int64_t(0));
  r.seq = h.value("seq", int64_t(0));
  r.duplicate = h.value("duplicate", false);
  return r;
}

}  // namespace

void Client::Impl::Pipeline(size_t count, int window, const std::function<uint32_t(size_t)>& send,
                            const std::function<void(size_t, const proto::Frame&)>& answer) {
  using Clock = std::chrono::steady_clock;
  std::map<uint32_t, size_t> pending;
  std::map<size_t, int> attempts;                     // item -> resends so far
  std::multimap<Clock::time_point, size_t> retry_at;  // items to resend, by when
  size_t sent = 0;
  while (sent < count || !pending.empty() || !retry_at.empty()) {
    while (static_cast<int>(pending.size()) < std::max(1, window)) {
      if (!retry_at.empty() && retry_at.begin()->first <= Clock::now()) {
        const size_t i = retry_at.begin()->second;
        retry_at.erase(retry_at.begin());
        pending[send(i)] = i;
      } else if (sent < count) {
        pending[send(sent)] = sent;
        ++sent;
      } else {
        break;
      }
    }
    if (pending.empty()) {  // only resends are left, none due yet
      std::this_thread::sleep_until(retry_at.begin()->first);
      continue;
    }
    proto::Frame f = Receive();
    auto it = pending.find(f.request_id);
    if (it == pending.end()) {
      if (IsError(f)) {
        auto [code, message] = ErrorOf(f);
        throw ClientError(code, message);
      }
      continue;  // stale answer
    }
    const size_t i = it->second;
    pending.erase(it);
    // A full server queue refused the request before doing anything: resend it later
    // (5 ms, 10 ms, ... up to 640 ms apart) instead of reporting a failure.
    if (IsError(f) && ErrorOf(f).first == "overloaded" && attempts[i] < overload_retries) {
      const int n = attempts[i]++;
      // Jitter (50-100% of the step) so that requests refused together do not return together.
      const double step = 5 << std::min(n, 7);
      const double ms = step * std::uniform_real_distribution<double>(0.5, 1.0)(jitter);
      retry_at.emplace(Clock::now() + std::chrono::microseconds(static_cast<int64_t>(ms * 1000)), i);
      continue;
    }
    answer(i, f);
  }
}

void Client::SetOverloadRetries(int retries) { impl_->overload_retries = std::max(0, retries); }

Client::Client(const std::string& host, uint16_t port, const TlsOptions& tls, const std::string& token)
    : impl_(std::make_unique<Impl>()) {
  Connect(host, port, tls);
  impl_->token = token;
  if (!token.empty()) Hello();
}

void Client::Connect(const std::string& host, uint16_t port, const TlsOptions& tls) {
  const std::string where = host + ":" + std::to_string(port);
  boost::system::error_code ec;
  asio::ip::tcp::resolver resolver(impl_->io);
  auto endpoints = resolver.resolve(host, std::to_string(port), ec);
  if (!ec) asio::connect(impl_->socket, endpoints, ec);
  if (ec) throw ClientError("connection_failed", "cannot connect to " + where + ": " + ec.message());
  impl_->socket.set_option(asio::ip::tcp::no_delay(true), ec);
  if (!tls.enabled) return;
  namespace ssl = asio::ssl;
  impl_->tls_context = std::make_unique<ssl::context>(ssl::context::tls_client);
  auto& ctx = *impl_->tls_context;
  ctx.set_options(ssl::context::default_workarounds | ssl::context::no_sslv2 | ssl::context::no_sslv3 |
                  ssl::context::no_tlsv1 | ssl::context::no_tlsv1_1);
  if (tls.ca_file.empty())
    ctx.set_default_verify_paths(ec);
  else
    ctx.load_verify_file(tls.ca_file, ec);
  if (ec)
    throw ClientError("connection_failed", "cannot load TLS CA certificates " + tls.ca_file + ": " + ec.message());
  ctx.set_verify_mode(ssl::verify_peer);
  const std::string name = tls.server_name.empty() ? host : tls.server_name;
  ctx.set_verify_callback(ssl::host_name_verification(name));
  impl_->tls = std::make_unique<ssl::stream<asio::ip::tcp::socket&>>(impl_->socket, ctx);
  SSL_set_tlsext_host_name(impl_->tls->native_handle(), name.c_str());  // SNI
  impl_->tls->handshake(ssl::stream_base::client, ec);
  if (ec) throw ClientError("connection_failed", "TLS handshake with " + where + " failed: " + ec.message());
}

Client::~Client() = default;
Client::Client(Client&&) noexcept = default;
Client& Client::operator=(Client&&) noexcept = default;

std::pair<nlohmann::json, std::string> RawCall(Client& client, uint8_t type, const nlohmann::json& header,
                                               const std::string& body) {
  return client.Call(type, header, body);
}

std::pair<nlohmann::json, std::string> Client::Call(uint8_t type, const nlohmann::json& header,
                                                    const std::string& body) {
  const uint32_t id = impl_->Send(type, header, body);
  for (;;) {
    proto::Frame f = impl_->Receive();
    if (f.request_id != id && !(IsError(f) && f.request_id == 0)) continue;  // stale answer
    if (IsError(f)) {
      auto [code, message] = ErrorOf(f);
      throw ClientError(code, message);
    }
    return {HeaderOf(f), std::move(f.body)};
  }
}

nlohmann::json Client::Hello(const std::string& client_name) {
  nlohmann::json h = {{"client", client_name}, {"protocol", proto::kVersion}};
  if (!impl_->token.empty()) h["token"] = impl_->token;
  return Call(uint8_t(MessageType::kHello), h).first;
}
void Client::CreateMap(const std::string& map, bool keep_images) {
  nlohmann::json h = {{"map", map}};
  if (keep_images) h["keep_images"] = true;
  Call(uint8_t(MessageType::kCreateMap), h);
}
int64_t Client::RedescribeMap(const std::string& map) {
  return Call(uint8_t(MessageType::kRedescribeMap), {{"map", map}}).first.value("total", int64_t(0));
}
void Client::DeleteMap(const std::string& map) { Call(uint8_t(MessageType::kDeleteMap), {{"map", map}}); }
std::vector<MapListing> Client::ListMaps() {
  std::vector<MapListing> out;
  for (const auto& m :
       Call(uint8_t(MessageType::kListMaps), nlohmann::json::object()).first.value("maps", nlohmann::json::array()))
    out.push_back({m.value("name", ""), m.value("places", int64_t(0)), m.value("traversals", int64_t(0)),
                   m.value("model_compatible", true)});
  return out;
}
nlohmann::json Client::MapInfo(const std::string& map) {
  return Call(uint8_t(MessageType::kMapInfo), {{"map", map}}).first;
}
nlohmann::json Client::Stats() { return Call(uint8_t(MessageType::kStats), nlohmann::json::object()).first; }

int64_t Client::DeletePlaces(const std::string& map, const std::string& traversal, std::optional<int64_t> seq) {
  nlohmann::json h = {{"map", map}, {"traversal", traversal}};
  if (seq) h["seq"] = *seq;
  return Call(uint8_t(MessageType::kDeletePlaces), h).first.value("deleted", int64_t(0));
}

UploadResult Client::Upload(const std::string& map, const PlaceUpload& p) {
  return UploadResultOf(Call(uint8_t(MessageType::kUpload), UploadHeader(map, p), p.image).first);
}

void Client::UploadMany(const std::string& map, size_t count, const std::function<PlaceUpload(size_t)>& next,
                        const std::function<void(size_t, const UploadResult&)>& done, int window) {
  impl_->Pipeline(
      count, window,
      [&](size_t i) {
        PlaceUpload p = next(i);
        return impl_->Send(uint8_t(MessageType::kUpload), UploadHeader(map, p), p.image);
      },
      [&](size_t i, const proto::Frame& f) {
        UploadResult r;
        if (IsError(f)) {
          std::tie(r.error_code, r.error_message) = ErrorOf(f);
        } else {
          r = UploadResultOf(HeaderOf(f));
        }
        done(i, r);
      });
}

std::vector<Candidate> Client::Query(const std::string& map, const std::string& image, const QueryOptions& o) {
  return Candidates(Call(uint8_t(MessageType::kQuery), QueryHeader(map, o), image).first);
}

std::vector<Candidate> Client::QueryDescriptor(const std::string& map, const std::vector<float>& d,
                                               const QueryOptions& o) {
  nlohmann::json h = QueryHeader(map, o);
  h["descriptor"] = true;
  return Candidates(Call(uint8_t(MessageType::kQuery), h, proto::EncodeDescriptor(d)).first);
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
        } else {
          r.ok = true;
          r.candidates = Candidates(HeaderOf(f));
        }
      });
  return out;
}

std::vector<float> Client::Describe(const std::string& image) {
  auto [h, body] = Call(uint8_t(MessageType::kDescribe), nlohmann::json::object(), image);
  std::vector<float> d;
  if (!proto::DecodeDescriptor(body, &d)) throw ClientError("protocol_error", "descriptor body has a bad length");
  return d;
}

std::pair<std::string, uint16_t> ParseServerAddress(const std::string& address) {
  std::string host;
  uint16_t port = 0;
  if (!proto::ParseAddress(address, proto::kDefaultPort, /*allow_port_zero=*/false, &host, &port))
    throw ClientError("bad_request", "bad server address '" + address + "' (want HOST:PORT)");
  return {host, port};
}

SequenceResult Client::QuerySequence(const std::string& map, const std::vector<SequenceFrame>& frames,
                                     const SequenceOptions& o) {
  nlohmann::json list = nlohmann::json::array();
  std::string body;
  for (const auto& f : frames) {
    const std::string bytes = f.descriptor.empty() ? f.image : proto::EncodeDescriptor(f.descriptor);
    list.push_back({{"type", f.descriptor.empty() ? "image" : "descriptor"}, {"bytes", bytes.size()}});
    body += bytes;
  }
  nlohmann::json h = {{"map", map}, {"k", o.k}, {"velocity", {o.min_velocity, o.max_velocity}}, {"frames", list}};
  if (!o.exclude_traversals.empty()) h["exclude_traversals"] = o.exclude_traversals;
  if (!o.traversals.empty()) h["traversals"] = o.traversals;
  AddFilters(h, o);
  SequenceResult r;
  impl_->Pipeline(
      1, 1, [&](size_t) { return impl_->Send(uint8_t(MessageType::kQuerySequence), h, body); },
      [&](size_t, const proto::Frame& f) {
        if (IsError(f)) {
          auto [code, message] = ErrorOf(f);
          throw ClientError(code, message);
        }
        const nlohmann::json rh = HeaderOf(f);
        r.candidates = Candidates(rh);
        std::vector<float> all;
        const int dim = rh.value("dim", 0);
        if (!proto::DecodeDescriptor(f.body, &all) || dim <= 0 ||
            all.size() != frames.size() * static_cast<size_t>(dim))
          throw ClientError("protocol_error", "query_sequence answer does not carry one descriptor per frame");
        for (size_t i = 0; i < frames.size(); ++i)
          r.descriptors.emplace_back(all.begin() + i * dim, all.begin() + (i + 1) * dim);
      });
  return r;
}

SequenceWindow::SequenceWindow(Client& client, std::string map, int frames, SequenceOptions options)
    : client_(client), map_(std::move(map)), frames_(std::max(1, frames)), options_(std::move(options)) {}

std::vector<Candidate> SequenceWindow::Push(const std::string& image) { return PushFrame({image, {}}); }

std::vector<Candidate> SequenceWindow::PushDescriptor(const std::vector<float>& descriptor) {
  return PushFrame({{}, descriptor});
}

std::vector<Candidate> SequenceWindow::PushFrame(SequenceFrame frame) {
  std::vector<SequenceFrame> window;
  for (const auto& d : past_) window.push_back({{}, d});
  window.push_back(std::move(frame));
  SequenceResult r = client_.QuerySequence(map_, window, options_);
  past_.push_back(std::move(r.descriptors.back()));
  if (static_cast<int>(past_.size()) > frames_ - 1) past_.erase(past_.begin());
  return std::move(r.candidates);
}

}  // namespace revisit::client
