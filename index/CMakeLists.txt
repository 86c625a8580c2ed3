add_library(revisit_index place_index.cc rerank.cc rerank_projection.cc second_stage.cc second_stage_table.cc sequence.cc confidence.cc)
add_library(revisit::index ALIAS revisit_index)
revisit_headers(revisit_index index)
# FLANN's headers use lz4 but its CMake target does not carry it.
target_link_libraries(revisit_index PUBLIC revisit::common flann::flann_cpp PkgConfig::LZ4 PRIVATE Eigen3::Eigen)
