// How revisit-ros2 meets ROS 2 on DDS: topic names, QoS profiles and participants as ROS 2's
// default middleware (rmw_fastrtps) makes them, so that a ROS 2 node and the bridge match.
//   - A ROS 2 topic "/camera/image_raw" is the DDS topic "rt/camera/image_raw" (ROS 2's "rt"
//     prefix for topics); its type "sensor_msgs/msg/Image" is the DDS type
//     "sensor_msgs::msg::dds_::Image_" (ros2_msgs/, generated with fastddsgen -typeros2).
//   - Camera frames are read with rmw_qos_profile_sensor_data (BEST_EFFORT, VOLATILE,
//     KEEP_LAST 5), which matches both reliable and best-effort publishers.
//   - Answers are written with rmw_qos_profile_default (RELIABLE, VOLATILE, KEEP_LAST 10), what
//     `ros2 topic echo` and a default rclcpp subscription ask for.
#pragma once

#include <memory>
#include <string>

#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/publisher/qos/DataWriterQos.hpp>
#include <fastdds/dds/subscriber/qos/DataReaderQos.hpp>

namespace revisit::bridge {

// "/camera/image_raw" (or "camera/image_raw": the bridge has no namespace) -> "rt/camera/image_raw".
// Throws std::invalid_argument for a name ROS 2 would refuse: empty, characters other than
// letters, digits, '_' and '/', an empty token ("//", a trailing '/'), a token starting with a digit.
std::string DdsTopicName(const std::string& ros_topic);

// The camera's QoS (rmw_qos_profile_sensor_data) and the answers' (rmw_qos_profile_default).
// Both let samples grow past what fastddsgen's types preallocate (PREALLOCATED_WITH_REALLOC;
// see LargeSampleType in ros2_bridge.cc's types).
eprosima::fastdds::dds::DataReaderQos SensorDataReaderQos();
eprosima::fastdds::dds::DataWriterQos AnswerWriterQos();

struct ParticipantOptions {
  int domain = 0;               // ROS_DOMAIN_ID: 0..232 with DDS's default port mapping
  bool localhost_only = false;  // ROS_LOCALHOST_ONLY=1: UDP on 127.0.0.1 and shared memory only
  std::string name = "revisit-ros2";
};

// A participant on `options.domain`, as rmw_fastrtps makes one (for localhost_only: the same
// transports). Throws std::runtime_error when Fast DDS refuses. Deleted with its entities.
std::shared_ptr<eprosima::fastdds::dds::DomainParticipant> MakeParticipant(const ParticipantOptions& options);

// The ROS 2 domain id and localhost-only setting of the environment (ROS_DOMAIN_ID, default 0;
// ROS_LOCALHOST_ONLY=1), as a ROS 2 node reads them.
int DomainFromEnvironment();
bool LocalhostOnlyFromEnvironment();

}  // namespace revisit::bridge
