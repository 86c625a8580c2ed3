// Revisit client library: a blocking connection to revisitd.
//
//   revisit::client::Client c("127.0.0.1", 7878);
//   c.CreateMap("campus");
//   c.Upload("campus", {.traversal = "day1", .name = "img0.jpg", .image = bytes});
//   auto candidates = c.Query("campus", query_bytes, {.k = 10});
//
// Every failure throws ClientError with the server's stable error code (see PROTOCOL.md) or a
// client-side code: "connection_failed", "connection_lost", "timeout" (a call passed its deadline,
// ClientOptions::timeout_s) or "protocol_error" (a reply that is not JSON, not an object, nests
// deeper than 64 levels, lacks a field the call needs or has one of another type, or a frame
// larger than the client takes; fields a newer server adds are ignored). A Client is not
// thread-safe: use one per thread (connections are cheap).
//
// Several replicas: Client(ParseServerList("a:7878,b:7878")) fails over between them (see
// the constructor).
#pragma once

#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include "proto/filters.h"
#include "proto/replies.h"

namespace revisit::client {

class ClientError : public std::runtime_error {
 public:
  ClientError(std::string code, const std::string& message) : std::runtime_error(message), code_(std::move(code)) {}
  const std::string& code() const { return code_; }

 private:
  std::string code_;
};

// The server's replies, as proto/replies.h types them (one wire model for server and clients).
using ServerHello = proto::HelloReply;  // hello: the server, its limits and its model
using proto::ModelInfo;
using proto::MapListing;  // list_maps
using MapDetails = proto::MapInfoReply;  // map_info
using proto::TraversalInfo;
using proto::MapModel;
using proto::KeptImages;
using proto::RedescribeProgress;
using proto::RerankInfo;
using proto::IndexInfo;
using ServerStats = proto::StatsReply;  // stats
using proto::InferenceStats;

// One candidate of a query or sequence query: a stored place and how it matched.
struct Candidate {
  int64_t place_id = 0;
  std::string name;  // the uploaded image's file name
  std::string traversal;
  int64_t seq = 0;     // position in its traversal
  float distance = 0;  // Euclidean descriptor distance: smaller is more similar
  // What ranked it (lower is better): with `reranked`, the fused score of the two stages (the
  // 128-d distance and the model's second stage, z-scored over the shortlist); otherwise the
  // distance itself.
  float score = 0;
  bool reranked = false;  // the server re-ranked this query's shortlist (QueryOptions::rerank)
  std::optional<double> timestamp;
  std::string meta = "{}";  // pose / GPS / anything given at upload: a JSON object, as compact JSON text
  // Sequence queries only: the mean z-scored distance along the best path ending here (lower is
  // better; what ranked the candidate), that path's velocity in places per frame, and how many
  // of the window's frames found a place on it.
  std::optional<float> sequence_score;
  std::optional<float> velocity;
  int frames_matched = 0;
  // The answer's confidence in its best candidate, so set on candidates[0] only: the calibrated
  // probability that it is a true revisit, and whether that reaches the model's acceptance
  // threshold (chosen for 99% precision where it was fitted). The server gives it where the
  // model's sidecar is calibrated for the answer: a query by image re-ranked with the server's
  // default shortlist, a sequence whose every frame was scored over both stages. Otherwise
  // (a query by descriptor, rerank off, a custom shortlist, a model without calibration) none.
  std::optional<float> confidence;
  bool accept = false;
};

// Which places a query or sequence query may answer (every field optional: exclude_traversals,
// traversals, near, time_from/time_to), applied inside the server's index search, so that k places
// that pass come back when the map has them. NearFilter: within `radius` metres of (x, y) (meta
// "x", "y") or, with lat_lon, of (x = lat, y = lon) (meta "lat", "lon", great-circle distance).
using proto::NearFilter;
using PlaceFilter = proto::PlaceFilters;

struct QueryOptions {
  int k = 10;  // candidates wanted (at most)
  PlaceFilter filter;
  std::optional<float> max_distance;  // drop candidates farther than this (>= 0); none: no cut-off
  bool rerank = true;  // re-rank the shortlist with the model's second stage where the map has it
  std::optional<int> shortlist;  // nearest places re-ranked; none: the server's default (--shortlist)
};

struct SequenceOptions {
  int k = 10;  // candidates wanted (at most)
  PlaceFilter filter;
  double min_velocity = 0.5, max_velocity = 2.0;  // places of the map per frame, 0 <= min <= max <= 4
};

// One frame of a sequence query: an encoded image, or a descriptor the server returned for it
// earlier (then no image is sent and no inference is spent on it), with the second stage it
// returned with it where it did (then the frame is sent as "described" and scored over both
// stages, as an image frame is; without it, by its 128-d descriptor alone).
struct SequenceFrame {
  std::string image;
  std::vector<float> descriptor;  // used when not empty
  std::string second_stage;       // with a descriptor: opaque bytes, as SequenceResult::second_stages has them
};

struct SequenceResult {
  std::vector<Candidate> candidates;            // for the newest frame, best sequence score first
  std::vector<std::vector<float>> descriptors;  // every frame's descriptor, oldest first
  // Every frame's second stage, parallel to `descriptors`: the server's stored form, opaque (8 +
  // 7680 bytes for the shipped model); "" for a frame without one (sent as a plain descriptor, a
  // model without a second stage, a server older than described frames).
  std::vector<std::string> second_stages;
  // The calibrated confidence in candidates[0] and whether it is accepted (as on Candidate, and
  // copied onto candidates[0]): only when every frame was scored over both stages and the model
  // is calibrated for sequences.
  std::optional<float> confidence;
  bool accept = false;
  int fused_frames = 0;  // frames scored over both stages (the others by their 128-d distance alone)
};

struct PlaceUpload {
  std::string traversal;
  std::string name;
  std::optional<int64_t> seq;  // none: the server assigns the next seq of the traversal; a seq makes a retry safe
  std::optional<double> timestamp;
  std::string meta = "{}";  // a JSON object, as JSON text (empty: none); "bad_request" from the server when it is not one
  std::string image;        // encoded image bytes (JPEG, PNG, ...)
};

// The place an upload stored (Upload throws when there is none).
struct UploadedPlace {
  int64_t place_id = 0;
  int64_t seq = 0;
  // The traversal already held this seq with the same image bytes (a retry): nothing new was
  // stored and place_id is the place stored before.
  bool duplicate = false;
};

// One upload of UploadMany: the place it stored, or the error it got.
struct UploadResult : UploadedPlace {
  bool ok = false;
  std::string error_code, error_message;  // when !ok
};

struct QueryResult {
  bool ok = false;
  std::vector<Candidate> candidates;
  std::string error_code, error_message;  // when !ok
};

// TLS for a server started with --tls-cert/--tls-key. The server's certificate is verified
// against `ca_file` (PEM; empty = the system's trusted CAs) and must name `host` (or
// `server_name` when set).
struct TlsOptions {
  bool enabled = false;
  std::string ca_file;
  std::string server_name;
};

// One revisitd to connect to.
struct ServerAddress {
  std::string host;
  uint16_t port = 0;
  std::string ToString() const;  // "HOST:PORT", an IPv6 host in brackets
};

// The longest deadline a call may have (ClientOptions::timeout_s), seconds.
inline constexpr double kMaxCallTimeoutS = 60;

// How a Client waits for a server and what it takes from one.
struct ClientOptions {
  // Deadline of each call, seconds, more than 0 and at most kMaxCallTimeoutS: sending the
  // request and receiving its whole reply, whatever else the server sends meanwhile (a resend
  // after a failover inside the call included). UploadMany and QueryMany: for each reply awaited
  // (no answer to any request in flight within it). Past it the call throws "timeout" (see Client).
  double timeout_s = 30;
  // Largest reply frame taken (its 20-byte frame header, JSON header and body), bytes, at least
  // 64 KiB: this, plus the server's max_frame_bytes once a hello on the connection announced it
  // (the token's hello on connecting, or Hello()), at most 1 GiB in all. Larger frames are
  // refused from their first 20 bytes ("protocol_error"), and the connection is closed. 16 MiB
  // holds the largest reply at the server's default limits (a query or sequence query's k = 1000
  // candidates with 4 KiB of meta each: about 5 MiB) and map listings of about 100,000 traversals.
  size_t max_reply_bytes = 16u << 20;
};

struct Connection;  // the client library's own (client/client_impl.h)

class Client {
 public:
  // Connects (TCP, and TLS when tls.enabled). Throws ClientError("connection_failed", ...),
  // also when the TLS handshake or the certificate check fails. With a `token` (for a server
  // started with --auth-file) the connection says hello with it at once, and throws the
  // server's "unauthorized" when it is refused. Connecting, the handshake and that hello must
  // end within 5 s, or the server counts as unreachable ("connection_failed"). A lost connection
  // is not retried: calls throw "connection_lost". A peer that stops answering (host down,
  // network cut) is found by TCP keepalive within about 30 s, and counts as lost.
  // Deadlines: a call not answered within options.timeout_s throws "timeout". The connection is
  // then closed, so that a late reply can never be taken for a later request's, and the call is
  // not resent (the server may still do it; its deadline is spent). A reply frame the client does
  // not take (ClientOptions::max_reply_bytes) or broken framing closes it too ("protocol_error").
  // Later calls then throw "connection_lost" (make a new Client); with several servers they go
  // to the next one, as after a dropped connection. Options out of range: "bad_request".
  Client(const std::string& host, uint16_t port, const TlsOptions& tls = {}, const std::string& token = {},
         const ClientOptions& options = {});
  // Replicas serving the same maps, tried in order: connects to the first that answers. With
  // one server this is the constructor above. With several, a connection that is refused,
  // reset or closed (or fails TLS), and a server answering "shutting_down", make the client
  // connect to the next server (wrapping around, each tried once per failure, the one that
  // failed last), say hello again with the token, and resend what was not answered:
  //  - a request answered "shutting_down", or not sent whole, whatever it is (nothing was done);
  //  - a request in flight when the connection dropped, only when repeating it is safe: hello,
  //    list_maps, map_info, stats, query, query_sequence, describe, and uploads with a seq
  //    (the server takes a repeat of the same seq and image as a duplicate). Any other (create,
  //    delete or redescribe a map, delete places, an upload without a seq) may or may not have
  //    been done: it fails with "connection_failed" (in UploadMany that place alone is reported
  //    so; the others go on), and the client is already connected to the next server.
  // When no server can be reached, or the same requests were dropped by as many connections
  // as there are servers, "connection_failed" is thrown naming every server tried. A server
  // that refuses the token still throws "unauthorized". `servers` must not be empty.
  explicit Client(std::vector<ServerAddress> servers, const TlsOptions& tls = {}, const std::string& token = {},
                  const ClientOptions& options = {});
  ~Client();
  Client(Client&&) noexcept;
  Client& operator=(Client&&) noexcept;

