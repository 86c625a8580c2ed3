# Benchmarks are separate programs, never timed tests (they are built, not run, by ctest).
add_executable(revisit-bench throughput_bench.cc)
target_link_libraries(revisit-bench PRIVATE revisit::server revisit::client revisit::test_support benchmark::benchmark)
revisit_headers(revisit-bench bench)  # bench/route_descriptors.h
# BM_PaperForward needs the trainer to write the paper's network; without it, it is left out.
if(REVISIT_BUILD_TRAINER)
  target_link_libraries(revisit-bench PRIVATE revisit::train)
  target_compile_definitions(revisit-bench PRIVATE REVISIT_BENCH_PAPER_NETWORK=1)
endif()

# revisit-load: many robots at once against a running server (not a benchmark of this build's
# internals; it needs only the client library).
add_executable(revisit-load load.cc)
target_link_libraries(revisit-load PRIVATE revisit::client CLI11::CLI11)

# revisit-index-bench: one map's index at a million places (search, recall, save/load, start-up).
add_executable(revisit-index-bench index_scale.cc)
target_link_libraries(revisit-index-bench PRIVATE revisit::server CLI11::CLI11 fmt::fmt)
revisit_headers(revisit-index-bench bench)  # bench/route_descriptors.h

# revisit-replica-bench: two replicas on one PostgreSQL database (propagation delay, queries/s
# and uploads/s through one and two replicas, side by side).
add_executable(revisit-replica-bench replica_bench.cc)
target_link_libraries(revisit-replica-bench PRIVATE revisit::server revisit::client CLI11::CLI11 ${OpenCV_LIBS})
target_compile_options(revisit-replica-bench PRIVATE -Wno-missing-field-initializers)  # QueryOptions{k}

# revisit-shortlist-bench: real queries against a map padded with distractors (issue 28): is the
# true place in the 128-d shortlist? Reads image folders at run time only.
add_executable(revisit-shortlist-bench shortlist_bench.cc)
target_link_libraries(revisit-shortlist-bench PRIVATE revisit::server CLI11::CLI11 fmt::fmt)
