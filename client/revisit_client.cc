#include "client/revisit_client.h"

#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sys/socket.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <limits>
#include <map>
#include <optional>
#include <random>
#include <set>
#include <sstream>
#include <thread>

#include <boost/asio.hpp>
#include <boost/asio/ssl.hpp>

#include "client/raw_call.h"
#include "client/replies.h"
#include "proto/address.h"
#include "proto/frame.h"
#include "proto/messages.h"

namespace revisit::client {

namespace asio = boost::asio;
using proto::MessageType;

namespace {
constexpr const char* kConnectionFailed = "connection_failed";
constexpr const char* kConnectionLost = "connection_lost";
constexpr const char* kTimeout = "timeout";
constexpr const char* kProtocolError = "protocol_error";
// No reply frame is taken beyond this, whatever a server's hello announces.
constexpr size_t kMaxReplyFrameBytes = 1u << 30;
constexpr size_t kMinReplyBytes = 64u << 10;  // ClientOptions::max_reply_bytes at least
// Connecting to one server (TCP, the TLS handshake and the token's hello) must end within this;
// otherwise that server counts as unreachable and the next one is tried.
constexpr auto kConnectTimeout = std::chrono::seconds(5);
// A connection whose peer stops answering (its host lost, a network partition) is found dead by
// TCP keepalive: probes after 10 s idle, every 5 s, 3 unanswered; data unacknowledged for 30 s
// ends it too (TCP_USER_TIMEOUT). A read or write then fails as a lost connection.
constexpr int kKeepIdleS = 10, kKeepIntervalS = 5, kKeepCount = 3, kUserTimeoutMs = 30000;

// The bytes an asynchronous read or write moved (connect and handshake handlers have none).
inline void TakeBytes(size_t* n, size_t bytes) { *n = bytes; }
template <class T>
void TakeBytes(size_t*, const T&) {}

uint32_t GetU32(const char* p) {
  auto u = reinterpret_cast<const unsigned char*>(p);
  return (uint32_t(u[0]) << 24) | (uint32_t(u[1]) << 16) | (uint32_t(u[2]) << 8) | uint32_t(u[3]);
}

bool IsError(const proto::Frame& f) { return f.type == static_cast<uint8_t>(MessageType::kError); }

// The header of the reply `f` to a request of type `type`: a frame of another type than its
// answer (or an error frame) is a protocol_error, as is a header ParseReplyHeader refuses.
nlohmann::json ReplyHeader(const proto::Frame& f, uint8_t type) {
  if (f.type != (type | proto::kResponseBit))
    throw ClientError(kProtocolError, std::string("malformed ") + proto::MessageName(type) +
                                          " reply from the server: message type " + std::to_string(f.type) +
                                          " answers a " + proto::MessageName(type) + " request");
  return ParseReplyHeader(f.header, proto::MessageName(type));
}

// An error frame's code and message; a malformed one is reported as protocol_error (never thrown,
// so that one bad error frame in a pipeline is that request's failure).
std::pair<std::string, std::string> ErrorOf(const proto::Frame& f) {
  try {
    return ParseErrorReply(ParseReplyHeader(f.header, "error"));
  } catch (const ClientError& e) {
    return {e.code(), e.what()};
  }
}
}  // namespace

struct Client::Impl {
  using Clock = std::chrono::steady_clock;
  asio::io_context io;
  asio::ip::tcp::socket socket{io};
  std::unique_ptr<asio::ssl::context> tls_context;
  std::unique_ptr<asio::ssl::stream<asio::ip::tcp::socket&>> tls;  // over `socket`, when TLS
  template <class F>
  auto WithStream(F&& f) {
    return tls ? f(*tls) : f(socket);
  }
  // Bytes read from the stream and not used yet, from in_pos: at most one read past the first 20
  // bytes of a frame (its header and body are read straight into the Frame, sized once).
  std::string in;
  size_t in_pos = 0;
  size_t reply_limit = 0;   // largest reply frame taken on this connection, bytes
  std::string closed_why;   // why the client closed the connection itself (a passed deadline, broken framing)
  uint32_t next_id = 1;
  int overload_retries = 8;  // resends of a request answered "overloaded", with backoff
  std::string token;         // sent in every hello
  std::minstd_rand jitter{std::random_device{}()};
  std::vector<ServerAddress> servers;  // never empty
  size_t current = 0;                  // the one connected (or last tried)
  TlsOptions tls_options;
  ClientOptions options;
  // Reads and writes run against `deadline`: while connecting (ConnectAny), the current
  // server's attempt's (kConnectTimeout); otherwise the running call's (options.timeout_s).
  Clock::time_point deadline = Clock::time_point::max();
  bool connecting = false;

  // A call (or, in a pipeline, the wait for the next reply) has options.timeout_s from now.
  void Arm() {
    deadline = Clock::now() + std::chrono::duration_cast<Clock::duration>(
                                  std::chrono::duration<double>(options.timeout_s));
  }

  // Runs one asynchronous operation on `io` to its end, or to `deadline`: then the socket is
  // closed, which ends the operation, *expired is set and timed_out returned. *bytes: what it moved.
  template <class Start>
  boost::system::error_code Await(Start&& start, size_t* bytes = nullptr, bool* expired = nullptr) {
    boost::system::error_code result = asio::error::would_block;
    size_t n = 0;
    io.restart();
    start([&](const boost::system::error_code& ec, auto&&... rest) {
      result = ec;
      (TakeBytes(&n, rest), ...);
    });
    io.run_until(deadline);
    if (result == asio::error::would_block) {
      boost::system::error_code ignored;
      socket.close(ignored);
      io.restart();
      io.run();  // the operation's handler, with operation_aborted
      result = asio::error::timed_out;
      if (expired) *expired = true;
    }
    if (bytes) *bytes = n;
    return result;
  }

