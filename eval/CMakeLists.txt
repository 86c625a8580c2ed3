# The evaluator sits on inference (the same preprocessing and network code as the server) and
# on the client library (to score a running server end to end).
add_library(revisit_eval metrics.cc methods.cc report.cc setup.cc)
add_library(revisit::eval ALIAS revisit_eval)
revisit_headers(revisit_eval eval)
# index: MethodResult carries index/confidence.h's features.
target_link_libraries(revisit_eval PUBLIC revisit::inference revisit::dataset revisit::client revisit::index Eigen3::Eigen
                      fmt::fmt PRIVATE OpenSSL::Crypto)

add_executable(revisit-eval main.cc)
target_link_libraries(revisit-eval PRIVATE revisit::eval revisit::recording CLI11::CLI11 spdlog::spdlog)

add_executable(revisit-amos-split amos_split.cc)
target_link_libraries(revisit-amos-split PRIVATE revisit::common CLI11::CLI11 opencv_imgcodecs opencv_core)
