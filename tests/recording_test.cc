// recording/: ROS 1 and ROS 2 bags and videos written here from synthetic images, read back as
// traversals: order, stamps, subsampling, positions, raw encodings, and damaged files.
#include <cmath>
#include <filesystem>
#include <fstream>

#include <gtest/gtest.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "recording/raw_image.h"
#include "recording/recording.h"
#include "tests/recordings.h"
#include "tests/synthetic_images.h"
#include "tests/test_util.h"

namespace revisit::recording {
namespace {

namespace fs = std::filesystem;
using testing::Carriage;
using testing::RecordedFrame;

// Eight frames 0.1 s apart along a straight line (2 m a frame), heading 0.3 rad, near Brisbane.
std::vector<RecordedFrame> Drive(int n = 8) {
  std::vector<RecordedFrame> frames;
  for (int i = 0; i < n; ++i) {
    RecordedFrame f;
    f.stamp = 1700000000.0 + 0.1 * i;
    f.image = testing::PlaceImage(i);
    f.x = 2.0 * i;
    f.y = 1.0;
    f.yaw = 0.3;
    f.lat = -27.47 + 1e-5 * i;
    f.lon = 153.02;
    frames.push_back(f);
  }
  return frames;
}

cv::Mat Decode(const std::string& bytes) {
  return cv::imdecode(cv::Mat(1, static_cast<int>(bytes.size()), CV_8U, const_cast<char*>(bytes.data())),
                      cv::IMREAD_COLOR);
}

// Recording::Open, its recording kept in `*r` where there is one: most tests look at the Status.
Status OpenInto(const std::string& path, bool video, const Options& o, std::unique_ptr<Recording>* r) {
  StatusOr<std::unique_ptr<Recording>> opened = Recording::Open(path, video, o);
  if (!opened.ok()) return opened.status();
  *r = std::move(opened).value();
  return Status::Ok();
}

std::vector<Frame> ReadAll(Recording& r) {
  std::vector<Frame> out(r.size());
  for (size_t k = 0; k < r.size(); ++k) {
    Status s = r.Read(k, &out[k]);
    EXPECT_TRUE(s.ok()) << s.message();
  }
  return out;
}

struct Kind {
  const char* name;
  bool ros2;
  Carriage carriage;
};

class BagTest : public ::testing::TestWithParam<Kind> {
 protected:
  std::string Write(const std::vector<RecordedFrame>& frames) {
    const Kind k = GetParam();
    if (k.ros2) {
      const std::string folder = (dir_ / "drive").string();
      testing::WriteRos2Bag(folder, "/camera/image", frames, k.carriage);
      return folder;
    }
    const std::string file = (dir_ / "drive.bag").string();
    testing::WriteRos1Bag(file, "/camera/image", frames, k.carriage);
    return file;
  }
  fs::path dir_ = testing::FreshTempDir("recording_test");
};

TEST_P(BagTest, reads_every_image_in_order_with_its_stamp_and_position) {
  const auto frames = Drive();
  Options o;
  o.topic = "/camera/image";
  o.pose_topic = "/odom";
  o.gps_topic = "/fix";
  std::unique_ptr<Recording> r;
  Status s = OpenInto(Write(frames), false, o, &r);
  ASSERT_TRUE(s.ok()) << s.message();
  EXPECT_EQ(r->Kind(), GetParam().ros2 ? "ROS 2 bag" : "ROS 1 bag");
  ASSERT_EQ(r->TotalImages(), 8);
  ASSERT_EQ(r->size(), 8u);
  const auto read = ReadAll(*r);
  for (size_t i = 0; i < read.size(); ++i) {
    SCOPED_TRACE(i);
    const Frame& f = read[i];
    EXPECT_EQ(f.index, static_cast<int64_t>(i));
    EXPECT_TRUE(f.problem.empty()) << f.problem;
    EXPECT_NEAR(f.stamp, frames[i].stamp, 1e-6);  // the header stamp, not the receive time (+0.01 s)
    const cv::Mat img = Decode(f.image);
    ASSERT_FALSE(img.empty());
    ASSERT_EQ(img.size(), frames[i].image.size());
    // Raw frames arrive exactly (PNG); JPEG ones within its loss. Another frame's is far off.
    const double err = cv::norm(img, frames[i].image, cv::NORM_L1) / img.total() / 3;
    const double other = cv::norm(img, frames[(i + 1) % 8].image, cv::NORM_L1) / img.total() / 3;
    if (GetParam().carriage == Carriage::kJpeg) EXPECT_LT(err, 6.0);
    else EXPECT_EQ(err, 0.0);
    EXPECT_GT(other, 20.0);
    ASSERT_TRUE(f.pose.has_value());
    // Stamps near 1.7e9 s as doubles resolve about 2e-7 s: 0.1 mm at this speed.
    EXPECT_NEAR(f.pose->x, frames[i].x, 1e-4);
    EXPECT_NEAR(f.pose->y, 1.0, 1e-4);
    EXPECT_NEAR(f.pose->yaw, 0.3, 1e-6);
    ASSERT_TRUE(f.fix.has_value());
    EXPECT_NEAR(f.fix->lat, frames[i].lat, 1e-9);  // 1e-5 degrees a frame: well inside
    EXPECT_NEAR(f.fix->lon, 153.02, 1e-9);
    ASSERT_TRUE(f.fix->alt.has_value());
    EXPECT_NEAR(*f.fix->alt, 100, 1e-9);
    EXPECT_EQ(f.name, read[i].name);
    EXPECT_NE(f.name.find(std::to_string(i)), std::string::npos);
  }
  // A second read (a rerun) gives the same bytes: an upload retried is recognised.
  Frame again;
  ASSERT_TRUE(r->Read(3, &again).ok());
  EXPECT_EQ(again.image, read[3].image);
}

TEST_P(BagTest, keeps_every_n_th_image_or_one_per_interval) {
  const auto frames = Drive();
  const std::string path = Write(frames);
  Options o;
  o.topic = "/camera/image";
  o.every_frames = 3;
  std::unique_ptr<Recording> r;
  ASSERT_TRUE(OpenInto(path, false, o, &r).ok());
  ASSERT_EQ(r->size(), 3u);  // 0, 3, 6
  auto read = ReadAll(*r);
  EXPECT_EQ(read[1].index, 3);
  EXPECT_EQ(read[2].index, 6);
  EXPECT_FALSE(read[0].pose.has_value());  // no pose topic asked for

  o.every_frames = 1;
  o.every_s = 0.25;  // stamps 0, 0.1, ... 0.7: kept 0, 0.3, 0.6
  ASSERT_TRUE(OpenInto(path, false, o, &r).ok());
  ASSERT_EQ(r->size(), 3u);
  read = ReadAll(*r);
  EXPECT_EQ(read[1].index, 3);
  EXPECT_EQ(read[2].index, 6);
}

TEST_P(BagTest, names_the_topics_there_are_and_refuses_wrong_types) {
  const std::string path = Write(Drive());
  Options o;
  o.topic = "/camera/imag";
  std::unique_ptr<Recording> r;
  Status s = OpenInto(path, false, o, &r);
  EXPECT_EQ(s.code(), StatusCode::kNotFound);
  EXPECT_NE(s.message().find("/camera/image ("), std::string::npos) << s.message();
  EXPECT_NE(s.message().find("/odom"), std::string::npos) << s.message();
  o.topic = "/odom";  // not an image topic
  s = OpenInto(path, false, o, &r);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("Odometry"), std::string::npos) << s.message();
  o.topic = "/camera/image";
  o.pose_topic = "/fix";  // a NavSatFix is no pose
  s = OpenInto(path, false, o, &r);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("NavSatFix"), std::string::npos) << s.message();
}

