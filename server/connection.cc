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
      deadline_(strand_),
      retry_read_(strand_),
      penalty_(strand_),
      options_(options),
      handler_(handler),
      auth_required_(handler->auth_enabled()),
      decoder_(options.max_frame_bytes) {
  if (tls) tls_ = std::make_unique<asio::ssl::stream<asio::ip::tcp::socket>>(std::move(socket_), *tls);
  handler_->CountConnection(+1);
  // With authentication, frames before a successful hello are small: an unauthenticated client
  // cannot make the server hold large frames.
  if (auth_required_) decoder_.set_max_frame_bytes(std::min(options.max_frame_bytes, kPreAuthFrameBytes));
}

Connection::~Connection() {
  handler_->AddBuffered(-held_);
  handler_->AddQueuedReplies(-static_cast<int64_t>(out_bytes_));
  handler_->CountConnection(-1);
}

void Connection::Start() {
  asio::dispatch(strand_, [self = shared_from_this()] {
    if (!self->tls_) {
      self->Read();
      self->ArmDeadline();
      return;
    }
    // A client that connects and never completes the handshake does not hold the connection.
    self->handshake_deadline_.expires_after(std::chrono::milliseconds(self->options_.tls_handshake_timeout_ms));
    self->handshake_deadline_.async_wait([self](const boost::system::error_code& ec) {
      if (ec) return;  // cancelled: the handshake finished first
      spdlog::debug("TLS handshake not finished in {} ms: closing", self->options_.tls_handshake_timeout_ms);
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
                                  self->last_activity_ = Clock::now();
                                  self->Read();
                                  self->ArmDeadline();
                                }));
  });
}

void Connection::Close() {
  asio::dispatch(strand_, [self = shared_from_this()] {
    if (self->closing_) return;
    self->closing_ = true;
    boost::system::error_code ec;
    self->deadline_.cancel();
    self->retry_read_.cancel();
    self->penalty_.cancel();
    self->handshake_deadline_.cancel();
    auto& tcp = self->tls_ ? self->tls_->next_layer() : self->socket_;
    tcp.shutdown(asio::ip::tcp::socket::shutdown_both, ec);
    tcp.close(ec);
  });
}

void Connection::UpdateHeld() {
  const int64_t now = static_cast<int64_t>(decoder_.buffered()) + inflight_bytes_;
  handler_->AddBuffered(now - held_);
  held_ = now;
}

void Connection::Read() {
  if (closing_ || reading_ || close_after_write_ || peer_closed_) return;
  if (Clock::now() < penalty_until_) {  // PenalizeAuthFailure's timer resumes
    paused_ = true;
    return;
  }
  // Paused: a reply or a finished write re-arms the read.
  if (inflight_ >= options_.max_inflight_per_connection || out_bytes_ > options_.max_queued_reply_bytes) {
    paused_ = true;
    return;
  }
  if (handler_->buffered_bytes() > static_cast<int64_t>(options_.max_buffered_bytes)) {
    // The server holds too many request bytes: look again shortly (nothing else would wake us).
    paused_ = true;
    if (retry_pending_) return;
    retry_pending_ = true;
    retry_read_.expires_after(std::chrono::milliseconds(10));
    retry_read_.async_wait(
        asio::bind_executor(strand_, [self = shared_from_this()](const boost::system::error_code& ec) {
          self->retry_pending_ = false;
          if (ec) return;
          self->Read();
          self->ArmDeadline();
        }));
    return;
  }
  // The client was made to wait: a frame it had started gets its full time from now.
  if (paused_ && decoder_.buffered() > 0) frame_started_ = Clock::now();
  paused_ = false;
  reading_ = true;
  WithStream([this](auto& stream) {
    stream.async_read_some(asio::buffer(buf_), asio::bind_executor(strand_, [self = shared_from_this()](
                                                                                const boost::system::error_code& ec,
                                                                                size_t n) { self->OnRead(ec, n); }));
  });
}

void Connection::OnRead(const boost::system::error_code& ec, size_t n) {
  reading_ = false;
  if (closing_) return;
  if (ec) {
    // End of stream (a half-close, or the peer went away): what it sent is still answered.
    peer_closed_ = true;
    CloseIfDone();
    return;
  }
  if (decoder_.buffered() == 0) frame_started_ = Clock::now();
  last_activity_ = Clock::now();
  decoder_.Append(buf_.data(), n);
  ProcessBuffered();
  UpdateHeld();
  Read();
  ArmDeadline();
}

