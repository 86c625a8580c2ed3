// Robot recordings written by tests from synthetic images: ROS 1 bags with librosbag, ROS 2
// bags (sqlite3 storage, rosbag2's schema, CDR payloads from ros2_msgs/), videos with OpenCV.
// Needs revisit::ros1, revisit::ros2_msgs, SQLite and OpenCV's videoio linked.
#pragma once

#include <sqlite3.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <stdexcept>
#include <string>
#include <vector>

#include <fastcdr/Cdr.h>
#include <fastcdr/FastBuffer.h>
#include <geometry_msgs/PoseStamped.h>
#include <nav_msgs/Odometry.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>
#include <rosbag/bag.h>
#include <sensor_msgs/CompressedImage.h>
#include <sensor_msgs/Image.h>
#include <sensor_msgs/NavSatFix.h>

#include "nav_msgs/msg/Odometry.h"
#include "sensor_msgs/msg/CompressedImage.h"
#include "sensor_msgs/msg/Image.h"
#include "sensor_msgs/msg/NavSatFix.h"

namespace revisit::testing {

// One camera frame of a recording, and where the robot was (a pose and a fix each frame).
struct RecordedFrame {
  double stamp = 0;  // seconds
  cv::Mat image;     // BGR
  double x = 0, y = 0, yaw = 0;
  double lat = 0, lon = 0;
};

// How the camera topic carries its frames.
enum class Carriage { kJpeg, kRawBgr8, kRawRgb8 };

inline std::string EncodeJpeg(const cv::Mat& img) {
  std::vector<uchar> buf;
  cv::imencode(".jpg", img, buf, {cv::IMWRITE_JPEG_QUALITY, 90});
  return std::string(buf.begin(), buf.end());
}

// The robot's position at `t` along the frames' positions, piecewise linear (extended along the
// first and last segments): the pose and fix samples, half a frame off the frames, come from it.
inline RecordedFrame PositionAt(const std::vector<RecordedFrame>& frames, double t) {
  size_t i = 1;
  while (i + 1 < frames.size() && frames[i].stamp < t) ++i;
  const RecordedFrame& a = frames[i - 1];
  const RecordedFrame& b = frames[i];
  const double w = (t - a.stamp) / (b.stamp - a.stamp);
  RecordedFrame p;
  p.stamp = t;
  p.x = a.x + (b.x - a.x) * w;
  p.y = a.y + (b.y - a.y) * w;
  p.yaw = a.yaw + (b.yaw - a.yaw) * w;
  p.lat = a.lat + (b.lat - a.lat) * w;
  p.lon = a.lon + (b.lon - a.lon) * w;
  return p;
}

// The stamps of the pose and fix samples: half a frame before each frame, and after the last.
inline std::vector<double> SampleStamps(const std::vector<RecordedFrame>& frames) {
  std::vector<double> out;
  for (const auto& f : frames) out.push_back(f.stamp - 0.05);
  out.push_back(frames.back().stamp + 0.05);
  return out;
}

// Writes a ROS 1 bag: `topic` (CompressedImage or Image), /odom (nav_msgs/Odometry) and /fix
// (sensor_msgs/NavSatFix), both half a frame off the frames' stamps (SampleStamps), so that
// every frame's position is interpolated, and is the frame's own. Messages are recorded at their header stamp + 0.01 s.
inline void WriteRos1Bag(const std::string& path, const std::string& topic, const std::vector<RecordedFrame>& frames,
                         Carriage carriage) {
  rosbag::Bag bag;
  bag.open(path, rosbag::bagmode::Write);
  bag.setCompression(rosbag::compression::LZ4);
  for (size_t i = 0; i < frames.size(); ++i) {
    const RecordedFrame& f = frames[i];
    const ros::Time t(f.stamp);
    const ros::Time received(f.stamp + 0.01);
    if (carriage == Carriage::kJpeg) {
      sensor_msgs::CompressedImage m;
      m.header.stamp = t;
      m.header.frame_id = "camera";
      m.format = "bgr8; jpeg compressed bgr8";
      const std::string jpeg = EncodeJpeg(f.image);
      m.data.assign(jpeg.begin(), jpeg.end());
      bag.write(topic, received, m);
    } else {
      sensor_msgs::Image m;
      m.header.stamp = t;
      m.height = f.image.rows;
      m.width = f.image.cols;
      m.encoding = carriage == Carriage::kRawBgr8 ? "bgr8" : "rgb8";
      m.step = f.image.cols * 3;
      cv::Mat px;  // not a header on f.image: cvtColor would write into the caller's frame
      if (carriage == Carriage::kRawRgb8) cv::cvtColor(f.image, px, cv::COLOR_BGR2RGB);
      else px = f.image;
      m.data.assign(px.data, px.data + px.total() * 3);
      bag.write(topic, received, m);
    }
  }
  // Positions half a frame off the frames (two frames at least).
  for (double stamp : SampleStamps(frames)) {
    const RecordedFrame p = PositionAt(frames, stamp);
    nav_msgs::Odometry o;
    o.header.stamp = ros::Time(stamp);
    o.header.frame_id = "map";
    o.pose.pose.position.x = p.x;
    o.pose.pose.position.y = p.y;
    o.pose.pose.orientation.z = std::sin(p.yaw / 2);
    o.pose.pose.orientation.w = std::cos(p.yaw / 2);
    bag.write("/odom", ros::Time(stamp), o);
    sensor_msgs::NavSatFix fix;
    fix.header.stamp = ros::Time(stamp);
    fix.latitude = p.lat;
    fix.longitude = p.lon;
    fix.altitude = 100;
    bag.write("/fix", ros::Time(stamp), fix);
  }
  bag.close();
}

// A CDR payload (encapsulation header and message) of a ros2_msgs class.
template <typename M>
std::string ToCdr(const M& msg) {
  std::vector<char> mem(M::getCdrSerializedSize(msg) + 64);
  eprosima::fastcdr::FastBuffer buffer(mem.data(), mem.size());
  eprosima::fastcdr::Cdr cdr(buffer, eprosima::fastcdr::Cdr::DEFAULT_ENDIAN, eprosima::fastcdr::Cdr::DDS_CDR);
  cdr.serialize_encapsulation();
  msg.serialize(cdr);
  return std::string(mem.data(), cdr.getSerializedDataLength());
}

// A ROS 2 bag as `ros2 bag record` (sqlite3 storage) writes it: FOLDER/metadata.yaml and
// FOLDER/NAME_0.db3 with its topics and messages tables; the same topics as WriteRos1Bag
// (/odom, /fix), the image topic as CompressedImage (kJpeg) or Image.
inline void WriteRos2Bag(const std::string& folder, const std::string& topic, const std::vector<RecordedFrame>& frames,
                         Carriage carriage) {
  namespace fs = std::filesystem;
  fs::create_directories(folder);
  const std::string file = fs::path(folder).filename().string() + "_0.db3";
  sqlite3* db = nullptr;
  if (sqlite3_open((fs::path(folder) / file).c_str(), &db) != SQLITE_OK) throw std::runtime_error("sqlite open");
  auto exec = [&](const std::string& sql) {
    char* err = nullptr;
    if (sqlite3_exec(db, sql.c_str(), nullptr, nullptr, &err) != SQLITE_OK) {
      std::string e = err ? err : "?";
      sqlite3_free(err);
      throw std::runtime_error(e);
    }
  };
  exec("CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);"
       "INSERT INTO schema VALUES (3, 'humble');"
       "CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, serialization_format "
       "TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);"
       "CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL, data "
       "BLOB NOT NULL);"
       "CREATE INDEX timestamp_idx ON messages (timestamp ASC);");
  exec("INSERT INTO topics VALUES (1, '" + topic + "', '" +
       std::string(carriage == Carriage::kJpeg ? "sensor_msgs/msg/CompressedImage" : "sensor_msgs/msg/Image") +
       "', 'cdr', ''), (2, '/odom', 'nav_msgs/msg/Odometry', 'cdr', ''), (3, '/fix', 'sensor_msgs/msg/NavSatFix', "
       "'cdr', '');");
  sqlite3_stmt* insert = nullptr;
  sqlite3_prepare_v2(db, "INSERT INTO messages (topic_id, timestamp, data) VALUES (?, ?, ?)", -1, &insert, nullptr);
  auto put = [&](int topic_id, double stamp, const std::string& data) {
    sqlite3_reset(insert);
    sqlite3_bind_int(insert, 1, topic_id);
    sqlite3_bind_int64(insert, 2, static_cast<int64_t>(std::llround(stamp * 1e9)));
    sqlite3_bind_blob(insert, 3, data.data(), static_cast<int>(data.size()), SQLITE_TRANSIENT);
    if (sqlite3_step(insert) != SQLITE_DONE) throw std::runtime_error("sqlite insert");
  };
  auto stamp_of = [](double s) {
    builtin_interfaces::msg::Time t;
    t.sec(static_cast<int32_t>(std::floor(s)));
    t.nanosec(static_cast<uint32_t>(std::llround((s - std::floor(s)) * 1e9)));
    return t;
  };
  exec("BEGIN");
  for (const RecordedFrame& f : frames) {
    std_msgs::msg::Header h;
    h.stamp(stamp_of(f.stamp));
    h.frame_id("camera");
    if (carriage == Carriage::kJpeg) {
      sensor_msgs::msg::CompressedImage m;
      m.header(h);
      m.format("jpeg");
      const std::string jpeg = EncodeJpeg(f.image);
      m.data(std::vector<uint8_t>(jpeg.begin(), jpeg.end()));
      put(1, f.stamp + 0.01, ToCdr(m));
    } else {
      sensor_msgs::msg::Image m;
      m.header(h);
      m.height(f.image.rows);
      m.width(f.image.cols);
      m.encoding(carriage == Carriage::kRawBgr8 ? "bgr8" : "rgb8");
      m.step(f.image.cols * 3);
      cv::Mat px;  // not a header on f.image: cvtColor would write into the caller's frame
      if (carriage == Carriage::kRawRgb8) cv::cvtColor(f.image, px, cv::COLOR_BGR2RGB);
      else px = f.image;
      m.data(std::vector<uint8_t>(px.data, px.data + px.total() * 3));
      put(1, f.stamp + 0.01, ToCdr(m));
    }
  }
  for (double stamp : SampleStamps(frames)) {
    const RecordedFrame p = PositionAt(frames, stamp);
    nav_msgs::msg::Odometry o;
    std_msgs::msg::Header h;
    h.stamp(stamp_of(stamp));
    h.frame_id("map");
    o.header(h);
    o.pose().pose().position().x(p.x);
    o.pose().pose().position().y(p.y);
    o.pose().pose().orientation().z(std::sin(p.yaw / 2));
    o.pose().pose().orientation().w(std::cos(p.yaw / 2));
    put(2, stamp, ToCdr(o));
    sensor_msgs::msg::NavSatFix fix;
    fix.header(h);
    fix.latitude(p.lat);
    fix.longitude(p.lon);
    fix.altitude(100);
    put(3, stamp, ToCdr(fix));
  }
  exec("COMMIT");
  sqlite3_finalize(insert);
  sqlite3_close(db);
  std::ofstream(fs::path(folder) / "metadata.yaml")
      << "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: sqlite3\n  relative_file_paths:\n    - "
      << file << "\n  message_count: " << frames.size() * 3 + 2 << "\n";
}

// Writes the frames as a Motion-JPEG AVI (OpenCV writes it without FFmpeg) at `fps`.
inline void WriteVideo(const std::string& path, const std::vector<RecordedFrame>& frames, double fps) {
  cv::VideoWriter w(path, cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), fps, frames.at(0).image.size());
  if (!w.isOpened()) throw std::runtime_error("cannot write " + path);
  for (const auto& f : frames) w.write(f.image);
}

}  // namespace revisit::testing
