# The client library: small public header (revisit_client.h), links only proto, Boost and OpenSSL (TLS).
add_library(revisit_client connection.cc pipeline.cc replies.cc calls.cc addresses.cc)
add_library(revisit::client ALIAS revisit_client)
# raw_call.h (any request, as given), replies.h (reading replies) and client_impl.h (the
# connection) are for the client's own use; tests that need them say so. nlohmann is private: the
# public header is JSON-free (proto/replies.h types the replies).
revisit_headers(revisit_client client INTERNAL raw_call.h replies.h client_impl.h)
target_include_directories(revisit_client INTERFACE $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}/revisit>)
set_target_properties(revisit_client PROPERTIES EXPORT_NAME client)
target_link_libraries(revisit_client PUBLIC revisit::proto PRIVATE Boost::boost OpenSSL::SSL OpenSSL::Crypto Threads::Threads)

add_executable(revisit cli/main.cc cli/cli.cc cli/map_commands.cc cli/place_commands.cc cli/query_commands.cc
                       cli/admin_commands.cc)
target_link_libraries(revisit PRIVATE revisit::client revisit::proto revisit::common revisit::recording CLI11::CLI11 OpenSSL::Crypto)
revisit_headers(revisit client)  # its own client/cli/cli.h
