// A Client's connection: connecting (TCP, TLS, the token's hello), deadlines, and framing.
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sys/socket.h>

#include <algorithm>
#include <cstdio>
#include <limits>

#include "client/client_impl.h"
#include "client/replies.h"

namespace revisit::client {

using proto::MessageType;

namespace {
// A connection whose peer stops answering (its host lost, a network partition) is found dead by
// TCP keepalive: probes after 10 s idle, every 5 s, 3 unanswered; data unacknowledged for 30 s
// ends it too (TCP_USER_TIMEOUT). A read or write then fails as a lost connection.
constexpr int kKeepIdleS = 10, kKeepIntervalS = 5, kKeepCount = 3, kUserTimeoutMs = 30000;

uint32_t GetU32(const char* p) {
  auto u = reinterpret_cast<const unsigned char*>(p);
  return (uint32_t(u[0]) << 24) | (uint32_t(u[1]) << 16) | (uint32_t(u[2]) << 8) | uint32_t(u[3]);
}
}  // namespace

std::string ServerAddress::ToString() const {
  const bool v6 = host.find(':') != std::string::npos;
  return (v6 ? "[" + host + "]" : host) + ":" + std::to_string(port);
}

void Connection::ConnectTo(const ServerAddress& s) {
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

void Connection::ConnectAny(size_t first) {
  std::string why;
  // The running call's deadline again afterwards, whatever ConnectTo or SayHello throws.
  struct RestoreDeadline {
    Connection* m;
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

bool Connection::PeerClosed() {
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

void Connection::Expired(const char* doing) {
  if (connecting)
    throw ClientError(kConnectionFailed, "server " + Where() + " did not answer within " +
                                             std::to_string(kConnectTimeout.count()) + " s of connecting");
  char seconds[32];
  std::snprintf(seconds, sizeof seconds, "%g", options.timeout_s);
  Close(std::string("a call passed its deadline of ") + seconds + " s");
  throw ClientError(kTimeout, "server " + Where() + " did not answer within " + seconds + " s (" + doing +
                                  "); the connection is closed and the request not resent");
}

void Connection::BrokenFraming(const std::string& why) {
  Close("the server sent a bad frame (" + why + ")");
  throw ClientError(kProtocolError, "bad frame from server " + Where() + ": " + why + "; the connection is closed");
}

uint32_t Connection::Send(uint8_t type, const nlohmann::json& header, const std::string& body) {
  if (!socket.is_open())
    throw ClientError(kConnectionLost, "the connection to server " + Where() + " is closed: " +
                                           (closed_why.empty() ? "it was lost" : closed_why));
  proto::Frame f;
  f.type = type;
  f.request_id = next_id++;
  try {
    f.header = header.dump();
  } catch (const nlohmann::json::type_error& e) {  // a string that is not UTF-8 (a name, a traversal)
    throw ClientError("bad_request", std::string("the request holds text that is not UTF-8: ") + e.what());
  }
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

size_t Connection::ReadSome(char* p, size_t n) {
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

void Connection::ReadInto(std::string& out, size_t n) {
  constexpr size_t kStep = 1u << 20;
  const size_t take = std::min(n, in.size() - in_pos);
  out.assign(in.data() + in_pos, take);
  in_pos += take;
  for (size_t filled = take; filled < n;) {
    out.resize(std::min(n, filled + kStep));
    while (filled < out.size()) filled += ReadSome(out.data() + filled, out.size() - filled);
  }
}

proto::Frame Connection::Receive() {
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

void Connection::SayHello() {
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

}  // namespace revisit::client
