// The trainer's two modes, each from a checked data set to an exported model and its sidecar.
#pragma once

#include <string>

#include <nlohmann/json.hpp>

#include "train/dataset.h"
#include "train/trainer.h"

namespace revisit::train {

// An ImageNet ONNX trunk (frozen, or its last nodes fine-tuned) whose features feed a trained head.
// The defaults are the shipped model's (models/default.json, docs/model.md "How to retrain it"):
// MobileNet v2 block 10, pooled 1x2, a 128 x 256 map on quarter-whitened principal directions,
// and block 10 as the second stage over a shortlist of 100 at weight 1.
struct TrunkModeOptions {
  std::string trunk_onnx;                      // the ImageNet model
  std::string trunk_layer = "onnx_node!t126";  // its output layer feeding the head
  std::string trunk_pool = "1x2";              // HxW average pooling before the head
  std::string tune_from;                       // fine-tune the nodes after this tensor ("" = frozen)
  std::string head_init = "pca";               // without pca_dims: "pca" or "random"
  float whiten = 0.25f;                        // eigenvalue^-whiten scaling of the principal directions
  int pca_dims = 256;                          // > 0: a dim x pca_dims map on that many principal directions
  int aug_copies = 0;                          // augmented copies of each image described
  int dim = 128;                               // descriptor floats
  bool keep_best = true;                       // export the step with the best validation R@1
  std::string rerank_layer = "onnx_node!t126";  // the second stage for re-ranked search ("" = none)
  int rerank_shortlist = 100;                  // with rerank_layer: places re-ranked
  float rerank_weight = 1.0f;                  // with rerank_layer: the second stage's share
  int rerank_keep = 0;                         // > 0: compress the second stage to this many
                                               // principal channels per position (train/rerank_compress.h)
  int rerank_subspaces = 0;                    // > 0: product-quantise them in this many groups
  bool rerank_fit_all = false;                 // fit them on every image, validation ranges too
};

// A whole LibTorch network (the paper's CaffeNet or a SqueezeNet trunk), trained end to end.
struct NetworkModeOptions {
  std::string arch_name = "caffenet4";
  std::string prototxt, caffemodel;  // Caffe weights to initialise from (layers matched by name)
  int dim = 128;
  bool resume = false;  // continue from the checkpoint in TrainOptions::run_dir
};

// The sidecar's "training" block: what both modes record (data config, steps, optimiser, seed,
// minutes), merged with the mode's own fields.
nlohmann::json Training(const nlohmann::json& config, const TrainOptions& o, double minutes,
                        const nlohmann::json& mode_fields);

// Each trains, validates and writes `out` (ONNX) with its sidecar; throws on any problem.
void RunTrunkMode(const TrunkModeOptions& t, const TrainOptions& o, const DataSet& data, const nlohmann::json& config,
                  const std::string& out);
void RunNetworkMode(const NetworkModeOptions& n, const TrainOptions& o, DataSet& data, const nlohmann::json& config,
                    const std::string& out);

// Trains nothing: copies `model` (and its sidecar) to `out` and compresses its second stage to
// `keep` channels fitted on the training images of `data` (AddRerankProjectionToSidecar).
void RunCompressRerank(const std::string& model, int keep, int subspaces, bool all_images, int threads,
                       const DataSet& data, const std::string& out);

// "HxW" with H, W >= 1 (the --trunk-pool syntax).
bool ParsePool(const std::string& v, int* h, int* w);

}  // namespace revisit::train
