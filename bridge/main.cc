// revisit-ros2: a ROS 2 camera topic answered with revisits (bridge/ros2_bridge.h).
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <thread>
#include <vector>

#include <fmt/format.h>
#include <spdlog/sinks/stdout_color_sinks.h>
#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>
#include <boost/asio.hpp>

#include "bridge/ros2_bridge.h"
#include "bridge/ros2_dds.h"
#include "common/config_keys.h"
#include "common/version.h"
#include "http/http_endpoint.h"
#include "proto/address.h"
#include "proto/messages.h"
#include "proto/requests.h"
#include "recording/raw_image.h"

namespace {

using revisit::bridge::BridgeOptions;

// What the command line says besides BridgeOptions' fields: read into these, then checked and
// turned into options by main.
struct CommandLine {
  std::string type = "auto";
  std::string server;  // HOST:PORT[,HOST:PORT...]
  std::string token_file;
  std::vector<double> velocity;  // MIN MAX
  std::string http;              // "" = no HTTP endpoint
  std::string log_level = "info";
};

// The ROS 2 side: the camera topic, the domain and where the answers go. False (having said why)
// when the environment's ROS 2 settings are not valid.
bool AddRos2Options(CLI::App& app, BridgeOptions& o, CommandLine& cl) {
  app.add_option("--topic", o.topic,
                 "camera topic, by its ROS 2 name (/camera/image_raw/compressed is the DDS topic "
                 "rt/camera/image_raw/compressed); read with ROS 2's sensor-data QoS (best effort, volatile, keep "
                 "last 5), which takes reliable and best-effort publishers")
      ->required();
  app.add_option("--type", cl.type,
                 std::string("its message type: compressed (sensor_msgs/msg/CompressedImage: JPEG, PNG or WebP), raw "
                             "(sensor_msgs/msg/Image, encoded to JPEG here: ") +
                     revisit::recording::SupportedRawEncodings() +
                     "), or auto: compressed when the topic name ends in /compressed, else raw")
      ->capture_default_str()
      ->check(CLI::IsMember({"auto", "compressed", "raw"}));
  try {
    o.domain = revisit::bridge::DomainFromEnvironment();
  } catch (const std::invalid_argument& e) {
    std::fprintf(stderr, "revisit-ros2: %s\n", e.what());
    return false;
  }
  app.add_option("--domain", o.domain, "ROS 2 domain id (default: $ROS_DOMAIN_ID, else 0)")
      ->capture_default_str()
      ->check(CLI::Range(0, 232));
  o.localhost_only = revisit::bridge::LocalhostOnlyFromEnvironment();
  app.add_flag("--localhost-only", o.localhost_only,
               "DDS on this host only: UDP on 127.0.0.1 and shared memory (default: on when $ROS_LOCALHOST_ONLY=1, "
               "as for ROS 2 nodes)");
  app.add_option("--answer-topic", o.answer_topic,
                 "topic the answers are published on, std_msgs/msg/String holding one JSON object per frame "
                 "(reliable, volatile, keep last 10: ROS 2's default QoS)")
      ->capture_default_str();
  return true;
}

// The revisitd side, as the revisit CLI takes it.
void AddServerOptions(CLI::App& app, BridgeOptions& o, CommandLine& cl) {
  const char* env = std::getenv("REVISIT_SERVER");
  const std::string default_server = "127.0.0.1:" + std::to_string(revisit::proto::kDefaultPort);
  cl.server = env && *env ? env : default_server;
  app.add_option("--server", cl.server,
                 "revisitd address HOST:PORT, or replicas as a comma-separated list (a:7878,b:7878): tried in order, "
                 "the next one taking over a refused or dropped connection (default: $REVISIT_SERVER, else " +
                     default_server + ")")
      ->capture_default_str();
  app.add_option(
         "--timeout", o.client.timeout_s,
         fmt::format("deadline of each request to revisitd, seconds (at most {:g})", revisit::client::kMaxCallTimeoutS))
      ->capture_default_str()
      ->check(CLI::Range(0.001, revisit::client::kMaxCallTimeoutS));
  app.add_flag("--tls", o.tls.enabled, "connect with TLS (a revisitd started with --tls-cert/--tls-key)");
  app.add_option("--tls-ca", o.tls.ca_file,
                 "PEM file of the CA(s) to verify the server's certificate with (implies --tls; default: the "
                 "system's trusted CAs)")
      ->check(CLI::ExistingFile);
  app.add_option("--tls-name", o.tls.server_name,
                 "name the server's certificate must carry (default: each --server host)");
  if (const char* t = std::getenv("REVISIT_TOKEN")) o.token = t;
  app.add_option("--token", o.token, "token for a server with --auth-file (default: $REVISIT_TOKEN)");
  app.add_option("--token-file", cl.token_file,
                 "read the token from this file (what `revisit token new > FILE` saves), instead of --token")
      ->check(CLI::ExistingFile);
}

// The queries.
void AddQueryOptions(CLI::App& app, BridgeOptions& o, CommandLine& cl) {
  const revisit::proto::RequestLimits limits;  // the server's defaults
  app.add_option("--map", o.map, "map to query (and to upload the live traversal to)")->required();
  app.add_option("--frames", o.frames,
                 "frames per sequence query: the new one and up to N-1 before it (each frame is sent and described "
                 "once; the earlier ones go back as descriptors)")
      ->capture_default_str()
      ->check(CLI::Range(1, limits.max_sequence));
  app.add_option("--rate", o.rate_hz,
                 "sequence queries per second at most (HZ); frames arriving between are dropped, the newest is "
                 "queried; 0 = one query after another, as fast as revisitd answers")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  app.add_option("-k", o.sequence.k, "candidates per answer (at most)")
      ->capture_default_str()
      ->check(CLI::Range(1, limits.max_k));
  cl.velocity = {o.sequence.min_velocity, o.sequence.max_velocity};
  app.add_option("--velocity", cl.velocity,
                 fmt::format("MIN MAX: places of the map per frame that the alignment searches, 0..{:g}",
                             revisit::proto::kMaxVelocity))
      ->expected(2)
      ->capture_default_str();
  app.add_option("--traversal", o.sequence.filter.traversals, "only places of this traversal (repeatable; default all)");
  app.add_option("--exclude", o.sequence.filter.exclude_traversals, "skip places of this traversal (repeatable)");
}

// The live traversal, reconnecting, monitoring and logging.
void AddUploadAndServiceOptions(CLI::App& app, BridgeOptions& o, CommandLine& cl) {
  o.first_seq = -1;
  app.add_option("--upload-traversal", o.upload_traversal,
                 "also upload frames to the map as this traversal (left out of the bridge's own queries)");
  app.add_option("--upload-every", o.upload_every, "with --upload-traversal: every N-th frame received")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--first-seq", o.first_seq,
                 "with --upload-traversal: seq of the first uploaded frame, the next ones counting up (default: after "
                 "the traversal's last seq, 0 for a new traversal)")
      ->check(CLI::NonNegativeNumber);
  app.add_option("--reconnect-max", o.reconnect_max_s,
                 fmt::format("seconds between tries to reach revisitd at most (the waits double from {:g} s)",
                             o.reconnect_min_s))
      ->capture_default_str()
      ->check(CLI::Range(o.reconnect_min_s, 3600.0));
  app.add_option("--http", cl.http,
                 "HOST:PORT to serve /metrics (Prometheus), /healthz and /readyz on (ready: connected to revisitd); "
                 "off by default, no authentication");
  app.add_option("--log-level", cl.log_level, "trace, debug, info, warn, error")->capture_default_str();
}

