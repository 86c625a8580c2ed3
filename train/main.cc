// revisit-train: trains a descriptor network with triplets and exports ONNX + sidecar.
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>

#include <CLI/CLI.hpp>

#include "train/frozen_trunk.h"
#include "train/net.h"
#include "train/onnx_export.h"
#include "train/trainer.h"

namespace fs = std::filesystem;
using namespace revisit::train;

// OpenBLAS threads fight LibTorch's, and glibc's malloc returns large blocks to the OS after
// every step (mmap/munmap per batch tensor): both are set before the process starts, so the
// tool re-executes itself once with them in place.
static void EnsureEnvironment(char** argv) {
  if (std::getenv("REVISIT_TRAIN_ENV")) return;
  setenv("REVISIT_TRAIN_ENV", "1", 1);
  setenv("OPENBLAS_NUM_THREADS", "1", 0);
  setenv("OMP_NUM_THREADS", "1", 0);
  if (!std::getenv("GLIBC_TUNABLES"))
    setenv("GLIBC_TUNABLES", "glibc.malloc.mmap_threshold=1073741824:glibc.malloc.trim_threshold=1073741824", 1);
  execv("/proc/self/exe", argv);  // on failure, carry on in this process
}

// "HxW" with H, W >= 1 (the --trunk-pool syntax).
static bool ParsePool(const std::string& v, int* h, int* w) {
  char x = 0, rest = 0;
  return std::sscanf(v.c_str(), "%d%c%d%c", h, &x, w, &rest) == 3 && x == 'x' && *h >= 1 && *w >= 1;
}

