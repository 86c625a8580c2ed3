add_library(revisit_train architecture.cc net.cc onnx_export.cc dataset.cc augment.cc trainer.cc frozen_trunk.cc onnx_blocks.cc
                          modes.cc rerank_compress.cc)
add_library(revisit::train ALIAS revisit_train)
revisit_headers(revisit_train train)
target_link_libraries(revisit_train PUBLIC revisit::inference revisit::dataset ${TORCH_LIBRARIES} onnx_proto ${Protobuf_LIBRARIES})
target_compile_definitions(revisit_train PUBLIC ONNX_NAMESPACE=onnx ONNX_ML=1)

add_executable(revisit-train main.cc)
target_link_libraries(revisit-train PRIVATE revisit::train CLI11::CLI11)
