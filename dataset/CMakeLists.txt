# Traversals on disk (image folders and their positions CSVs), for the trainer and the evaluator.
add_library(revisit_dataset positions.cc)
add_library(revisit::dataset ALIAS revisit_dataset)
revisit_headers(revisit_dataset dataset)
target_link_libraries(revisit_dataset PUBLIC revisit::common opencv_core)
