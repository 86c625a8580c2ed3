# Benchmarks are separate programs, never timed tests (they are built, not run, by ctest).
add_executable(revisit-bench throughput_bench.cc)
target_link_libraries(revisit-bench PRIVATE revisit::server revisit::client revisit::train benchmark::benchmark)
