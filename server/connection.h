// Connection: one client socket. Reads frames with the incremental decoder, hands each request
// to the RequestHandler and writes responses in completion order (they carry request ids).
// Broken framing gets one error frame, then the connection closes; nothing a connection does
// can stall another. With a TLS context the connection first completes a TLS handshake and
// then carries the same frames inside TLS.
#pragma once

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
  void Start();
  // Closes the socket (from any thread).
  void Close();

 private:
  void Read();
  void OnRead(const boost::system::error_code& ec, size_t n);
  void ProcessBuffered();
  void Send(std::string bytes, bool close_after);
  void Write();
  // Calls f with the stream frames travel on: the TLS stream, or the plain socket.
  template <class F>
  void WithStream(F&& f) {
    if (tls_) f(*tls_);
    else f(socket_);
  }

  boost::asio::ip::tcp::socket socket_;  // plain TCP, or moved into tls_
  std::unique_ptr<boost::asio::ssl::stream<boost::asio::ip::tcp::socket>> tls_;
  boost::asio::strand<boost::asio::any_io_executor> strand_;
  boost::asio::steady_timer handshake_deadline_;  // TLS only: drops a client slow to handshake
  const int handshake_timeout_ms_;
  RequestHandler* handler_;
  const int max_inflight_;
  proto::FrameDecoder decoder_;
  std::array<char, 65536> buf_;
  std::deque<std::string> out_;
  bool writing_ = false, reading_ = false, closing_ = false, close_after_write_ = false;
  int inflight_ = 0;
};

}  // namespace revisit::server
