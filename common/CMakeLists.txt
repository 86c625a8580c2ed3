add_library(revisit_common sha256.cc image_files.cc csv.cc status.cc edit_distance.cc)
add_library(revisit::common ALIAS revisit_common)
revisit_headers(revisit_common common)
target_link_libraries(revisit_common PRIVATE OpenSSL::Crypto)
# The version header, generated from the project's VERSION (common/version.h.in).
configure_file(version.h.in ${PROJECT_BINARY_DIR}/generated/common/version.h @ONLY)
target_include_directories(revisit_common PUBLIC ${PROJECT_BINARY_DIR}/generated)
