// Trainer: triplet training of a DescriptorNet with the paper's ratio loss, validation
// Recall@1, checkpoints and export.
#pragma once

#include <chrono>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "train/augment.h"
#include "train/dataset.h"
#include "train/net.h"

namespace revisit::train {

struct TrainOptions {
  int iterations = 40000;                // optimiser steps
  int batch = 16;                        // triplets per step
  float lr = 0.001f;                     // global learning rate (the paper's)
  float trunk_lr_mult = 0.001f;          // pretrained layers' multiplier (paper: 1/1000); 0 freezes them
  float weight_decay = 5e-4f;            // lambda in lambda*||w||^2
  float margin = 1.0f;                   // beta in the loss
  std::string optimizer = "sgd";         // "sgd" (momentum 0.9, as Caffe) or "adam"
  bool batch_negatives = true;           // also use every other-place image in the batch as a negative
  uint64_t seed = 1;                     // fixes initialisation, sampling and augmentation
  int log_every = 20;                    // steps between progress lines
  int val_every = 500;                   // steps between validations (0 = only at the end)
  int checkpoint_every = 500;            // steps between checkpoints (0 = only at the end)
  std::string run_dir = "runs/default";  // checkpoints and log
  AugmentOptions augment;
};

// Ratio loss of the paper: max(0, 1 - d(a,n) / (margin + d(a,p))), per (anchor, negative) pair.
// a, p: [B, D]; n: [B, K, D] or [B, D]; mask: [B, K] (1 where n is a valid negative) or empty.
// Returns {mean loss over valid pairs, fraction of valid pairs with positive loss}.
std::pair<torch::Tensor, double> RatioLoss(const torch::Tensor& a, const torch::Tensor& p, const torch::Tensor& n,
                                           const torch::Tensor& mask, float margin);

// One image of a training batch: route, traversal and frame.
struct ImageRef {
  int route, traversal, frame;
};

// The loss of one batch of embeddings e = [anchors; positives; negatives] (3B x D, rows in the
// order of `refs`). With batch_negatives, every image of the batch that shows another place than
// anchor b is a negative for b; otherwise only the sampled one.
std::pair<torch::Tensor, double> BatchLoss(const DataSet& data, const std::vector<ImageRef>& refs,
                                           const torch::Tensor& e, bool batch_negatives, float margin);

// The progress line of a training loop: steps/s, triplets/s, mean loss and active fraction
// since the last line, ETA. Step() applies the optimiser to one batch's loss.
class StepLog {
 public:
  StepLog(const TrainOptions& options, int start_iteration);
  void Step(torch::optim::Optimizer& opt, const std::pair<torch::Tensor, double>& loss, int iteration);

 private:
  const TrainOptions& o_;
  int start_;
  std::chrono::steady_clock::time_point t0_ = std::chrono::steady_clock::now();
  double loss_ = 0, active_ = 0;
  int n_ = 0;
};

struct ValidationResult {
  std::string route, reference, query;
  int queries = 0;
  double recall_at_1 = 0;
};

// Recall@1 on every validation pair, with descriptors computed exactly as the server does
// (inference::Preprocess + L2 normalisation).
std::vector<ValidationResult> Validate(DescriptorNet& net, const DataSet& data);

// Recall@1 of one validation pair of `route` (traversal indices ri, qi) from the descriptors of
// its validation frames, one row per frame in order: each query's nearest reference counts when
// it lies within the route's positive radius. Shared by Validate and the frozen-trunk mode.
ValidationResult ScoreValidationPair(const RouteData& route, int ri, int qi, const torch::Tensor& queries,
                                     const torch::Tensor& references);

nlohmann::json ValidationJson(const std::vector<ValidationResult>& results);

// Runs training; resumes from `run_dir` when it holds a checkpoint and `resume` is set.
// Returns the last validation.
std::vector<ValidationResult> Train(DescriptorNet& net, const DataSet& data, const TrainOptions& options, bool resume);

}  // namespace revisit::train
