// The compact second stage's fitting: the channel projection of a model's second-stage layer
// (index/rerank_projection.h), fitted on a data set's training images and written into the
// model's sidecar (rerank.projection; inference/model_spec.h).
#pragma once

#include <string>

#include <nlohmann/json.hpp>

#include "train/dataset.h"

namespace revisit::train {

struct RerankCompressOptions {
  int keep = 12;       // principal channels kept at each position of the layer
  int subspaces = 0;   // > 0: product-quantise the kept channels in this many groups of
                       // keep / subspaces, 256 centroids each (one byte per group and position)
  int kmeans_vectors = 200000;  // training vectors per group for k-means (a seeded sample)
  bool all_images = false;      // fit on every image of the data set's traversals, not only the
                                // training ranges (the routes are then not held out from it)
  int batch = 16;   // images per forward pass
  int threads = 0;  // describer threads; 0 = every core
};

// Describes every image in the training ranges of `data` (o.all_images: every image) with the model at `onnx_path` (its
// sidecar's rerank block names the layer; a projection already there is ignored: the layer itself
// is fitted), fits the projection onto its `keep` principal channels and rewrites the sidecar with
// it: rerank.dim becomes keep x layer_dim / channels, and rerank.projection records the matrix with
// its provenance (data routes, images, retained variance). A confidence block is dropped: it was
// calibrated on the second stage as it was. The layer's channel count is read off
// its output shape in OpenCV dnn. Throws std::runtime_error on any problem (no rerank block, a
// layer that is not C x H x W, keep outside 1..C, an unreadable image).
void AddRerankProjectionToSidecar(const std::string& onnx_path, const DataSet& data, const RerankCompressOptions& o);

}  // namespace revisit::train
