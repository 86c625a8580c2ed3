add_library(revisit_common sha256.cc image_files.cc csv.cc status.cc edit_distance.cc config_keys.cc)
add_library(revisit::common ALIAS revisit_common)
revisit_headers(revisit_common common)
target_link_libraries(revisit_common PRIVATE OpenSSL::Crypto CLI11::CLI11)  # CLI11: config_keys.cc (header only)
# The version header, generated from the project's VERSION (common/version.h.in).
configure_file(version.h.in ${PROJECT_BINARY_DIR}/generated/common/version.h @ONLY)
target_include_directories(revisit_common PUBLIC ${PROJECT_BINARY_DIR}/generated)
