// The recording kinds behind Recording::Open (recording.h), one file each. Internal.
#pragma once

#include <map>
#include <memory>
#include <string>
#include <vector>

#include "recording/recording.h"

namespace revisit::recording {

std::unique_ptr<Recording> MakeRos1Bag(const std::string& path);  // ros1_bag.cc (librosbag)
std::unique_ptr<Recording> MakeRos2Bag(const std::string& path);  // ros2_bag.cc (SQLite, Fast-CDR)
std::unique_ptr<Recording> MakeVideo(const std::string& path);    // video.cc (OpenCV videoio)

// OK when the bag at `path` has topic `name` of one of the `want` types (`types`: topic -> type);
// kNotFound naming the topics there are, or kInvalidArgument naming its type (`what`: "image").
Status CheckTopic(const std::string& path, const std::map<std::string, std::string>& types, const std::string& name,
                  const std::vector<std::string>& want, const char* what);

// What to do with a ROS 2 bag in MCAP storage, which is not read here.
std::string McapAdvice(const std::string& path);

// Limit on one message's bytes (an image, raw or encoded): larger ones are a problem, not read.
inline constexpr size_t kMaxMessageBytes = 256u << 20;

// The yaw (radians, about z) of a unit quaternion.
double YawOf(double x, double y, double z, double w);

// ROS 2's topic-type names for the messages read.
inline constexpr const char* kRos2CompressedImage = "sensor_msgs/msg/CompressedImage";
inline constexpr const char* kRos2Image = "sensor_msgs/msg/Image";
inline constexpr const char* kRos2Odometry = "nav_msgs/msg/Odometry";
inline constexpr const char* kRos2PoseStamped = "geometry_msgs/msg/PoseStamped";
inline constexpr const char* kRos2NavSatFix = "sensor_msgs/msg/NavSatFix";

}  // namespace revisit::recording
