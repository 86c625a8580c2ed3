#include "http/http_endpoint.h"

#include <atomic>
#include <chrono>

#include <spdlog/spdlog.h>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>

namespace revisit::http {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace bhttp = beast::http;

namespace {

// One HTTP connection: read a request, answer it, repeat while the client keeps it alive.
class HttpSession : public std::enable_shared_from_this<HttpSession> {
 public:
  HttpSession(asio::ip::tcp::socket socket, std::shared_ptr<const HttpEndpoint::Handlers> handlers,
              std::shared_ptr<std::atomic<int>> open)
      : stream_(std::move(socket)), handlers_(std::move(handlers)), open_(std::move(open)) {
    ++*open_;
  }
  ~HttpSession() { --*open_; }
  void Read() {
    parser_.emplace();
    parser_->header_limit(8 * 1024);
    parser_->body_limit(0);
    stream_.expires_after(std::chrono::seconds(10));
    bhttp::async_read(stream_, buffer_, *parser_, [self = shared_from_this()](beast::error_code ec, size_t) {
      if (ec) return self->Close();
      self->Answer(self->parser_->release());
    });
  }

 private:
  void Answer(const bhttp::request<bhttp::empty_body>& req) {
    auto res = std::make_shared<bhttp::response<bhttp::string_body>>();
    res->version(req.version());
    res->keep_alive(req.keep_alive());
    res->set(bhttp::field::server, handlers_->server_name);
    const std::string target(req.target());
    const std::string path = target.substr(0, target.find('?'));
    std::string why;
    if (req.method() != bhttp::verb::get && req.method() != bhttp::verb::head) {
      res->result(bhttp::status::method_not_allowed);
      res->body() = "GET only\n";
    } else if (path == "/metrics") {
      res->result(bhttp::status::ok);
      res->set(bhttp::field::content_type, "text/plain; version=0.0.4; charset=utf-8");
      res->body() = handlers_->metrics();
    } else if (path == "/healthz") {
      res->result(bhttp::status::ok);
      res->body() = "ok\n";
    } else if (path == "/readyz") {
      const bool ready = handlers_->ready(&why);
      res->result(ready ? bhttp::status::ok : bhttp::status::service_unavailable);
      res->body() = ready ? "ready\n" : "not ready: " + why + "\n";
    } else {
      res->result(bhttp::status::not_found);
      res->body() = "not found: /metrics, /healthz and /readyz are served\n";
    }
    if (res->find(bhttp::field::content_type) == res->end())
      res->set(bhttp::field::content_type, "text/plain; charset=utf-8");
    res->prepare_payload();
    if (req.method() == bhttp::verb::head) res->body().clear();
    stream_.expires_after(std::chrono::seconds(10));
    bhttp::async_write(stream_, *res, [self = shared_from_this(), res](beast::error_code ec, size_t) {
      if (ec || !res->keep_alive()) return self->Close();
      self->Read();
    });
  }
  void Close() {
    beast::error_code ec;
    stream_.socket().shutdown(asio::ip::tcp::socket::shutdown_send, ec);
    stream_.close();
  }

  beast::tcp_stream stream_;
  beast::flat_buffer buffer_;
  std::optional<bhttp::request_parser<bhttp::empty_body>> parser_;
  std::shared_ptr<const HttpEndpoint::Handlers> handlers_;
  std::shared_ptr<std::atomic<int>> open_;  // the endpoint's count of open sessions
};

}  // namespace

HttpEndpoint::HttpEndpoint(asio::io_context& io, const std::string& host, uint16_t port, Handlers handlers,
                           int max_connections)
    : acceptor_(io),
      retry_(io),
      handlers_(std::make_shared<const Handlers>(std::move(handlers))),
      max_connections_(max_connections) {
  boost::system::error_code ec;
  auto address = asio::ip::make_address(host, ec);
  if (ec) throw std::runtime_error("invalid --http address '" + host + "'");
  asio::ip::tcp::endpoint ep(address, port);
  acceptor_.open(ep.protocol(), ec);
  if (!ec) acceptor_.set_option(asio::ip::tcp::acceptor::reuse_address(true), ec);
  if (!ec) acceptor_.bind(ep, ec);
  if (!ec) acceptor_.listen(asio::socket_base::max_listen_connections, ec);
  if (ec) throw std::runtime_error("cannot serve HTTP on " + host + ":" + std::to_string(port) + ": " + ec.message());
  port_ = acceptor_.local_endpoint().port();
  if (!address.is_loopback())
    spdlog::warn("HTTP metrics on {} carry no authentication: keep that address to a monitoring network", host);
  Accept();
}

void HttpEndpoint::Accept() {
  acceptor_.async_accept(asio::make_strand(acceptor_.get_executor()),
                         [this](const boost::system::error_code& ec, asio::ip::tcp::socket s) {
                           if (ec == asio::error::operation_aborted || !acceptor_.is_open()) return;
                           if (!ec) {
                             if (open_->load() >= max_connections_) {
                               // Full: closed at once, so idle clients cannot take the process's
                               // descriptors (the protocol port needs them).
                               boost::system::error_code ignored;
                               s.close(ignored);
                               ++refused_;
                               if ((refused_ & (refused_ - 1)) == 0)  // 1, 2, 4, 8, ...: a flood logs little
                                 spdlog::warn("HTTP: {} connections refused so far ({} open, the limit)", refused_,
                                              max_connections_);
                             } else {
                               std::make_shared<HttpSession>(std::move(s), handlers_, open_)->Read();
                             }
                             return Accept();
                           }
                           // e.g. EMFILE: the connection stays in the backlog; try again shortly.
                           retry_.expires_after(std::chrono::milliseconds(100));
                           retry_.async_wait([this](const boost::system::error_code& e) {
                             if (!e) Accept();
                           });
                         });
}

void HttpEndpoint::Close() {
  asio::post(acceptor_.get_executor(), [this] {
    boost::system::error_code ec;
    acceptor_.close(ec);
    retry_.cancel();
  });
}

}  // namespace revisit::http
