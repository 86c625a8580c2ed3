// revisitd: the Revisit place-map server.
#include <unistd.h>

#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <string>
#include <vector>

#include <fmt/format.h>
#include <spdlog/sinks/stdout_color_sinks.h>
#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>

#include "common/config_keys.h"
#include "common/version.h"
#include "inference/describer.h"
#include "inference/model_spec.h"
#include "proto/address.h"
#include "server/server.h"

namespace {

using revisit::server::ServerOptions;

// What the command line says besides ServerOptions' fields: read into these, then checked and
// turned into options by main.
struct CommandLine {
  std::string listen = "127.0.0.1:" + std::to_string(revisit::proto::kDefaultPort);
  std::string http;  // "" = no HTTP endpoint
  std::string engine = "auto";
  std::string log_level = "info";
  bool full_decode = false;  // overrides --reduced-decode
};

// Where to listen, the database, the model and the threads that run it.
void AddServiceOptions(CLI::App& app, ServerOptions& o, CommandLine& cl) {
  app.add_option("--listen", cl.listen, "HOST:PORT to listen on (port 0 = any free port)")->capture_default_str();
  app.add_option("--db", o.db_path,
                 "SQLite database file (created with its folder if missing), or a PostgreSQL URI "
                 "(postgresql://user@host:port/dbname) shared by several revisitd replicas; a password comes from "
                 "the URI, PGPASSFILE or PGPASSWORD and is never logged")
      ->capture_default_str();
  app.add_option("--follow-poll-ms", o.follow_poll_ms,
                 "PostgreSQL: read the change log at least this often (ms), besides when notified of a change")
      ->capture_default_str()
      ->check(CLI::Range(10, 60000));
  app.add_option("--model", o.model_path, "model file (.onnx, or .caffemodel); its JSON sidecar sits beside it")
      ->capture_default_str();
  app.add_option("--io-threads", o.io_threads, "socket I/O threads")->capture_default_str();
  app.add_option("--work-threads", o.work_threads,
                 "threads for searches and in-memory work, as many again for image decoding (requests that decode "
                 "nothing never wait behind images), and as many for requests that call the database, uploads' "
                 "commits among them (queries never wait behind a slow commit)")
      ->capture_default_str();
  app.add_option("--inference-workers", o.inference.workers,
                 "inference threads, each with its own network (0 = one per core on XNNPACK, one on OpenCV dnn)")
      ->capture_default_str();
  app.add_option(
         "--max-batch", o.inference.max_batch,
         fmt::format("images per forward pass (0 = {} on XNNPACK, which runs a batch's images one after another, "
                     "{} on OpenCV dnn)",
                     revisit::inference::kXnnpackBatch, revisit::inference::kOpenCvBatch))
      ->capture_default_str()
      ->check(CLI::Range(0, 1024));
  app.add_option("--max-wait-ms", o.inference.max_wait_ms,
                 "ms a worker waits to fill a batch (with --max-batch above 1)")
      ->capture_default_str()
      ->check(CLI::Range(0, 10000));
  app.add_option("--queue-capacity", o.inference.queue_capacity, "queued images before requests get 'overloaded'")
      ->capture_default_str();
  app.add_option("--dnn-threads", o.inference.dnn_threads,
                 "threads per forward pass (0 = OpenCV's default on OpenCV dnn, 1 on XNNPACK)")
      ->capture_default_str();
  app.add_option("--engine", cl.engine,
                 fmt::format("inference engine: auto (XNNPACK where it runs the model and matches OpenCV dnn to {:g}, "
                             "else OpenCV dnn), xnnpack (or fail), opencv",
                             revisit::inference::kEngineTolerance))
      ->capture_default_str()
      ->check(CLI::IsMember({"auto", "xnnpack", "opencv"}));
}

// Bounds on what one request, one connection and the whole server may take.
void AddLimitOptions(CLI::App& app, ServerOptions& o, CommandLine& cl) {
  app.add_option("--max-frame-bytes", o.max_frame_bytes, "largest accepted frame; larger ones close the connection")
      ->capture_default_str();
  app.add_option("--max-inflight", o.max_inflight_per_connection,
                 "requests in flight per connection before reading pauses")
      ->capture_default_str();
  app.add_option("--max-k", o.max_k, "largest k a query may ask for")->capture_default_str();
  app.add_option("--max-header-bytes", o.max_header_bytes, "largest JSON header of a request")->capture_default_str();
  app.add_option("--max-json-depth", o.max_json_depth, "deepest nesting of a request's JSON header")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--max-image-pixels", o.max_image_pixels,
                 "largest image (width x height, read from its header before decoding) an upload or query may send")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--max-kept-image-bytes", o.max_kept_image_bytes,
                 "bytes of images a map that keeps images may hold (an upload past it is refused with "
                 "quota_exceeded); 0: no limit")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  app.add_option("--max-jpeg-scans", o.max_jpeg_scans,
                 "most scans a JPEG may have (a progressive JPEG has about 10; each scan can cost a pass over "
                 "every pixel, so this bounds a JPEG's decoding time)")
      ->capture_default_str()
      ->check(CLI::Range(1, 10000));
  // Two flags rather than CLI11's "--reduced-decode,!--full-decode", which --help shows as
  // "--reduced-decode,--full-decode{false}".
  app.add_flag("--reduced-decode", o.reduced_decode,
               "decode JPEGs at least twice the network input's size at 1/2, 1/4 or 1/8 scale (libjpeg DCT scaling, "
               "never below twice the input size); the default");
  app.add_flag("--full-decode", cl.full_decode, "decode every image in full (overrides --reduced-decode)");
  app.add_option("--max-meta-bytes", o.max_meta_bytes, "largest upload 'meta' object, as JSON")->capture_default_str();
  app.add_option("--max-queued-reply-bytes", o.max_queued_reply_bytes,
                 "a connection stops being read while its unsent replies exceed this many bytes")
      ->capture_default_str();
  app.add_option("--max-buffered-bytes", o.max_buffered_bytes,
                 "every connection stops reading while the server holds this many bytes of requests")
      ->capture_default_str();
  app.add_option("--max-connections", o.max_connections, "open connections; more are refused with overloaded")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--idle-timeout-s", o.idle_timeout_s,
                 "close a connection idle this long (nothing in flight), or whose reply the client has not taken")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--frame-timeout-ms", o.frame_timeout_ms,
                 "close a connection whose started frame is not complete by then")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--max-sequence", o.max_sequence, "most frames one sequence query may carry")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
}