void Connection::ProcessBuffered() {
  while (!closing_ && !AuthPenaltyApplies() && !close_after_write_ && inflight_ < options_.max_inflight_per_connection &&
         out_bytes_ <= options_.max_queued_reply_bytes) {
    proto::DecodeResult r = decoder_.Next();
    if (r.status == proto::DecodeStatus::kNeedMore) break;
    if (r.status == proto::DecodeStatus::kError) {
      handler_->CountFramingError(r.error_code);
      Send(proto::EncodeFrame(proto::MakeError(r.request_id, r.error_code, r.error_message + "; closing connection")),
           true);
      break;
    }
    // The next frame (if any bytes of it are here) started now.
    frame_started_ = Clock::now();
    ++inflight_;
    const int64_t bytes = static_cast<int64_t>(r.frame.header.size() + r.frame.body.size() + proto::kFrameHeaderSize);
    inflight_bytes_ += bytes;
    // The reply holds the connection: it lives until every answer is written or dropped.
    const bool authenticated_before = session_.principal != nullptr;
    handler_->Handle(std::move(r.frame), &session_, [self = shared_from_this(), bytes](proto::Frame response) {
      std::string encoded = proto::EncodeFrame(response);
      asio::dispatch(self->strand_, [self, bytes, encoded = std::move(encoded)]() mutable {
        --self->inflight_;
        self->inflight_bytes_ -= bytes;
        self->last_activity_ = Clock::now();
        self->Send(std::move(encoded), false);
        self->ProcessBuffered();  // frames held back by the in-flight limit
        self->UpdateHeld();
        self->Read();
        self->CloseIfDone();
        self->ArmDeadline();
      });
    });
    // hello runs synchronously: once it authenticated, full-size frames are accepted.
    if (!authenticated_before && session_.principal) decoder_.set_max_frame_bytes(options_.max_frame_bytes);
    // ... and once a failed hello took it away, small frames again.
    if (authenticated_before && !session_.principal)
      decoder_.set_max_frame_bytes(std::min(options_.max_frame_bytes, kPreAuthFrameBytes));
  }
}

bool Connection::AuthPenaltyApplies() {
  // Checked before every frame: a synchronous reply (hello, unauthorized) runs ProcessBuffered
  // again from inside Handle, so the failure is seen wherever the loop stands.
  if (session_.auth_failures > penalized_failures_) {
    penalized_failures_ = session_.auth_failures;
    PenalizeAuthFailure();
  }
  return Clock::now() < penalty_until_;
}

void Connection::PenalizeAuthFailure() {
  // Token guessing is slowed down, then the connection is closed once the reply is written.
  if (session_.auth_failures >= kMaxAuthFailures) {
    spdlog::debug("closing a connection: {} failed authentications", session_.auth_failures);
    close_after_write_ = true;
    return;
  }
  penalty_until_ = Clock::now() + kAuthPenalty * (1 << (session_.auth_failures - 1));
  penalty_.expires_at(penalty_until_);
  penalty_.async_wait(asio::bind_executor(strand_, [self = shared_from_this()](const boost::system::error_code& ec) {
    if (ec || self->closing_) return;
    self->ProcessBuffered();
    self->UpdateHeld();
    self->Read();
    self->CloseIfDone();
    self->ArmDeadline();
  }));
}

void Connection::Send(std::string bytes, bool close_after) {
  if (closing_) return;
  out_bytes_ += bytes.size();
  handler_->AddQueuedReplies(static_cast<int64_t>(bytes.size()));
  out_.push_back(std::move(bytes));
  if (close_after) close_after_write_ = true;
  Write();
}

void Connection::Write() {
  if (writing_ || out_.empty() || closing_) return;
  writing_ = true;
  write_started_ = Clock::now();
  WithStream([this](auto& stream) {
    asio::async_write(
        stream, asio::buffer(out_.front()),
        asio::bind_executor(strand_, [self = shared_from_this()](const boost::system::error_code& ec, size_t) {
          self->writing_ = false;
          self->out_bytes_ -= self->out_.front().size();
          self->handler_->AddQueuedReplies(-static_cast<int64_t>(self->out_.front().size()));
          self->out_.pop_front();
          if (ec) return self->Close();
          self->last_activity_ = Clock::now();
          if (self->out_.empty() && self->close_after_write_) return self->Close();
          self->Write();
          self->ProcessBuffered();  // below the reply bound again
          self->UpdateHeld();
          self->Read();
          self->CloseIfDone();
          self->ArmDeadline();
        }));
  });
}

void Connection::CloseIfDone() {
  if (peer_closed_ && inflight_ == 0 && out_.empty() && !writing_) {
    // Frames the client sent whole before closing were handled; a partial one never will be.
    if (decoder_.buffered() > 0) spdlog::debug("client closed in the middle of a frame");
    Close();
  }
}

void Connection::ArmDeadline() {
  if (closing_) return;
  Clock::time_point when = Clock::time_point::max();
  const char* why = nullptr;
  if (writing_) {
    when = write_started_ + std::chrono::seconds(options_.idle_timeout_s);
    why = "a reply was not taken by the client";
  } else if (decoder_.buffered() > 0 && !reading_ && inflight_ > 0) {
    // Reading is paused behind requests in flight: the server is the one working.
  } else if (decoder_.buffered() > 0) {
    // Also while paused by the server-wide budget: a stalled partial frame must not hold it.
    when = frame_started_ + std::chrono::milliseconds(options_.frame_timeout_ms);
    why = "a frame was not completed in time";
  } else if (inflight_ == 0 && out_.empty()) {
    when = last_activity_ + std::chrono::seconds(options_.idle_timeout_s);
    why = "idle";
  }
  if (auth_required_ && !session_.principal) {
    const auto hello_by = connected_at_ + std::chrono::milliseconds(options_.hello_timeout_ms);
    if (hello_by < when) {
      when = hello_by;
      why = "no valid hello in time";
    }
  }
  if (!why) {
    deadline_.cancel();
    return;
  }
  deadline_.expires_at(when);
  deadline_.async_wait(
      asio::bind_executor(strand_, [self = shared_from_this(), why](const boost::system::error_code& ec) {
        if (ec || self->closing_) return;  // re-armed or cancelled
        if (Clock::now() < self->deadline_.expiry()) return;
        spdlog::info("closing a connection: {}", why);
        self->Close();
      }));
}

}  // namespace revisit::server
