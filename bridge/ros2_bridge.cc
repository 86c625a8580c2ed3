#include "bridge/ros2_bridge.h"

#include <chrono>
#include <cstdio>
#include <stdexcept>

#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/DataReaderListener.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/topic/Topic.hpp>
#include <fastdds/dds/topic/TypeSupport.hpp>
#include <spdlog/spdlog.h>

#include "bridge/ros2_dds.h"
#include "common/version.h"
#include "recording/raw_image.h"
#include "sensor_msgs/msg/CompressedImagePubSubTypes.h"
#include "sensor_msgs/msg/ImagePubSubTypes.h"
#include "std_msgs/msg/StringPubSubTypes.h"

namespace revisit::bridge {

namespace dds = eprosima::fastdds::dds;
using Clock = std::chrono::steady_clock;

namespace {

bool EndsWith(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}

// Codes after which the connection is gone or closed (client library): a new Client is made.
bool LosesConnection(const std::string& code) {
  return code == "connection_failed" || code == "connection_lost" || code == "timeout" || code == "protocol_error" ||
         code == "shutting_down";
}

}  // namespace

// One camera message, copied out of DDS, and its image as revisitd takes it (made once, by
// whichever thread needs it first).
struct Bridge::Frame {
  int64_t index = 0;         // among the messages received, from 0
  int64_t upload_index = -1;  // >= 0: the upload_index-th frame of the live traversal
  FrameStamp stamp;
  bool compressed = true;
  std::string format;  // CompressedImage
  recording::RawImage raw;  // Image: its fields; raw.data points into `data`
  std::vector<uint8_t> data;

  // The encoded image, or "" with `problem` set.
  const std::string& Image(std::string* problem) {
    std::call_once(once_, [this] {
      if (compressed) {
        Status s = recording::CheckCompressedFormat(format);
        if (s.ok())
          image_.assign(data.begin(), data.end());
        else
          problem_ = s.message();
      } else {
        raw.data = data.data();
        raw.size = data.size();
        Status s = recording::EncodeRawImage(raw, recording::ImageCodec::kJpeg, &image_);
        if (!s.ok()) problem_ = s.message(), image_.clear();
      }
    });
    *problem = problem_;
    return image_;
  }

 private:
  std::once_flag once_;
  std::string image_, problem_;
};

// Takes every sample the reader holds, copies it into a Frame and hands it to the bridge.
class Bridge::Listener : public dds::DataReaderListener {
 public:
  Listener(Bridge* bridge, bool compressed) : bridge_(bridge), compressed_(compressed) {}
  void on_data_available(dds::DataReader* reader) override {
    dds::SampleInfo info;
    for (;;) {
      auto frame = std::make_shared<Frame>();
      frame->compressed = compressed_;
      const std_msgs::msg::Header* header = nullptr;
      if (compressed_) {
        if (reader->take_next_sample(&compressed_msg_, &info) != ReturnCode_t::RETCODE_OK) return;
        if (!info.valid_data) continue;
        header = &compressed_msg_.header();
        frame->format = compressed_msg_.format();
        frame->data = std::move(compressed_msg_.data());
      } else {
        if (reader->take_next_sample(&raw_msg_, &info) != ReturnCode_t::RETCODE_OK) return;
        if (!info.valid_data) continue;
        header = &raw_msg_.header();
        frame->raw.width = raw_msg_.width();
        frame->raw.height = raw_msg_.height();
        frame->raw.encoding = raw_msg_.encoding();
        frame->raw.big_endian = raw_msg_.is_bigendian() != 0;
        frame->raw.step = raw_msg_.step();
        frame->data = std::move(raw_msg_.data());
      }
      frame->stamp.sec = header->stamp().sec();
      frame->stamp.nanosec = header->stamp().nanosec();
      frame->stamp.frame_id = header->frame_id();
      if (frame->stamp.sec == 0 && frame->stamp.nanosec == 0) {  // no stamp: the writer's send time
        frame->stamp.sec = info.source_timestamp.seconds();
        frame->stamp.nanosec = info.source_timestamp.nanosec();
      }
      bridge_->Receive(std::move(frame));
    }
  }

