// ModelSpec: what the JSON sidecar beside a model file says about it, and the one
// preprocessing routine shared by the server, the trainer and the evaluator (so that a
// descriptor is computed the same way everywhere).
#pragma once

#include <array>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "index/rerank_projection.h"

namespace revisit::inference {

// The second stage of re-ranked search (index/rerank.h): which tensor of the same forward pass
// is kept for each place, and how the shortlist is re-ordered with it. Sidecar block "rerank"
// (not part of the model identity: a map made without it keeps its descriptors and answers
// single-stage).
//
// Sidecar block "confidence" (read only with "rerank"): the calibration of the fused scores
// (index/confidence.h), {"single": C, "sequence": C}, each C = {"bias": float, "weights":
// {"best": float, "margin": float}, "accept": probability 0..1, "shortlist": int, "weight":
// float} plus notes; shortlist and weight are the settings it was fitted with (a server run with
// others gives no confidence).
struct ConfidenceSpec {
  float bias = 0, w_best = 0, w_margin = 0;
  float accept = 1;    // the probability from which an answer is accepted
  int shortlist = 0;   // the (sequence) shortlist it was fitted with
  float weight = 0;    // the fusion weight it was fitted with
};

//
// Sidecar field rerank.projection (optional): the compact second stage (index/rerank_projection.h),
// {"kind": "channel_pca", "layer_dim": floats of the layer, "channels": C, "keep": K, "matrix":
// [K x C floats, row-major]} and optionally {"subspaces": M, "codebooks": [M x 256 x K/M floats]}
// (product quantisation, index/rerank_projection.h), plus notes; rerank.dim is then what it
// gives, K * layer_dim / C.
struct RerankSpec {
  std::string layer;    // the tensor's layer name, as output.layer names one (e.g. "onnx_node!t126")
  int dim = 0;          // floats per image of the second stage as stored and compared
  int layer_dim = 0;    // floats the layer has per image (flattened, then L2-normalised); = dim
                        // without a projection
  std::optional<index::ChannelProjection> projection;  // layer -> dim floats, when compressed
  int shortlist = 50;   // first-stage candidates re-ordered per query
  float weight = 0.7f;  // share of the second stage's z-score in the fused score, 0..1
  std::optional<ConfidenceSpec> confidence_single, confidence_sequence;

  // What tags the stored vectors (index::RerankTag's layer): the layer's name, and with a
  // projection its fingerprint too, so that vectors of another projection are never compared.
  std::string TagLayer() const;
  // The second stage as it was without the projection (dim = layer_dim): what a map of this
  // model made before the projection holds.
  RerankSpec Uncompressed() const;
};

struct ModelSpec {
  std::string architecture;            // free-form name, e.g. "squeezenet_fire5"
  int input_width = 160;               // pixels
  int input_height = 120;              // pixels
  std::string channel_order = "BGR";   // "BGR" or "RGB": order of the input planes
  std::array<float, 3> mean{0, 0, 0};  // subtracted per plane, in channel_order, 0..255 units
  float scale = 1.0f;                  // multiplied after mean subtraction
  std::string output_layer;            // empty: the network's default output
  int descriptor_dim = 128;            // floats per descriptor
  bool l2_normalize = true;            // the server L2-normalises network outputs
  std::string prototxt;                // Caffe models only: deploy file, relative to sidecar
  std::optional<RerankSpec> rerank;    // the second stage, when the model has one
  nlohmann::json extra;                // everything else (training data, validation figures)

  // Parses a sidecar; throws std::runtime_error naming the bad field.
  static ModelSpec FromJson(const nlohmann::json& j);
  static ModelSpec Load(const std::string& sidecar_path);
  nlohmann::json ToJson() const;

  size_t InputFloats() const { return 3u * input_width * input_height; }
};

// "models/default.onnx" -> "models/default.json".
std::string SidecarPathFor(const std::string& model_path);

// Where the shipped default model is: "models/default.onnx" from the working directory (the
// repository root), else beside the executable's tree (build/<dir>/<exe> -> ../../models,
// installed bin/ -> ../share/revisit/models). Falls back to the relative path.
std::string DefaultModelPath();

// Resizes, reorders channels, subtracts the mean and scales `image` (8-bit, 1, 3 or 4
// channels, BGR as OpenCV decodes it) into `out` (size InputFloats(), CHW layout).
void Preprocess(const cv::Mat& image, const ModelSpec& spec, float* out);

// Same, for an image already at input size and 3-channel BGR 8-bit (used by the trainer after
// its own augmentation).
void PreprocessResized(const cv::Mat& bgr, const ModelSpec& spec, float* out);

// In-place L2 normalisation of `n` floats; leaves an all-zero vector untouched.
void L2Normalize(float* v, int n);

}  // namespace revisit::inference