  // The server connected now ("HOST:PORT"); after a failover, the one that took over.
  std::string server() const;

  // Sends hello (with the connection's token, if any). Returns the server's answer; its
  // max_frame_bytes raises the connection's reply limit (ClientOptions::max_reply_bytes).
  ServerHello Hello(const std::string& client_name = "revisit-client");
  // keep_images: the server stores each upload's image too, so that RedescribeMap can move the
  // map to another model later (costs the images' bytes; map info shows them).
  void CreateMap(const std::string& map, bool keep_images = false);
  // Starts re-describing a map that keeps images with the server's current model (in the
  // background; progress in MapInfo's redescribe). Returns the number of images to describe.
  int64_t RedescribeMap(const std::string& map);
  void DeleteMap(const std::string& map);
  std::vector<MapListing> ListMaps();          // in name order
  MapDetails MapInfo(const std::string& map);  // "unknown_map" when there is none
  ServerStats Stats();                         // the server's counters

  UploadedPlace Upload(const std::string& map, const PlaceUpload& place);  // throws on error
  // Deletes a traversal's places: all of them, or the one(s) at `seq`. Returns how many.
  int64_t DeletePlaces(const std::string& map, const std::string& traversal, std::optional<int64_t> seq = std::nullopt);
  // UploadMany and QueryMany resend a request that the server refused with "overloaded"
  // (its inference queue was full, nothing was done) up to `retries` times, waiting about 5 ms,
  // 10 ms, ... 640 ms between tries (each wait 50-100% of that, at random, so that refused
  // requests spread out); only then is "overloaded" reported. Default 8; 0 = never.
  void SetOverloadRetries(int retries);