  // Failing over needs somewhere else to go: with one server, nothing is retried.
  bool failover() const { return servers.size() > 1; }
  std::string Where() const { return servers[current].ToString(); }
  std::string AllServers() const {
    std::string out;
    for (const auto& s : servers) out += (out.empty() ? "" : ", ") + s.ToString();
    return out;
  }

  // A fresh connection to `s` (the reply limit too); throws ClientError("connection_failed").
  void ConnectTo(const ServerAddress& s);
  // Connects to the servers in order from `first` (wrapping around, each tried once), saying
  // hello with the token where there is one. With one server its own error is thrown; with
  // several, "connection_failed" naming each and why it failed. The running call's deadline is
  // kept for after it.
  void ConnectAny(size_t first);
  // The connection dropped (or its server is shutting down): on to the next server. `drops`
  // counts the failovers since the last answer; past one per server, "connection_failed".
  void Failover(int* drops) {
    if (++*drops > static_cast<int>(servers.size()))
      throw ClientError(kConnectionFailed, "every server (" + AllServers() +
                                               ") dropped the connection or was shutting down before answering");
    ConnectAny(current + 1);
  }
  // With failover, a connection its server closed while it was idle (e.g. a stopped server), or
  // that the client closed (a passed deadline), is replaced before a request is sent on it, so
  // that nothing is lost with it.
  void ReplaceIfClosed(int* drops) {
    if (failover() && PeerClosed()) Failover(drops);
  }
  bool PeerClosed();

  // Closes the connection for good: nothing more is read from it, so no late or unframed reply
  // is ever taken for another request's.
  void Close(const std::string& why) {
    closed_why = why;
    tls.reset();
    boost::system::error_code ignored;
    socket.close(ignored);
    in.clear();
    in_pos = 0;
  }
  // The deadline passed during a read or write (Await closed the socket).
  [[noreturn]] void Expired(const char* doing) {
    if (connecting)
      throw ClientError(kConnectionFailed, "server " + Where() + " did not answer within " +
                                               std::to_string(kConnectTimeout.count()) + " s of connecting");
    char seconds[32];
    std::snprintf(seconds, sizeof seconds, "%g", options.timeout_s);
    Close(std::string("a call passed its deadline of ") + seconds + " s");
    throw ClientError(kTimeout, "server " + Where() + " did not answer within " + seconds + " s (" + doing +
                                    "); the connection is closed and the request not resent");
  }
  // The stream cannot be followed any further.
  [[noreturn]] void BrokenFraming(const std::string& why) {
    Close("the server sent a bad frame (" + why + ")");
    throw ClientError(kProtocolError, "bad frame from server " + Where() + ": " + why + "; the connection is closed");
  }
  // A hello's answer on this connection tells what the server takes: replies may be that large
  // too (plus options.max_reply_bytes for what a reply adds to a request's size).
  void LearnLimits(int64_t max_frame_bytes) {
    const size_t announced =
        static_cast<size_t>(std::clamp<int64_t>(max_frame_bytes, 0, static_cast<int64_t>(kMaxReplyFrameBytes)));
    reply_limit = std::min(kMaxReplyFrameBytes, options.max_reply_bytes + announced);
  }

  uint32_t Send(uint8_t type, const nlohmann::json& header, const std::string& body) {
    if (!socket.is_open())
      throw ClientError(kConnectionLost, "the connection to server " + Where() + " is closed: " +
                                             (closed_why.empty() ? "it was lost" : closed_why));
    proto::Frame f;
    f.type = type;
    f.request_id = next_id++;
    f.header = header.dump();
    f.body = body;
    std::string bytes = proto::EncodeFrame(f);
    bool expired = false;
    const boost::system::error_code ec = Await(
        [&](auto handler) {
          WithStream([&](auto& stream) { asio::async_write(stream, asio::buffer(bytes), handler); });
        },
        nullptr, &expired);
    if (expired) Expired("sending a request");
    // Not written whole: the server cannot have taken the request, so it is always safe to resend.
    if (ec) throw ClientError(kConnectionLost, "cannot send to server " + Where() + ": " + ec.message());
    return f.request_id;
  }

  // Keeps up to `window` requests in flight: send(i) sends item i and returns its request id;
  // answer(i, frame) receives its response. An error frame that answers no pending request
  // (e.g. a framing error, id 0) ends the pipeline with a throw. With failover, resendable(i)
  // says whether item i may be sent again after a connection dropped with it unanswered;
  // otherwise it is answered with a "connection_failed" error frame made here. Each reply
  // awaited has the deadline (options.timeout_s) from the last answer.
  void Pipeline(size_t count, int window, const std::function<uint32_t(size_t)>& send,
                const std::function<void(size_t, const proto::Frame&)>& answer,
                const std::function<bool(size_t)>& resendable);

