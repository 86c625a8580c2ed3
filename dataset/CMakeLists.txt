# Traversals on disk (image folders and their positions CSVs), for the trainer and the evaluator.
add_library(revisit_dataset positions.cc)
add_library(revisit::dataset ALIAS revisit_dataset)
target_include_directories(revisit_dataset PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(revisit_dataset PUBLIC revisit::common opencv_core)
