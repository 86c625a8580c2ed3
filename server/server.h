// Server: the listening socket, the I/O threads, and an orderly shutdown:
// stop accepting -> let in-flight requests finish (or fail them with shutting_down after the
// grace period) -> stop inference -> persist changed indexes and checkpoint SQLite -> exit.
#pragma once

#include <atomic>
#include <condition_variable>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#include <boost/asio.hpp>
#include <boost/asio/ssl.hpp>

#include "inference/batch_pool.h"
#include "http/http_endpoint.h"
#include "server/map_registry.h"
#include "server/options.h"
#include "server/request_handler.h"
#include "storage/database.h"

namespace revisit::server {

class Connection;

class Server {
 public:
  explicit Server(ServerOptions options);
  ~Server();

  // Loads the model and database, binds the socket and starts the threads. Throws
  // std::runtime_error with a message fit for an operator on any failure.
  void Start();
  uint16_t port() const { return port_; }
  uint16_t http_port() const;  // 0 without --http
  int http_open_connections() const;  // open HTTP connections now (0 without --http)
  // Blocks until Stop() or (when enabled) SIGINT/SIGTERM, then shuts down in order.
  void Wait(bool handle_signals);
  // Requests shutdown from any thread.
  void Stop();
  // Reads --auth-file again (what SIGHUP does): new tokens and rights apply to the next request
  // of every connection; a file that does not parse leaves the previous ones in force.
  void ReloadAuth();

 private:
  // Start's steps, in order.
  void LoadTls();
  std::string StartInference();
  void OpenDatabase();
  RerankSettings RerankFor(const inference::ModelSpec& spec) const;
  void LoadMaps(const std::string& identity, const RerankSettings& rerank);
  void Listen();
  void StartHttp();
  void StartSaver();
  void Accept();
  void Shutdown();
  void WaitForHangup();

  ServerOptions options_;
  std::unique_ptr<boost::asio::ssl::context> tls_;  // set when the options name a certificate
  std::unique_ptr<storage::Database> db_;
  std::unique_ptr<inference::BatchPool> pool_;
  std::unique_ptr<MapRegistry> registry_;
  std::unique_ptr<RequestHandler> handler_;
  boost::asio::io_context io_;
  std::unique_ptr<boost::asio::executor_work_guard<boost::asio::io_context::executor_type>> guard_;
  boost::asio::ip::tcp::acceptor acceptor_{io_};
  boost::asio::steady_timer accept_retry_{io_};
  std::unique_ptr<boost::asio::signal_set> hangup_;  // SIGHUP: reload the auth file
  std::unique_ptr<http::HttpEndpoint> http_;  // --http, when given
  int accept_backoff_ms_ = 0;                  // accept failed (e.g. EMFILE): try again later
  std::thread saver_;
  std::vector<std::thread> threads_;
  std::mutex conn_mu_;
  std::vector<std::weak_ptr<Connection>> connections_;
  uint16_t port_ = 0;
  int lock_fd_ = -1;  // flock held on <db>.lock while this server runs
  std::mutex stop_mu_;
  std::condition_variable stop_cv_;
  bool stop_requested_ = false, shut_down_ = false;
};

}  // namespace revisit::server
