#include "server/connection.h"

#include <spdlog/spdlog.h>

#include "proto/messages.h"

namespace revisit::server {

namespace asio = boost::asio;

Connection::Connection(asio::ip::tcp::socket socket, RequestHandler* handler, const ServerOptions& options,
                       asio::ssl::context* tls)
    : socket_(std::move(socket)),
      strand_(asio::make_strand(socket_.get_executor())),
      handshake_deadline_(strand_),
      handshake_timeout_ms_(options.tls_handshake_timeout_ms),
      handler_(handler),
      max_inflight_(options.max_inflight_per_connection),
      decoder_(options.max_frame_bytes) {
  if (tls) tls_ = std::make_unique<asio::ssl::stream<asio::ip::tcp::socket>>(std::move(socket_), *tls);
}

void Connection::Start() {
  handler_->CountConnection(+1);
  asio::dispatch(strand_, [self = shared_from_this()] {
    if (!self->tls_) return self->Read();
    // A client that connects and never completes the handshake does not hold the connection.
    self->handshake_deadline_.expires_after(std::chrono::milliseconds(self->handshake_timeout_ms_));
    self->handshake_deadline_.async_wait([self](const boost::system::error_code& ec) {
      if (ec) return;  // cancelled: the handshake finished first
      spdlog::debug("TLS handshake not finished in {} ms: closing", self->handshake_timeout_ms_);
      self->Close();
    });
    self->tls_->async_handshake(asio::ssl::stream_base::server,
                                asio::bind_executor(self->strand_, [self](const boost::system::error_code& ec) {
                                  self->handshake_deadline_.cancel();
                                  if (ec) {
                                    // Not a TLS client (or a bad one): nothing to answer in.
                                    spdlog::debug("TLS handshake failed: {}", ec.message());
                                    return self->Close();
                                  }
                                  self->Read();
                                }));
  });
}

void Connection::Close() {
  asio::dispatch(strand_, [self = shared_from_this()] {
    if (self->closing_) return;
    self->closing_ = true;
    boost::system::error_code ec;
    auto& tcp = self->tls_ ? self->tls_->next_layer() : self->socket_;
    tcp.shutdown(asio::ip::tcp::socket::shutdown_both, ec);
    tcp.close(ec);
    self->handler_->CountConnection(-1);
  });
}

void Connection::Read() {
  if (closing_ || reading_ || close_after_write_ || inflight_ >= max_inflight_) return;
  reading_ = true;
  WithStream([this](auto& stream) {
    stream.async_read_some(asio::buffer(buf_),
                           asio::bind_executor(strand_, [self = shared_from_this()](const boost::system::error_code& ec,
                                                                                    size_t n) { self->OnRead(ec, n); }));
  });
}

void Connection::OnRead(const boost::system::error_code& ec, size_t n) {
  reading_ = false;
  if (ec) {
    // Peer closed or reset: responses still being computed are dropped when they arrive.
    if (out_.empty()) Close();
    else close_after_write_ = true;
    return;
  }
  decoder_.Append(buf_.data(), n);
  ProcessBuffered();
  Read();
}

void Connection::ProcessBuffered() {
  while (!closing_ && !close_after_write_ && inflight_ < max_inflight_) {
    proto::DecodeResult r = decoder_.Next();
    if (r.status == proto::DecodeStatus::kNeedMore) return;
    if (r.status == proto::DecodeStatus::kError) {
      handler_->CountFramingError(r.error_code);
      Send(proto::EncodeFrame(proto::MakeError(r.request_id, r.error_code, r.error_message + "; closing connection")), true);
      return;
    }
    ++inflight_;
    std::weak_ptr<Connection> weak = shared_from_this();
    handler_->Handle(std::move(r.frame), [weak, this](proto::Frame response) {
      auto self = weak.lock();
      if (!self) return;
      std::string bytes = proto::EncodeFrame(response);
      asio::dispatch(strand_, [self, bytes = std::move(bytes)]() mutable {
        --self->inflight_;
        self->Send(std::move(bytes), false);
        self->ProcessBuffered();  // frames held back by the in-flight limit
        self->Read();
      });
    });
  }
}

void Connection::Send(std::string bytes, bool close_after) {
  if (closing_) return;
  out_.push_back(std::move(bytes));
  if (close_after) close_after_write_ = true;
  Write();
}

void Connection::Write() {
  if (writing_ || out_.empty() || closing_) return;
  writing_ = true;
  WithStream([this](auto& stream) {
    asio::async_write(stream, asio::buffer(out_.front()),
                      asio::bind_executor(strand_, [self = shared_from_this()](const boost::system::error_code& ec, size_t) {
                        self->writing_ = false;
                        self->out_.pop_front();
                        if (ec) return self->Close();
                        if (self->out_.empty() && self->close_after_write_) return self->Close();
                        self->Write();
                      }));
  });
}

}  // namespace revisit::server