INSTANTIATE_TEST_SUITE_P(Bags, BagTest,
                         ::testing::Values(Kind{"ros1_jpeg", false, Carriage::kJpeg},
                                           Kind{"ros1_rgb8", false, Carriage::kRawRgb8},
                                           Kind{"ros2_jpeg", true, Carriage::kJpeg},
                                           Kind{"ros2_bgr8", true, Carriage::kRawBgr8},
                                           Kind{"ros2_rgb8", true, Carriage::kRawRgb8}),
                         [](const auto& info) { return std::string(info.param.name); });

TEST(Recording, a_ros2_bag_is_read_from_its_db3_file_too) {
  const fs::path dir = testing::FreshTempDir("recording_db3");
  testing::WriteRos2Bag((dir / "run").string(), "/cam", Drive(4), Carriage::kJpeg);
  Options o;
  o.topic = "/cam";
  std::unique_ptr<Recording> r;
  Status s = OpenInto((dir / "run" / "run_0.db3").string(), false, o, &r);
  ASSERT_TRUE(s.ok()) << s.message();
  EXPECT_EQ(r->size(), 4u);
}

TEST(Recording, a_ros1_bag_cut_short_gives_a_clear_error) {
  const fs::path dir = testing::FreshTempDir("recording_cut");
  const std::string path = (dir / "cut.bag").string();
  testing::WriteRos1Bag(path, "/cam", Drive(), Carriage::kJpeg);
  fs::resize_file(path, fs::file_size(path) * 2 / 3);  // the index, at the end, is gone
  Options o;
  o.topic = "/cam";
  std::unique_ptr<Recording> r;
  Status s = OpenInto(path, false, o, &r);
  EXPECT_EQ(s.code(), StatusCode::kCorrupt);
  EXPECT_FALSE(s.message().empty());
  // Not a bag at all.
  std::ofstream(dir / "junk.bag") << "this is not a bag";
  s = OpenInto((dir / "junk.bag").string(), false, o, &r);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("neither"), std::string::npos) << s.message();
}