  // Reads at least one byte into [p, p + n), before the deadline.
  size_t ReadSome(char* p, size_t n) {
    size_t got = 0;
    bool expired = false;
    const boost::system::error_code ec = Await(
        [&](auto handler) {
          WithStream([&](auto& stream) { stream.async_read_some(asio::buffer(p, n), handler); });
        },
        &got, &expired);
    if (expired) Expired("waiting for a reply");
    // (ETIMEDOUT from keepalive on a connection in use is a lost one.)
    if (ec)
      throw ClientError(kConnectionLost,
                        "server " + Where() + " closed the connection: " + ec.message() +
                            (tls ? "" : " (a server that serves TLS closes plain connections: connect with TLS)"));
    return got;
  }
  // Fills `out` with the next n bytes of the stream: those already read first, then straight from it.
  // `out` grows as the bytes arrive (1 MiB at a time), so that a length a server announced but
  // does not send costs no memory.
  void ReadInto(std::string& out, size_t n) {
    constexpr size_t kStep = 1u << 20;
    const size_t take = std::min(n, in.size() - in_pos);
    out.assign(in.data() + in_pos, take);
    in_pos += take;
    for (size_t filled = take; filled < n;) {
      out.resize(std::min(n, filled + kStep));
      while (filled < out.size()) filled += ReadSome(out.data() + filled, out.size() - filled);
    }
  }

  // The next frame from the server. Its magic and version are checked byte by byte as they
  // arrive, and its lengths against reply_limit before any of its header or body is read.
  proto::Frame Receive() {
    for (;;) {
      const size_t have = in.size() - in_pos;
      const size_t prefix = std::min(have, proto::kFrameHeaderSize);
      proto::DecodeResult r =
          proto::DecodeFrame(in.data() + in_pos, prefix, std::numeric_limits<size_t>::max());  // magic, version
      if (r.status == proto::DecodeStatus::kError) BrokenFraming(r.error_message);
      if (have >= proto::kFrameHeaderSize) break;
      in.erase(0, in_pos);  // fewer than 20 bytes left
      in_pos = 0;
      char buf[65536];
      const size_t n = ReadSome(buf, sizeof buf);
      in.append(buf, n);
    }
    const char* p = in.data() + in_pos;
    const uint64_t header_bytes = GetU32(p + 12), body_bytes = GetU32(p + 16);
    const uint64_t total = proto::kFrameHeaderSize + header_bytes + body_bytes;
    if (total > reply_limit)
      BrokenFraming("a reply frame of " + std::to_string(total) + " bytes (header " + std::to_string(header_bytes) +
                    ", body " + std::to_string(body_bytes) + ") is larger than the client takes, " +
                    std::to_string(reply_limit) +
                    " bytes (ClientOptions::max_reply_bytes, plus the max_frame_bytes a hello announced)");
    proto::Frame f;
    f.type = static_cast<uint8_t>(p[5]);
    f.flags = static_cast<uint16_t>((static_cast<unsigned char>(p[6]) << 8) | static_cast<unsigned char>(p[7]));
    f.request_id = GetU32(p + 8);
    in_pos += proto::kFrameHeaderSize;
    ReadInto(f.header, header_bytes);
    ReadInto(f.body, body_bytes);
    if (in_pos == in.size()) {
      in.clear();
      in_pos = 0;
    }
    return f;
  }

