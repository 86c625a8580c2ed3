// Writes a DescriptorNet as an ONNX file (opset 11) that OpenCV dnn reads, using the ONNX
// protobuf classes (LibTorch's C++ API has no ONNX exporter), and its JSON sidecar.
#pragma once

#include <map>
#include <string>

#include <nlohmann/json.hpp>

#include "inference/model_spec.h"
#include "train/net.h"

namespace revisit::train {

// Input "data" [N, 3, H, W] (N symbolic), output "descriptor" [N, dim] (raw fc output; the
// sidecar says l2_normalize so the server normalises it). Throws on I/O failure.
void ExportOnnx(DescriptorNet& net, const std::string& path);

// Writes ExportOnnx's file plus `<path without extension>.json` from net.arch().spec merged
// with `extra` (training data, settings, validation figures).
void ExportModel(DescriptorNet& net, const std::string& onnx_path, const nlohmann::json& extra);

// Copies the nodes of the ONNX model `trunk_path` that `layer` (a tensor name, a node name, or
// OpenCV's "onnx_node!<tensor>") depends on, and appends [AveragePool pool_h x pool_w, stride
// = window, when either is > 1 ->] Flatten -> L2 normalisation -> Gemm(weight [dim, F], bias
// [dim]) with output "descriptor". The opset stays the trunk's. `replace` gives new values for
// some of the trunk's initializers (fine-tuned weights, same shapes; throws otherwise).
void ExportTruncatedWithHead(const std::string& trunk_path, const std::string& layer, const torch::Tensor& weight,
                             const torch::Tensor& bias, const std::string& path, int pool_h = 1, int pool_w = 1,
                             const std::map<std::string, torch::Tensor>& replace = {});

// The JSON sidecar of `onnx_path`: `spec` (output layer cleared) merged with `extra`.
void WriteSidecar(const inference::ModelSpec& spec, const std::string& onnx_path, const nlohmann::json& extra);

// Gives an exported model a second stage for re-ranked search: tensor `layer` of its own graph
// (its size read by running the model), with the shortlist and weight revisitd re-ranks with.
// Rewrites the sidecar beside `onnx_path`; the model identity does not change.
void AddRerankToSidecar(const std::string& onnx_path, const std::string& layer, int shortlist, float weight,
                        const nlohmann::json& provenance);

}  // namespace revisit::train
