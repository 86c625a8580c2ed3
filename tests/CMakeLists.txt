include(GoogleTest)

# One test binary per library, as STYLE.md asks.
add_executable(common_test common_test.cc)
target_link_libraries(common_test PRIVATE revisit::common revisit::test_support GTest::gtest_main)
gtest_discover_tests(common_test)

add_executable(proto_test proto_test.cc)
target_link_libraries(proto_test PRIVATE revisit::proto GTest::gtest_main)
gtest_discover_tests(proto_test)

add_executable(storage_test storage_test.cc)
target_link_libraries(storage_test PRIVATE revisit::storage revisit::test_support GTest::gtest_main)
gtest_discover_tests(storage_test)

# The storage interface on SQLite and on PostgreSQL (REVISIT_TEST_POSTGRES, tests/pg_test_util.h).
add_executable(storage_backends_test storage_backends_test.cc)
target_link_libraries(storage_backends_test PRIVATE revisit::storage revisit::test_support PostgreSQL::PostgreSQL GTest::gtest_main)
gtest_discover_tests(storage_backends_test PROPERTIES TIMEOUT 120)

# The bounded image decoder: hostile images made in the test (zlib writes PNG chunks).
# libpng writes interlaced PNGs (OpenCV writes none).
find_package(ZLIB REQUIRED)
find_package(PNG REQUIRED)
add_executable(image_decoder_test image_decoder_test.cc)
target_link_libraries(image_decoder_test PRIVATE revisit::inference revisit::test_support ZLIB::ZLIB PNG::PNG GTest::gtest_main)
gtest_discover_tests(image_decoder_test)

add_executable(index_test index_test.cc rerank_projection_test.cc)
target_link_libraries(index_test PRIVATE revisit::index GTest::gtest_main)
gtest_discover_tests(index_test)