// The model's second stage (its defaults come from the sidecar beside the model), the index, and
// saving and shutting down.
void AddSearchOptions(CLI::App& app, ServerOptions& o) {
  app.add_option("--shortlist", o.shortlist,
                 "nearest places (descriptor index) a query re-ranks with the model's second stage; 0 = the "
                 "sidecar's rerank.shortlist (models/default.json for the shipped model); a value other than the one "
                 "the sidecar's single-query confidence was fitted with gives answers without a confidence")
      ->capture_default_str()
      ->check(CLI::Range(0, 1000));
  app.add_option("--rerank-weight", o.rerank_weight,
                 "the second stage's share of the fused re-ranking score, 0..1 (1: its distance alone); -1 = the "
                 "sidecar's rerank.weight; a value other than the one its confidence was fitted with gives answers "
                 "without a confidence")
      ->capture_default_str()
      ->check(CLI::Range(-1.0, 1.0));
  app.add_flag("--no-rerank", o.no_rerank,
               "answer every query single-stage and keep no second-stage vectors in memory (saves the bytes per "
               "place the start-up log gives: the sidecar's rerank.dim and 8 more, or its codes and 8 with codebooks; "
               "new places still store theirs, for a later start without this flag)");
  app.add_flag("--convert-rerank", o.convert_rerank,
               "with a model whose sidecar compresses its second stage (rerank.projection): convert the places a "
               "map stored before it (the layer's own vectors) to the compact form at start, and store them so "
               "(one way: a later start with the uncompressed sidecar cannot use them, and neither can replicas "
               "still on it; under 1 ms per place, once). Without it such places are answered single-stage and a "
               "warning says how many");
  app.add_option("--sequence-shortlist", o.sequence_shortlist,
                 "nearest places per frame (descriptor index) whose neighbourhoods a sequence query aligns over, and "
                 "over which a frame with its second stage is normalised; the model's sequence confidence holds only "
                 "for the value it was fitted with (the sidecar's confidence.sequence.shortlist)")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--trees", o.index.trees, "randomized k-d trees per map")->capture_default_str();
  app.add_option("--checks", o.index.checks,
                 "leaves checked per query; 0 = grow with the map (256 up to about 134k places, then 5 per cube root "
                 "of the places: 335 at 300k, 500 at 1M) and with the places a search asks for above 10 ((k/10)^0.7 "
                 "times: 5x for a shortlist of 100, at most 4096); -1 = exact search, which a map of at most 10x the checks "
                 "gets anyway (a linear scan: exact, and faster there than the forest)")
      ->capture_default_str();
  app.add_option("--index-save-interval", o.index_save_interval_s,
                 "seconds between saves of changed indexes (0 = only at exit)")
      ->capture_default_str();
  app.add_option("--shutdown-grace-ms", o.shutdown_grace_ms, "ms in-flight requests get to finish at shutdown")
      ->capture_default_str();
}