 private:
  Bridge* const bridge_;
  const bool compressed_;
  sensor_msgs::msg::CompressedImage compressed_msg_;  // reused: on_data_available runs on one thread
  sensor_msgs::msg::Image raw_msg_;
};

// The DDS entities. The listener outlives the participant (which deletes the reader).
struct Bridge::Dds {
  std::unique_ptr<Listener> listener;
  std::shared_ptr<dds::DomainParticipant> participant;
  dds::TypeSupport image_type, answer_type;
  dds::DataReader* reader = nullptr;
  dds::DataWriter* writer = nullptr;
};

Bridge::Bridge(BridgeOptions options)
    : options_(std::move(options)),
      compressed_(options_.type == ImageType::kCompressed ||
                  (options_.type == ImageType::kAuto && EndsWith(options_.topic, "/compressed"))) {
  DdsTopicName(options_.topic);  // throws for a bad name
  DdsTopicName(options_.answer_topic);
  if (options_.domain < 0 || options_.domain > 232) throw std::invalid_argument("the domain id must be 0..232");
  if (options_.servers.empty()) throw std::invalid_argument("no revisitd server given");
  if (options_.map.empty()) throw std::invalid_argument("no map given");
  if (options_.frames < 1 || options_.frames > 32) throw std::invalid_argument("frames must be 1..32");
  if (options_.rate_hz < 0) throw std::invalid_argument("the rate must be >= 0");
  if (options_.upload_every < 1) throw std::invalid_argument("upload-every must be >= 1");
  if (options_.reconnect_min_s <= 0 || options_.reconnect_max_s < options_.reconnect_min_s)
    throw std::invalid_argument("reconnect waits must be > 0, the largest at least the smallest");
}

Bridge::~Bridge() { Stop(); }

std::string Bridge::image_type_name() const {
  return compressed_ ? "sensor_msgs::msg::dds_::CompressedImage_" : "sensor_msgs::msg::dds_::Image_";
}

void Bridge::Start() {
  auto d = std::make_unique<Dds>();
  d->participant = MakeParticipant({options_.domain, options_.localhost_only, "revisit-ros2"});
  // fastddsgen's types preallocate samples as if every unbounded sequence held 100 elements
  // (m_typeSize); camera frames are 100 KB to several MB. The memory policy of both endpoints
  // (PREALLOCATED_WITH_REALLOC, ros2_dds.cc) lets a sample's payload grow to its real size, so
  // m_typeSize stays the small preallocation it is (raising it would preallocate that size for
  // every sample the history may hold).
  if (compressed_)
    d->image_type.reset(new sensor_msgs::msg::CompressedImagePubSubType());
  else
    d->image_type.reset(new sensor_msgs::msg::ImagePubSubType());
  d->answer_type.reset(new std_msgs::msg::StringPubSubType());
  if (d->image_type.register_type(d->participant.get()) != ReturnCode_t::RETCODE_OK ||
      d->answer_type.register_type(d->participant.get()) != ReturnCode_t::RETCODE_OK)
    throw std::runtime_error("Fast DDS refused to register the message types");
  dds::Topic* image_topic = d->participant->create_topic(DdsTopicName(options_.topic), d->image_type.get_type_name(),
                                                         dds::TOPIC_QOS_DEFAULT);
  dds::Topic* answer_topic = d->participant->create_topic(DdsTopicName(options_.answer_topic),
                                                          d->answer_type.get_type_name(), dds::TOPIC_QOS_DEFAULT);
  if (image_topic == nullptr || answer_topic == nullptr) throw std::runtime_error("Fast DDS refused to make the topics");
  dds::Publisher* publisher = d->participant->create_publisher(dds::PUBLISHER_QOS_DEFAULT);
  dds::Subscriber* subscriber = d->participant->create_subscriber(dds::SUBSCRIBER_QOS_DEFAULT);
  if (publisher == nullptr || subscriber == nullptr) throw std::runtime_error("Fast DDS refused a publisher or subscriber");
  d->writer = publisher->create_datawriter(answer_topic, AnswerWriterQos());
  if (d->writer == nullptr) throw std::runtime_error("Fast DDS refused the answers' writer");
  d->listener = std::make_unique<Listener>(this, compressed_);
  {
    std::lock_guard<std::mutex> lock(mu_);
    stopping_ = false;
  }
  dds_ = std::move(d);
  query_thread_ = std::thread([this] { QueryLoop(); });
  if (!options_.upload_traversal.empty()) upload_thread_ = std::thread([this] { UploadLoop(); });
  dds_->reader = subscriber->create_datareader(image_topic, SensorDataReaderQos(), dds_->listener.get());
  if (dds_->reader == nullptr) {
    Stop();
    throw std::runtime_error("Fast DDS refused the camera topic's reader");
  }
  spdlog::info("reading {} ({}) on domain {}, answering on {}", options_.topic, image_type_name(), options_.domain,
               options_.answer_topic);
}

void Bridge::Stop() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stopping_ = true;
  }
  cv_.notify_all();
  if (query_thread_.joinable()) query_thread_.join();
  if (upload_thread_.joinable()) upload_thread_.join();
  dds_.reset();
}

