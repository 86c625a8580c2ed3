// Frozen ONNX trunk + trained 128-d head.
//
// For an ImageNet model that LibTorch cannot load (an ONNX file such as MobileNet v2), the
// trunk stays frozen and runs in OpenCV dnn exactly as revisitd will run it: its features for
// every training and validation image are computed once, and only the head is trained with the
// paper's ratio loss on those cached features. The head is [average pooling ->] Flatten -> L2
// normalisation -> fc;
// it starts from the (optionally whitened) principal directions of the training features, the
// classic compression of CNN features for retrieval, so training refines a good projection
// instead of a random one. The export keeps the trunk's ONNX nodes up to the chosen layer and
// appends the head, so the shipped file is one ONNX model with its sidecar.
#pragma once

#include <map>
#include <string>
#include <tuple>
#include <vector>

#include <torch/torch.h>
#include <nlohmann/json.hpp>

#include "inference/model_spec.h"
#include "train/dataset.h"
#include "train/onnx_blocks.h"
#include "train/trainer.h"

namespace revisit::train {

struct FrozenTrunk {
  std::string onnx_path;       // ImageNet model
  std::string layer;           // OpenCV layer name of the trunk's output, e.g. "onnx_node!t120"
  inference::ModelSpec input;  // preprocessing and input size (output fields unused)
  // Average pooling of the layer's C x H x W output before the head, in non-overlapping
  // pool_h x pool_w windows (1 x 1 = none). Pooling along the width makes the descriptor
  // tolerate lateral shifts of the view.
  int pool_h = 1, pool_w = 1;
  // Fine-tuning: a tensor before `layer` (e.g. "onnx_node!t113"). When set, the cache holds
  // this tensor's raw output and the trunk's nodes from here to `layer` are trained (OnnxBlocks).
  std::string tune_from;
};

// The output shape {C, H, W} of `layer` (default: the trunk layer) for one image (one forward
// pass in OpenCV dnn).
std::vector<int64_t> TrunkOutputShape(const FrozenTrunk& trunk, const std::string& layer = "");

// Throws std::invalid_argument unless trunk's pooling windows tile the {C, H, W} map exactly.
void CheckPooling(const std::vector<int64_t>& shape, const FrozenTrunk& trunk);

// Rows of unpooled, L2-normalised trunk features ([N, C*H*W], `shape` = {C, H, W}) average-pooled
// as `trunk` says and L2-normalised again: what the exported model computes. Throws
// std::invalid_argument when the windows do not tile H x W exactly (CheckPooling).
torch::Tensor PoolFeatures(const torch::Tensor& features, const std::vector<int64_t>& shape, const FrozenTrunk& trunk);

// The MobileNet v2 convention (RGB, (x - 128) / 128) at the paper's 160x120 input.
FrozenTrunk MobileNetTrunk(const std::string& onnx_path, const std::string& layer);

struct FeatureCache {
  torch::Tensor features;                             // [N, F], each row L2-normalised
  std::map<std::tuple<int, int, int>, int64_t> rows;  // (route, traversal, frame) -> row
  // Rows of augmented copies of training images (same key); training samples among the image
  // and its copies, validation and PCA use the image itself.
  std::map<std::tuple<int, int, int>, std::vector<int64_t>> copies;

  // Throws std::out_of_range for an image outside the training and validation ranges.
  int64_t Row(int route, int traversal, int frame) const { return rows.at({route, traversal, frame}); }
};

// Features of every image in the training and validation ranges of `data`: the trunk layer's
// output L2-normalised, or with tune_from set, that tensor's raw output. With a non-empty
// `cache_dir` they are saved there (features.pt + features.json naming trunk, layer, input and
// files) and reused by a later run whose trunk, layer, input and files are the same.
// `copies` augmented versions (train/augment.h, seeded by `seed`) of every training image are
// described too.
FeatureCache ComputeFeatures(const FrozenTrunk& trunk, const DataSet& data, const std::string& cache_dir,
                             int copies = 0, const AugmentOptions& augment = {}, uint64_t seed = 1, int batch = 16);

struct LinearHead {
  torch::Tensor weight;  // [dim, F]
  torch::Tensor bias;    // [dim]
  torch::Tensor Apply(const torch::Tensor& x) const { return torch::addmm(bias, x, weight.t()); }
};

// Principal directions of the training rows (each route weighted equally, scaled by its
// "weight"), scaled by eigenvalue^-whiten_power (0 = plain PCA, 0.5 = full whitening), with the
// bias that centres the data.
LinearHead PcaHead(const FeatureCache& cache, const DataSet& data, int dim, float whiten_power);

// Recall@1 on every validation pair, from the cached features (the same rule as Validate).
std::vector<ValidationResult> ValidateHead(const LinearHead& head, const FeatureCache& cache, const DataSet& data);

// The trained stretch of a fine-tuned trunk between the cache and the head: cached raw rows of
// blocks->from() (shape {C, H, W}) run through `blocks`, are pooled as `trunk` says,
// L2-normalised and projected by the fixed `basis` (the PCA subspace; no projection while
// `basis` is empty, which is how the subspace is fitted).
struct TunedStretch {
  OnnxBlocks* blocks = nullptr;
  std::vector<int64_t> from_shape;  // {C, H, W} of blocks->from()
  FrozenTrunk trunk;
  LinearHead basis;
  torch::Tensor Features(const torch::Tensor& raw_rows) const;
  // Features of every row of `cache`, in batches, without gradients.
  torch::Tensor AllFeatures(const FeatureCache& cache) const;
};

// Trains the head in place with the ratio loss (options: iterations, batch, lr, weight_decay,
// margin, optimizer, batch_negatives, seed, log_every, val_every). Keeps the head with the best
// mean validation Recall@1 seen (checked every val_every steps) when keep_best is set. Returns
// the validation of the head it leaves. With `tuned`, `cache` holds raw rows of
// tuned->blocks->from() and the blocks' weights train too, at trunk_lr_mult x lr (kept with the
// best head).
std::vector<ValidationResult> TrainHead(LinearHead& head, const FeatureCache& cache, const DataSet& data,
                                        const TrainOptions& options, bool keep_best, TunedStretch* tuned = nullptr);

// Writes trunk (up to `trunk.layer`) [+ its pooling] + head as one ONNX file, and its sidecar. The output is
// "descriptor" [N, dim]; the sidecar states l2_normalize. `tuned_weights` replace trunk
// initializers of the same names (OnnxBlocks::Weights()).
void ExportFrozenTrunkModel(const FrozenTrunk& trunk, const LinearHead& head, const std::string& onnx_path,
                            const nlohmann::json& extra,
                            const std::map<std::string, torch::Tensor>& tuned_weights = {});

}  // namespace revisit::train