// TLS, tokens, the monitoring endpoint and logging.
void AddAccessOptions(CLI::App& app, ServerOptions& o, CommandLine& cl) {
  app.add_option("--tls-cert", o.tls_cert, "PEM certificate chain: serve TLS only (needs --tls-key)")
      ->check(CLI::ExistingFile);
  app.add_option("--tls-key", o.tls_key, "PEM private key of --tls-cert")->check(CLI::ExistingFile);
  app.add_option("--tls-handshake-timeout-ms", o.tls_handshake_timeout_ms,
                 "ms a client gets to finish its TLS handshake before it is dropped")
      ->capture_default_str();
  app.add_option("--auth-file", o.auth_file,
                 "TOML file of [[token]] entries (name, sha256, role, maps); every client must then say hello with a "
                 "token; reloaded on SIGHUP (see README, Security)")
      ->check(CLI::ExistingFile);
  app.add_option("--hello-timeout-ms", o.hello_timeout_ms,
                 fmt::format("with --auth-file: close a connection that has not said hello with a valid token by "
                             "then (until then its frames are limited to {} KiB)",
                             revisit::server::kPreAuthFrameBytes >> 10))
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_flag(
      "--insecure-no-auth", o.insecure_no_auth,
      "allow listening on a non-loopback address without --auth-file (anyone who connects can change any map)");
  app.add_option(
      "--http", cl.http,
      "HOST:PORT to serve /metrics (Prometheus), /healthz and /readyz on (off by default; no authentication, "
      "keep it on loopback or a monitoring network: /metrics names every map)");
  app.add_option("--http-max-connections", o.http_max_connections,
                 "open HTTP connections at once; more are closed as they arrive")
      ->capture_default_str()
      ->check(CLI::Range(1, 4096));
  app.add_option("--log-level", cl.log_level, "trace, debug, info, warn, error")->capture_default_str();
}

void StartLogging(const std::string& level) {
  auto logger = spdlog::stderr_color_mt("revisitd");
  spdlog::set_default_logger(logger);
  spdlog::set_level(spdlog::level::from_str(level));
}

// --listen and --http into o; false (having logged why) when one is not HOST:PORT.
bool ParseAddresses(const CommandLine& cl, ServerOptions* o) {
  if (!revisit::proto::ParseAddress(cl.listen, std::nullopt, /*allow_port_zero=*/true, &o->host, &o->port)) {
    spdlog::error("--listen must be HOST:PORT, got '{}'", cl.listen);
    return false;
  }
  if (!cl.http.empty() &&
      !revisit::proto::ParseAddress(cl.http, std::nullopt, /*allow_port_zero=*/true, &o->http_host, &o->http_port)) {
    spdlog::error("--http must be HOST:PORT, got '{}'", cl.http);
    return false;
  }
  return true;
}

// Runs the server until a signal stops it; 1 when it cannot start.
int Serve(const ServerOptions& o) {
  try {
    revisit::server::Server server(o);
    server.Start();
    spdlog::info("listening on {}:{}{}", o.host, server.port(), o.tls_cert.empty() ? "" : " (TLS)");
    server.Wait(/*handle_signals=*/true);
    spdlog::info("stopped");
  } catch (const std::exception& e) {
    spdlog::error("{}", e.what());
    return 1;
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  ServerOptions o;
  o.model_path = revisit::inference::DefaultModelPath();
  CommandLine cl;
  CLI::App app{
      "revisitd: the Revisit place-map server. Holds maps of places (images described by a CNN into "
      "descriptors, indexed in a FLANN k-d forest, stored in SQLite or PostgreSQL) and answers uploads and "
      "queries over the Revisit protocol (proto/PROTOCOL.md): ranked candidates, sequences of frames, and a "
      "calibrated confidence to accept a revisit by."};
  app.set_version_flag("--version", REVISIT_VERSION);
  app.set_config("--config", "", "TOML config file; its keys are these options' long names (command-line flags win)");
  AddServiceOptions(app, o, cl);
  AddLimitOptions(app, o, cl);
  AddSearchOptions(app, o);
  AddAccessOptions(app, o, cl);
  CLI11_PARSE(app, argc, argv);
  if (cl.full_decode) o.reduced_decode = false;
  if (!revisit::CheckConfigKeys(app, "revisitd")) return 2;
  o.inference.engine = revisit::inference::ParseEngine(cl.engine);
  StartLogging(cl.log_level);
  if (!ParseAddresses(cl, &o)) return 2;
  return Serve(o);
}
