// revisit-ros2's bridge: a ROS 2 camera topic in, sequence queries to revisitd, answers out.
//
//   DDS listener thread          query thread                        upload thread (optional)
//   take frame -> latest slot -> (at most --rate per second) encode,   every N-th frame: encode,
//                 (a frame not    SequenceWindow::Push, publish the     Upload with seq
//                 yet taken is    answer as JSON on the answer topic    first_seq + i
//                 dropped: newest wins)
//
// The listener never waits on the network: it copies the frame into a slot (one deep; the query
// thread takes the newest) and, for uploads, into a bounded queue. Each worker thread owns its
// own Client (a Client is not thread-safe); a lost connection is replaced by a new Client after
// a backoff, with failover between the servers as the client library does it, and the window
// starts again. No revisitd error ends the bridge: each is counted by code (/metrics).
#pragma once

#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "bridge/answer_json.h"
#include "client/revisit_client.h"
#include "http/prometheus_text.h"

namespace revisit::bridge {

enum class ImageType {
  kAuto,        // CompressedImage when the topic ends in "/compressed", else Image
  kCompressed,  // sensor_msgs/msg/CompressedImage (JPEG, PNG or WebP in `data`)
  kRaw,         // sensor_msgs/msg/Image (pixels; encoded to JPEG by the bridge)
};

struct BridgeOptions {
  // ROS 2 side.
  int domain = 0;                         // ROS_DOMAIN_ID
  bool localhost_only = false;            // ROS_LOCALHOST_ONLY=1
  std::string topic;                      // camera topic, ROS 2 name ("/camera/image_raw/compressed")
  ImageType type = ImageType::kAuto;
  std::string answer_topic = "/revisit/answers";  // std_msgs/msg/String, JSON (answer_json.h)
  // revisitd side.
  std::vector<client::ServerAddress> servers;  // tried in order, failing over (client library)
  client::TlsOptions tls;
  std::string token;
  client::ClientOptions client;
  std::string map;
  int frames = 5;                    // frames per sequence query (the rolling window), 1..32
  double rate_hz = 2;                // sequence queries per second at most; 0 = as fast as answered
  client::SequenceOptions sequence;  // k, velocities, traversal filters
  // Live traversal: every `upload_every`-th frame received is uploaded to `upload_traversal`
  // (none when empty), the i-th of them with seq first_seq + i. Queries leave that traversal out.
  std::string upload_traversal;
  int upload_every = 10;
  int64_t first_seq = 0;
  size_t upload_queue = 32;  // frames waiting to be uploaded at most; more drop the oldest
  // Reconnecting after a lost or refused connection: waits double from min to max, seconds.
  double reconnect_min_s = 0.25, reconnect_max_s = 30;
};

// What the bridge has done since it started (the /metrics counters).
struct BridgeCounters {
  uint64_t frames_received = 0;   // camera messages taken from DDS
  uint64_t frames_queried = 0;    // frames sent in a sequence query that was answered
  uint64_t frames_dropped = 0;    // frames a newer one replaced before a query took them (--rate)
  uint64_t answers_published = 0;
  uint64_t uploads = 0;           // frames stored in the live traversal (duplicates included)
  uint64_t uploads_dropped = 0;   // frames the upload queue had no room for
  uint64_t connects = 0;          // connections made to revisitd (both threads)
  std::map<std::string, uint64_t> errors;  // by code: revisitd's, the client's, the bridge's own
};

class Bridge {
 public:
  // Checks the options (std::invalid_argument naming the problem).
  explicit Bridge(BridgeOptions options);
  ~Bridge();  // Stop()
  Bridge(const Bridge&) = delete;
  Bridge& operator=(const Bridge&) = delete;

  // Joins the DDS domain (reader and writer) and starts the worker threads. Throws
  // std::runtime_error when DDS refuses; revisitd need not be up (the workers connect).
  void Start();
  // Stops reading, lets the threads finish the call in progress (bounded by its deadline).
  void Stop();

  BridgeCounters counters() const;
  // The /metrics page: the counters, query latency, connection state, process figures.
  std::string PrometheusText() const;
  // /readyz: joined the domain and the query thread holds a connection to revisitd.
  bool Ready(std::string* why) const;
  // The DDS type name of the camera topic, as chosen ("sensor_msgs::msg::dds_::CompressedImage_").
  std::string image_type_name() const;

 private:
  struct Frame;
  struct Dds;
  class Listener;
  void Receive(std::shared_ptr<Frame> frame);
  void QueryLoop();
  void UploadLoop();
  // A connected Client, or none when stopping; connects with backoff (counting failures).
  std::optional<client::Client> Connect(const char* who);
  bool WaitFor(double seconds);  // false when stopping
  void CountError(const std::string& code, const std::string& message);
  void Publish(const std::string& json);

  const BridgeOptions options_;
  const bool compressed_;
  std::unique_ptr<Dds> dds_;

  mutable std::mutex mu_;
  std::condition_variable cv_;
  bool stopping_ = false;
  std::shared_ptr<Frame> latest_;             // newest frame not yet queried
  std::deque<std::shared_ptr<Frame>> uploads_;  // frames to upload, oldest first
  BridgeCounters counters_;
  http::Histogram query_latency_;
  bool connected_ = false;  // the query thread's
  std::string last_error_;
  std::atomic<int64_t> received_{0};

  std::thread query_thread_, upload_thread_;
};

}  // namespace revisit::bridge