void StartLogging(const std::string& level) {
  auto logger = spdlog::stderr_color_mt("revisit-ros2");
  spdlog::set_default_logger(logger);
  spdlog::set_level(spdlog::level::from_str(level));
}

// The command line's values into o (and the HTTP address); false, having logged why, when one is
// not valid.
bool FinishOptions(const CommandLine& cl, BridgeOptions* o, std::string* http_host, uint16_t* http_port) {
  o->type = cl.type == "compressed" ? revisit::bridge::ImageType::kCompressed
            : cl.type == "raw"      ? revisit::bridge::ImageType::kRaw
                                    : revisit::bridge::ImageType::kAuto;
  o->sequence.min_velocity = cl.velocity[0];
  o->sequence.max_velocity = cl.velocity[1];
  if (!o->tls.ca_file.empty() || !o->tls.server_name.empty()) o->tls.enabled = true;
  if (!cl.http.empty() &&
      !revisit::proto::ParseAddress(cl.http, std::nullopt, /*allow_port_zero=*/true, http_host, http_port)) {
    spdlog::error("--http must be HOST:PORT, got '{}'", cl.http);
    return false;
  }
  try {
    if (!cl.token_file.empty()) o->token = revisit::client::ReadTokenFile(cl.token_file);
    o->servers = revisit::client::ParseServerList(cl.server);
  } catch (const revisit::client::ClientError& e) {
    spdlog::error("{}", e.what());
    return false;
  }
  return true;
}

