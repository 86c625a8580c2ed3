add_library(revisit_proto frame.cc messages.cc address.cc requests.cc reply_json.cc)
add_library(revisit::proto ALIAS revisit_proto)
revisit_headers(revisit_proto proto)
target_include_directories(revisit_proto INTERFACE $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}/revisit>)
set_target_properties(revisit_proto PROPERTIES EXPORT_NAME proto)
# nlohmann is a dependency of the build tree only: the one proto header installed (replies.h, for
# the client's public header) is JSON-free.
target_link_libraries(revisit_proto PUBLIC $<BUILD_INTERFACE:nlohmann_json::nlohmann_json>)
