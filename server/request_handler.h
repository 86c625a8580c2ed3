// RequestHandler: turns one request frame into one response frame. Never throws; every
// failure becomes an error frame with a stable code. Searches and other in-memory work run on
// the work pool, image decoding on the decode pool, requests that read or write the database
// (uploads' commits among them) on the store pool, inference on the batch pool, so I/O threads
// never block and a slow database never holds the threads queries search on.
// docs/development.md follows a query through it, function by function.
#pragma once

#include <atomic>
#include <chrono>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <shared_mutex>
#include <utility>

#include <boost/asio/thread_pool.hpp>
#include <nlohmann/json.hpp>

#include "http/prometheus_text.h"
#include "proto/replies.h"
#include "inference/batch_pool.h"
#include "inference/image_decoder.h"
#include "proto/messages.h"
#include "proto/requests.h"
#include "server/auth.h"
#include "server/map_registry.h"
#include "server/options.h"

namespace revisit::server {

// What one connection has proven: the token presented in its hello (with an auth file).
struct Session {
  std::string token;                           // as sent in hello; empty before
  std::shared_ptr<const AuthTable> table;      // the table `principal` was found in
  std::shared_ptr<const Principal> principal;  // null: not (or no longer) authenticated
  int auth_failures = 0;  // hellos refused and requests refused as unauthorized on this connection
};

class RequestHandler {
 public:
  using Reply = std::function<void(proto::Frame)>;

  RequestHandler(const ServerOptions& options, MapRegistry* registry, inference::BatchPool* pool,
                 std::string model_identity);
  ~RequestHandler();

  // `reply` is called exactly once, from any thread. `session` is the connection's; it is read
  // and updated (hello) synchronously, on the caller's thread.
  void Handle(proto::Frame request, Session* session, Reply reply);

  // The tokens and rights in force (null: no authentication). Safe to call while serving
  // (SIGHUP): sessions look their token up again in the new table.
  void SetAuth(std::shared_ptr<const AuthTable> table);
  bool auth_enabled();

  // From now on new requests get shutting_down. Waits up to grace_ms for in-flight ones.
  // Returns the number still in flight when it gave up.
  int Drain(int grace_ms);
  void StopWorkers();

  // Prometheus text exposition of every counter (the /metrics page; names in docs/operations.md).
  std::string PrometheusText();
  // Ready to serve: model and database loaded (they are, once a handler exists) and not draining.
  bool Ready(std::string* why) const;

  void CountConnection(int delta);
  int64_t open_connections() const { return connections_.load(); }
  // Request bytes held by connections (partial frames and requests in flight), server-wide.
  void AddBuffered(int64_t delta) { buffered_bytes_ += delta; }
  int64_t buffered_bytes() const { return buffered_bytes_.load(); }
  // Reply bytes queued on connections and not yet written, server-wide (for stats).
  void AddQueuedReplies(int64_t delta) { queued_reply_bytes_ += delta; }
  void CountFramingError(const std::string& code);

 private:
  // One request being answered: what its reply needs (type and id), who sent it (for logs), and
  // the reply, called exactly once (null after). Carried along the request's thread hops
  // instead of its frame.
  struct Call {
    uint8_t type = 0;
    uint32_t id = 0;
    std::string who;  // the token's name; "(no auth)" without authentication
    Reply reply;
    Call() = default;
    Call(const Call&) = default;
    Call& operator=(const Call&) = default;
    // A Call moved to another thread leaves no reply behind, so that the catch in Handle does
    // not answer it a second time (a moved-from std::function is only "valid but unspecified").
    Call(Call&& other) noexcept
        : type(other.type), id(other.id), who(std::move(other.who)), reply(std::exchange(other.reply, nullptr)) {}
    Call& operator=(Call&& other) noexcept {
      type = other.type;
      id = other.id;
      who = std::move(other.who);
      reply = std::exchange(other.reply, nullptr);
      return *this;
    }
  };
  using Body = std::shared_ptr<const std::string>;  // a request's body, shared by its hops

  void Dispatch(proto::Frame request, Session* session, Call& call);
  // With authentication: false after answering unauthorized/forbidden (logged with the token's
  // name) when the session may not send this request. Sets call.who.
  bool Authorize(Call& call, Session* session, const nlohmann::json& header);
  // The reply: a response of the request's type, or an error (counted by its code here).
  void Answer(Call& call, const nlohmann::json& header, std::string body = {});
  void Fail(Call& call, const std::string& code, const std::string& message);
  void Fail(Call& call, const proto::Error& error) { Fail(call, error.code, error.message); }
  void Fail(Call& call, const Status& status);