  // Uploads `count` places produced by `next(i)` (called once per place) with up to `window`
  // requests in flight. `done(i, result)` is called once for each as its answer arrives (any
  // order). Per-place failures are reported there, not thrown, a malformed reply too
  // ("protocol_error": that place's outcome is unknown); connection failures throw (with
  // several servers, after failing over as the constructor says: give places a seq to make
  // every upload in flight safe to resend). No answer to any upload in flight within the
  // deadline (ClientOptions::timeout_s) throws "timeout"; the places whose `done` was not called
  // may or may not be stored (resend those with a seq).
  void UploadMany(const std::string& map, size_t count, const std::function<PlaceUpload(size_t)>& next,
                  const std::function<void(size_t, const UploadResult&)>& done, int window = 16);

  std::vector<Candidate> Query(const std::string& map, const std::string& image, const QueryOptions& options = {});
  std::vector<Candidate> QueryDescriptor(const std::string& map, const std::vector<float>& descriptor,
                                         const QueryOptions& options = {});
  // Pipelined queries; results in input order. Per-query failures are inside QueryResult: the
  // server's error, or "protocol_error" for a malformed reply (the other queries are answered).
  // Connection failures and a passed deadline (for each reply awaited) throw, as in UploadMany.
  std::vector<QueryResult> QueryMany(const std::string& map, size_t count,
                                     const std::function<std::string(size_t)>& image, const QueryOptions& options = {},
                                     int window = 16);