  // The token's hello on a new connection; the server's refusal ("unauthorized") is thrown.
  void SayHello() {
    const uint32_t id = Send(uint8_t(MessageType::kHello),
                             {{"client", "revisit-client"}, {"protocol", proto::kVersion}, {"token", token}}, {});
    for (;;) {
      proto::Frame f = Receive();
      if (f.request_id != id && !(IsError(f) && f.request_id == 0)) continue;  // skips stale answers
      if (!IsError(f)) {
        // Only its frame limit matters here (Hello() reads the rest): without one, the limit stays.
        const nlohmann::json h = ReplyHeader(f, uint8_t(MessageType::kHello));
        const auto limit = h.find("max_frame_bytes");
        if (limit != h.end() && limit->is_number_integer()) LearnLimits(limit->get<int64_t>());
        return;
      }
      auto [code, message] = ErrorOf(f);
      // A server on its way down counts as one that cannot be reached.
      if (failover() && code == proto::errc::kShuttingDown)
        throw ClientError(kConnectionFailed, Where() + " is shutting down");
      throw ClientError(code, message);
    }
  }
};

std::string ServerAddress::ToString() const {
  const bool v6 = host.find(':') != std::string::npos;
  return (v6 ? "[" + host + "]" : host) + ":" + std::to_string(port);
}

void Client::Impl::ConnectTo(const ServerAddress& s) {
  tls.reset();
  boost::system::error_code ec;
  socket.close(ec);
  in.clear();
  in_pos = 0;
  closed_why.clear();
  reply_limit = options.max_reply_bytes;  // until a hello tells the server's limit
  const std::string where = s.ToString();
  asio::ip::tcp::resolver resolver(io);
  auto endpoints = resolver.resolve(s.host, std::to_string(s.port), ec);
  if (!ec) ec = Await([&](auto handler) { asio::async_connect(socket, endpoints, handler); });
  if (ec) throw ClientError(kConnectionFailed, "cannot connect to " + where + ": " + ec.message());
  socket.set_option(asio::ip::tcp::no_delay(true), ec);
  socket.set_option(asio::socket_base::keep_alive(true), ec);
  const int fd = socket.native_handle();
  ::setsockopt(fd, IPPROTO_TCP, TCP_KEEPIDLE, &kKeepIdleS, sizeof kKeepIdleS);
  ::setsockopt(fd, IPPROTO_TCP, TCP_KEEPINTVL, &kKeepIntervalS, sizeof kKeepIntervalS);
  ::setsockopt(fd, IPPROTO_TCP, TCP_KEEPCNT, &kKeepCount, sizeof kKeepCount);
  ::setsockopt(fd, IPPROTO_TCP, TCP_USER_TIMEOUT, &kUserTimeoutMs, sizeof kUserTimeoutMs);
  if (!tls_options.enabled) return;
  namespace ssl = asio::ssl;
  if (!tls_context) {
    auto ctx = std::make_unique<ssl::context>(ssl::context::tls_client);
    ctx->set_options(ssl::context::default_workarounds | ssl::context::no_sslv2 | ssl::context::no_sslv3 |
                     ssl::context::no_tlsv1 | ssl::context::no_tlsv1_1);
    if (tls_options.ca_file.empty())
      ctx->set_default_verify_paths(ec);
    else
      ctx->load_verify_file(tls_options.ca_file, ec);
    if (ec)
      throw ClientError(kConnectionFailed,
                        "cannot load TLS CA certificates " + tls_options.ca_file + ": " + ec.message());
    ctx->set_verify_mode(ssl::verify_peer);
    tls_context = std::move(ctx);
  }
  const std::string name = tls_options.server_name.empty() ? s.host : tls_options.server_name;
  tls = std::make_unique<ssl::stream<asio::ip::tcp::socket&>>(socket, *tls_context);
  tls->set_verify_callback(ssl::host_name_verification(name), ec);
  SSL_set_tlsext_host_name(tls->native_handle(), name.c_str());  // SNI
  ec = Await([&](auto handler) { tls->async_handshake(ssl::stream_base::client, handler); });
  if (ec) throw ClientError(kConnectionFailed, "TLS handshake with " + where + " failed: " + ec.message());
}

void Client::Impl::ConnectAny(size_t first) {
  std::string why;
  // The running call's deadline again afterwards, whatever ConnectTo or SayHello throws.
  struct RestoreDeadline {
    Impl* m;
    Clock::time_point deadline;
    bool connecting;
    ~RestoreDeadline() {
      m->deadline = deadline;
      m->connecting = connecting;
    }
  } restore{this, deadline, connecting};
  for (size_t k = 0; k < servers.size(); ++k) {
    current = (first + k) % servers.size();
    deadline = Clock::now() + kConnectTimeout;
    connecting = true;
    try {
      ConnectTo(servers[current]);
      if (!token.empty()) SayHello();
      return;
    } catch (const ClientError& e) {
      const bool unreachable = e.code() == kConnectionFailed || e.code() == kConnectionLost;
      if (!failover() || !unreachable) throw;
      why += std::string(why.empty() ? "" : "; ") + e.what();
    }
  }
  throw ClientError(kConnectionFailed, "no server could be reached (" + AllServers() + "): " + why);
}

bool Client::Impl::PeerClosed() {
  if (!socket.is_open()) return true;
  pollfd p{socket.native_handle(), POLLIN | POLLRDHUP, 0};
  if (::poll(&p, 1, 0) <= 0) return false;
  if (p.revents & (POLLERR | POLLHUP | POLLRDHUP | POLLNVAL)) return true;
  if (p.revents & POLLIN) {  // readable with nothing to read: the end of the stream
    boost::system::error_code ec;
    return socket.available(ec) == 0 || ec;
  }
  return false;
}

namespace {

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

nlohmann::json UploadHeader(const std::string& map, const PlaceUpload& p) {
  nlohmann::json h = {{"map", map}, {"traversal", p.traversal}, {"name", p.name}, {"meta", p.meta}};
  if (p.seq >= 0) h["seq"] = p.seq;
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

bool IsShuttingDown(const proto::Frame& f) { return IsError(f) && ErrorOf(f).first == proto::errc::kShuttingDown; }

// One JSON object of a typed call's reply. A field asked for that is missing (or null) or of
// another type throws ClientError("protocol_error") with its path ("index.state"); fields not
// asked for are ignored, so that a newer server may send more.
class Fields {
 public:
  Fields(const nlohmann::json& j, const char* reply, std::string path = {})
      : j_(j), reply_(reply), path_(std::move(path)) {
    if (!j_.is_object()) Bad(path_.empty() ? "the reply" : "'" + path_ + "'", "is not an object");
  }
  bool Has(const char* key) const {
    auto it = j_.find(key);
    return it != j_.end() && !it->is_null();
  }
  std::string String(const char* key) const {
    const auto& v = At(key);
    if (!v.is_string()) BadField(key, "is not a string");
    return v.get<std::string>();
  }
  bool Bool(const char* key) const {
    const auto& v = At(key);
    if (!v.is_boolean()) BadField(key, "is not a boolean");
    return v.get<bool>();
  }
  double Number(const char* key) const {
    const auto& v = At(key);
    if (!v.is_number()) BadField(key, "is not a number");
    return v.get<double>();
  }
  // A finite number that a float holds (distances, scores).
  float Float(const char* key) const {
    const double v = Number(key);
    if (!std::isfinite(v) || std::abs(v) > std::numeric_limits<float>::max()) BadField(key, "is out of range");
    return static_cast<float>(v);
  }
  // A probability, 0..1.
  float Probability(const char* key) const {
    const double v = Number(key);
    if (!(v >= 0 && v <= 1)) BadField(key, "is not a probability (0..1)");
    return static_cast<float>(v);
  }
  // Any JSON object, as it is (a place's meta).
  const nlohmann::json& AnyObject(const char* key) const {
    const auto& v = At(key);
    if (!v.is_object()) BadField(key, "is not an object");
    return v;
  }
  int64_t Int(const char* key) const { return IntOf(At(key), Name(key)); }
  int SmallInt(const char* key) const {
    const int64_t v = Int(key);
    if (v < std::numeric_limits<int>::min() || v > std::numeric_limits<int>::max()) BadField(key, "is out of range");
    return static_cast<int>(v);
  }
  Fields Object(const char* key) const { return Fields(At(key), reply_, Name(key)); }
  // Each element of an array of objects.
  std::vector<Fields> Objects(const char* key) const {
    const auto& v = At(key);
    if (!v.is_array()) BadField(key, "is not an array");
    std::vector<Fields> out;
    for (size_t i = 0; i < v.size(); ++i) out.emplace_back(v[i], reply_, Name(key) + "[" + std::to_string(i) + "]");
    return out;
  }
  // A field that is there and well typed but does not fit the rest of the reply.
  [[noreturn]] void Fail(const char* key, const std::string& why) const { BadField(key, why); }
  // An object of counters: name -> integer >= 0.
  std::map<std::string, uint64_t> Counters(const char* key) const {
    const auto& v = At(key);
    if (!v.is_object()) BadField(key, "is not an object");
    std::map<std::string, uint64_t> out;
    for (const auto& [name, n] : v.items()) {
      const std::string where = Name(key) + "." + name;
      if (!n.is_number_integer() || (!n.is_number_unsigned() && n.get<int64_t>() < 0))
        Bad("'" + where + "'", "is not an integer >= 0");
      out[name] = n.get<uint64_t>();
    }
    return out;
  }

 private:
  const nlohmann::json& At(const char* key) const {
    auto it = j_.find(key);
    if (it == j_.end() || it->is_null()) BadField(key, "is missing");
    return *it;
  }
  std::string Name(const char* key) const { return path_.empty() ? key : path_ + "." + key; }
  int64_t IntOf(const nlohmann::json& v, const std::string& name) const {
    if (!v.is_number_integer()) Bad("'" + name + "'", "is not an integer");
    if (v.is_number_unsigned() && v.get<uint64_t>() > uint64_t(std::numeric_limits<int64_t>::max()))
      Bad("'" + name + "'", "is out of range");
    return v.get<int64_t>();
  }
  [[noreturn]] void BadField(const char* key, const std::string& why) const { Bad("'" + Name(key) + "'", why); }
  [[noreturn]] void Bad(const std::string& what, const std::string& why) const {
    throw ClientError("protocol_error",
                      std::string("malformed ") + reply_ + " reply from the server: " + what + " " + why);
  }

  const nlohmann::json& j_;
  const char* reply_;  // the message it answers ("map_info")
  std::string path_;   // of this object in the reply; empty at the top
};

// One candidate of a query (or, with `sequence`, a query_sequence) reply: a place and its distances.
Candidate ParseCandidate(const Fields& c, bool reranked, bool sequence) {
  Candidate x;
  x.place_id = c.Int("place_id");
  x.name = c.String("name");
  x.traversal = c.String("traversal");
  x.seq = c.Int("seq");
  x.distance = c.Float("distance");
  x.reranked = reranked;
  if (c.Has("timestamp")) x.timestamp = c.Number("timestamp");
  x.meta = c.Has("meta") ? c.AnyObject("meta") : nlohmann::json::object();
  if (sequence) {
    x.score = x.distance;
    x.sequence_score = c.Float("sequence_score");
    x.velocity = c.Float("velocity");
    x.frames_matched = c.SmallInt("frames_matched");
  } else {
    x.score = c.Has("score") ? c.Float("score") : x.distance;  // absent from a server older than re-ranking
  }
  return x;
}

// A reply's "confidence" and "accept" (query, query_sequence): both or neither.
void ParseConfidence(const Fields& f, std::optional<float>* confidence, bool* accept) {
  if (!f.Has("confidence") && !f.Has("accept")) return;
  *confidence = f.Probability("confidence");
  *accept = f.Bool("accept");
}

}  // namespace

nlohmann::json ParseReplyHeader(const std::string& text, const char* reply) {
  const std::string what = std::string("malformed ") + reply + " reply from the server: ";
  if (text.empty()) return nlohmann::json::object();
  if (proto::JsonDepth(text, kMaxReplyJsonDepth) > kMaxReplyJsonDepth)
    throw ClientError(kProtocolError,
                      what + "its header nests deeper than " + std::to_string(kMaxReplyJsonDepth) + " levels");
  nlohmann::json j = nlohmann::json::parse(text, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded()) throw ClientError(kProtocolError, what + "its header is not JSON");
  if (!j.is_object()) throw ClientError(kProtocolError, what + "its header is not a JSON object");
  return j;
}

std::pair<std::string, std::string> ParseErrorReply(const nlohmann::json& reply) {
  const Fields f(reply, "error");
  return {f.String("code"), f.String("message")};
}

int64_t ParseRedescribeStarted(const nlohmann::json& reply) { return Fields(reply, "redescribe_map").Int("total"); }

int64_t ParseDeletedPlaces(const nlohmann::json& reply) { return Fields(reply, "delete_places").Int("deleted"); }

std::vector<Candidate> ParseQueryReply(const nlohmann::json& reply) {
  const Fields f(reply, "query");
  const bool reranked = f.Has("reranked") && f.Bool("reranked");  // absent from a server older than re-ranking
  std::vector<Candidate> out;
  for (const auto& c : f.Objects("candidates")) out.push_back(ParseCandidate(c, reranked, false));
  std::optional<float> confidence;
  bool accept = false;
  ParseConfidence(f, &confidence, &accept);
  if (!out.empty()) {  // the answer's confidence in its best candidate
    out[0].confidence = confidence;
    out[0].accept = accept;
  }
  return out;
}

std::vector<float> ParseDescribeReply(const nlohmann::json& reply, const std::string& body) {
  const int dim = Fields(reply, "describe").SmallInt("dim");
  std::vector<float> d;
  if (dim <= 0 || !proto::DecodeDescriptor(body, &d) || d.size() != static_cast<size_t>(dim))
    throw ClientError(kProtocolError, "malformed describe reply from the server: a body of " +
                                          std::to_string(body.size()) + " bytes is not one descriptor of 'dim' " +
                                          std::to_string(dim) + " floats");
  return d;
}

SequenceResult ParseSequenceReply(const nlohmann::json& reply, const std::string& body, size_t frames) {
  const Fields f(reply, "query_sequence");
  SequenceResult r;
  for (const auto& c : f.Objects("candidates")) r.candidates.push_back(ParseCandidate(c, false, true));
  const int dim = f.SmallInt("dim");
  if (dim <= 0) f.Fail("dim", "is not a positive number of floats");
  const size_t own = 4 * static_cast<size_t>(dim);  // a descriptor's bytes
  auto bad_body = [&](const std::string& why) {
    throw ClientError(kProtocolError, "malformed query_sequence reply from the server: a body of " +
                                          std::to_string(body.size()) + " bytes " + why);
  };
  if (f.Has("returned")) {
    // Each frame as "returned" lays it out: its descriptor, then (described) its second stage.
    const std::vector<Fields> returned = f.Objects("returned");
    if (returned.size() != frames)
      f.Fail("returned", "lists " + std::to_string(returned.size()) + " frames, not the " + std::to_string(frames) +
                             " sent");
    size_t offset = 0;
    for (const Fields& x : returned) {
      const std::string type = x.String("type");
      const int64_t bytes = x.Int("bytes");
      int64_t second = 0;
      if (type == "described") {
        second = x.Int("second_stage_bytes");
        if (second < 1) x.Fail("second_stage_bytes", "is not 1 or more");
      } else if (type != "descriptor") {
        x.Fail("type", "is \"" + type + "\", not \"descriptor\" or \"described\"");
      }
      if (bytes < 0 || static_cast<uint64_t>(bytes) != own + static_cast<uint64_t>(second))
        x.Fail("bytes", "is " + std::to_string(bytes) + ", not 4 x dim (" + std::to_string(own) + ")" +
                            (second ? " + second_stage_bytes" : ""));
      if (static_cast<uint64_t>(bytes) > body.size() - offset) bad_body("ends before the frames 'returned' lists");
      std::vector<float> d;
      proto::DecodeDescriptor(body.substr(offset, own), &d);
      r.descriptors.push_back(std::move(d));
      r.second_stages.push_back(body.substr(offset + own, static_cast<size_t>(second)));
      offset += static_cast<size_t>(bytes);
    }
    if (offset != body.size())
      bad_body("is longer than the frames 'returned' lists (" + std::to_string(offset) + " bytes)");
  } else {  // a server older than described frames: one descriptor per frame
    std::vector<float> all;
    if (!proto::DecodeDescriptor(body, &all) || all.size() != frames * static_cast<size_t>(dim))
      bad_body("is not one descriptor of 'dim' " + std::to_string(dim) + " floats per frame (" +
               std::to_string(frames) + " frames)");
    for (size_t i = 0; i < frames; ++i) {
      r.descriptors.emplace_back(all.begin() + i * dim, all.begin() + (i + 1) * dim);
      r.second_stages.emplace_back();
    }
  }
  if (f.Has("fused_frames")) {  // absent from a server older than it: none
    r.fused_frames = f.SmallInt("fused_frames");
    if (r.fused_frames < 0 || static_cast<size_t>(r.fused_frames) > frames)
      f.Fail("fused_frames", "is not 0 .. " + std::to_string(frames) + " (the frames sent)");
  }
  ParseConfidence(f, &r.confidence, &r.accept);
  if (!r.candidates.empty()) {
    r.candidates[0].confidence = r.confidence;
    r.candidates[0].accept = r.accept;
  }
  return r;
}

UploadedPlace ParseUploaded(const nlohmann::json& reply) {
  const Fields f(reply, "upload");
  return {f.Int("place_id"), f.Int("seq"), f.Bool("duplicate")};
}

std::vector<MapListing> ParseMapList(const nlohmann::json& reply) {
  std::vector<MapListing> out;
  for (const auto& m : Fields(reply, "list_maps").Objects("maps"))
    out.push_back({m.String("name"), m.Int("places"), m.Int("traversals"), m.Bool("model_compatible")});
  return out;
}

ServerHello ParseHello(const nlohmann::json& reply) {
  const Fields f(reply, "hello");
  const Fields m = f.Object("model");
  return {f.String("server"),
          f.String("server_version"),
          f.SmallInt("protocol"),
          f.String("auth"),
          f.Int("max_frame_bytes"),
          {m.String("identity"), m.String("architecture"), m.SmallInt("dim"), m.SmallInt("input_width"),
           m.SmallInt("input_height")}};
}

MapDetails ParseMapInfo(const nlohmann::json& reply) {
  const Fields f(reply, "map_info");
  MapDetails d;
  d.name = f.String("name");
  d.places = f.Int("places");
  d.created_at = f.Number("created_at");
  for (const auto& t : f.Objects("traversals"))
    d.traversals.push_back({t.String("name"), t.Int("places"), t.Int("first_seq"), t.Int("last_seq")});
  const Fields model = f.Object("model");
  d.model = {model.String("identity"), model.SmallInt("dim"), model.Bool("compatible")};
  if (f.Has("images")) {  // absent from a server older than keep_images: none kept
    const Fields i = f.Object("images");
    d.images = {i.Bool("kept"), i.Int("count"), i.Int("bytes")};
  }
  if (f.Has("redescribe")) {
    const Fields r = f.Object("redescribe");
    d.redescribe = RedescribeProgress{r.String("state"), r.Int("done"), r.Int("total")};
  }
  if (f.Has("rerank")) {  // absent from a server older than re-ranking: no second stage
    const Fields r = f.Object("rerank");
    d.rerank = {r.Int("places"), r.SmallInt("dim"), r.SmallInt("bytes_per_place")};
  }
  const Fields i = f.Object("index");
  d.index = {i.String("type"), i.SmallInt("trees"), i.SmallInt("checks"),
             i.Int("points"),  i.String("state"),   i.Bool("unsaved_changes")};
  return d;
}

ServerStats ParseStats(const nlohmann::json& reply) {
  const Fields f(reply, "stats");
  ServerStats s;
  s.requests = f.Counters("requests");
  s.errors = f.Counters("errors");
  s.uptime_s = f.Number("uptime_s");
  const Fields c = f.Object("connections");
  s.connections = {c.Int("open"), c.Int("total")};
  s.inflight = f.Int("inflight");
  s.buffered_request_bytes = f.Int("buffered_request_bytes");
  s.queued_reply_bytes = f.Int("queued_reply_bytes");
  if (f.Has("rss_bytes")) s.rss_bytes = f.Int("rss_bytes");
  const Fields i = f.Object("inference");
  s.inference = {i.Int("images"),
                 i.Int("batches"),
                 i.Number("mean_batch"),
                 i.Int("queued"),
                 i.Int("rejected_overloaded"),
                 i.Int("failures"),
                 i.SmallInt("workers"),
                 i.String("engine"),
                 i.SmallInt("max_batch")};
  s.maps = f.Int("maps");
  s.model_identity = f.String("model");
  return s;
}

void Client::Impl::Pipeline(size_t count, int window, const std::function<uint32_t(size_t)>& send,
                            const std::function<void(size_t, const proto::Frame&)>& answer,
                            const std::function<bool(size_t)>& resendable) {
  std::map<uint32_t, size_t> pending;
  std::map<size_t, int> attempts;                     // item -> resends so far
  std::multimap<Clock::time_point, size_t> retry_at;  // items to resend, by when
  std::set<size_t> resend;                            // items to send again at once (failover)
  size_t sent = 0;
  bool draining = false;  // the server answered shutting_down: nothing more is sent to it
  int drops = 0;          // failovers since the last answer
  Arm();
  ReplaceIfClosed(&drops);
  while (sent < count || !pending.empty() || !retry_at.empty() || !resend.empty()) {
    try {
      if (draining && pending.empty()) {  // the old server answered all it had: move on
        draining = false;
        Failover(&drops);
        Arm();
      }
      while (!draining && static_cast<int>(pending.size()) < std::max(1, window)) {
        size_t i;
        if (!resend.empty()) {
          i = *resend.begin();
          resend.erase(resend.begin());
        } else if (!retry_at.empty() && retry_at.begin()->first <= Clock::now()) {
          i = retry_at.begin()->second;
          retry_at.erase(retry_at.begin());
        } else if (sent < count) {
          i = sent++;
        } else {
          break;
        }
        try {
          pending[send(i)] = i;
        } catch (const ClientError& e) {
          if (e.code() == kConnectionLost) resend.insert(i);  // not sent whole
          throw;
        }
      }
      if (pending.empty()) {  // only resends are left, none due yet
        if (!draining && resend.empty()) std::this_thread::sleep_until(retry_at.begin()->first);
        Arm();  // no reply was awaited meanwhile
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
      Arm();  // the next reply awaited has a deadline of its own
      // The server is stopping and did nothing with this request: a replica takes it, and the
      // rest, once this server has answered what it is still working on.
      if (failover() && IsShuttingDown(f)) {
        resend.insert(i);
        draining = true;
        continue;
      }
      drops = 0;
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
    } catch (const ClientError& e) {
      if (!failover() || e.code() != kConnectionLost) throw;
      // The connection dropped with `pending` unanswered: those safe to repeat go to the next
      // server, the others are reported as failed (they may or may not have been done).
      const std::string where = Where();
      std::set<size_t> lost;
      for (const auto& [id, i] : pending) lost.insert(i);
      pending.clear();
      draining = false;
      Failover(&drops);
      Arm();
      for (size_t i : lost) {
        if (resendable(i)) {
          resend.insert(i);
        } else {
          answer(i, proto::MakeError(0, kConnectionFailed,
                                     where + " dropped the connection before answering; not resent, as it may "
                                             "have been done (an upload without a seq)"));
        }
      }
    }
  }
}

void Client::SetOverloadRetries(int retries) { impl_->overload_retries = std::max(0, retries); }

Client::Client(const std::string& host, uint16_t port, const TlsOptions& tls, const std::string& token,
               const ClientOptions& options)
    : Client(std::vector<ServerAddress>{{host, port}}, tls, token, options) {}

Client::Client(std::vector<ServerAddress> servers, const TlsOptions& tls, const std::string& token,
               const ClientOptions& options)
    : impl_(std::make_unique<Impl>()) {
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
  return client.Call(type, header, body);
}

std::pair<nlohmann::json, std::string> Client::Call(uint8_t type, const nlohmann::json& header,
                                                    const std::string& body) {
  Impl& m = *impl_;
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
  ServerHello hello = ParseHello(Call(uint8_t(MessageType::kHello), h).first);
  impl_->LearnLimits(hello.max_frame_bytes);
  return hello;
}
void Client::CreateMap(const std::string& map, bool keep_images) {
  nlohmann::json h = {{"map", map}};
  if (keep_images) h["keep_images"] = true;
  Call(uint8_t(MessageType::kCreateMap), h);
}
int64_t Client::RedescribeMap(const std::string& map) {
  return ParseRedescribeStarted(Call(uint8_t(MessageType::kRedescribeMap), {{"map", map}}).first);
}
void Client::DeleteMap(const std::string& map) { Call(uint8_t(MessageType::kDeleteMap), {{"map", map}}); }
std::vector<MapListing> Client::ListMaps() {
  return ParseMapList(Call(uint8_t(MessageType::kListMaps), nlohmann::json::object()).first);
}
MapDetails Client::MapInfo(const std::string& map) {
  return ParseMapInfo(Call(uint8_t(MessageType::kMapInfo), {{"map", map}}).first);
}
ServerStats Client::Stats() { return ParseStats(Call(uint8_t(MessageType::kStats), nlohmann::json::object()).first); }

int64_t Client::DeletePlaces(const std::string& map, const std::string& traversal, std::optional<int64_t> seq) {
  nlohmann::json h = {{"map", map}, {"traversal", traversal}};
  if (seq) h["seq"] = *seq;
  return ParseDeletedPlaces(Call(uint8_t(MessageType::kDeletePlaces), h).first);
}

UploadedPlace Client::Upload(const std::string& map, const PlaceUpload& p) {
  return ParseUploaded(Call(uint8_t(MessageType::kUpload), UploadHeader(map, p), p.image).first);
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
            static_cast<UploadedPlace&>(r) = ParseUploaded(ReplyHeader(f, uint8_t(MessageType::kUpload)));
            r.ok = true;
          } catch (const ClientError& e) {  // a malformed reply: this place's outcome is unknown
            r.error_code = e.code();
            r.error_message = e.what();
          }
        }
        done(i, r);
      },
      [&](size_t i) { return unanswered.at(i).seq >= 0; });
}

