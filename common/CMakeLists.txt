add_library(revisit_common sha256.cc)
add_library(revisit::common ALIAS revisit_common)
target_include_directories(revisit_common PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(revisit_common PRIVATE OpenSSL::Crypto)
