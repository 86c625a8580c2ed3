#include "bridge/ros2_dds.h"

#include <cstdlib>
#include <stdexcept>

#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/rtps/transport/UDPv4TransportDescriptor.h>
#include <fastdds/rtps/transport/shared_mem/SharedMemTransportDescriptor.h>

namespace revisit::bridge {

namespace dds = eprosima::fastdds::dds;

std::string DdsTopicName(const std::string& ros_topic) {
  std::string name = ros_topic;
  if (!name.empty() && name[0] == '/') name.erase(0, 1);
  if (name.empty()) throw std::invalid_argument("empty topic name '" + ros_topic + "'");
  bool token_start = true;
  for (char c : name) {
    const bool letter = (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || c == '_';
    const bool digit = c >= '0' && c <= '9';
    if (c == '/') {
      if (token_start) throw std::invalid_argument("topic name '" + ros_topic + "' has an empty token ('//')");
      token_start = true;
      continue;
    }
    if (!letter && !digit)
      throw std::invalid_argument("topic name '" + ros_topic + "' holds '" + std::string(1, c) +
                                  "' (ROS 2 names take letters, digits, '_' and '/')");
    if (digit && token_start)
      throw std::invalid_argument("topic name '" + ros_topic + "' has a token starting with a digit");
    token_start = false;
  }
  if (token_start) throw std::invalid_argument("topic name '" + ros_topic + "' ends with '/'");
  return "rt/" + name;
}

dds::DataReaderQos SensorDataReaderQos() {
  dds::DataReaderQos q = dds::DATAREADER_QOS_DEFAULT;
  q.reliability().kind = dds::BEST_EFFORT_RELIABILITY_QOS;
  q.durability().kind = dds::VOLATILE_DURABILITY_QOS;
  q.history().kind = dds::KEEP_LAST_HISTORY_QOS;
  q.history().depth = 5;
  q.endpoint().history_memory_policy = eprosima::fastrtps::rtps::PREALLOCATED_WITH_REALLOC_MEMORY_MODE;
  return q;
}

dds::DataWriterQos AnswerWriterQos() {
  dds::DataWriterQos q = dds::DATAWRITER_QOS_DEFAULT;
  q.reliability().kind = dds::RELIABLE_RELIABILITY_QOS;
  q.durability().kind = dds::VOLATILE_DURABILITY_QOS;
  q.history().kind = dds::KEEP_LAST_HISTORY_QOS;
  q.history().depth = 10;
  q.endpoint().history_memory_policy = eprosima::fastrtps::rtps::PREALLOCATED_WITH_REALLOC_MEMORY_MODE;
  return q;
}

std::shared_ptr<dds::DomainParticipant> MakeParticipant(const ParticipantOptions& options) {
  dds::DomainParticipantFactory* factory = dds::DomainParticipantFactory::get_instance();
  // The factory's default: a Fast DDS XML profile (FASTRTPS_DEFAULT_PROFILES_FILE) applies, as to ROS 2 nodes.
  dds::DomainParticipantQos q = factory->get_default_participant_qos();
  q.name(options.name);
  if (options.localhost_only) {
    // rmw_fastrtps' ROS_LOCALHOST_ONLY: the builtin transports replaced by UDP on loopback and
    // shared memory.
    q.transport().use_builtin_transports = false;
    auto udp = std::make_shared<eprosima::fastdds::rtps::UDPv4TransportDescriptor>();
    udp->interfaceWhiteList.emplace_back("127.0.0.1");
    q.transport().user_transports.push_back(udp);
    q.transport().user_transports.push_back(std::make_shared<eprosima::fastdds::rtps::SharedMemTransportDescriptor>());
  }
  dds::DomainParticipant* p = factory->create_participant(options.domain, q);
  if (p == nullptr)
    throw std::runtime_error("Fast DDS could not make a participant on domain " + std::to_string(options.domain));
  return std::shared_ptr<dds::DomainParticipant>(p, [](dds::DomainParticipant* p) {
    p->delete_contained_entities();
    dds::DomainParticipantFactory::get_instance()->delete_participant(p);
  });
}

int DomainFromEnvironment() {
  const char* d = std::getenv("ROS_DOMAIN_ID");
  if (d == nullptr || *d == '\0') return 0;
  char* end = nullptr;
  const long v = std::strtol(d, &end, 10);
  if (*end != '\0' || v < 0 || v > 232) throw std::invalid_argument(std::string("ROS_DOMAIN_ID='") + d + "' is not 0..232");
  return int(v);
}

bool LocalhostOnlyFromEnvironment() {
  const char* l = std::getenv("ROS_LOCALHOST_ONLY");
  return l != nullptr && std::string(l) == "1";
}

}  // namespace revisit::bridge