  // One function per message: parse (proto/requests.h), check, describe, search, reply. Each
  // answers `call`, or moves it on to the work pool where it is answered (so that an exception
  // before the hand-off is still answered by Handle).
  void HandleHello(Call& call, const nlohmann::json& header, Session* session);
  void HandleCreateMap(Call& call, const nlohmann::json& header);
  void HandleDeleteMap(Call& call, const nlohmann::json& header);
  void HandleMapInfo(Call& call, const nlohmann::json& header);
  void HandleRedescribeMap(Call& call, const nlohmann::json& header);
  void HandleListMaps(Call& call, std::shared_ptr<const Principal> principal);
  void HandleStats(Call& call, const Principal* principal);
  void HandleDeletePlaces(Call& call, const nlohmann::json& header);
  void HandleUpload(Call& call, const nlohmann::json& header, Body body);
  // Upload's steps after HandleUpload, in order.
  void UploadUnlessRetry(Call& call, const proto::UploadRequest& req, Body body);
  void StoreUpload(Call& call, const std::string& map, const storage::PlaceRow& place, const Body& image,
                   const inference::Description& described);
  void AnswerUpload(Call& call, const storage::PlaceRow& stored, bool duplicate);
  void HandleQuery(Call& call, const nlohmann::json& header, Body body);
  void SearchAndAnswer(Call& call, const std::string& map, const QuerySpec& spec, inference::Description d);
  void HandleDescribe(Call& call, Body body);
  void HandleQuerySequence(Call& call, const nlohmann::json& header, Body body);
  void SequenceSearchAndAnswer(Call& call, proto::QuerySequenceRequest& req,
                               std::vector<inference::Description> described);

  // Runs `task` on the work pool; an exception it throws answers the request with `internal`
  // (unless it was answered already).
  void OnWorkPool(Call call, std::function<void(Call&)> task);
  void OnStorePool(Call call, std::function<void(Call&)> task);  // store_: work that calls the database
  void OnPool(boost::asio::thread_pool& pool, Call call, std::function<void(Call&)> task);
  // A byte range [offset, offset + size) of a request's body.
  struct Slice {
    size_t offset = 0, size = 0;
  };
  // Decodes and preprocesses the images in `slices` of `body` on the decode pool, then describes
  // them on the batch pool; `then` runs on `then_pool` (null: the work pool) with their
  // descriptions, in slice order (each with its second-stage vector where the model has one).
  // Any image that does not decode fails the request (bad_image) before inference; a full queue
  // fails it with overloaded.
  using DescribedThen = std::function<void(std::vector<inference::Description>, Call&)>;
  void DescribeImages(Call call, Body body, std::vector<Slice> slices, DescribedThen then,
                      boost::asio::thread_pool* then_pool = nullptr);
  // The decoder's limits and scale for this server's model and flags.
  inference::DecodeOptions DecodeOptionsForModel() const;
  // A decoder refusal as the client reads it: "body is ..." (the limits carry the flags' names).
  static Status ForClient(Status s);
  // Decodes within the limits (at reduced scale where that is enough) and preprocesses into the
  // network's input; kInvalidArgument with the client's message otherwise.
  Status DecodeForModel(const char* data, size_t size, std::vector<float>* input) const;
  // Describes one image and waits for it (for background jobs, never on I/O or work threads).
  bool DescribeBlocking(const std::string& bytes, std::vector<float>* out, std::vector<float>* rerank,
                        std::string* why);
  // The stats reply (request_metrics.cc, with PrometheusText).
  // principal: the caller's token (null without an auth file), whose visible maps are counted.
  proto::StatsReply Stats(const Principal* principal);

  const ServerOptions options_;
  MapRegistry* registry_;
  inference::BatchPool* pool_;
  const std::string model_identity_;
  const proto::RequestLimits limits_;
  // Logs an authentication failure, rate-limited (WarnAuthFailure).
  void WarnAuthFailure(const std::string& line);
  std::mutex auth_log_mu_;
  std::chrono::steady_clock::time_point auth_log_window_{};
  int auth_log_lines_ = 0;
  int64_t auth_log_suppressed_ = 0;
  std::mutex auth_mu_;
  std::shared_ptr<const AuthTable> auth_;
  boost::asio::thread_pool work_;    // searches, hashing, in-memory requests; --work-threads threads
  boost::asio::thread_pool decode_;  // image decoding and preprocessing (DescribeImages), --work-threads threads
  // Requests that call the database, --work-threads threads: uploads' commits (StoreUpload,
  // waiting there for the commit ahead of them, MapRegistry's group commit), map_info,
  // create_map, delete_map, delete_places, redescribe_map. Every database call waits for the
  // database's one lock, which a commit holds while it writes: on threads of their own, a slow
  // commit and whatever waits behind it never hold the threads that queries search on.
  boost::asio::thread_pool store_;
  std::shared_mutex pools_mu_;        // held shared while posting to any of the three pools
  bool pools_stopped_ = false;        // StopWorkers began: nothing more is posted
  std::atomic<bool> draining_{false};
  std::atomic<int> inflight_{0};
  const std::chrono::steady_clock::time_point started_ = std::chrono::steady_clock::now();
  std::mutex stats_mu_;
  std::map<std::string, uint64_t> requests_, errors_;
  // Request latency by message type (from arrival to reply), Prometheus buckets in seconds.
  std::map<std::string, http::Histogram> latency_;
  void Observe(const std::string& type, double seconds);
  std::atomic<int64_t> connections_{0}, connections_total_{0};
  std::atomic<int64_t> buffered_bytes_{0}, queued_reply_bytes_{0};
};

}  // namespace revisit::server
