// revisit-ros2 (bridge/) against a real revisitd, on a DDS domain of the test's own: a Fast DDS
// "camera" in the test publishes real-sized frames on the ROS 2 topic, the bridge (the
// revisit-ros2 executable, or the library in-process) queries and answers on its topic, and the
// test reads the answers as a ROS 2 subscriber would. Also: the type names, QoS and CDR layout
// that ROS 2's interface definitions and its default middleware (rmw_fastrtps) give them.
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <condition_variable>
#include <cstring>
#include <fstream>
#include <functional>
#include <mutex>
#include <regex>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/DataReaderListener.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/topic/Topic.hpp>
#include <fastdds/dds/topic/TypeSupport.hpp>
#include <fastdds/rtps/common/SerializedPayload.h>
#include <boost/asio.hpp>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>
#include <opencv2/imgproc.hpp>

#include "bridge/ros2_bridge.h"
#include "bridge/ros2_dds.h"
#include "sensor_msgs/msg/CompressedImagePubSubTypes.h"
#include "sensor_msgs/msg/ImagePubSubTypes.h"
#include "std_msgs/msg/StringPubSubTypes.h"
#include "tests/child_process.h"
#include "tests/synthetic_images.h"
#include "tests/test_server.h"

namespace {

namespace dds = eprosima::fastdds::dds;
using revisit::testing::Jpeg;
using revisit::testing::PlaceImage;
using revisit::testing::Revisit;
using Clock = std::chrono::steady_clock;

constexpr int32_t kStampBase = 1700000000;

// A DDS domain of this process's own, so that test runs in parallel do not meet.
int TestDomain() { return 1 + int(getpid() % 200); }

// Polls `done` until it holds or `seconds` pass.
bool WaitUntil(const std::function<bool()>& done, double seconds) {
  const auto deadline = Clock::now() + std::chrono::duration<double>(seconds);
  while (!done()) {
    if (Clock::now() > deadline) return false;
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  return true;
}

// The frame a robot sees at place `seed` of the reference traversal, at a camera's size.
cv::Mat CameraFrame(int seed, cv::Size size) {
  cv::Mat big;
  cv::resize(Revisit(PlaceImage(seed), seed), big, size, 0, 0, cv::INTER_CUBIC);
  cv::Mat noise(big.size(), CV_8UC3);
  cv::randn(noise, 0, 4);  // sensor noise at full resolution: JPEGs of a real camera's size
  return big + noise;
}

std::string CameraJpeg(int seed) {
  std::vector<uchar> buf;
  cv::imencode(".jpg", CameraFrame(seed, {960, 540}), buf, {cv::IMWRITE_JPEG_QUALITY, 95});
  return std::string(buf.begin(), buf.end());
}

// The robot's side: a camera publisher on a ROS 2 image topic and a subscriber to the answers,
// with the QoS of a ROS 2 camera driver (rmw_qos_profile_default) and of `ros2 topic echo`.
class RosNode : public dds::DataReaderListener {
 public:
  RosNode(const std::string& image_topic, bool compressed, const std::string& answer_topic = "/revisit/answers")
      : compressed_(compressed) {
    participant_ = revisit::bridge::MakeParticipant({TestDomain(), /*localhost_only=*/true, "test-camera"});
    image_type_.reset(compressed ? static_cast<dds::TopicDataType*>(new sensor_msgs::msg::CompressedImagePubSubType())
                                 : new sensor_msgs::msg::ImagePubSubType());
    answer_type_.reset(new std_msgs::msg::StringPubSubType());
    EXPECT_EQ(image_type_.register_type(participant_.get()), ReturnCode_t::RETCODE_OK);
    EXPECT_EQ(answer_type_.register_type(participant_.get()), ReturnCode_t::RETCODE_OK);
    auto* it = participant_->create_topic(revisit::bridge::DdsTopicName(image_topic), image_type_.get_type_name(),
                                          dds::TOPIC_QOS_DEFAULT);
    auto* at = participant_->create_topic(revisit::bridge::DdsTopicName(answer_topic), answer_type_.get_type_name(),
                                          dds::TOPIC_QOS_DEFAULT);
    dds::DataWriterQos wq = revisit::bridge::AnswerWriterQos();  // reliable, keep last 10, growing samples
    writer_ = participant_->create_publisher(dds::PUBLISHER_QOS_DEFAULT)->create_datawriter(it, wq);
    dds::DataReaderQos rq = dds::DATAREADER_QOS_DEFAULT;
    rq.reliability().kind = dds::RELIABLE_RELIABILITY_QOS;
    rq.history().kind = dds::KEEP_LAST_HISTORY_QOS;
    rq.history().depth = 10;
    rq.endpoint().history_memory_policy = eprosima::fastrtps::rtps::PREALLOCATED_WITH_REALLOC_MEMORY_MODE;
    reader_ = participant_->create_subscriber(dds::SUBSCRIBER_QOS_DEFAULT)->create_datareader(at, rq, this);
    EXPECT_NE(writer_, nullptr);
    EXPECT_NE(reader_, nullptr);
  }
  ~RosNode() override { participant_.reset(); }

  // Both ends matched with the bridge's.
  bool WaitMatched(double seconds) {
    return WaitUntil(
        [&] {
          dds::PublicationMatchedStatus p;
          dds::SubscriptionMatchedStatus s;
          writer_->get_publication_matched_status(p);
          reader_->get_subscription_matched_status(s);
          return p.current_count > 0 && s.current_count > 0;
        },
        seconds);
  }

  void PublishJpeg(int32_t sec, const std::string& jpeg) {
    sensor_msgs::msg::CompressedImage m;
    m.header().stamp().sec(sec);
    m.header().stamp().nanosec(1000);
    m.header().frame_id("camera");
    m.format("jpeg");
    m.data(std::vector<uint8_t>(jpeg.begin(), jpeg.end()));
    ASSERT_TRUE(writer_->write(&m));
  }
  void PublishRaw(int32_t sec, const cv::Mat& bgr, const std::string& encoding = "rgb8") {
    cv::Mat rgb;
    cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
    sensor_msgs::msg::Image m;
    m.header().stamp().sec(sec);
    m.header().frame_id("camera");
    m.height(rgb.rows);
    m.width(rgb.cols);
    m.encoding(encoding);
    m.is_bigendian(0);
    m.step(rgb.cols * 3);
    m.data(std::vector<uint8_t>(rgb.data, rgb.data + rgb.total() * 3));
    ASSERT_TRUE(writer_->write(&m));
  }

  // The first answer for the frame stamped `sec` (publish() again after each `resend_s` without
  // one: frames are best effort), or null after `seconds`.
  nlohmann::json AnswerFor(int32_t sec, const std::function<void()>& publish, double seconds = 120,
                           double resend_s = 10) {
    const auto deadline = Clock::now() + std::chrono::duration<double>(seconds);
    publish();
    auto resend = Clock::now() + std::chrono::duration<double>(resend_s);
    std::unique_lock<std::mutex> lock(mu_);
    for (;;) {
      for (const auto& a : answers_)
        if (a["stamp"]["sec"] == sec) return a;
      if (Clock::now() > deadline) return nullptr;
      if (Clock::now() > resend) {
        lock.unlock();
        publish();
        lock.lock();
        resend = Clock::now() + std::chrono::duration<double>(resend_s);
      }
      cv_.wait_until(lock, std::min(deadline, resend));
    }
  }
  size_t answers() {
    std::lock_guard<std::mutex> lock(mu_);
    return answers_.size();
  }

  void on_data_available(dds::DataReader* reader) override {
    std_msgs::msg::String m;
    dds::SampleInfo info;
    while (reader->take_next_sample(&m, &info) == ReturnCode_t::RETCODE_OK) {
      if (!info.valid_data) continue;
      std::lock_guard<std::mutex> lock(mu_);
      answers_.push_back(nlohmann::json::parse(m.data()));
      cv_.notify_all();
    }
  }

 private:
  const bool compressed_;
  std::shared_ptr<dds::DomainParticipant> participant_;
  dds::TypeSupport image_type_, answer_type_;
  dds::DataWriter* writer_ = nullptr;
  dds::DataReader* reader_ = nullptr;
  std::mutex mu_;
  std::condition_variable cv_;
  std::vector<nlohmann::json> answers_;
};

// A real revisitd with the calibrated test model and a map "m" whose traversal "ref" holds the
// places 0..29 (the synthetic images at their own size, 320x240).
class Ros2BridgeTest : public revisit::testing::LoopbackServerTest {
 protected:
  void SetUp() override {
    LoopbackServerTest::SetUp();
    options_.model_path = revisit::testing::CalibratedModel(dir_ / "calibrated");
  }
  void StartWithMap() {
    StartServer();
    revisit::client::Client c = Connect();
    c.CreateMap("m");
    c.UploadMany(
        "m", 30,
        [](size_t i) {
          return revisit::client::PlaceUpload{.traversal = "ref",
                                              .name = "ref_" + std::to_string(i) + ".jpg",
                                              .seq = int64_t(i),
                                              .image = Jpeg(PlaceImage(int(i)))};
        },
        [](size_t i, const revisit::client::UploadResult& r) { ASSERT_TRUE(r.ok) << i << ": " << r.error_message; });
  }
  revisit::bridge::BridgeOptions Options(const std::string& topic) {
    revisit::bridge::BridgeOptions o;
    o.domain = TestDomain();
    o.localhost_only = true;
    o.topic = topic;
    o.servers = {{"127.0.0.1", port_}};
    o.map = "m";
    o.rate_hz = 0;
    o.sequence.k = 3;
    o.reconnect_max_s = 0.5;
    return o;
  }
};

// The answer names place `seq` of "ref" best, for the frame stamped kStampBase + seq.
void ExpectAnswerNames(const nlohmann::json& a, int seq) {
  ASSERT_FALSE(a.is_null()) << "no answer for frame " << seq;
  EXPECT_EQ(a["stamp"]["sec"], kStampBase + seq);
  EXPECT_EQ(a["frame_id"], "camera");
  EXPECT_EQ(a["map"], "m");
  ASSERT_FALSE(a["candidates"].empty()) << a.dump();
  const auto& best = a["candidates"][0];
  EXPECT_EQ(best["traversal"], "ref") << a.dump();
  EXPECT_EQ(best["seq"], seq) << a.dump();
  EXPECT_EQ(best["name"], "ref_" + std::to_string(seq) + ".jpg");
  EXPECT_TRUE(best["distance"].is_number());
  EXPECT_TRUE(best["place_id"].is_number_integer());
  EXPECT_TRUE(best["meta"].is_object());
}

// GET `path` from 127.0.0.1:port: {status, body}.
std::pair<int, std::string> HttpGet(uint16_t port, const std::string& path) {
  boost::asio::io_context io;
  boost::asio::ip::tcp::socket s(io);
  s.connect({boost::asio::ip::make_address("127.0.0.1"), port});
  const std::string req = "GET " + path + " HTTP/1.0\r\nHost: localhost\r\n\r\n";
  boost::asio::write(s, boost::asio::buffer(req));
  std::string reply;
  boost::system::error_code ec;
  boost::asio::read(s, boost::asio::dynamic_buffer(reply), ec);
  const int status = reply.size() > 12 ? std::stoi(reply.substr(9, 3)) : 0;
  const size_t body = reply.find("\r\n\r\n");
  return {status, body == std::string::npos ? "" : reply.substr(body + 4)};
}

// A sample's value on a /metrics page, or -1.
double Metric(const std::string& page, const std::string& name) {
  std::smatch m;
  if (!std::regex_search(page, m, std::regex("\n" + name + " ([0-9.e+-]+)\n"))) return -1;
  return std::stod(m[1]);
}

// The revisit-ros2 executable, its output in `log`.
class BridgeProcess {
 public:
  BridgeProcess(const std::vector<std::string>& args, const std::filesystem::path& log) : log_(log) {
    std::vector<std::string> argv = {REVISIT_ROS2};
    argv.insert(argv.end(), args.begin(), args.end());
    pid_ = revisit::testing::SpawnWithLog(argv, log.string());
  }
  ~BridgeProcess() {
    if (!Reaped()) {
      kill(pid_, SIGKILL);
      waitpid(pid_, nullptr, 0);
    }
  }
  std::string Log() const {
    std::ifstream in(log_);
    return std::string(std::istreambuf_iterator<char>(in), {});
  }
  // The --http port it logged, or 0 after `seconds`.
  uint16_t HttpPort(double seconds) {
    std::smatch m;
    uint16_t port = 0;
    WaitUntil(
        [&] {
          const std::string log = Log();
          if (std::regex_search(log, m, std::regex("monitoring on http://127\\.0\\.0\\.1:([0-9]+)")))
            port = uint16_t(std::stoi(m[1]));
          return port != 0 || !Running();
        },
        seconds);
    return port;
  }
  bool Running() { return !Reaped(); }
  // SIGTERM (or `signal`; 0: none, for a program that ends by itself), then its exit status (-1
  // when it did not exit within `seconds`).
  int Terminate(double seconds, int signal = SIGTERM) {
    if (signal != 0 && !Reaped()) kill(pid_, signal);
    if (!WaitUntil([&] { return Reaped(); }, seconds)) return -1;
    return WIFEXITED(status_) ? WEXITSTATUS(status_) : 128 + WTERMSIG(status_);
  }

 private:
  // Whether it has exited (its status then in status_).
  bool Reaped() {
    if (!reaped_ && waitpid(pid_, &status_, WNOHANG) == pid_) reaped_ = true;
    return reaped_;
  }
  std::filesystem::path log_;
  pid_t pid_ = 0;
  bool reaped_ = false;
  int status_ = 0;
};

TEST(Ros2Types, type_names_are_the_ones_ros2_gives_its_interfaces) {
  // rosidl's DDS names for sensor_msgs/msg/CompressedImage, sensor_msgs/msg/Image, std_msgs/msg/String.
  dds::TypeSupport compressed(new sensor_msgs::msg::CompressedImagePubSubType());
  dds::TypeSupport raw(new sensor_msgs::msg::ImagePubSubType());
  dds::TypeSupport text(new std_msgs::msg::StringPubSubType());
  EXPECT_EQ(compressed.get_type_name(), "sensor_msgs::msg::dds_::CompressedImage_");
  EXPECT_EQ(raw.get_type_name(), "sensor_msgs::msg::dds_::Image_");
  EXPECT_EQ(text.get_type_name(), "std_msgs::msg::dds_::String_");
  // ROS 2 messages have no key: NO_KEY topics, as rmw_fastrtps makes them.
  EXPECT_FALSE(compressed->m_isGetKeyDefined);
  EXPECT_FALSE(raw->m_isGetKeyDefined);
  EXPECT_FALSE(text->m_isGetKeyDefined);

  // The bridge's choice of type: by the topic's suffix, or as told.
  auto o = revisit::bridge::BridgeOptions{};
  o.servers = {{"127.0.0.1", 1}};
  o.map = "m";
  o.topic = "/camera/image_raw/compressed";
  EXPECT_EQ(revisit::bridge::Bridge(o).image_type_name(), "sensor_msgs::msg::dds_::CompressedImage_");
  o.topic = "/camera/image_raw";
  EXPECT_EQ(revisit::bridge::Bridge(o).image_type_name(), "sensor_msgs::msg::dds_::Image_");
  o.type = revisit::bridge::ImageType::kCompressed;
  EXPECT_EQ(revisit::bridge::Bridge(o).image_type_name(), "sensor_msgs::msg::dds_::CompressedImage_");
}

TEST(Ros2Types, compressed_image_serialises_to_the_cdr_bytes_ros2_sends) {
  sensor_msgs::msg::CompressedImage m;
  m.header().stamp().sec(0x01020304);
  m.header().stamp().nanosec(5);
  m.header().frame_id("cam");
  m.format("jpeg");
  m.data({0xAA, 0xBB, 0xCC});
  sensor_msgs::msg::CompressedImagePubSubType type;
  eprosima::fastrtps::rtps::SerializedPayload_t payload(type.getSerializedSizeProvider(&m)());
  std::memset(payload.data, 0xEE, payload.max_size);  // padding must be what CDR says, whatever was there
  ASSERT_TRUE(type.serialize(&m, &payload));
  const std::vector<uint8_t> expected = {
      0x00, 0x01, 0x00, 0x00,                          // encapsulation: CDR, little endian; options 0
      0x04, 0x03, 0x02, 0x01,                          // header.stamp.sec (int32)
      0x05, 0x00, 0x00, 0x00,                          // header.stamp.nanosec (uint32)
      0x04, 0x00, 0x00, 0x00, 'c',  'a',  'm',  0x00,  // header.frame_id: length with its NUL, bytes, NUL
      0x05, 0x00, 0x00, 0x00, 'j',  'p',  'e',  'g',  0x00,  // format
      0xEE, 0xEE, 0xEE,                                // padding to the sequence length's 4-byte alignment
      0x03, 0x00, 0x00, 0x00, 0xAA, 0xBB, 0xCC,        // data: element count, bytes
  };
  ASSERT_EQ(payload.length, expected.size());
  std::vector<uint8_t> got(payload.data, payload.data + payload.length);
  // CDR leaves padding bytes unspecified; compare all the others.
  for (size_t i = 29; i < 32; ++i) got[i] = 0xEE;
  EXPECT_EQ(got, expected);

  // And back.
  sensor_msgs::msg::CompressedImage back;
  ASSERT_TRUE(type.deserialize(&payload, &back));
  EXPECT_EQ(back, m);

  // std_msgs/String: the answers.
  std_msgs::msg::String s;
  s.data("{}");
  std_msgs::msg::StringPubSubType string_type;
  eprosima::fastrtps::rtps::SerializedPayload_t sp(string_type.getSerializedSizeProvider(&s)());
  ASSERT_TRUE(string_type.serialize(&s, &sp));
  EXPECT_EQ(std::vector<uint8_t>(sp.data, sp.data + sp.length),
            (std::vector<uint8_t>{0x00, 0x01, 0x00, 0x00, 0x03, 0x00, 0x00, 0x00, '{', '}', 0x00}));
}

TEST(Ros2Qos, camera_and_answer_qos_are_ros2s_sensor_data_and_default_profiles) {
  // rmw_qos_profile_sensor_data: best effort, volatile, keep last 5.
  const dds::DataReaderQos camera = revisit::bridge::SensorDataReaderQos();
  EXPECT_EQ(camera.reliability().kind, dds::BEST_EFFORT_RELIABILITY_QOS);
  EXPECT_EQ(camera.durability().kind, dds::VOLATILE_DURABILITY_QOS);
  EXPECT_EQ(camera.history().kind, dds::KEEP_LAST_HISTORY_QOS);
  EXPECT_EQ(camera.history().depth, 5);
  // rmw_qos_profile_default: reliable, volatile, keep last 10.
  const dds::DataWriterQos answers = revisit::bridge::AnswerWriterQos();
  EXPECT_EQ(answers.reliability().kind, dds::RELIABLE_RELIABILITY_QOS);
  EXPECT_EQ(answers.durability().kind, dds::VOLATILE_DURABILITY_QOS);
  EXPECT_EQ(answers.history().kind, dds::KEEP_LAST_HISTORY_QOS);
  EXPECT_EQ(answers.history().depth, 10);
  // Samples larger than fastddsgen's preallocation (100 elements per sequence) grow.
  EXPECT_EQ(camera.endpoint().history_memory_policy, eprosima::fastrtps::rtps::PREALLOCATED_WITH_REALLOC_MEMORY_MODE);
  EXPECT_EQ(answers.endpoint().history_memory_policy, eprosima::fastrtps::rtps::PREALLOCATED_WITH_REALLOC_MEMORY_MODE);
}

TEST(Ros2Topics, ros2_names_become_dds_topics_with_the_rt_prefix) {
  using revisit::bridge::DdsTopicName;
  EXPECT_EQ(DdsTopicName("/camera/image_raw/compressed"), "rt/camera/image_raw/compressed");
  EXPECT_EQ(DdsTopicName("/revisit/answers"), "rt/revisit/answers");
  EXPECT_EQ(DdsTopicName("front_camera"), "rt/front_camera");  // no namespace: relative is absolute
  for (const char* bad : {"", "/", "//camera", "/camera/", "/camera//image", "/camera image", "/1camera", "/cam-era"})
    EXPECT_THROW(DdsTopicName(bad), std::invalid_argument) << bad;
}

TEST_F(Ros2BridgeTest, executable_answers_camera_jpegs_with_the_place_they_show_and_uploads_a_live_traversal) {
  StartWithMap();
  RosNode robot("/camera/image_raw/compressed", /*compressed=*/true);
  BridgeProcess bridge({"--topic", "/camera/image_raw/compressed", "--map", "m", "--server",
                        "127.0.0.1:" + std::to_string(port_), "--domain", std::to_string(TestDomain()),
                        "--localhost-only", "--rate", "0", "--frames", "5", "-k", "3", "--http", "127.0.0.1:0",
                        "--upload-traversal", "live", "--upload-every", "3", "--log-level", "debug"},
                       dir_ / "bridge.log");
  const uint16_t http_port = bridge.HttpPort(30);
  ASSERT_NE(http_port, 0) << bridge.Log();
  ASSERT_TRUE(robot.WaitMatched(30)) << bridge.Log();

  // A drive along places 10..17 of "ref" (960x540 JPEGs, each larger than a UDP datagram).
  const std::string first = CameraJpeg(10);
  EXPECT_GT(first.size(), 64u << 10) << "frames should need DDS fragmentation";
  nlohmann::json last;
  for (int seq = 10; seq <= 17; ++seq) {
    const std::string jpeg = seq == 10 ? first : CameraJpeg(seq);
    last = robot.AnswerFor(kStampBase + seq, [&] { robot.PublishJpeg(kStampBase + seq, jpeg); });
    ExpectAnswerNames(last, seq);
    if (HasFatalFailure()) return;
    EXPECT_EQ(last["frames"], std::min(seq - 10 + 1, 5));
  }
  // Five revisits in a row, every frame over both stages: a calibrated, accepted answer.
  EXPECT_EQ(last["fused_frames"], 5) << last.dump();
  ASSERT_TRUE(last["confidence"].is_number()) << last.dump();
  EXPECT_TRUE(last["accept"].get<bool>()) << last.dump();
  EXPECT_EQ(last["candidates"][0]["frames_matched"], 5);

  // Every third frame received went to the live traversal, seq 0, 1, 2 (none before: a new one).
  revisit::client::Client c = Connect();
  auto live_places = [&]() -> int64_t {
    for (const auto& t : c.MapInfo("m").traversals)
      if (t.name == "live") return t.places;
    return 0;
  };
  ASSERT_TRUE(WaitUntil([&] { return live_places() >= 3; }, 60)) << bridge.Log();
  for (const auto& t : c.MapInfo("m").traversals) {
    if (t.name == "live") {
      EXPECT_EQ(t.first_seq, 0);
    }
  }

  // /metrics, /readyz.
  const auto [status, page] = HttpGet(http_port, "/metrics");
  EXPECT_EQ(status, 200);
  EXPECT_GE(Metric(page, "revisit_ros2_frames_received_total"), 8) << page;
  EXPECT_GE(Metric(page, "revisit_ros2_frames_queried_total"), 8);
  EXPECT_GE(Metric(page, "revisit_ros2_answers_published_total"), 8);
  EXPECT_GE(Metric(page, "revisit_ros2_uploads_total"), 3);
  EXPECT_GE(Metric(page, "revisit_ros2_query_duration_seconds_count"), 8);
  EXPECT_EQ(Metric(page, "revisit_ros2_connected"), 1);
  EXPECT_NE(page.find("process_resident_memory_bytes"), std::string::npos);
  EXPECT_EQ(HttpGet(http_port, "/readyz").first, 200);

  EXPECT_EQ(bridge.Terminate(30), 0) << bridge.Log();
}

TEST_F(Ros2BridgeTest, raw_camera_frames_are_answered_once_revisitd_comes_back) {
  StartWithMap();
  const uint16_t port = port_;
  StopServer();
  RosNode robot("/camera/image_raw", /*compressed=*/false);
  revisit::bridge::Bridge bridge(Options("/camera/image_raw"));  // auto: sensor_msgs/msg/Image
  bridge.Start();
  ASSERT_TRUE(robot.WaitMatched(30));
  std::string why;
  EXPECT_FALSE(bridge.Ready(&why));

  // 640x480 rgb8: 900 KB a frame. No revisitd: the bridge counts the refusals and keeps trying.
  const cv::Mat frame20 = CameraFrame(20, {640, 480});
  // (Published again until it arrives: matched on the camera's side may come before the bridge's.)
  bool refused = false;
  for (int i = 0; i < 10 && !refused; ++i) {
    robot.PublishRaw(kStampBase + 20, frame20);
    refused = WaitUntil([&] { return bridge.counters().errors.count("connection_failed") > 0; }, 3);
  }
  ASSERT_TRUE(refused);
  EXPECT_FALSE(bridge.Ready(&why));
  EXPECT_NE(why.find("connection_failed"), std::string::npos) << why;

  options_.port = port;
  StartServer();
  for (int seq = 20; seq <= 23; ++seq) {
    const cv::Mat f = seq == 20 ? frame20 : CameraFrame(seq, {640, 480});
    const nlohmann::json a = robot.AnswerFor(kStampBase + seq, [&] { robot.PublishRaw(kStampBase + seq, f); });
    ExpectAnswerNames(a, seq);
    if (HasFatalFailure()) return;
  }
  EXPECT_TRUE(bridge.Ready(&why)) << why;
  EXPECT_GE(bridge.counters().connects, 1u);

  // An encoding the bridge does not read is counted and skipped; the next frame is answered.
  bool skipped = false;
  for (int i = 0; i < 10 && !skipped; ++i) {
    robot.PublishRaw(kStampBase + 99, frame20, "yuv422");
    skipped = WaitUntil([&] { return bridge.counters().errors.count("unsupported_image") > 0; }, 3);
  }
  ASSERT_TRUE(skipped);
  const cv::Mat f24 = CameraFrame(24, {640, 480});
  ExpectAnswerNames(robot.AnswerFor(kStampBase + 24, [&] { robot.PublishRaw(kStampBase + 24, f24); }), 24);
  bridge.Stop();
}

TEST_F(Ros2BridgeTest, frames_between_queries_are_dropped_and_the_newest_is_answered) {
  StartWithMap();
  RosNode robot("/front/compressed", /*compressed=*/true);
  auto o = Options("/front/compressed");
  o.rate_hz = 1;  // one query a second at most
  revisit::bridge::Bridge bridge(o);
  bridge.Start();
  ASSERT_TRUE(robot.WaitMatched(30));
  // Warm the connection: one frame answered.
  const std::string j5 = CameraJpeg(5);
  ExpectAnswerNames(robot.AnswerFor(kStampBase + 5, [&] { robot.PublishJpeg(kStampBase + 5, j5); }), 5);
  // A burst of six frames within the second after it: at most one query more before the newest.
  std::vector<std::string> burst;
  for (int seq = 6; seq <= 11; ++seq) burst.push_back(CameraJpeg(seq));
  const size_t answers_before = robot.answers();
  for (int seq = 6; seq < 11; ++seq) robot.PublishJpeg(kStampBase + seq, burst[seq - 6]);
  const nlohmann::json newest = robot.AnswerFor(kStampBase + 11, [&] { robot.PublishJpeg(kStampBase + 11, burst[5]); });
  ASSERT_FALSE(newest.is_null());
  EXPECT_EQ(newest["stamp"]["sec"], kStampBase + 11);
  const auto n = bridge.counters();
  EXPECT_LE(robot.answers() - answers_before, 3u) << "frames between queries were queried";
  EXPECT_GE(n.frames_dropped, 1u);
  EXPECT_EQ(n.frames_queried + n.frames_dropped, n.frames_received);
  bridge.Stop();
}

TEST(Ros2Config, config_keys_are_checked_and_the_example_config_starts) {
  const auto dir = revisit::testing::FreshTempDir("revisit_ros2_config");
  {
    std::ofstream(dir / "typos.toml") << "topik = \"/camera/image_raw\"\nmap = \"m\"\n";
    BridgeProcess bridge({"--config", (dir / "typos.toml").string(), "--topic", "/camera/image_raw"}, dir / "typos.log");
    EXPECT_EQ(bridge.Terminate(30, /*signal=*/0), 2) << bridge.Log();
    EXPECT_NE(bridge.Log().find("unknown key 'topik'; did you mean 'topic'?"), std::string::npos) << bridge.Log();
  }
  // deploy/revisit-ros2.toml, on this test's domain and with no revisitd: it starts, and waits.
  BridgeProcess bridge({"--config", std::string(REVISIT_SOURCE_DIR) + "/deploy/revisit-ros2.toml", "--domain",
                        std::to_string(TestDomain()), "--localhost-only", "--http", "127.0.0.1:0", "--server",
                        "127.0.0.1:1"},
                       dir / "example.log");
  const uint16_t http_port = bridge.HttpPort(30);
  ASSERT_NE(http_port, 0) << bridge.Log();
  ASSERT_TRUE(WaitUntil([&] { return bridge.Log().find("reading /camera/image_raw/compressed") != std::string::npos; },
                        30))
      << bridge.Log();
  const auto [status, body] = HttpGet(http_port, "/readyz");
  EXPECT_EQ(status, 503);
  EXPECT_NE(body.find("not connected to revisitd"), std::string::npos) << body;
  EXPECT_EQ(bridge.Terminate(30), 0) << bridge.Log();
  std::filesystem::remove_all(dir);
}

}  // namespace