# RequestHandler and MapRegistry without sockets (frames in, frames out; the registry alone).
add_executable(request_handler_test request_handler_test.cc)
target_link_libraries(request_handler_test PRIVATE revisit::server revisit::test_support GTest::gtest_main)
target_compile_definitions(request_handler_test PRIVATE REVISIT_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
gtest_discover_tests(request_handler_test WORKING_DIRECTORY ${PROJECT_SOURCE_DIR} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)

add_executable(server_test server_test.cc)
target_link_libraries(server_test PRIVATE revisit::server revisit::client revisit::test_support GTest::gtest_main)
revisit_headers(server_test client)  # client/raw_call.h (internal): requests the typed calls never send
target_compile_definitions(server_test PRIVATE REVISIT_SOURCE_DIR="${PROJECT_SOURCE_DIR}" REVISIT_CLI="$<TARGET_FILE:revisit>")
add_dependencies(server_test revisit)
# The tests brace-initialise option structs with their leading fields only.
target_compile_options(server_test PRIVATE -Wno-missing-field-initializers)
gtest_discover_tests(server_test WORKING_DIRECTORY ${PROJECT_SOURCE_DIR} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)

# Client failover between replicas: real servers in-process, stopped mid-run.
add_executable(failover_test failover_test.cc)
target_link_libraries(failover_test PRIVATE revisit::server revisit::client revisit::test_support GTest::gtest_main)
target_compile_definitions(failover_test PRIVATE REVISIT_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
gtest_discover_tests(failover_test WORKING_DIRECTORY ${PROJECT_SOURCE_DIR} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)

# The client library against a hostile stand-in server on loopback (deadlines, reply limits,
# malformed replies), and the CLI's --timeout.
add_executable(client_test client_test.cc)
target_link_libraries(client_test PRIVATE revisit::client revisit::proto Threads::Threads GTest::gtest_main)
target_compile_definitions(client_test PRIVATE REVISIT_CLI="$<TARGET_FILE:revisit>")
add_dependencies(client_test revisit)
gtest_discover_tests(client_test PROPERTIES TIMEOUT 120)

# Replicas on one PostgreSQL database (REVISIT_TEST_POSTGRES): real servers in-process.
add_executable(replica_test replica_test.cc)
target_link_libraries(replica_test PRIVATE revisit::server revisit::client revisit::test_support PostgreSQL::PostgreSQL GTest::gtest_main)
target_compile_definitions(replica_test PRIVATE REVISIT_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
                                               REVISIT_COPY_DB="$<TARGET_FILE:revisit-copy-db>")
add_dependencies(replica_test revisit-copy-db)
target_compile_options(replica_test PRIVATE -Wno-missing-field-initializers)  # QueryOptions{k}
gtest_discover_tests(replica_test WORKING_DIRECTORY ${PROJECT_SOURCE_DIR} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)

add_executable(hardening_test hardening_test.cc)
target_link_libraries(hardening_test PRIVATE revisit::server revisit::client revisit::test_support GTest::gtest_main)
revisit_headers(hardening_test client)  # client/raw_call.h (internal): requests the typed calls never send
target_compile_definitions(hardening_test PRIVATE REVISIT_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
target_compile_options(hardening_test PRIVATE -Wno-missing-field-initializers)
gtest_discover_tests(hardening_test WORKING_DIRECTORY ${PROJECT_SOURCE_DIR} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)

if(REVISIT_BUILD_TRAINER)
  add_executable(train_test train_test.cc)
  target_link_libraries(train_test PRIVATE revisit::train revisit::test_support GTest::gtest_main)
  gtest_discover_tests(train_test WORKING_DIRECTORY ${PROJECT_SOURCE_DIR} DISCOVERY_TIMEOUT 60)
  # revisit-train's defaults are the shipped model's; --out never overwrites without --force.
  add_test(NAME TrainCli.defaults_are_the_shipped_models_and_out_is_never_overwritten
           COMMAND ${PROJECT_SOURCE_DIR}/tests/train_cli_test.sh $<TARGET_FILE:revisit-train> ${PROJECT_SOURCE_DIR})
endif()

add_executable(eval_test eval_test.cc)
# EvalBags runs the revisit-eval executable on bags the test writes (tests/recordings.h).
target_link_libraries(eval_test PRIVATE revisit::eval revisit::server revisit::client revisit::test_support revisit::ros1
                                        revisit::ros2_msgs SQLite::SQLite3 opencv_videoio GTest::gtest_main)
target_compile_definitions(eval_test PRIVATE REVISIT_SOURCE_DIR="${PROJECT_SOURCE_DIR}" REVISIT_EVAL="$<TARGET_FILE:revisit-eval>")
add_dependencies(eval_test revisit-eval)
gtest_discover_tests(eval_test WORKING_DIRECTORY ${PROJECT_SOURCE_DIR} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)

# eval/fit_confidence.py (the confidence model's offline fitter) on synthetic samples; Python 3's
# standard library only.
find_package(Python3 COMPONENTS Interpreter)
if(Python3_Interpreter_FOUND)
  add_test(NAME fit_confidence COMMAND ${Python3_EXECUTABLE} ${PROJECT_SOURCE_DIR}/tests/test_fit_confidence.py)
  set_tests_properties(fit_confidence PROPERTIES TIMEOUT 120)
endif()

# Quality gate: the shipped model on held-out development pairings of ../shared/datasets;
# skipped (exit 77) where the datasets are absent. Minimums live in eval/quality/*.json.
add_test(NAME eval_quality_gate
         COMMAND ${PROJECT_SOURCE_DIR}/eval/quality_check.sh $<TARGET_FILE:revisit-eval> ${CMAKE_BINARY_DIR}/quality)
set_tests_properties(eval_quality_gate PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 600)

# kill -9 during pipelined uploads, then restart: nothing acknowledged is lost, the file passes
# PRAGMA integrity_check, the index agrees with the database (tests/crash_test.cc). ctest runs 4
# trials; `build/tests/revisit-crash-test build/server/revisitd models/default.onnx 20` runs more.
add_executable(revisit-crash-test crash_test.cc)
target_link_libraries(revisit-crash-test PRIVATE revisit::client revisit::test_support SQLite::SQLite3 ${OpenCV_LIBS})
add_test(NAME crash_kill9_during_uploads
         COMMAND revisit-crash-test $<TARGET_FILE:revisitd> ${PROJECT_SOURCE_DIR}/models/default.onnx 4)
set_tests_properties(crash_kill9_during_uploads PROPERTIES TIMEOUT 300)

# revisitd refuses unknown config keys (naming the nearest option) and starts on deploy/revisitd.toml.
add_test(NAME revisitd_config_unknown_keys
         COMMAND ${PROJECT_SOURCE_DIR}/tests/revisitd_config_test.sh $<TARGET_FILE:revisitd>
                 ${PROJECT_SOURCE_DIR}/models/default.onnx)
set_tests_properties(revisitd_config_unknown_keys PROPERTIES TIMEOUT 120)

# The Python client (client/python), installed with pip into the build tree and tested with
# pytest against the real revisitd; skipped (77) without python3-pytest/pip/wheel.
add_test(NAME python_client COMMAND ${PROJECT_SOURCE_DIR}/client/python/run_tests.sh ${CMAKE_BINARY_DIR})
set_tests_properties(python_client PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 300)
# The README's venv recipe for the Python client, run as written, offline (client/python/recipe_test.sh).
add_test(NAME python_client_readme_recipe COMMAND ${PROJECT_SOURCE_DIR}/client/python/recipe_test.sh)
set_tests_properties(python_client_readme_recipe PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 300)

# A short libFuzzer run (ASan + UBSan) over the frame decoder, header parsing and image headers;
# skipped (77) without clang. fuzz/run.sh SECONDS runs it for longer.
add_test(NAME fuzz_requests_smoke COMMAND ${PROJECT_SOURCE_DIR}/fuzz/run.sh 15 ${CMAKE_BINARY_DIR}/fuzz)
set_tests_properties(fuzz_requests_smoke PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 300)

# The install tree and the client library's CMake package, used from outside the source tree.
add_test(NAME install_and_link_client COMMAND ${PROJECT_SOURCE_DIR}/tests/install_test.sh ${CMAKE_BINARY_DIR})
set_tests_properties(install_and_link_client PROPERTIES TIMEOUT 300)

# The XNNPACK engine against OpenCV dnn (needs the fast path, and libonnx to write test graphs).
if(REVISIT_HAVE_XNNPACK)
  add_executable(inference_test inference_test.cc)
  target_link_libraries(inference_test PRIVATE revisit::inference revisit::test_support onnx_proto ${Protobuf_LIBRARIES} GTest::gtest_main)
  target_compile_definitions(inference_test PRIVATE ONNX_NAMESPACE=onnx ONNX_ML=1)
  gtest_discover_tests(inference_test WORKING_DIRECTORY ${PROJECT_SOURCE_DIR} DISCOVERY_TIMEOUT 60)
endif()

# The same with revisitd on PostgreSQL: a replica killed mid-upload loses no acknowledged place.
# deploy/pg-test-db.sh makes a database of its own on the test cluster and drops it afterwards.
add_test(NAME crash_kill9_during_uploads_postgresql
         COMMAND ${PROJECT_SOURCE_DIR}/deploy/pg-test-db.sh REVISIT_CRASH_POSTGRES --
                 $<TARGET_FILE:revisit-crash-test> $<TARGET_FILE:revisitd> ${PROJECT_SOURCE_DIR}/models/default.onnx 3)
set_tests_properties(crash_kill9_during_uploads_postgresql PROPERTIES TIMEOUT 300 SKIP_RETURN_CODE 77)

# The revisit CLI run as a user runs it (the binary, through a shell) against a real revisitd
# in-process: refusals before sending, typos, tokens, metadata, exit statuses.
add_executable(cli_test cli_test.cc)
# Bags and videos for `upload --bag/--video` are written by the test (tests/recordings.h).
target_link_libraries(cli_test PRIVATE revisit::server revisit::client revisit::test_support revisit::ros1 revisit::ros2_msgs
                               SQLite::SQLite3 opencv_videoio GTest::gtest_main)
target_compile_definitions(cli_test PRIVATE REVISIT_SOURCE_DIR="${PROJECT_SOURCE_DIR}" REVISIT_CLI="$<TARGET_FILE:revisit>")
add_dependencies(cli_test revisit)
target_compile_options(cli_test PRIVATE -Wno-missing-field-initializers)
gtest_discover_tests(cli_test WORKING_DIRECTORY ${PROJECT_SOURCE_DIR} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)

# A dropped Status is a compile error where warnings are errors (common/status.h: [[nodiscard]]):
# the compiler must refuse tests/status_nodiscard_check.cc, naming the ignored return value.
add_test(NAME status_is_nodiscard
         COMMAND ${CMAKE_CXX_COMPILER} -std=c++17 -fsyntax-only -Werror=unused-result
                 -I${PROJECT_BINARY_DIR}/include/common/all ${PROJECT_SOURCE_DIR}/tests/status_nodiscard_check.cc)
set_tests_properties(status_is_nodiscard PROPERTIES PASS_REGULAR_EXPRESSION "ignoring return(ed)? value")

# Bags and videos written by the test (librosbag, SQLite + Fast-CDR, OpenCV) and read back.
add_executable(recording_test recording_test.cc)
target_link_libraries(recording_test PRIVATE revisit::recording revisit::ros1 revisit::ros2_msgs revisit::test_support
                                             SQLite::SQLite3 opencv_imgcodecs opencv_imgproc opencv_videoio GTest::gtest_main)
gtest_discover_tests(recording_test)

# revisit-ros2 on a DDS domain of the test's own (from its pid): a Fast DDS camera in the test
# publishes real-sized frames, the bridge (the executable, and the library in-process) answers
# against a real revisitd in-process; the ROS 2 type names, QoS and CDR layout.
add_executable(ros2_bridge_test ros2_bridge_test.cc)
target_link_libraries(ros2_bridge_test PRIVATE revisit::bridge revisit::ros2_types revisit::server revisit::client
                      revisit::test_support ${OpenCV_LIBS} GTest::gtest_main)
target_compile_definitions(ros2_bridge_test PRIVATE REVISIT_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
                                                    REVISIT_ROS2="$<TARGET_FILE:revisit-ros2>")
add_dependencies(ros2_bridge_test revisit-ros2)
target_compile_options(ros2_bridge_test PRIVATE -Wno-missing-field-initializers)
gtest_discover_tests(ros2_bridge_test WORKING_DIRECTORY ${PROJECT_SOURCE_DIR} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)

add_executable(reply_json_test reply_json_test.cc)
target_link_libraries(reply_json_test PRIVATE revisit::proto GTest::gtest_main)
target_compile_definitions(reply_json_test PRIVATE REVISIT_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
gtest_discover_tests(reply_json_test)
