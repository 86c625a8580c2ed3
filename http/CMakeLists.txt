# Monitoring over HTTP for the programs (revisitd, revisit-ros2): the --http endpoint (Boost.Beast)
# and the Prometheus text it serves.
add_library(revisit_http http_endpoint.cc prometheus_text.cc)
add_library(revisit::http ALIAS revisit_http)
revisit_headers(revisit_http http)
target_link_libraries(revisit_http PUBLIC Boost::boost Threads::Threads PRIVATE spdlog::spdlog fmt::fmt)