TEST(Recording, a_truncated_ros2_bag_gives_a_clear_error) {
  const fs::path dir = testing::FreshTempDir("recording_cut2");
  testing::WriteRos2Bag((dir / "run").string(), "/cam", Drive(), Carriage::kJpeg);
  const fs::path db = dir / "run" / "run_0.db3";
  fs::resize_file(db, fs::file_size(db) / 3);
  Options o;
  o.topic = "/cam";
  std::unique_ptr<Recording> r;
  Status s = OpenInto((dir / "run").string(), false, o, &r);
  EXPECT_FALSE(s.ok());
  EXPECT_EQ(s.code(), StatusCode::kCorrupt) << s.message();
}

TEST(Recording, damaged_messages_are_named_and_the_others_read) {
  const fs::path dir = testing::FreshTempDir("recording_damaged");
  const fs::path folder = dir / "run";
  testing::WriteRos2Bag(folder.string(), "/cam", Drive(4), Carriage::kJpeg);
  // Message 2's data length claims 4 GiB; message 3 is cut inside its header; message 4 has a
  // negative row id.
  {
    sqlite3* db = nullptr;
    ASSERT_EQ(sqlite3_open((folder / "run_0.db3").c_str(), &db), SQLITE_OK);
    ASSERT_EQ(sqlite3_exec(db,
                           "UPDATE messages SET data = substr(data, 1, 32) || x'ffffffff' WHERE id = 2;"
                           "UPDATE messages SET data = substr(data, 1, 6) WHERE id = 3;"
                           "UPDATE messages SET id = -9000000000000000000 WHERE id = 4;",  // any row id is read
                           nullptr, nullptr, nullptr),
              SQLITE_OK);
    sqlite3_close(db);
  }
  Options o;
  o.topic = "/cam";
  std::unique_ptr<Recording> r;
  Status s = OpenInto(folder.string(), false, o, &r);
  ASSERT_TRUE(s.ok()) << s.message();
  const auto read = ReadAll(*r);
  ASSERT_EQ(read.size(), 4u);
  EXPECT_TRUE(read[0].problem.empty());
  EXPECT_FALSE(read[0].image.empty());
  EXPECT_NE(read[1].problem.find("damaged"), std::string::npos) << read[1].problem;
  EXPECT_TRUE(read[1].image.empty());
  EXPECT_NE(read[2].problem.find("damaged"), std::string::npos) << read[2].problem;
  EXPECT_TRUE(read[3].problem.empty());
}

TEST(Recording, a_damaged_ros1_length_is_caught_before_it_is_allocated) {
  const fs::path dir = testing::FreshTempDir("recording_damaged1");
  const std::string path = (dir / "d.bag").string();
  // An uncompressed bag, so the message's bytes can be found and damaged in place.
  {
    rosbag::Bag bag;
    bag.open(path, rosbag::bagmode::Write);
    sensor_msgs::CompressedImage m;
    m.header.stamp = ros::Time(5.0);
    m.format = "jpeg";
    const std::string jpeg = testing::EncodeJpeg(testing::PlaceImage(1));
    m.data.assign(jpeg.begin(), jpeg.end());
    bag.write("/cam", ros::Time(5.0), m);
    bag.close();
  }
  std::string bytes;
  {
    std::ifstream in(path, std::ios::binary);
    bytes.assign(std::istreambuf_iterator<char>(in), {});
  }
  // "jpeg" (length 4) then the data length: made 0xfffffff0.
  const size_t at = bytes.find(std::string("\x04\0\0\0jpeg", 8));
  ASSERT_NE(at, std::string::npos);
  bytes.replace(at + 8, 4, std::string("\xf0\xff\xff\xff", 4));
  std::ofstream(path, std::ios::binary) << bytes;
  Options o;
  o.topic = "/cam";
  std::unique_ptr<Recording> r;
  Status s = OpenInto(path, false, o, &r);
  ASSERT_TRUE(s.ok()) << s.message();
  Frame f;
  ASSERT_TRUE(r->Read(0, &f).ok());
  EXPECT_NE(f.problem.find("damaged"), std::string::npos) << f.problem;
}