  std::vector<float> Describe(const std::string& image);

  // Sequence query: `frames` oldest first (at most the server's --max-sequence, default 32),
  // matched along the map's traversals; candidates are places for the newest frame. The reply
  // returns every frame's descriptor and second stage, to send back as the next window's earlier
  // frames. A request the server refused as overloaded is resent as QueryMany does. A frame whose
  // second stage is not the running model's (altered, or from another model) is bad_descriptor.
  SequenceResult QuerySequence(const std::string& map, const std::vector<SequenceFrame>& frames,
                               const SequenceOptions& options = {});

 private:
  friend struct ClientAccess;  // the client's own code (client/client_impl.h), not the API
  std::unique_ptr<Connection> impl_;
};

// The rolling window of a robot's frames: each Push queries with the last `frames` frames
// ending at the new one (fewer until that many were pushed), sending only the new image and,
// for the earlier ones, the descriptors and second stages the server returned (described
// frames), so that each frame is uploaded and described once and every frame is still scored
// over both stages (the answer then has a confidence, where the model is calibrated).
//
//   revisit::client::SequenceWindow w(client, "campus", 5);
//   for (;;) {
//     auto candidates = w.Push(camera.NextJpeg());
//     if (!candidates.empty() && candidates[0].accept) ...  // a loop closure
//   }
class SequenceWindow {
 public:
  SequenceWindow(Client& client, std::string map, int frames, SequenceOptions options = {});
  // Queries with the window ending at this image; the frame joins the window only when the
  // query succeeds (a ClientError leaves the window as it was).
  std::vector<Candidate> Push(const std::string& image);
  // The same with a descriptor (e.g. from Describe) instead of an image, and its second stage
  // where a reply returned one (without, the frame is scored by its 128-d descriptor alone, and
  // windows holding it have no confidence).
  std::vector<Candidate> PushDescriptor(const std::vector<float>& descriptor, const std::string& second_stage = {});
  void Clear() { past_.clear(); }
  size_t size() const { return past_.size(); }  // earlier frames kept (at most frames - 1)
  // The whole answer to the last push that succeeded (its confidence, fused_frames, the frames'
  // descriptors and second stages); empty before the first.
  const SequenceResult& last() const { return last_; }

 private:
  std::vector<Candidate> PushFrame(SequenceFrame frame);
  Client& client_;
  const std::string map_;
  const int frames_;
  const SequenceOptions options_;
  std::vector<SequenceFrame> past_;  // oldest first: descriptors, with their second stages
  SequenceResult last_;
};

// Parses "HOST:PORT" (or "HOST", default port; an IPv6 host in brackets: "[::1]:7878"). Throws
// ClientError("bad_request") otherwise.
ServerAddress ParseServerAddress(const std::string& address);
// Parses a comma-separated list of such addresses ("a:7878,b:7878,[::1]:7878"; spaces around
// the commas are allowed). Throws ClientError("bad_request") for a bad or empty entry.
std::vector<ServerAddress> ParseServerList(const std::string& list);
// The token in a token file: the token alone (what `revisit token new > FILE` saves; surrounding
// whitespace ignored), or a first line "token: TOKEN" as earlier releases printed it. Throws
// ClientError("file_error") for a file that cannot be read or holds no token.
std::string ReadTokenFile(const std::string& path);

}  // namespace revisit::client
