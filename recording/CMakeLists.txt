# Robot recordings (ROS 1 and ROS 2 bags, videos) read as traversals; raw camera pixels encoded.
# ROS 1: librosbag's storage library (rosbag_storage) and roscpp's serialisation, with the
# sensor_msgs / nav_msgs / geometry_msgs headers (Debian's ROS 1 packages ship no CMake targets
# that work outside catkin, so the libraries are found one by one). ROS 2: SQLite, Fast-CDR and
# ros2_msgs/'s generated classes; yaml-cpp reads a bag folder's metadata.yaml.
set(ros1_libraries rosbag_storage roslz4 rostime cpp_common roscpp_serialization console_bridge boost_filesystem)
set(ros1_paths)
foreach(lib IN LISTS ros1_libraries)
  find_library(REVISIT_ROS1_${lib} ${lib} REQUIRED)
  list(APPEND ros1_paths ${REVISIT_ROS1_${lib}})
endforeach()
find_path(REVISIT_PLUGINLIB_INCLUDE pluginlib/class_loader.hpp PATH_SUFFIXES pluginlib REQUIRED)
find_path(REVISIT_CLASS_LOADER_INCLUDE class_loader/class_loader.hpp PATH_SUFFIXES class_loader REQUIRED)
find_path(REVISIT_RCUTILS_INCLUDE rcutils/types.h PATH_SUFFIXES rcutils REQUIRED)
find_path(REVISIT_RCPPUTILS_INCLUDE rcpputils/filesystem_helper.hpp PATH_SUFFIXES rcpputils REQUIRED)
find_path(REVISIT_AMENT_INDEX_INCLUDE ament_index_cpp/get_package_prefix.hpp PATH_SUFFIXES ament_index_cpp REQUIRED)
# ROS 1 bag reading and writing as one target: this library, and the tests that write bags.
add_library(revisit_ros1 INTERFACE)
add_library(revisit::ros1 ALIAS revisit_ros1)
target_include_directories(revisit_ros1 SYSTEM INTERFACE ${REVISIT_PLUGINLIB_INCLUDE} ${REVISIT_CLASS_LOADER_INCLUDE}
                                                         ${REVISIT_RCUTILS_INCLUDE} ${REVISIT_RCPPUTILS_INCLUDE}
                                                         ${REVISIT_AMENT_INDEX_INCLUDE})
target_link_libraries(revisit_ros1 INTERFACE ${ros1_paths})

add_library(revisit_recording recording.cc ros1_bag.cc ros2_bag.cc video.cc raw_image.cc export.cc)
add_library(revisit::recording ALIAS revisit_recording)
revisit_headers(revisit_recording recording INTERNAL backends.h)
target_link_libraries(revisit_recording PUBLIC revisit::common
                      PRIVATE revisit::ros2_msgs revisit::ros1 SQLite::SQLite3 yaml-cpp
                              opencv_core opencv_imgproc opencv_imgcodecs opencv_videoio)