void Bridge::Receive(std::shared_ptr<Frame> frame) {
  std::lock_guard<std::mutex> lock(mu_);
  if (stopping_) return;
  frame->index = int64_t(counters_.frames_received++);
  if (!options_.upload_traversal.empty() && frame->index % options_.upload_every == 0) {
    frame->upload_index = frame->index / options_.upload_every;
    if (uploads_.size() >= options_.upload_queue) {
      uploads_.pop_front();
      ++counters_.uploads_dropped;
    }
    uploads_.push_back(frame);
  }
  if (latest_) ++counters_.frames_dropped;
  latest_ = std::move(frame);
  cv_.notify_all();
}

bool Bridge::WaitFor(double seconds) {
  std::unique_lock<std::mutex> lock(mu_);
  return !cv_.wait_for(lock, std::chrono::duration<double>(seconds), [this] { return stopping_; });
}

void Bridge::CountError(const std::string& code, const std::string& message) {
  uint64_t n;
  {
    std::lock_guard<std::mutex> lock(mu_);
    n = ++counters_.errors[code];
    last_error_ = code + ": " + message;
  }
  if ((n & (n - 1)) == 0)  // the 1st, 2nd, 4th, 8th ... of each code: a flood logs little
    spdlog::warn("{}: {} ({} so far)", code, message, n);
}

std::optional<client::Client> Bridge::Connect(const char* who) {
  double wait = options_.reconnect_min_s;
  for (;;) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (stopping_) return std::nullopt;
    }
    try {
      client::Client c(options_.servers, options_.tls, options_.token, options_.client);
      {
        std::lock_guard<std::mutex> lock(mu_);
        ++counters_.connects;
      }
      spdlog::info("{}: connected to {}", who, c.server());
      return c;
    } catch (const client::ClientError& e) {
      CountError(e.code(), e.what());
    }
    if (!WaitFor(wait)) return std::nullopt;
    wait = std::min(wait * 2, options_.reconnect_max_s);
  }
}

void Bridge::Publish(const std::string& json) {
  std_msgs::msg::String msg;
  msg.data(json);
  if (dds_->writer->write(&msg)) {
    std::lock_guard<std::mutex> lock(mu_);
    ++counters_.answers_published;
  } else {
    CountError("dds_write_failed", "the answer could not be written on " + options_.answer_topic);
  }
}

void Bridge::QueryLoop() {
  client::SequenceOptions sequence = options_.sequence;
  if (!options_.upload_traversal.empty()) sequence.filter.exclude_traversals.push_back(options_.upload_traversal);
  std::optional<client::Client> c;
  std::optional<client::SequenceWindow> window;  // on *c: reset before c
  Clock::time_point next = Clock::now();
  double backoff = options_.reconnect_min_s;
  for (;;) {
    std::shared_ptr<Frame> frame;
    {
      std::unique_lock<std::mutex> lock(mu_);
      cv_.wait(lock, [this] { return stopping_ || latest_; });
      // At most --rate queries per second: frames arriving meanwhile replace latest_.
      if (options_.rate_hz > 0) cv_.wait_until(lock, next, [this] { return stopping_; });
      if (stopping_) return;
      frame = std::move(latest_);
    }
    if (!c) {
      c = Connect("query");
      if (!c) return;
      window.emplace(*c, options_.map, options_.frames, sequence);
      std::lock_guard<std::mutex> lock(mu_);
      connected_ = true;
    }
    std::string problem;
    const std::string& image = frame->Image(&problem);
    if (!problem.empty()) {
      CountError("unsupported_image", problem);
      continue;
    }
    const Clock::time_point start = Clock::now();
    if (options_.rate_hz > 0) next = start + std::chrono::duration_cast<Clock::duration>(
                                                 std::chrono::duration<double>(1 / options_.rate_hz));
    try {
      window->Push(image);
      const double seconds = std::chrono::duration<double>(Clock::now() - start).count();
      {
        std::lock_guard<std::mutex> lock(mu_);
        ++counters_.frames_queried;
        query_latency_.Observe(seconds);
      }
      backoff = options_.reconnect_min_s;
      const client::SequenceResult& r = window->last();
      Publish(AnswerJson(frame->stamp, options_.map, int(r.descriptors.size()), r).dump());
    } catch (const client::ClientError& e) {
      CountError(e.code(), e.what());
      if (LosesConnection(e.code())) {
        window.reset();
        c.reset();
        {
          std::lock_guard<std::mutex> lock(mu_);
          connected_ = false;
        }
        if (!WaitFor(backoff)) return;
        backoff = std::min(backoff * 2, options_.reconnect_max_s);
      }
    }
  }
}

