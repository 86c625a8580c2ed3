# revisit-ros2: a ROS 2 camera topic streamed into revisitd's sequence queries over Fast DDS (no
# ROS 2 installation needed), the answers published back on a topic. A client of revisitd: it
# links the client library, never the server.
add_library(revisit_bridge ros2_bridge.cc ros2_dds.cc answer_json.cc)
add_library(revisit::bridge ALIAS revisit_bridge)
revisit_headers(revisit_bridge bridge)
target_link_libraries(revisit_bridge PUBLIC revisit::client revisit::http fastrtps nlohmann_json::nlohmann_json
                      PRIVATE revisit::ros2_types revisit::recording revisit::common spdlog::spdlog Threads::Threads)

add_executable(revisit-ros2 main.cc)
target_link_libraries(revisit-ros2 PRIVATE revisit::bridge revisit::client revisit::proto revisit::recording revisit::common
                                           CLI11::CLI11 spdlog::spdlog Boost::boost)