TEST(Recording, mcap_storage_is_refused_with_the_conversion) {
  const fs::path dir = testing::FreshTempDir("recording_mcap") / "run";
  fs::create_directories(dir);
  std::ofstream(dir / "metadata.yaml")
      << "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n  relative_file_paths:\n    - "
         "run_0.mcap\n";
  Options o;
  o.topic = "/cam";
  std::unique_ptr<Recording> r;
  Status s = OpenInto(dir.string(), false, o, &r);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("ros2 bag convert"), std::string::npos) << s.message();
  // A compressed sqlite3 bag (rosbag2's zstd modes) is refused too, not read as damaged messages.
  const fs::path zstd = dir.parent_path() / "zstd";
  testing::WriteRos2Bag(zstd.string(), "/cam", Drive(2), Carriage::kJpeg);
  std::ofstream(zstd / "metadata.yaml", std::ios::app) << "  compression_format: zstd\n  compression_mode: message\n";
  s = OpenInto(zstd.string(), false, o, &r);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("compressed (zstd)"), std::string::npos) << s.message();
  std::ofstream(dir / "run_0.mcap", std::ios::binary) << "\x89MCAP0\r\n";
  s = OpenInto((dir / "run_0.mcap").string(), false, o, &r);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("MCAP"), std::string::npos) << s.message();
}

TEST(Recording, a_video_is_read_frame_by_frame_with_its_position_as_stamp) {
  const fs::path dir = testing::FreshTempDir("recording_video");
  const auto frames = Drive(10);
  const std::string path = (dir / "drive.avi").string();
  testing::WriteVideo(path, frames, 10);
  Options o;
  o.every_frames = 2;
  std::unique_ptr<Recording> r;
  Status s = OpenInto(path, true, o, &r);
  ASSERT_TRUE(s.ok()) << s.message();
  EXPECT_EQ(r->Kind(), "video");
  EXPECT_EQ(r->TotalImages(), 10);
  ASSERT_EQ(r->size(), 5u);
  const auto read = ReadAll(*r);
  for (size_t k = 0; k < read.size(); ++k) {
    SCOPED_TRACE(k);
    EXPECT_EQ(read[k].index, static_cast<int64_t>(2 * k));
    EXPECT_NEAR(read[k].stamp, 0.2 * k, 1e-3);
    const cv::Mat img = Decode(read[k].image);
    ASSERT_EQ(img.size(), frames[2 * k].image.size());
    EXPECT_LT(cv::norm(img, frames[2 * k].image, cv::NORM_L1) / img.total() / 3, 8.0);
    EXPECT_GT(cv::norm(img, frames[(2 * k + 1) % 10].image, cv::NORM_L1) / img.total() / 3, 20.0);
  }
  o.pose_topic = "/odom";
  EXPECT_EQ(OpenInto(path, true, o, &r).code(), StatusCode::kInvalidArgument);
  std::ofstream(dir / "junk.avi") << "not a video";
  EXPECT_FALSE(OpenInto((dir / "junk.avi").string(), true, Options{}, &r).ok());
}

