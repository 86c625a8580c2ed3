// ServerOptions: everything revisitd can be told, with defaults and units.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>

#include "index/place_index.h"
#include "inference/batch_pool.h"
#include "proto/frame.h"
#include "proto/messages.h"
#include "proto/requests.h"

namespace revisit::server {

// With an auth file: the largest frame a connection may send before a valid hello (bytes), or
// max_frame_bytes when that is smaller.
inline constexpr size_t kPreAuthFrameBytes = 64u << 10;

struct ServerOptions {
  std::string host = "127.0.0.1";                         // address to listen on ("0.0.0.0" for all)
  uint16_t port = proto::kDefaultPort;                    // 0 = any free port (see Server::port())
  std::string db_path = "data/revisit.db";                // SQLite file, created with its folder if missing
  std::string model_path;                                 // ONNX (or .caffemodel) with a JSON sidecar beside it
  int io_threads = 2;                                     // threads running socket I/O
  int work_threads = 2;                                   // threads for searches and in-memory work; as many
                                                          // again decode images, and as many call the database
  inference::BatchPoolOptions inference;                  // workers, max_batch, max_wait_ms, queue capacity
  size_t max_frame_bytes = proto::kDefaultMaxFrameBytes;  // larger frames close the connection
  int max_inflight_per_connection = 64;                   // a connection stops being read beyond this many
  size_t max_queued_reply_bytes = 16u << 20;              // ... and while its unsent replies exceed this
  size_t max_buffered_bytes = 1u << 30;  // request bytes held server-wide before every connection stops reading
  int max_connections = 1024;            // more are refused (overloaded) and closed
  int idle_timeout_s = 300;      // a connection with nothing in flight (or a reply not taken) is closed after this
  int frame_timeout_ms = 30000;  // a frame started must be complete within this
  int max_k = proto::RequestLimits{}.max_k;                       // largest k a query may ask for
  size_t max_header_bytes = proto::HeaderLimits{}.max_bytes;      // a request's JSON header
  int max_json_depth = proto::HeaderLimits{}.max_depth;           // nesting of a request's JSON header
  size_t max_meta_bytes = proto::RequestLimits{}.max_meta_bytes;  // an upload's meta, as JSON
  int64_t max_image_pixels = 16'000'000;      // width x height read from an image's header before decoding
  int64_t max_kept_image_bytes = 16ll << 30;  // per map that keeps images (upload: quota_exceeded past it); 0 = none
  int max_jpeg_scans = 64;                    // scans (SOS segments) a JPEG may have; a progressive one has about 10
  bool reduced_decode = true;  // decode large JPEGs at 1/2, 1/4 or 1/8 scale (never below twice the input size)
  int max_sequence = proto::RequestLimits{}.max_sequence;  // most frames one query_sequence may carry
  int sequence_shortlist = 50;                             // nearest places per frame that seed a sequence's alignment
  int shortlist = 0;                        // first-stage candidates a query re-ranks; 0 = the model's sidecar value
  float rerank_weight = -1;                 // second stage's share of the fused score, 0..1; < 0 = the sidecar's
  bool no_rerank = false;                   // answer single-stage and keep no second-stage vectors in memory
  bool convert_rerank = false;              // store maps' layer vectors as the model's compact second stage
                                            // at start (one way; index/second_stage.h)
  index::IndexOptions index;                // trees, checks (default: index::kAutoChecks, growing with the map)
  int index_save_interval_s = 30;           // changed indexes are persisted this often (and at exit)
  int follow_poll_ms = 500;                 // shared database: the change log is read at least this often
  double change_log_max_age_s = 7 * 86400;  // change-log entries kept (pruned at index saves)
  int shutdown_grace_ms = 10000;            // in-flight requests get this long to finish at shutdown
  // TLS: with both set, every connection is TLS (PEM certificate chain and private key files).
  std::string tls_cert, tls_key;
  int tls_handshake_timeout_ms = 10000;  // a client that has not finished its TLS handshake by then is dropped
  // Tokens and per-map rights (server/auth.h); reloaded on SIGHUP. Without one, revisitd
  // listens only on loopback addresses unless insecure_no_auth is set.
  std::string auth_file;
  bool insecure_no_auth = false;
  // With auth_file: a connection not authenticated by then is closed (and until then, its frames
  // are limited to kPreAuthFrameBytes).
  int hello_timeout_ms = 10000;
  // Monitoring over HTTP (http/http_endpoint.h): /metrics, /healthz, /readyz. Off when empty.
  std::string http_host;
  uint16_t http_port = 0;         // 0 = any free port (see Server::http_port())
  int http_max_connections = 64;  // open HTTP connections; more are closed on accept
};

}  // namespace revisit::server