std::vector<Candidate> Client::Query(const std::string& map, const std::string& image, const QueryOptions& o) {
  return ParseQueryReply(Call(uint8_t(MessageType::kQuery), QueryHeader(map, o), image).first);
}

std::vector<Candidate> Client::QueryDescriptor(const std::string& map, const std::vector<float>& d,
                                               const QueryOptions& o) {
  nlohmann::json h = QueryHeader(map, o);
  h["descriptor"] = true;
  return ParseQueryReply(Call(uint8_t(MessageType::kQuery), h, proto::EncodeDescriptor(d)).first);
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
          r.candidates = ParseQueryReply(ReplyHeader(f, uint8_t(MessageType::kQuery)));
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
  auto [h, body] = Call(uint8_t(MessageType::kDescribe), nlohmann::json::object(), image);
  return ParseDescribeReply(h, body);
}

std::pair<std::string, uint16_t> ParseServerAddress(const std::string& address) {
  std::string host;
  uint16_t port = 0;
  if (!proto::ParseAddress(address, proto::kDefaultPort, /*allow_port_zero=*/false, &host, &port))
    throw ClientError("bad_request", "bad server address '" + address + "' (want HOST:PORT)");
  return {host, port};
}

std::string ReadTokenFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::ostringstream text;
  text << in.rdbuf();
  if (!in) throw ClientError("file_error", "cannot read the token file " + path);
  std::istringstream lines(text.str());
  std::string t;
  std::getline(lines, t);
  if (t.rfind("token:", 0) == 0) t = t.substr(6);  // an earlier `revisit token new`'s whole output
  const char* ws = " \t\r\n";
  const size_t b = t.find_first_not_of(ws);
  if (b == std::string::npos) throw ClientError("file_error", "the token file " + path + " holds no token");
  return t.substr(b, t.find_last_not_of(ws) - b + 1);
}

std::vector<ServerAddress> ParseServerList(const std::string& list) {
  std::vector<ServerAddress> out;
  size_t from = 0;
  for (;;) {
    const size_t comma = std::min(list.find(',', from), list.size());
    std::string entry = list.substr(from, comma - from);
    entry.erase(0, entry.find_first_not_of(" \t"));
    entry.erase(entry.find_last_not_of(" \t") + 1);
    if (entry.empty())
      throw ClientError("bad_request", "bad server list '" + list + "': an empty entry (want HOST:PORT,HOST:PORT,...)");
    auto [host, port] = ParseServerAddress(entry);
    out.push_back({host, port});
    if (comma == list.size()) return out;
    from = comma + 1;
  }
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
        r = ParseSequenceReply(ReplyHeader(f, uint8_t(MessageType::kQuerySequence)), f.body, frames.size());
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
