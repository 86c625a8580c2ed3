cmake_minimum_required(VERSION 3.18)
project(revisit VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

option(REVISIT_BUILD_TRAINER "Build revisit-train (needs LibTorch and ONNX)" ON)
option(REVISIT_BUILD_TESTS "Build the GoogleTest suites" ON)

find_package(Threads REQUIRED)
find_package(Boost 1.74 REQUIRED)
find_package(OpenSSL REQUIRED)
find_package(OpenCV 4 REQUIRED COMPONENTS core imgproc imgcodecs dnn videoio)
find_package(flann REQUIRED)
find_package(SQLite3 REQUIRED)
find_package(PostgreSQL REQUIRED)  # libpq: the shared storage backend (storage/postgres_database.h)
find_package(nlohmann_json 3 REQUIRED)
find_package(CLI11 REQUIRED)
find_package(spdlog REQUIRED)
find_package(fmt REQUIRED)
find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(tomlplusplus 3 REQUIRED)
# ROS data (recording/, revisit-ros2): Fast-CDR and Fast DDS, ROS 2's default DDS; librosbag for ROS 1
# bags (found in recording/CMakeLists.txt); yaml-cpp for a ROS 2 bag's metadata.yaml.
find_package(fastcdr REQUIRED)
find_package(fastrtps REQUIRED)
find_package(yaml-cpp REQUIRED)
find_package(PkgConfig REQUIRED)
pkg_check_modules(LZ4 REQUIRED IMPORTED_TARGET liblz4)
# Image headers read before decoding (inference/image_header.h).
pkg_check_modules(JPEG REQUIRED IMPORTED_TARGET libjpeg)
pkg_check_modules(WEBP REQUIRED IMPORTED_TARGET libwebp)
# The fast inference path (inference/xnn_network.h): XNNPACK with its thread pool, fed from
# the ONNX file through libonnx's protobuf classes. Without them the build keeps OpenCV dnn alone.
option(REVISIT_WITH_XNNPACK "Run ONNX models through XNNPACK where it supports them" ON)
find_package(ONNX QUIET)
find_package(Protobuf QUIET)
find_path(XNNPACK_INCLUDE_DIR xnnpack.h)
find_library(XNNPACK_LIBRARY XNNPACK)
find_library(PTHREADPOOL_LIBRARY pthreadpool)
if(REVISIT_WITH_XNNPACK AND ONNX_FOUND AND Protobuf_FOUND AND XNNPACK_INCLUDE_DIR AND XNNPACK_LIBRARY AND PTHREADPOOL_LIBRARY)
  set(REVISIT_HAVE_XNNPACK ON)
else()
  set(REVISIT_HAVE_XNNPACK OFF)
  if(REVISIT_WITH_XNNPACK)
    message(WARNING "XNNPACK, pthreadpool or ONNX not found (deploy/setup.sh installs them): inference runs on OpenCV dnn only")
  endif()
endif()

# Where the shipped model lives; compiled into revisitd as its default, resolved relative
# to the executable so that running from the repository root or the build tree both work.
set(REVISIT_SOURCE_DIR "${CMAKE_CURRENT_SOURCE_DIR}")

add_compile_options(-Wall -Wextra -Wno-unused-parameter)
include(GNUInstallDirs)
# revisit_headers(): a target includes only the headers of its own folder and of the libraries
# it links; no target has the repository root as an include directory.
include(cmake/RevisitHeaders.cmake)

# Module order follows the data flow: proto -> storage -> index -> inference -> server;
# client sits on proto only; the evaluator on inference and client. common (hashing) sits
# under index, inference and server; http (the --http monitoring endpoint) under server and
# bridge (revisit-ros2, a client of revisitd on Fast DDS).
add_subdirectory(common)
add_subdirectory(http)
add_subdirectory(proto)
add_subdirectory(storage)
add_subdirectory(index)
add_subdirectory(inference)
add_subdirectory(dataset)
add_subdirectory(ros2_msgs)
add_subdirectory(recording)
add_subdirectory(server)
add_subdirectory(client)
add_subdirectory(bridge)
add_subdirectory(eval)

if(REVISIT_BUILD_TRAINER)
  find_package(Torch QUIET)
  if(Torch_FOUND AND ONNX_FOUND)
    add_subdirectory(train)
  else()
    message(WARNING "LibTorch or ONNX not found: revisit-train is not built")
    set(REVISIT_BUILD_TRAINER OFF)
  endif()
endif()

# The test helpers (tests/*.h: synthetic images, temporary folders, in-process servers), header
# only; the tests, revisit-bench and fuzz/make_corpus use them. Each header's own needs (GTest,
# the server, the client, libpq) come from what the program using it links.
add_library(revisit_test_support INTERFACE)
add_library(revisit::test_support ALIAS revisit_test_support)
revisit_headers(revisit_test_support tests)

find_package(benchmark QUIET)
if(benchmark_FOUND)
  add_subdirectory(bench)
endif()

# `cmake --install build [--prefix P]`: the programs, the shipped model where revisitd looks
# for it (P/share/revisit/models), and the client library as a CMake package:
# find_package(Revisit) then link revisit::client (client/example shows it).
install(TARGETS revisitd revisit revisit-eval revisit-copy-db revisit-ros2 RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
if(REVISIT_BUILD_TRAINER)
  install(TARGETS revisit-train RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
endif()
install(FILES models/default.onnx models/default.json DESTINATION ${CMAKE_INSTALL_DATADIR}/revisit/models)
# The systemd service, its user, and the example configuration it reads (deploy/).
# The unit names installed paths, so it is written at install time (`--prefix` is known then),
# and so is the configuration's folder: GNUInstallDirs computes CMAKE_INSTALL_FULL_SYSCONFDIR
# from the prefix given at configure time, so its special cases are applied again here to the
# prefix of `cmake --install --prefix P`: /etc/revisit for / and /usr, /etc/opt/PKG for /opt/PKG
# (FHS), else P/etc/revisit (an absolute CMAKE_INSTALL_SYSCONFDIR is used as given).
# REVISIT_SYSTEMD_UNIT_DIR puts the unit elsewhere than P/lib/systemd/system, e.g.
# /etc/systemd/system for a prefix systemd does not search (docs/operations.md, "As a service").
set(REVISIT_SYSTEMD_UNIT_DIR "" CACHE PATH "folder for revisitd.service (empty: PREFIX/lib/systemd/system)")
install(CODE "
  set(REVISIT_BIN_DIR \"\${CMAKE_INSTALL_PREFIX}/${CMAKE_INSTALL_BINDIR}\")
  set(REVISIT_DOC_DIR \"\${CMAKE_INSTALL_PREFIX}/${CMAKE_INSTALL_DOCDIR}\")
  if(IS_ABSOLUTE \"${CMAKE_INSTALL_SYSCONFDIR}\")
    set(REVISIT_SYSCONF_DIR \"${CMAKE_INSTALL_SYSCONFDIR}\")
  elseif(\"\${CMAKE_INSTALL_PREFIX}\" MATCHES \"^/(usr/?)?$\")
    set(REVISIT_SYSCONF_DIR \"/${CMAKE_INSTALL_SYSCONFDIR}\")
  elseif(\"\${CMAKE_INSTALL_PREFIX}\" MATCHES \"^/opt/([^/]+)/?$\")
    set(REVISIT_CONFIG_DIR \"/${CMAKE_INSTALL_SYSCONFDIR}/opt/\${CMAKE_MATCH_1}\")  # already the package's own
  else()
    set(REVISIT_SYSCONF_DIR \"\${CMAKE_INSTALL_PREFIX}/${CMAKE_INSTALL_SYSCONFDIR}\")
  endif()
  if(NOT REVISIT_CONFIG_DIR)
    set(REVISIT_CONFIG_DIR \"\${REVISIT_SYSCONF_DIR}/revisit\")
  endif()
  set(REVISIT_UNIT_DIR \"${REVISIT_SYSTEMD_UNIT_DIR}\")
  if(NOT REVISIT_UNIT_DIR)
    set(REVISIT_UNIT_DIR \"\${CMAKE_INSTALL_PREFIX}/lib/systemd/system\")
  endif()
  configure_file(\"${PROJECT_SOURCE_DIR}/deploy/revisitd.service.in\"
                 \"\$ENV{DESTDIR}\${REVISIT_UNIT_DIR}/revisitd.service\" @ONLY)
  message(STATUS \"Installing: \$ENV{DESTDIR}\${REVISIT_UNIT_DIR}/revisitd.service\")
  file(INSTALL DESTINATION \"\${REVISIT_CONFIG_DIR}\" TYPE FILE RENAME revisitd.toml
       FILES \"${PROJECT_SOURCE_DIR}/deploy/revisitd.service.toml\")
")
install(FILES deploy/revisit.sysusers DESTINATION lib/sysusers.d RENAME revisit.conf)
install(FILES README.md DESTINATION ${CMAKE_INSTALL_DOCDIR})
install(TARGETS revisit_client revisit_proto EXPORT RevisitTargets ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR})
install(FILES client/revisit_client.h DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/revisit/client)
install(FILES proto/replies.h proto/filters.h DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/revisit/proto)
install(EXPORT RevisitTargets NAMESPACE revisit:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/Revisit)
include(CMakePackageConfigHelpers)
configure_package_config_file(deploy/RevisitConfig.cmake.in ${CMAKE_BINARY_DIR}/RevisitConfig.cmake
                              INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/Revisit)
write_basic_package_version_file(${CMAKE_BINARY_DIR}/RevisitConfigVersion.cmake COMPATIBILITY SameMajorVersion)
install(FILES ${CMAKE_BINARY_DIR}/RevisitConfig.cmake ${CMAKE_BINARY_DIR}/RevisitConfigVersion.cmake
        DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/Revisit)

if(REVISIT_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  add_subdirectory(tests)
endif()
