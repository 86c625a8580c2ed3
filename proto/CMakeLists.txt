add_library(revisit_proto frame.cc messages.cc)
add_library(revisit::proto ALIAS revisit_proto)
target_include_directories(revisit_proto PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(revisit_proto PUBLIC nlohmann_json::nlohmann_json)
