// HttpEndpoint: a program's --http HOST:PORT, for monitoring (Boost.Beast, plain HTTP/1.1);
// revisitd and revisit-ros2 serve one:
//   GET /metrics   Prometheus text format (Handlers::metrics; http/prometheus_text.h writes it)
//   GET /healthz   200 "ok" while the process serves
//   GET /readyz    200 "ready" while Handlers::ready says so (revisitd: the model and database
//                  are loaded and it is not stopping); 503 with the reason otherwise
// Anything else is 404 (405 for another method). Requests are bounded (8 KiB of headers, no
// body, 10 s to arrive); connections may be kept alive, at most `max_connections` at once (more
// are closed on accept). It carries no authentication and /metrics names every map: it is for
// the operator, bound to loopback or a monitoring network.
#pragma once

#include <atomic>
#include <functional>
#include <memory>
#include <optional>
#include <string>

#include <boost/asio.hpp>

namespace revisit::http {

class HttpEndpoint {
 public:
  struct Handlers {
    std::function<std::string()> metrics;
    std::function<bool(std::string* why)> ready;
    std::string server_name = "revisitd";  // the replies' Server header
  };
  // Binds and listens (throws std::runtime_error, naming --http, on failure); serves on `io`'s threads.
  HttpEndpoint(boost::asio::io_context& io, const std::string& host, uint16_t port, Handlers handlers,
               int max_connections = 64);
  uint16_t port() const { return port_; }
  int open_connections() const { return open_->load(); }
  void Close();

 private:
  void Accept();
  boost::asio::ip::tcp::acceptor acceptor_;
  boost::asio::steady_timer retry_;
  std::shared_ptr<const Handlers> handlers_;
  uint16_t port_ = 0;
  const int max_connections_;
  std::shared_ptr<std::atomic<int>> open_ = std::make_shared<std::atomic<int>>(0);
  uint64_t refused_ = 0;  // touched by the accept handler only
};

}  // namespace revisit::http
