add_library(revisit_inference model_spec.cc describer.cc batch_pool.cc traversal.cc image_header.cc)
add_library(revisit::inference ALIAS revisit_inference)
target_include_directories(revisit_inference PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(revisit_inference PUBLIC ${OpenCV_LIBS} nlohmann_json::nlohmann_json Threads::Threads
                      PRIVATE revisit::common PkgConfig::JPEG PkgConfig::WEBP)
