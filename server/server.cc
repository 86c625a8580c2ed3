#include "server/server.h"

#include <fcntl.h>
#include <sys/file.h>
#include <unistd.h>

#include <cerrno>
#include <cmath>
#include <cstring>
#include <filesystem>

#include <spdlog/spdlog.h>

#include "server/connection.h"

namespace revisit::server {

namespace asio = boost::asio;
namespace fs = std::filesystem;

Server::Server(ServerOptions options) : options_(std::move(options)) {}

Server::~Server() {
  Stop();
  Shutdown();
  registry_.reset();
  db_.reset();
  if (lock_fd_ >= 0) ::close(lock_fd_);  // after the database is closed: the next server may take it
}

void Server::Start() {
  if (options_.model_path.empty()) throw std::runtime_error("no model given (--model)");
  if (options_.tls_cert.empty() != options_.tls_key.empty())
    throw std::runtime_error("TLS needs both a certificate (--tls-cert) and its private key (--tls-key)");
  LoadTls();
  const std::string identity = StartInference();
  OpenDatabase();
  LoadMaps(identity, RerankFor(pool_->spec()));
  handler_ = std::make_unique<RequestHandler>(options_, registry_.get(), pool_.get(), identity);
  if (!options_.auth_file.empty()) {
    auto table = AuthTable::Load(options_.auth_file);
    spdlog::info("authentication: {} token(s) from {}", table->size(), options_.auth_file);
    handler_->SetAuth(std::move(table));
  }
  Listen();
  StartHttp();
  guard_ = std::make_unique<asio::executor_work_guard<asio::io_context::executor_type>>(io_.get_executor());
  Accept();
  StartSaver();
  for (int i = 0; i < std::max(1, options_.io_threads); ++i) threads_.emplace_back([this] { io_.run(); });
}

// The certificate and key, when the options name them.
void Server::LoadTls() {
  if (options_.tls_cert.empty()) return;
  namespace ssl = asio::ssl;
  tls_ = std::make_unique<ssl::context>(ssl::context::tls_server);
  tls_->set_options(ssl::context::default_workarounds | ssl::context::no_sslv2 | ssl::context::no_sslv3 |
                    ssl::context::no_tlsv1 | ssl::context::no_tlsv1_1);
  boost::system::error_code ec;
  tls_->use_certificate_chain_file(options_.tls_cert, ec);
  if (ec) throw std::runtime_error("cannot use TLS certificate " + options_.tls_cert + ": " + ec.message());
  tls_->use_private_key_file(options_.tls_key, ssl::context::pem, ec);
  if (ec) throw std::runtime_error("cannot use TLS private key " + options_.tls_key + ": " + ec.message());
}

// The model and its inference pool; returns the model's identity.
std::string Server::StartInference() {
  inference::ModelFiles files{options_.model_path, ""};
  pool_ = std::make_unique<inference::BatchPool>(files, options_.inference);
  const auto& spec = pool_->spec();
  std::string identity = inference::ModelIdentity(files, spec);
  spdlog::info("model {} ({}, {}x{} -> {}-d, identity {}…)", options_.model_path, spec.architecture, spec.input_width,
               spec.input_height, spec.descriptor_dim, identity.substr(0, 12));
  const inference::Describer& net = pool_->describer();
  if (net.engine() == inference::Engine::kXnnpack)
    spdlog::info("inference on XNNPACK: {} workers, batches of {}, {:.0f} MFLOP per image, within {:.1e} of OpenCV dnn",
                 pool_->workers(), pool_->max_batch(), 2e-6 * static_cast<double>(net.macs_per_image()),
                 net.engine_difference());
  else if (!net.fallback_reason().empty())
    spdlog::info("inference on OpenCV dnn ({} workers, batches of {}): XNNPACK not used: {}", pool_->workers(),
                 pool_->max_batch(), net.fallback_reason());
  else
    spdlog::info("inference on OpenCV dnn ({} workers, batches of {})", pool_->workers(), pool_->max_batch());
  return identity;
}

// The database (created, and locked against a second revisitd on the same SQLite file).
void Server::OpenDatabase() {
  const bool sqlite_file = options_.db_path != ":memory:" && !storage::IsPostgresUri(options_.db_path);
  if (sqlite_file) {
    fs::path parent = fs::path(options_.db_path).parent_path();
    std::error_code ec;
    if (!parent.empty()) fs::create_directories(parent, ec);
  }
  if (sqlite_file) {
    // One process per database: a second revisitd on the same file would hand out the same
    // seqs. The lock is on a file beside it (SQLite's own POSIX locks on the database file do
    // not survive another descriptor of that file being closed), and the kernel drops it when
    // the process dies.
    const std::string lock_path = options_.db_path + ".lock";
    lock_fd_ = ::open(lock_path.c_str(), O_RDWR | O_CREAT | O_CLOEXEC, 0644);
    if (lock_fd_ < 0) throw std::runtime_error("cannot open lock file " + lock_path + ": " + std::strerror(errno));
    if (::flock(lock_fd_, LOCK_EX | LOCK_NB) != 0) {
      const int err = errno;
      ::close(lock_fd_);
      lock_fd_ = -1;
      if (err == EWOULDBLOCK)
        throw std::runtime_error("database " + options_.db_path + " is already served by another revisitd (" +
                                 lock_path + " is locked); stop it first, or give this one another --db");
      throw std::runtime_error("cannot lock " + lock_path + ": " + std::strerror(err));
    }
  }
  storage::Status st;
  db_ = storage::Database::Open(options_.db_path, &st);
  if (!db_) throw std::runtime_error(st.message());
  if (db_->migrated_duplicates() > 0)
    spdlog::warn(
        "schema 3: {} place(s) shared a seq with an earlier place of their traversal; they were moved to "
        "the end of it (see map info)",
        db_->migrated_duplicates());
}

namespace {
// " projected onto K of its C channels[, product-quantised in M groups]" for a compact second stage.
std::string ProjectionText(const inference::RerankSpec& r) {
  if (!r.projection) return "";
  std::string text = " projected onto " + std::to_string(r.projection->keep) + " of its " +
                     std::to_string(r.projection->channels) + " channels";
  if (r.projection->Quantised())
    text += ", product-quantised in " + std::to_string(r.projection->subspaces) + " groups";
  return text;
}
}  // namespace

// The model's second stage, with the operator's overrides.
RerankSettings Server::RerankFor(const inference::ModelSpec& spec) const {
  RerankSettings rerank;
  if (spec.rerank) {
    rerank.layer = spec.rerank->TagLayer();
    rerank.dim = spec.rerank->dim;
    if (spec.rerank->projection) {
      rerank.projection = std::make_shared<const index::ChannelProjection>(*spec.rerank->projection);
      rerank.layer_name = spec.rerank->layer;
      rerank.layer_dim = spec.rerank->layer_dim;
    }
    rerank.shortlist = options_.shortlist > 0 ? options_.shortlist : spec.rerank->shortlist;
    rerank.weight = options_.rerank_weight >= 0 ? options_.rerank_weight : spec.rerank->weight;
    rerank.serve = !options_.no_rerank;
    rerank.convert = options_.convert_rerank;
    // A calibration holds for the settings it was fitted with.
    auto calibrated = [&](const std::optional<inference::ConfidenceSpec>& c, int shortlist, const char* what,
                          const char* flag) -> std::optional<index::ConfidenceModel> {
      if (!c || !rerank.serve) return std::nullopt;
      if (c->shortlist != shortlist || std::abs(c->weight - rerank.weight) > 1e-6f) {
        spdlog::warn(
            "confidence: {} answers carry none: the model's calibration was fitted with shortlist {} and "
            "weight {}, this server runs {} {} and weight {}",
            what, c->shortlist, c->weight, flag, shortlist, rerank.weight);
        return std::nullopt;
      }
      return index::ConfidenceModel{c->bias, c->w_best, c->w_margin, c->accept};
    };
    rerank.confidence_single = calibrated(spec.rerank->confidence_single, rerank.shortlist, "single", "--shortlist");
    rerank.confidence_sequence =
        calibrated(spec.rerank->confidence_sequence, options_.sequence_shortlist, "sequence", "--sequence-shortlist");
    if (rerank.serve)
      spdlog::info("re-ranking: second stage {}{} ({} floats, {} bytes per place stored), shortlist {}, weight {}",
                   spec.rerank->layer, ProjectionText(*spec.rerank), rerank.dim,
                   index::SecondStageCodec(rerank.dim, 0, rerank.projection, rerank.layer_dim).stored_bytes(),
                   rerank.shortlist, rerank.weight);
    else
      spdlog::info("re-ranking: off (--no-rerank); new places still store their second stage ({})", spec.rerank->layer);
  } else {
    spdlog::info("re-ranking: off (the model's sidecar has no rerank block)");
  }
  return rerank;
}

// Every map of the database, followed when other replicas write it too.
void Server::LoadMaps(const std::string& identity, const RerankSettings& rerank) {
  const auto& spec = pool_->spec();
  registry_ = std::make_unique<MapRegistry>(
      db_.get(), identity, spec.descriptor_dim, options_.index,
      [](LogLevel level, const std::string& m) {
        if (level == LogLevel::kWarning)
          spdlog::warn("{}", m);
        else
          spdlog::info("{}", m);
      },
      rerank, options_.max_kept_image_bytes);
  if (const Status s = registry_->LoadAll(); !s.ok())
    throw std::runtime_error("cannot load maps from " + db_->description() + ": " + s.message());
  if (db_->shared()) {
    // Other replicas write the same database: follow their changes.
    registry_->Follow(options_.follow_poll_ms);
    spdlog::info("database {} ({} maps), shared: following its change log (LISTEN/NOTIFY, polled every {} ms)",
                 db_->description(), registry_->map_count(), options_.follow_poll_ms);
  } else {
    spdlog::info("database {} ({} maps)", db_->description(), registry_->map_count());
  }
}

// The protocol's listening socket (refused on a non-loopback address without authentication).
void Server::Listen() {
  boost::system::error_code ec;
  auto address = asio::ip::make_address(options_.host, ec);
  if (ec) throw std::runtime_error("invalid listen address '" + options_.host + "'");
  if (options_.auth_file.empty() && !address.is_loopback()) {
    if (!options_.insecure_no_auth)
      throw std::runtime_error("refusing to listen on " + options_.host +
                               " without authentication: give --auth-file (see README, Security), or "
                               "--insecure-no-auth to let anyone on the network change every map");
    spdlog::warn("listening on {} without authentication (--insecure-no-auth): anyone who can connect may delete maps",
                 options_.host);
  }
  asio::ip::tcp::endpoint ep(address, options_.port);
  acceptor_.open(ep.protocol(), ec);
  if (!ec) acceptor_.set_option(asio::ip::tcp::acceptor::reuse_address(true), ec);
  if (!ec) acceptor_.bind(ep, ec);
  if (!ec) acceptor_.listen(asio::socket_base::max_listen_connections, ec);
  if (ec)
    throw std::runtime_error("cannot listen on " + options_.host + ":" + std::to_string(options_.port) + ": " +
                             ec.message());
  port_ = acceptor_.local_endpoint().port();
}

// The --http endpoint (/metrics, /healthz, /readyz), when asked for.
void Server::StartHttp() {
  if (options_.http_host.empty()) return;
  http_ = std::make_unique<http::HttpEndpoint>(
      io_, options_.http_host, options_.http_port,
      http::HttpEndpoint::Handlers{[this] { return handler_->PrometheusText(); },
                                   [this](std::string* why) { return handler_->Ready(why); }},
      options_.http_max_connections);
  spdlog::info("monitoring on http://{}:{} (/metrics, /healthz, /readyz)", options_.http_host, http_->port());
}

// Persists changed indexes periodically, off the I/O threads (serialising takes a while).
void Server::StartSaver() {
  if (options_.index_save_interval_s <= 0) return;
  saver_ = std::thread([this] {
    std::unique_lock<std::mutex> lock(stop_mu_);
    while (!stop_cv_.wait_for(lock, std::chrono::seconds(options_.index_save_interval_s),
                              [this] { return stop_requested_; })) {
      lock.unlock();
      try {
        int n = registry_->SaveDirtyIndexes();
        if (n > 0) spdlog::debug("saved {} index(es)", n);
        registry_->PruneChanges(options_.change_log_max_age_s);
      } catch (const std::exception& e) {
        spdlog::error("saving indexes failed: {} (retried at the next interval)", e.what());
      }
      lock.lock();
    }
  });
}

void Server::Accept() {
  acceptor_.async_accept(asio::make_strand(io_), [this](const boost::system::error_code& ec, asio::ip::tcp::socket s) {
    if (ec) {
      if (ec == asio::error::operation_aborted || !acceptor_.is_open()) return;
      // Out of file descriptors (or another accept failure): the pending connection stays in the
      // backlog, so accepting again at once would spin. Back off 10 ms .. 1 s, one log line each.
      accept_backoff_ms_ = std::min(1000, std::max(10, accept_backoff_ms_ * 2));
      spdlog::warn("accept failed: {}; retrying in {} ms", ec.message(), accept_backoff_ms_);
      accept_retry_.expires_after(std::chrono::milliseconds(accept_backoff_ms_));
      accept_retry_.async_wait([this](const boost::system::error_code& e) {
        if (!e) Accept();
      });
      return;
    }
    accept_backoff_ms_ = 0;
    if (handler_->open_connections() >= options_.max_connections) {
      // Refused in the protocol's terms where the client can read them (plain TCP), then closed.
      spdlog::warn("refusing a connection: {} open (--max-connections)", handler_->open_connections());
      handler_->CountFramingError(proto::errc::kOverloaded);
      if (!tls_) {
        auto sock = std::make_shared<asio::ip::tcp::socket>(std::move(s));
        auto bytes = std::make_shared<std::string>(proto::EncodeFrame(proto::MakeError(
            0, proto::errc::kOverloaded,
            "too many connections (" + std::to_string(options_.max_connections) + "); try again later")));
        asio::async_write(*sock, asio::buffer(*bytes), [sock, bytes](const boost::system::error_code&, size_t) {
          boost::system::error_code ignored;
          sock->shutdown(asio::ip::tcp::socket::shutdown_both, ignored);
          sock->close(ignored);
        });
      }
    } else {
      boost::system::error_code nd;
      s.set_option(asio::ip::tcp::no_delay(true), nd);
      auto c = std::make_shared<Connection>(std::move(s), handler_.get(), options_, tls_.get());
      {
        std::lock_guard<std::mutex> lock(conn_mu_);
        connections_.erase(
            std::remove_if(connections_.begin(), connections_.end(), [](auto& w) { return w.expired(); }),
            connections_.end());
        connections_.push_back(c);
      }
      c->Start();
    }
    Accept();
  });
}

void Server::Stop() {
  std::lock_guard<std::mutex> lock(stop_mu_);
  stop_requested_ = true;
  stop_cv_.notify_all();
}

uint16_t Server::http_port() const { return http_ ? http_->port() : 0; }
int Server::http_open_connections() const { return http_ ? http_->open_connections() : 0; }

void Server::ReloadAuth() {
  if (options_.auth_file.empty()) {
    spdlog::info("SIGHUP: no --auth-file to reload");
    return;
  }
  try {
    auto table = AuthTable::Load(options_.auth_file);
    spdlog::info("auth file reloaded: {} token(s) from {}", table->size(), options_.auth_file);
    handler_->SetAuth(std::move(table));
  } catch (const std::exception& e) {
    spdlog::error("auth file not reloaded, the previous tokens stay in force: {}", e.what());
  }
}

void Server::WaitForHangup() {
  hangup_->async_wait([this](const boost::system::error_code& ec, int) {
    if (ec) return;
    ReloadAuth();
    WaitForHangup();
  });
}

void Server::Wait(bool handle_signals) {
  std::unique_ptr<asio::signal_set> signals;
  if (handle_signals) {
    hangup_ = std::make_unique<asio::signal_set>(io_, SIGHUP);
    WaitForHangup();
    signals = std::make_unique<asio::signal_set>(io_, SIGINT, SIGTERM);
    signals->async_wait([this](const boost::system::error_code& ec, int sig) {
      if (!ec) {
        spdlog::info("signal {}: shutting down", sig);
        Stop();
      }
    });
  }
  {
    std::unique_lock<std::mutex> lock(stop_mu_);
    stop_cv_.wait(lock, [this] { return stop_requested_; });
  }
  if (signals) {
    boost::system::error_code ec;
    signals->cancel(ec);
    hangup_->cancel(ec);
  }
  Shutdown();
}

void Server::Shutdown() {
  if (shut_down_ || !handler_) return;
  Stop();
  shut_down_ = true;
  asio::post(io_, [this] {
    boost::system::error_code ec;
    acceptor_.close(ec);
    accept_retry_.cancel();
  });
  if (http_) http_->Close();
  if (saver_.joinable()) saver_.join();
  const int left = handler_->Drain(options_.shutdown_grace_ms);
  if (left > 0) spdlog::warn("{} request(s) still in flight after the grace period", left);
  registry_->StopJobs();  // re-describe jobs use the inference pool
  registry_->StopFollowing();
  pool_->Stop();
  handler_->StopWorkers();
  const int saved = registry_->SaveDirtyIndexes();
  db_->Checkpoint();
  spdlog::info("saved {} index(es); database flushed", saved);
  {
    std::lock_guard<std::mutex> lock(conn_mu_);
    for (auto& w : connections_)
      if (auto c = w.lock()) c->Close();
  }
  guard_.reset();
  // Let the closes and the last writes run, then stop.
  asio::post(io_, [this] { io_.stop(); });
  for (auto& t : threads_)
    if (t.joinable()) t.join();
  threads_.clear();
}

}  // namespace revisit::server
