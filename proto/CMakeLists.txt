add_library(revisit_proto frame.cc messages.cc address.cc requests.cc)
add_library(revisit::proto ALIAS revisit_proto)
target_include_directories(revisit_proto PUBLIC $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}>
                                                $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}/revisit>)
set_target_properties(revisit_proto PROPERTIES EXPORT_NAME proto)
target_link_libraries(revisit_proto PUBLIC nlohmann_json::nlohmann_json)