int main(int argc, char** argv) {
  EnsureEnvironment(argv);
  CLI::App app{
      "revisit-train: train an appearance-invariant place descriptor with triplets (ratio loss), "
      "then export it as ONNX plus the JSON sidecar revisitd reads."};
  std::string data_path, arch_name = "caffenet4", out = "models/default.onnx", prototxt, caffemodel;
  int dim = 128, threads = 0;
  bool resume = false, keep_best = false;
  TrainOptions o;
  std::string trunk_onnx, trunk_layer = "onnx_node!t120", head_init = "pca";
  float whiten = 0.5f;
  int pca_dims = 0, aug_copies = 0;
  std::string trunk_pool = "1x1", tune_from, rerank_layer;
  int rerank_shortlist = 50;
  float rerank_weight = 0.7f;
  app.add_option("--data", data_path, "training data config (JSON; see docs/model.md, \"Data configs\")")
      ->required()
      ->check(CLI::ExistingFile);
  app.add_option("--arch", arch_name,
                 "architecture: caffenet4 (the paper's) or squeezenet_fire2..9 (for an ONNX trunk see --trunk-onnx)")
      ->capture_default_str();
  app.add_option("--dim", dim, "descriptor dimension")->capture_default_str();
  app.add_option("--init-prototxt", prototxt, "Caffe deploy.prototxt to initialise from (layers matched by name)");
  app.add_option("--init-caffemodel", caffemodel, "Caffe .caffemodel with the pretrained weights");
  app.add_option("--iterations", o.iterations, "optimiser steps")->capture_default_str();
  app.add_option("--batch", o.batch, "triplets per step")->capture_default_str();
  app.add_option("--lr", o.lr, "global learning rate")->capture_default_str();
  app.add_option("--trunk-lr-mult", o.trunk_lr_mult,
                 "learning-rate multiplier of the pretrained layers; 0 freezes them")
      ->capture_default_str();
  app.add_option("--weight-decay", o.weight_decay, "lambda of lambda*||w||^2")->capture_default_str();
  app.add_option("--margin", o.margin, "beta of the ratio loss")->capture_default_str();
  app.add_option("--optimizer", o.optimizer, "sgd (momentum 0.9) or adam")
      ->check(CLI::IsMember({"sgd", "adam"}))
      ->capture_default_str();
  app.add_option("--batch-negatives", o.batch_negatives,
                 "use every other-place image of a batch as a negative (true/false)")
      ->capture_default_str();
  app.add_option("--aug-photometric", o.augment.photometric, "photometric augmentation strength (0 = off)")
      ->capture_default_str();
  app.add_option("--aug-geometric", o.augment.geometric, "geometric augmentation strength (0 = off)")
      ->capture_default_str();
  app.add_option("--seed", o.seed, "random seed (initialisation, sampling, augmentation)")->capture_default_str();
  app.add_option("--threads", threads, "LibTorch threads (0 = all cores)")->capture_default_str();
  app.add_option("--log-every", o.log_every, "steps between progress lines")->capture_default_str();
  app.add_option("--val-every", o.val_every, "steps between validations (0 = at the end only)")->capture_default_str();
  app.add_option("--checkpoint-every", o.checkpoint_every, "steps between checkpoints")->capture_default_str();
  app.add_option("--run-dir", o.run_dir, "folder for checkpoints")->capture_default_str();
  app.add_flag("--resume", resume, "continue from the checkpoint in --run-dir");
  app.add_option("--trunk-onnx", trunk_onnx,
                 "frozen-trunk mode: an ImageNet ONNX model (MobileNet v2 convention: RGB, (x-128)/128) whose "
                 "--trunk-layer output feeds a trained head; --arch and --init-* are then unused");
  app.add_option("--trunk-layer", trunk_layer, "frozen-trunk mode: the trunk's output layer (OpenCV name)")
      ->capture_default_str();
  app.add_option("--trunk-pool", trunk_pool,
                 "frozen-trunk mode: average-pool the layer's output in HxW windows before the head (1x2 halves "
                 "the width: tolerance to lateral shifts)")
      ->check([](const std::string& v) {
        int h = 0, w = 0;
        return ParsePool(v, &h, &w) ? std::string() : "expected HxW with H, W >= 1, e.g. 1x2";
      })
      ->capture_default_str();
  app.add_option("--tune-from", tune_from,
                 "frozen-trunk mode with --pca-dims: fine-tune the trunk's nodes after this tensor (e.g. "
                 "'onnx_node!t113') up to --trunk-layer, at --trunk-lr-mult x --lr; features are cached here");
  app.add_option("--head-init", head_init,
                 "frozen-trunk mode without --pca-dims: pca (principal directions of the training features) or random")
      ->check(CLI::IsMember({"pca", "random"}))
      ->capture_default_str();
  app.add_option("--whiten", whiten,
                 "frozen-trunk mode, pca init: eigenvalue^-POWER scaling (0 = plain PCA, 0.5 = whitening)")
      ->capture_default_str();
  app.add_option("--pca-dims", pca_dims,
                 "frozen-trunk mode: train a --dim x N map on the top N principal directions instead of a full head "
                 "(0 = full head)")
      ->capture_default_str();
  app.add_option("--aug-copies", aug_copies,
                 "frozen-trunk mode: augmented copies of each training image to describe and sample from "
                 "(--aug-photometric/--aug-geometric set their strength)")
      ->capture_default_str();
  app.add_flag("--keep-best", keep_best, "frozen-trunk mode: export the head with the best validation R@1 seen");
  app.add_option("--rerank-layer", rerank_layer,
                 "frozen-trunk mode: give the model a second stage for re-ranked search, this tensor of its graph "
                 "(e.g. the --trunk-layer, 'onnx_node!t126'; sidecar block rerank)");
  app.add_option("--rerank-shortlist", rerank_shortlist, "with --rerank-layer: nearest places revisitd re-ranks")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000));
  app.add_option("--rerank-weight", rerank_weight, "with --rerank-layer: the second stage's share of the fused score")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1.0));
  app.add_option("--out", out, "ONNX file to write; the sidecar goes beside it with .json")->capture_default_str();
  CLI11_PARSE(app, argc, argv);

  try {
    torch::set_num_threads(threads > 0 ? threads : static_cast<int>(std::thread::hardware_concurrency()));
    torch::manual_seed(o.seed);
    Architecture arch = MakeArchitecture(arch_name, dim);
    nlohmann::json config;
    {
      std::ifstream in(data_path);
      try {
        in >> config;
      } catch (const std::exception& e) {
        throw std::runtime_error(data_path + " is not valid JSON: " + e.what());
      }
    }
    // Validate everything before spending time.
    DataSet data = ReadDataConfig(config, fs::path(data_path).parent_path().string());
    size_t n_images = 0;
    for (auto& r : data.routes)
      for (auto& t : r.traversals) n_images += t.files.size();
    std::fprintf(stderr, "data: %zu routes, %zu images; loading...\n", data.routes.size(), n_images);
    if (!trunk_onnx.empty()) {
      const auto t0 = std::chrono::steady_clock::now();
      FrozenTrunk trunk = MobileNetTrunk(trunk_onnx, trunk_layer);
      ParsePool(trunk_pool, &trunk.pool_h, &trunk.pool_w);
      const bool pooled = trunk.pool_h * trunk.pool_w > 1;
      trunk.tune_from = tune_from;
      if (!tune_from.empty() && pca_dims <= 0) throw std::runtime_error("--tune-from needs --pca-dims");
      // Pooling and the nodes to fine-tune are checked before the features are computed.
      std::vector<int64_t> shape;
      if (pooled || !tune_from.empty()) {
        shape = TrunkOutputShape(trunk);
        CheckPooling(shape, trunk);
      }
      std::unique_ptr<OnnxBlocks> blocks;
      TunedStretch tuned;
      if (!tune_from.empty()) {
        blocks = std::make_unique<OnnxBlocks>(trunk_onnx, tune_from, trunk_layer);
        tuned = {blocks.get(), TrunkOutputShape(trunk, tune_from), trunk, {}};
        std::fprintf(stderr, "fine-tuning %zu nodes (%s) from %s to %s, %lld weights, at %g x lr\n", blocks->size(),
                     blocks->Describe().c_str(), tune_from.c_str(), trunk_layer.c_str(),
                     static_cast<long long>(blocks->WeightCount()), o.trunk_lr_mult);
      }
      FeatureCache cache = ComputeFeatures(trunk, data, o.run_dir, aug_copies, o.augment, o.seed);
      // The cache stays unpooled (and with --tune-from, raw at that tensor); `at_layer` holds
      // what the head sees.
      FeatureCache at_layer = cache;
      if (blocks)
        at_layer.features = tuned.AllFeatures(cache);
      else if (pooled)
        at_layer.features = PoolFeatures(cache.features, shape, trunk);
      const int64_t f = at_layer.features.size(1);
      LinearHead head;
      std::vector<ValidationResult> untrained, val;
      if (pca_dims > 0) {
        // Train a dim x pca_dims map on the fixed principal subspace (far fewer parameters than
        // a full dim x F head), starting from "keep the first dim directions".
        if (pca_dims < dim) throw std::runtime_error("--pca-dims must be at least --dim");
        LinearHead basis = PcaHead(at_layer, data, pca_dims, whiten);
        FeatureCache projected{basis.Apply(at_layer.features).detach(), cache.rows, cache.copies};
        LinearHead map{torch::eye(dim, pca_dims), torch::zeros({dim})};
        untrained = ValidateHead(map, projected, data);
        if (blocks) {
          // The subspace stays fixed while the nodes before it train on the raw cache.
          tuned.basis = basis;
          val = TrainHead(map, cache, data, o, keep_best, &tuned);
        } else {
          val = TrainHead(map, projected, data, o, keep_best);
        }
        head = {map.weight.mm(basis.weight), map.weight.mv(basis.bias) + map.bias};
      } else {
        if (head_init == "pca") {
          head = PcaHead(at_layer, data, dim, whiten);
        } else {
          const double bound = 1.0 / std::sqrt(static_cast<double>(f));
          head = {torch::rand({dim, f}) * 2 * bound - bound, torch::rand({dim}) * 2 * bound - bound};
        }
        untrained = ValidateHead(head, at_layer, data);
        val = TrainHead(head, at_layer, data, o, keep_best);
      }
      const double minutes = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() / 60;
      nlohmann::json extra = {
          {"trained_by", "revisit-train"},
          {"architecture_detail", std::string(blocks ? "" : "frozen ") + fs::path(trunk_onnx).filename().string() +
                                      (blocks ? " fine-tuned after " + tune_from : std::string()) + " up to " +
                                      trunk_layer + (pooled ? ", average-pooled " + trunk_pool : std::string()) + " (" +
                                      std::to_string(f) + " features), L2-normalised, fc to " + std::to_string(dim)},
          {"training",
           {{"data", config},
            {"mode", blocks ? "tuned_trunk" : "frozen_trunk"},
            {"trunk", fs::path(trunk_onnx).filename().string()},
            {"trunk_layer", trunk_layer},
            {"trunk_pool", {trunk.pool_h, trunk.pool_w}},
            {"tune_from", blocks ? nlohmann::json(tune_from) : nlohmann::json(nullptr)},
            {"trunk_lr_mult", blocks ? nlohmann::json(o.trunk_lr_mult) : nlohmann::json(nullptr)},
            {"head_init", pca_dims > 0 ? std::string("pca subspace + trained map") : head_init},
            {"pca_dims", pca_dims},
            {"whiten", whiten},
            {"keep_best", keep_best},
            {"iterations", o.iterations},
            {"batch_triplets", o.batch},
            {"lr", o.lr},
            {"weight_decay", o.weight_decay},
            {"margin", o.margin},
            {"optimizer", o.optimizer},
            {"batch_negatives", o.batch_negatives},
            {"augment", aug_copies == 0 ? nlohmann::json("none")
                                        : nlohmann::json({{"copies", aug_copies},
                                                          {"photometric", o.augment.photometric},
                                                          {"geometric", o.augment.geometric}})},
            {"seed", o.seed},
            {"minutes", minutes}}},
          {"validation", ValidationJson(val)},
          {"validation_head_init", ValidationJson(untrained)}};
      trunk.input.architecture = std::string(blocks ? "tuned_onnx_trunk:" : "frozen_onnx_trunk:") +
                                 fs::path(trunk_onnx).stem().string() + ":" + trunk_layer +
                                 (pooled ? ":avgpool" + trunk_pool : std::string()) +
                                 (blocks ? ":tuned_after:" + tune_from : std::string());
      if (fs::path(out).has_parent_path()) fs::create_directories(fs::path(out).parent_path());
      ExportFrozenTrunkModel(trunk, head, out, extra,
                             blocks ? blocks->Weights() : std::map<std::string, torch::Tensor>{});
      if (!rerank_layer.empty())
        AddRerankToSidecar(out, rerank_layer, rerank_shortlist, rerank_weight,
                           {{"what", rerank_layer + " of the exported graph, flattened and L2-normalised"}});
      std::fprintf(stderr, "wrote %s and %s\n", out.c_str(), revisit::inference::SidecarPathFor(out).c_str());
      return 0;
    }
    const int store_w = arch.spec.input_width * 11 / 10, store_h = arch.spec.input_height * 11 / 10;
    LoadImages(data, store_w, store_h);
    DescriptorNet net(arch);
    std::vector<std::string> loaded;
    if (!caffemodel.empty()) {
      if (prototxt.empty()) throw std::runtime_error("--init-caffemodel needs --init-prototxt");
      loaded = LoadCaffe(net, prototxt, caffemodel);
      if (loaded.empty()) throw std::runtime_error("no layer of " + caffemodel + " matches architecture " + arch_name);
      std::fprintf(stderr, "initialised %zu layers from %s\n", loaded.size(), caffemodel.c_str());
    }
    const auto t0 = std::chrono::steady_clock::now();
    std::vector<ValidationResult> untrained;
    if (!resume) untrained = Validate(net, data);
    auto val = Train(net, data, o, resume);
    const double minutes = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() / 60;
    nlohmann::json extra = {{"trained_by", "revisit-train"},
                            {"training",
                             {{"data", config},
                              {"init", caffemodel.empty() ? "random" : fs::path(caffemodel).filename().string()},
                              {"layers_initialised", loaded},
                              {"iterations", o.iterations},
                              {"batch_triplets", o.batch},
                              {"lr", o.lr},
                              {"trunk_lr_mult", o.trunk_lr_mult},
                              {"weight_decay", o.weight_decay},
                              {"margin", o.margin},
                              {"optimizer", o.optimizer},
                              {"batch_negatives", o.batch_negatives},
                              {"augment", {{"photometric", o.augment.photometric}, {"geometric", o.augment.geometric}}},
                              {"seed", o.seed},
                              {"minutes", minutes}}},
                            {"validation", ValidationJson(val)},
                            {"validation_untrained", ValidationJson(untrained)}};
    if (fs::path(out).has_parent_path()) fs::create_directories(fs::path(out).parent_path());
    ExportModel(net, out, extra);
    std::fprintf(stderr, "wrote %s and %s\n", out.c_str(), revisit::inference::SidecarPathFor(out).c_str());
  } catch (const std::exception& e) {
    std::fprintf(stderr, "revisit-train: error: %s\n", e.what());
    return 1;
  }
  return 0;
}
