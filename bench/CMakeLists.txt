# Benchmarks are separate programs, never timed tests (they are built, not run, by ctest).
add_executable(revisit-bench throughput_bench.cc)
target_link_libraries(revisit-bench PRIVATE revisit::server revisit::client benchmark::benchmark)
# BM_PaperForward needs the trainer to write the paper's network; without it, it is left out.
if(REVISIT_BUILD_TRAINER)
  target_link_libraries(revisit-bench PRIVATE revisit::train)
  target_compile_definitions(revisit-bench PRIVATE REVISIT_BENCH_PAPER_NETWORK=1)
endif()