// Runs the bridge (and the HTTP endpoint when http_host is set) until SIGINT or SIGTERM; 2 for
// options the bridge refuses, 1 when it fails.
int Run(const BridgeOptions& o, bool http, const std::string& http_host, uint16_t http_port) {
  try {
    revisit::bridge::Bridge bridge(o);
    boost::asio::io_context io;
    boost::asio::signal_set signals(io, SIGINT, SIGTERM);
    signals.async_wait([&](const boost::system::error_code&, int signal) {
      spdlog::info("signal {}: stopping", signal);
      io.stop();
    });
    std::unique_ptr<revisit::http::HttpEndpoint> endpoint;
    if (http) {
      endpoint = std::make_unique<revisit::http::HttpEndpoint>(
          io, http_host, http_port,
          revisit::http::HttpEndpoint::Handlers{[&] { return bridge.PrometheusText(); },
                                                [&](std::string* why) { return bridge.Ready(why); }, "revisit-ros2"});
      spdlog::info("monitoring on http://{}:{} (/metrics, /healthz, /readyz)", http_host, endpoint->port());
    }
    bridge.Start();
    io.run();  // until SIGINT or SIGTERM
    if (endpoint) endpoint->Close();
    bridge.Stop();
    spdlog::info("stopped");
  } catch (const std::invalid_argument& e) {
    spdlog::error("{}", e.what());
    return 2;
  } catch (const std::exception& e) {
    spdlog::error("{}", e.what());
    return 1;
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  BridgeOptions o;
  CommandLine cl;
  CLI::App app{
      "revisit-ros2: a ROS 2 camera topic streamed into revisitd's sequence queries, over Fast DDS (ROS 2's "
      "default middleware; no ROS 2 installation needed). Each frame taken (at most --rate per second; frames "
      "between are dropped, the newest wins) is queried with the frames before it (--frames, the client library's "
      "SequenceWindow), and the answer is published as JSON in a std_msgs/msg/String on --answer-topic "
      "(`ros2 topic echo /revisit/answers`). Optionally every --upload-every-th frame is uploaded to the map as a "
      "live traversal. A lost connection is retried with backoff; the bridge keeps running."};
  app.set_version_flag("--version", REVISIT_VERSION);
  app.set_config("--config", "", "TOML config file; its keys are these options' long names (command-line flags win)");
  if (!AddRos2Options(app, o, cl)) return 2;
  AddServerOptions(app, o, cl);
  AddQueryOptions(app, o, cl);
  AddUploadAndServiceOptions(app, o, cl);
  CLI11_PARSE(app, argc, argv);
  if (!revisit::CheckConfigKeys(app, "revisit-ros2")) return 2;
  StartLogging(cl.log_level);
  std::string http_host;
  uint16_t http_port = 0;
  if (!FinishOptions(cl, &o, &http_host, &http_port)) return 2;
  return Run(o, !cl.http.empty(), http_host, http_port);
}