void Bridge::UploadLoop() {
  std::optional<client::Client> c;
  int64_t first_seq = options_.first_seq;  // < 0: after the traversal's last seq, read once
  for (;;) {
    std::shared_ptr<Frame> frame;
    {
      std::unique_lock<std::mutex> lock(mu_);
      cv_.wait(lock, [this] { return stopping_ || !uploads_.empty(); });
      if (stopping_) return;
      frame = uploads_.front();  // taken off once done with: a lost connection retries it
    }
    auto done = [&] {
      std::lock_guard<std::mutex> lock(mu_);
      if (!uploads_.empty() && uploads_.front() == frame) uploads_.pop_front();
    };
    std::string problem;
    const std::string& image = frame->Image(&problem);
    if (!problem.empty()) {
      CountError("unsupported_image", problem);
      done();
      continue;
    }
    if (!c) {
      c = Connect("upload");
      if (!c) return;
    }
    try {
      if (first_seq < 0) {
        int64_t after = 0;
        for (const client::TraversalInfo& t : c->MapInfo(options_.map).traversals)
          if (t.name == options_.upload_traversal) after = t.last_seq + 1;
        first_seq = after;
        spdlog::info("uploading every {}. frame to traversal {} from seq {}", options_.upload_every,
                     options_.upload_traversal, first_seq);
      }
      client::PlaceUpload place;
      place.traversal = options_.upload_traversal;
      place.seq = first_seq + frame->upload_index;
      char name[64];
      std::snprintf(name, sizeof name, "%06lld_%.6f", static_cast<long long>(frame->index), frame->stamp.seconds());
      place.name = name;
      place.timestamp = frame->stamp.seconds();
      if (!frame->stamp.frame_id.empty()) place.meta = nlohmann::json{{"frame_id", frame->stamp.frame_id}}.dump();
      place.image = image;
      c->Upload(options_.map, place);
      {
        std::lock_guard<std::mutex> lock(mu_);
        ++counters_.uploads;
      }
      done();
    } catch (const client::ClientError& e) {
      CountError(e.code(), e.what());
      if (LosesConnection(e.code())) {
        c.reset();  // the frame stays first: its seq makes the retry safe
        if (!WaitFor(options_.reconnect_min_s)) return;
      } else {
        done();
      }
    }
  }
}

BridgeCounters Bridge::counters() const {
  std::lock_guard<std::mutex> lock(mu_);
  return counters_;
}

bool Bridge::Ready(std::string* why) const {
  std::lock_guard<std::mutex> lock(mu_);
  if (!dds_ || dds_->reader == nullptr) {
    *why = "not reading the camera topic";
    return false;
  }
  if (!connected_) {
    *why = "not connected to revisitd" + (last_error_.empty() ? std::string() : " (last error: " + last_error_ + ")");
    return false;
  }
  return true;
}

std::string Bridge::PrometheusText() const {
  http::PrometheusText page;
  const auto label = &http::PrometheusText::Label;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto counter = [&](const char* name, const char* help, uint64_t v) {
      page.Family(name, "counter", help);
      page.Sample(name, "", double(v));
    };
    counter("revisit_ros2_frames_received_total", "Camera messages taken from the topic.", counters_.frames_received);
    counter("revisit_ros2_frames_queried_total", "Frames sent in an answered sequence query.",
            counters_.frames_queried);
    counter("revisit_ros2_frames_dropped_total", "Frames replaced by a newer one before a query took them (--rate).",
            counters_.frames_dropped);
    counter("revisit_ros2_answers_published_total", "Answers written on the answer topic.",
            counters_.answers_published);
    counter("revisit_ros2_uploads_total", "Frames stored in the live traversal.", counters_.uploads);
    counter("revisit_ros2_uploads_dropped_total", "Frames the upload queue had no room for.",
            counters_.uploads_dropped);
    counter("revisit_ros2_connects_total", "Connections made to revisitd.", counters_.connects);
    page.Family("revisit_ros2_errors_total", "counter", "Errors, by code (revisitd's, the client's, the bridge's).");
    for (const auto& [code, n] : counters_.errors) page.Sample("revisit_ros2_errors_total", label("code", code), double(n));
    page.Family("revisit_ros2_query_duration_seconds", "histogram", "Time from sending a sequence query to its answer.");
    page.Samples("revisit_ros2_query_duration_seconds", "", query_latency_);
    page.Family("revisit_ros2_connected", "gauge", "1 while the query thread holds a connection to revisitd.");
    page.Sample("revisit_ros2_connected", "", connected_ ? 1 : 0);
  }
  page.Family("revisit_ros2_build_info", "gauge", "Always 1; its labels say which revisit-ros2 this is.");
  page.Sample("revisit_ros2_build_info", label("version", REVISIT_VERSION), 1);
  page.ProcessSamples();
  return page.Take();
}

}  // namespace revisit::bridge
