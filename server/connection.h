// Connection: one client socket. Reads frames with the incremental decoder, hands each request
// to the RequestHandler and writes responses in completion order (they carry request ids).
// Broken framing gets one error frame, then the connection closes; nothing a connection does
// can stall another. With a TLS context the connection first completes a TLS handshake and
// then carries the same frames inside TLS.
//
// Bounded: the connection stops reading (and so lets TCP push back on the client) while it has
// --max-inflight requests in flight, while its queued replies exceed --max-queued-reply-bytes,
// or while the server's buffered request bytes exceed --max-buffered-bytes (then it looks again
// every few milliseconds). It is closed when a started frame is not complete within
// --frame-timeout-ms, when it has been idle (nothing in flight, nothing to write) for
// --idle-timeout-s, or when a reply has not been taken by the client within --idle-timeout-s.
// A client that half-closes still gets the replies to everything it sent; the connection closes
// once they are written. The object lives until its last reply is written or dropped.
#pragma once

#include <array>
#include <chrono>
#include <deque>
#include <memory>
#include <string>

#include <boost/asio.hpp>
#include <boost/asio/ssl.hpp>

#include "proto/frame.h"
#include "server/request_handler.h"

namespace revisit::server {

class Connection : public std::enable_shared_from_this<Connection> {
 public:
  // `tls`: the server's TLS context, or null for plain TCP.
  Connection(boost::asio::ip::tcp::socket socket, RequestHandler* handler, const ServerOptions& options,
             boost::asio::ssl::context* tls = nullptr);
  ~Connection();
  void Start();
  // Closes the socket (from any thread).
  void Close();

 private:
  using Clock = std::chrono::steady_clock;
  void Read();
  void OnRead(const boost::system::error_code& ec, size_t n);
  void ProcessBuffered();
  void Send(std::string bytes, bool close_after);
  void Write();
  // Closes once everything owed to a half-closed client is written.
  void CloseIfDone();
  // The next deadline that applies now (frame completion, idle, a write not taken), armed on
  // deadline_; on expiry the connection is closed with a log line saying which.
  void ArmDeadline();
  // Brings this connection's share of the server's buffered-request budget up to date.
  void UpdateHeld();
  // After a failed hello (or an unauthorized request): frames are not read for kAuthPenalty,
  // doubled with each failure; at kMaxAuthFailures the connection is closed after the reply.
  void PenalizeAuthFailure();
  // Applies a failure not yet penalized; true while frames are held back for one.
  bool AuthPenaltyApplies();
  // Calls f with the stream frames travel on: the TLS stream, or the plain socket.
  template <class F>
  void WithStream(F&& f) {
    if (tls_)
      f(*tls_);
    else
      f(socket_);
  }

  boost::asio::ip::tcp::socket socket_;  // plain TCP, or moved into tls_
  std::unique_ptr<boost::asio::ssl::stream<boost::asio::ip::tcp::socket>> tls_;
  boost::asio::strand<boost::asio::any_io_executor> strand_;
  boost::asio::steady_timer handshake_deadline_;  // TLS only: drops a client slow to handshake
  boost::asio::steady_timer deadline_;            // frame, idle and write timeouts
  boost::asio::steady_timer retry_read_;          // the server's buffer budget was full
  boost::asio::steady_timer penalty_;             // resumes reading after a failed authentication
  const ServerOptions& options_;
  RequestHandler* handler_;
  const bool auth_required_;  // the server has an auth file (fixed for the server's life)
  proto::FrameDecoder decoder_;
  Session session_;  // touched only on strand_ (Handle reads and updates it synchronously)
  std::array<char, 65536> buf_;
  std::deque<std::string> out_;
  size_t out_bytes_ = 0;        // bytes in out_
  int64_t held_ = 0;            // bytes counted against the server's budget
  int64_t inflight_bytes_ = 0;  // bytes of requests being handled
  bool writing_ = false, reading_ = false, closing_ = false, close_after_write_ = false;
  bool peer_closed_ = false;  // the client half-closed (or the read side failed)
  bool retry_pending_ = false;
  bool paused_ = false;  // reading stopped by a limit
  static constexpr int kMaxAuthFailures = 5;
  static constexpr std::chrono::milliseconds kAuthPenalty{200};
  Clock::time_point penalty_until_{};
  int penalized_failures_ = 0;  // session_.auth_failures already penalized
  int inflight_ = 0;
  Clock::time_point frame_started_{}, last_activity_ = Clock::now(), write_started_{};
  const Clock::time_point connected_at_ = Clock::now();
};

}  // namespace revisit::server
