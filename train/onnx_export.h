// Writes a DescriptorNet as an ONNX file (opset 11) that OpenCV dnn reads, using the ONNX
// protobuf classes (LibTorch's C++ API has no ONNX exporter), and its JSON sidecar.
#pragma once

#include <string>

#include <nlohmann/json.hpp>

#include "train/net.h"

namespace revisit::train {

// Input "data" [N, 3, H, W] (N symbolic), output "descriptor" [N, dim] (raw fc output; the
// sidecar says l2_normalize so the server normalises it). Throws on I/O failure.
void ExportOnnx(DescriptorNet& net, const std::string& path);

// Writes ExportOnnx's file plus `<path without extension>.json` from net.arch().spec merged
// with `extra` (training data, settings, validation figures).
void ExportModel(DescriptorNet& net, const std::string& onnx_path, const nlohmann::json& extra);

}  // namespace revisit::train