TEST(RawImage, encodings_give_the_same_picture) {
  const cv::Mat bgr = testing::PlaceImage(3);
  auto encode = [&](const cv::Mat& px, const std::string& encoding, bool big_endian = false) {
    RawImage raw;
    raw.width = px.cols;
    raw.height = px.rows;
    raw.encoding = encoding;
    raw.big_endian = big_endian;
    raw.step = static_cast<uint32_t>(px.step);
    raw.data = px.data;
    raw.size = px.total() * px.elemSize();
    std::string out;
    Status s = EncodeRawImage(raw, ImageCodec::kPng, &out);
    EXPECT_TRUE(s.ok()) << encoding << ": " << s.message();
    return cv::imdecode(cv::Mat(1, static_cast<int>(out.size()), CV_8U, out.data()), cv::IMREAD_UNCHANGED);
  };
  cv::Mat rgb, bgra, grey;
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  cv::cvtColor(bgr, bgra, cv::COLOR_BGR2BGRA);
  cv::cvtColor(bgr, grey, cv::COLOR_BGR2GRAY);
  EXPECT_EQ(cv::norm(encode(bgr, "bgr8"), bgr, cv::NORM_INF), 0);
  EXPECT_EQ(cv::norm(encode(rgb, "rgb8"), bgr, cv::NORM_INF), 0);
  EXPECT_EQ(cv::norm(encode(bgra, "bgra8"), bgr, cv::NORM_INF), 0);
  EXPECT_EQ(cv::norm(encode(grey, "mono8"), grey, cv::NORM_INF), 0);
  // mono16 keeps the top byte, in either byte order.
  cv::Mat wide;
  grey.convertTo(wide, CV_16U, 256);
  EXPECT_EQ(cv::norm(encode(wide, "mono16"), grey, cv::NORM_INF), 0);
  cv::Mat swapped = wide.clone();
  swapped.forEach<uint16_t>([](uint16_t& v, const int*) { v = static_cast<uint16_t>((v << 8) | (v >> 8)); });
  EXPECT_EQ(cv::norm(encode(swapped, "mono16", true), grey, cv::NORM_INF), 0);
  // An RGGB mosaic of the picture demosaics back close to it (not exactly: half the samples).
  cv::Mat mosaic(bgr.size(), CV_8UC1);
  for (int y = 0; y < bgr.rows; ++y)
    for (int x = 0; x < bgr.cols; ++x) {
      const cv::Vec3b p = bgr.at<cv::Vec3b>(y, x);
      const int channel = (y % 2 == 0) ? (x % 2 == 0 ? 2 : 1) : (x % 2 == 0 ? 1 : 0);  // R G / G B
      mosaic.at<uint8_t>(y, x) = p[channel];
    }
  const cv::Mat demosaiced = encode(mosaic, "bayer_rggb8");
  EXPECT_LT(cv::norm(demosaiced, bgr, cv::NORM_L1) / bgr.total() / 3, 12.0);
  // The other patterns, read from the same bytes, give other colours.
  EXPECT_GT(cv::norm(encode(mosaic, "bayer_bggr8"), bgr, cv::NORM_L1) / bgr.total() / 3, 20.0);
}

TEST(RawImage, bad_messages_are_refused_by_name) {
  std::vector<uint8_t> px(100 * 3 * 10);
  RawImage raw;
  raw.width = 100;
  raw.height = 10;
  raw.step = 300;
  raw.data = px.data();
  raw.size = px.size();
  std::string out;
  raw.encoding = "yuv422";
  Status s = EncodeRawImage(raw, ImageCodec::kPng, &out);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("yuv422"), std::string::npos);
  raw.encoding = "rgb8";
  raw.step = 200;  // shorter than a row
  EXPECT_NE(EncodeRawImage(raw, ImageCodec::kPng, &out).message().find("step"), std::string::npos);
  raw.step = 300;
  raw.height = 11;  // more rows than bytes
  EXPECT_NE(EncodeRawImage(raw, ImageCodec::kPng, &out).message().find("fewer"), std::string::npos);
  raw.height = 100000;
  raw.width = 100000;
  EXPECT_EQ(EncodeRawImage(raw, ImageCodec::kPng, &out).code(), StatusCode::kInvalidArgument);
  raw.height = 10;
  raw.width = 100;
  EXPECT_TRUE(EncodeRawImage(raw, ImageCodec::kJpeg, &out).ok());
  EXPECT_EQ(static_cast<uint8_t>(out[0]), 0xff);  // a JPEG
  EXPECT_EQ(CheckCompressedFormat("16UC1; compressedDepth png").code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(CheckCompressedFormat("theora").code(), StatusCode::kInvalidArgument);
  EXPECT_TRUE(CheckCompressedFormat("rgb8; jpeg compressed bgr8").ok());
  EXPECT_TRUE(CheckCompressedFormat("png").ok());
}

TEST(Recording, poses_interpolate_the_short_way_round) {
  Pose a{0, 0, 0, 3.0}, b{2, 4, 0, -3.0};  // 0.28 rad apart across pi
  auto p = InterpolatePose(0.5, 0, a, 1, b);
  ASSERT_TRUE(p.has_value());
  EXPECT_NEAR(p->x, 1, 1e-12);
  EXPECT_NEAR(p->y, 2, 1e-12);
  EXPECT_NEAR(std::fabs(p->yaw), 3.14159265, 1e-6);
  EXPECT_FALSE(InterpolatePose(1.5, 0, a, 1, b).has_value());
}

}  // namespace
}  // namespace revisit::recording
