// Not part of the installed client API: the connection under a Client (Connection) and what
// the client's files share: connection.cc (connecting, TLS, framing, deadlines), pipeline.cc
// (requests in flight, resends), replies.cc (reading replies), calls.cc (the typed calls).
#pragma once

#include <chrono>
#include <cstdint>
#include <functional>
#include <memory>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include <boost/asio.hpp>
#include <boost/asio/ssl.hpp>
#include <nlohmann/json.hpp>

#include "client/revisit_client.h"
#include "proto/frame.h"
#include "proto/messages.h"

namespace revisit::client {

namespace asio = boost::asio;

// Client-side error codes (the server's are proto::errc).
inline constexpr const char* kConnectionFailed = "connection_failed";
inline constexpr const char* kConnectionLost = "connection_lost";
inline constexpr const char* kTimeout = "timeout";
inline constexpr const char* kProtocolError = proto::errc::kProtocolError;
// No reply frame is taken beyond this, whatever a server's hello announces.
inline constexpr size_t kMaxReplyFrameBytes = 1u << 30;
inline constexpr size_t kMinReplyBytes = 64u << 10;  // ClientOptions::max_reply_bytes at least
// Connecting to one server (TCP, the TLS handshake and the token's hello) must end within this;
// otherwise that server counts as unreachable and the next one is tried.
inline constexpr auto kConnectTimeout = std::chrono::seconds(5);

inline bool IsError(const proto::Frame& f) { return f.type == static_cast<uint8_t>(proto::MessageType::kError); }

// The bytes an asynchronous read or write moved (connect and handshake handlers have none).
inline void TakeBytes(size_t* n, size_t bytes) { *n = bytes; }
template <class T>
void TakeBytes(size_t*, const T&) {}

struct Connection {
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
  [[noreturn]] void Expired(const char* doing);
  // The stream cannot be followed any further.
  [[noreturn]] void BrokenFraming(const std::string& why);
  // A hello's answer on this connection tells what the server takes: replies may be that large
  // too (plus options.max_reply_bytes for what a reply adds to a request's size).
  void LearnLimits(int64_t max_frame_bytes) {
    const size_t announced =
        static_cast<size_t>(std::clamp<int64_t>(max_frame_bytes, 0, static_cast<int64_t>(kMaxReplyFrameBytes)));
    reply_limit = std::min(kMaxReplyFrameBytes, options.max_reply_bytes + announced);
  }

  uint32_t Send(uint8_t type, const nlohmann::json& header, const std::string& body);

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
  size_t ReadSome(char* p, size_t n);
  // Fills `out` with the next n bytes of the stream: those already read first, then straight from it.
  // `out` grows as the bytes arrive (1 MiB at a time), so that a length a server announced but
  // does not send costs no memory.
  void ReadInto(std::string& out, size_t n);

  // The next frame from the server. Its magic and version are checked byte by byte as they
  // arrive, and its lengths against reply_limit before any of its header or body is read.
  proto::Frame Receive();

  // The token's hello on a new connection; the server's refusal ("unauthorized") is thrown.
  void SayHello();
};

// The client's own way in to a Client (RawCall and the typed calls).
struct ClientAccess {
  static Connection& Of(Client& c) { return *c.impl_; }
};

// Sends one request and waits for its answer: {header JSON, body}; throws ClientError on an
// error frame, and fails over as the Client constructor says.
std::pair<nlohmann::json, std::string> Call(Connection& m, uint8_t type, const nlohmann::json& header,
                                            const std::string& body = {});

}  // namespace revisit::client
