add_library(revisit_server errors.cc map.cc map_query.cc map_redescribe.cc map_registry.cc request_handler.cc request_metrics.cc connection.cc server.cc auth.cc)
add_library(revisit::server ALIAS revisit_server)
revisit_headers(revisit_server server)
target_link_libraries(revisit_server PUBLIC revisit::proto revisit::storage revisit::index revisit::inference revisit::common revisit::http
                      Boost::boost OpenSSL::SSL OpenSSL::Crypto spdlog::spdlog Threads::Threads
                      PRIVATE tomlplusplus::tomlplusplus)

add_executable(revisitd main.cc)
target_link_libraries(revisitd PRIVATE revisit::server CLI11::CLI11)
