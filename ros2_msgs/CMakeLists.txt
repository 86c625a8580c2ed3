# ROS 2 message types as C++ classes with CDR (de)serialisation, generated at build time by
# fastddsgen from the IDL files in idl/ (each a transcription of the ROS 2 interface of the same
# name). -typeros2 gives the types ROS 2's DDS names ("sensor_msgs::msg::dds_::CompressedImage_"),
# so that a ROS 2 node and revisit-ros2 see one topic type.
#   revisit::ros2_msgs   the classes and their Fast-CDR code: the ROS 2 bag reader (recording/)
#   revisit::ros2_types  their Fast DDS TopicDataTypes too: revisit-ros2 and its tests
# The generated headers are included as ROS 2 code includes them: "sensor_msgs/msg/Image.h".
find_program(FASTDDSGEN fastddsgen REQUIRED)
set(idl_dir "${CMAKE_CURRENT_SOURCE_DIR}/idl")
set(gen_dir "${PROJECT_BINARY_DIR}/generated/ros2_msgs")
set(messages
  builtin_interfaces/msg/Time
  std_msgs/msg/Header std_msgs/msg/String
  geometry_msgs/msg/Point geometry_msgs/msg/Vector3 geometry_msgs/msg/Quaternion geometry_msgs/msg/Pose
  geometry_msgs/msg/PoseStamped geometry_msgs/msg/PoseWithCovariance geometry_msgs/msg/Twist
  geometry_msgs/msg/TwistWithCovariance
  nav_msgs/msg/Odometry
  sensor_msgs/msg/CompressedImage sensor_msgs/msg/Image sensor_msgs/msg/NavSatStatus sensor_msgs/msg/NavSatFix)
file(GLOB_RECURSE all_idl CONFIGURE_DEPENDS "${idl_dir}/*.idl")
set(type_sources)
set(pubsub_sources)
foreach(message IN LISTS messages)
  get_filename_component(package_dir "${message}" DIRECTORY)
  get_filename_component(name "${message}" NAME)
  set(out "${gen_dir}/${package_dir}")
  add_custom_command(
    OUTPUT "${out}/${name}.h" "${out}/${name}.cxx" "${out}/${name}PubSubTypes.h" "${out}/${name}PubSubTypes.cxx"
    COMMAND ${CMAKE_COMMAND} -E make_directory "${out}"
    COMMAND ${FASTDDSGEN} -typeros2 -cs -replace -I "${idl_dir}" -d "${out}" "${idl_dir}/${message}.idl" > /dev/null
    DEPENDS ${all_idl}
    COMMENT "fastddsgen ${message}.idl")
  list(APPEND type_sources "${out}/${name}.cxx")
  list(APPEND pubsub_sources "${out}/${name}PubSubTypes.cxx")
endforeach()

add_library(revisit_ros2_msgs ${type_sources})
add_library(revisit::ros2_msgs ALIAS revisit_ros2_msgs)
target_include_directories(revisit_ros2_msgs SYSTEM PUBLIC "${gen_dir}")
target_compile_options(revisit_ros2_msgs PRIVATE -w)  # generated code
target_link_libraries(revisit_ros2_msgs PUBLIC fastcdr)

add_library(revisit_ros2_types ${pubsub_sources})
add_library(revisit::ros2_types ALIAS revisit_ros2_types)
target_compile_options(revisit_ros2_types PRIVATE -w)
target_link_libraries(revisit_ros2_types PUBLIC revisit::ros2_msgs fastrtps)
