// revisit-train: trains a descriptor network with triplets and exports ONNX + sidecar.
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>

#include <CLI/CLI.hpp>

#include "common/version.h"
#include "train/modes.h"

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

namespace {

// Every option's value. The defaults reproduce the shipped model (docs/model.md, "How to retrain
// it"; only --data and --threads 1 are to be given): frozen-trunk mode on MobileNet v2
// (TrunkModeOptions) with these training settings. TrainOptions' own defaults are the paper's,
// used with --arch (ApplyMode).
struct CommandLine {
  std::string data_path, out = "revisit-model.onnx";
  std::string compress_model;  // --compress-rerank: fit the second stage's projection only
  bool force = false, no_keep_best = false;
  int threads = 0;
  TrainOptions o = ShippedTraining();
  TrunkModeOptions t = ShippedTrunk();
  NetworkModeOptions n;

  static TrainOptions ShippedTraining() {
    TrainOptions o;
    o.iterations = 3000;
    o.batch = 32;
    o.lr = 1e-4f;
    o.optimizer = "adam";
    o.val_every = 250;
    return o;
  }
  static TrunkModeOptions ShippedTrunk() {
    TrunkModeOptions t;
    t.trunk_onnx = "../shared/models/mobilenet_v2_1.0/mobilenet_v2_1.0.onnx";
    return t;
  }
};

// The data, and network mode's network.
void AddDataAndNetworkOptions(CLI::App& app, CommandLine& cl) {
  app.add_option("--data", cl.data_path, "training data config (JSON; see docs/model.md, \"Data configs\")")
      ->required()
      ->check(CLI::ExistingFile);
  const TrainOptions paper;
  std::ostringstream arch_help;
  arch_help << "network mode, a whole network trained end to end instead of a head on --trunk-onnx: caffenet4 "
               "(the paper's) or squeezenet_fire2..9; the paper's settings then become the defaults of "
               "--iterations ("
            << paper.iterations << "), --batch (" << paper.batch << "), --lr (" << paper.lr << "), --optimizer ("
            << paper.optimizer << ") and --val-every (" << paper.val_every << ")";
  app.add_option("--arch", cl.n.arch_name, arch_help.str());
  app.add_option("--dim", cl.n.dim, "descriptor dimension")->capture_default_str();
  app.add_option("--init-prototxt", cl.n.prototxt, "Caffe deploy.prototxt to initialise from (layers matched by name)");
  app.add_option("--init-caffemodel", cl.n.caffemodel, "Caffe .caffemodel with the pretrained weights");
}

// The optimisation, in both modes.
void AddTrainingOptions(CLI::App& app, CommandLine& cl) {
  app.add_option("--iterations", cl.o.iterations, "optimiser steps")->capture_default_str();
  app.add_option("--batch", cl.o.batch, "triplets per step")->capture_default_str();
  app.add_option("--lr", cl.o.lr, "global learning rate")->capture_default_str();
  app.add_option("--trunk-lr-mult", cl.o.trunk_lr_mult,
                 "learning-rate multiplier of the pretrained layers; 0 freezes them")
      ->capture_default_str();
  app.add_option("--weight-decay", cl.o.weight_decay, "lambda of lambda*||w||^2")->capture_default_str();
  app.add_option("--margin", cl.o.margin, "beta of the ratio loss")->capture_default_str();
  app.add_option("--optimizer", cl.o.optimizer, "sgd (momentum 0.9) or adam")
      ->check(CLI::IsMember({"sgd", "adam"}))
      ->capture_default_str();
  app.add_option("--batch-negatives", cl.o.batch_negatives,
                 "use every other-place image of a batch as a negative (true/false)")
      ->capture_default_str();
  app.add_option("--aug-photometric", cl.o.augment.photometric, "photometric augmentation strength (0 = off)")
      ->capture_default_str();
  app.add_option("--aug-geometric", cl.o.augment.geometric, "geometric augmentation strength (0 = off)")
      ->capture_default_str();
  app.add_option("--seed", cl.o.seed, "random seed (initialisation, sampling, augmentation)")->capture_default_str();
  app.add_option("--threads", cl.threads, "LibTorch threads (0 = all cores)")->capture_default_str();
  app.add_option("--log-every", cl.o.log_every, "steps between progress lines")->capture_default_str();
  app.add_option("--val-every", cl.o.val_every, "steps between validations (0 = at the end only)")
      ->capture_default_str();
  app.add_option("--checkpoint-every", cl.o.checkpoint_every, "steps between checkpoints")->capture_default_str();
  app.add_option("--run-dir", cl.o.run_dir, "folder for checkpoints")->capture_default_str();
  app.add_flag("--resume", cl.n.resume, "continue from the checkpoint in --run-dir");
}

// Frozen-trunk mode's trunk, head and second stage.
void AddTrunkOptions(CLI::App& app, CommandLine& cl) {
  app.add_option("--trunk-onnx", cl.t.trunk_onnx,
                 "frozen-trunk mode: an ImageNet ONNX model (MobileNet v2 convention: RGB, (x-128)/128) whose "
                 "--trunk-layer output feeds a trained head (the default mode; with --arch unused)")
      ->capture_default_str();
  app.add_option("--trunk-layer", cl.t.trunk_layer, "frozen-trunk mode: the trunk's output layer (OpenCV name)")
      ->capture_default_str();
  app.add_option("--trunk-pool", cl.t.trunk_pool,
                 "frozen-trunk mode: average-pool the layer's output in HxW windows before the head (1x2 halves "
                 "the width: tolerance to lateral shifts)")
      ->check([](const std::string& v) {
        int h = 0, w = 0;
        return ParsePool(v, &h, &w) ? std::string() : "expected HxW with H, W >= 1, e.g. 1x2";
      })
      ->capture_default_str();
  app.add_option("--tune-from", cl.t.tune_from,
                 "frozen-trunk mode with --pca-dims: fine-tune the trunk's nodes after this tensor (e.g. "
                 "'onnx_node!t113') up to --trunk-layer, at --trunk-lr-mult x --lr; features are cached here");
  app.add_option("--head-init", cl.t.head_init,
                 "frozen-trunk mode without --pca-dims: pca (principal directions of the training features) or random")
      ->check(CLI::IsMember({"pca", "random"}))
      ->capture_default_str();
  app.add_option("--whiten", cl.t.whiten,
                 "frozen-trunk mode, pca init: eigenvalue^-POWER scaling (0 = plain PCA, 0.5 = whitening)")
      ->capture_default_str();
  app.add_option("--pca-dims", cl.t.pca_dims,
                 "frozen-trunk mode: train a --dim x N map on the top N principal directions instead of a full head "
                 "(0 = full head)")
      ->capture_default_str();
  app.add_option("--aug-copies", cl.t.aug_copies,
                 "frozen-trunk mode: augmented copies of each training image to describe and sample from "
                 "(--aug-photometric/--aug-geometric set their strength)")
      ->capture_default_str();
  app.add_flag("--keep-best", cl.t.keep_best,
               "frozen-trunk mode: export the head with the best validation R@1 seen (the default)");
  app.add_flag("--no-keep-best", cl.no_keep_best, "frozen-trunk mode: export the head of the last step");
  app.add_option("--rerank-layer", cl.t.rerank_layer,
                 "frozen-trunk mode: give the model a second stage for re-ranked search, this tensor of its graph "
                 "(sidecar block rerank; '' = none)")
      ->capture_default_str();
  app.add_option("--rerank-shortlist", cl.t.rerank_shortlist, "with --rerank-layer: nearest places revisitd re-ranks")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000));
  app.add_option("--rerank-weight", cl.t.rerank_weight,
                 "with --rerank-layer: the second stage's share of the fused score")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1.0));
  app.add_option("--rerank-keep", cl.t.rerank_keep,
                 "compress the second stage: keep this many principal channels at each position of the rerank "
                 "layer, fitted on the training images (sidecar field rerank.projection; 0 = the whole layer)")
      ->capture_default_str()
      ->check(CLI::Range(0, 4096));
  app.add_option("--rerank-subspaces", cl.t.rerank_subspaces,
                 "with --rerank-keep: product-quantise the kept channels in this many groups of 256 centroids "
                 "(one byte per group and position; must divide --rerank-keep; 0 = int8 values)")
      ->capture_default_str()
      ->check(CLI::Range(0, 4096));
  app.add_option("--compress-rerank", cl.compress_model,
                 "train nothing: copy this model to --out with its second stage compressed to --rerank-keep "
                 "channels, fitted on --data's training images (the way to compress a model already trained)");
  app.add_flag("--rerank-fit-all", cl.t.rerank_fit_all,
               "with --rerank-keep: fit on every image of --data's traversals, validation ranges included");
}

void AddOutputOptions(CLI::App& app, CommandLine& cl) {
  app.add_option("--out", cl.out,
                 "ONNX file to write; the sidecar goes beside it with .json (never models/default.onnx unless "
                 "named: that is the shipped model)")
      ->capture_default_str();
  app.add_flag("--force", cl.force, "overwrite --out (and its sidecar) if it exists");
}

// Network mode (--arch or --init-prototxt) takes the paper's settings where none were given, and
// frozen-trunk mode needs its trunk. Returns the exit status for a refused combination, else 0.
int ApplyMode(const CLI::App& app, CommandLine& cl) {
  if (cl.no_keep_best) cl.t.keep_best = false;
  const bool network_mode = app.count("--arch") > 0 || app.count("--init-prototxt") > 0;
  if (network_mode) {
    if (app.count("--trunk-onnx") > 0) {
      std::fprintf(stderr,
                   "revisit-train: error: --trunk-onnx (frozen-trunk mode) and --arch/--init-prototxt "
                   "(network mode) exclude each other\n");
      return 2;
    }
    const TrainOptions paper;
    cl.t.trunk_onnx.clear();
    if (app.count("--iterations") == 0) cl.o.iterations = paper.iterations;
    if (app.count("--batch") == 0) cl.o.batch = paper.batch;
    if (app.count("--lr") == 0) cl.o.lr = paper.lr;
    if (app.count("--optimizer") == 0) cl.o.optimizer = paper.optimizer;
    if (app.count("--val-every") == 0) cl.o.val_every = paper.val_every;
  } else if (cl.compress_model.empty() && !fs::exists(cl.t.trunk_onnx)) {
    std::fprintf(stderr,
                 "revisit-train: error: trunk %s not found: give --trunk-onnx FILE (an ImageNet ONNX model), or "
                 "--arch for network mode\n",
                 cl.t.trunk_onnx.c_str());
    return 2;
  }
  return 0;
}

// Neither --out nor its sidecar is overwritten without --force. Returns the exit status, 0 to go on.
int CheckOutput(const CommandLine& cl) {
  const fs::path sidecar = fs::path(cl.out).replace_extension(".json");
  for (const fs::path& existing : {fs::path(cl.out), sidecar}) {
    if (!cl.force && fs::exists(existing)) {
      std::fprintf(stderr, "revisit-train: error: %s exists; give another --out, or --force to overwrite it\n",
                   existing.string().c_str());
      return 2;
    }
  }
  return 0;
}

// Reads and checks the data config, then trains and exports in the mode chosen; the exit status.
int Run(CommandLine& cl) {
  TrainOptions& o = cl.o;
  TrunkModeOptions& t = cl.t;
  try {
    torch::set_num_threads(cl.threads > 0 ? cl.threads : static_cast<int>(std::thread::hardware_concurrency()));
    torch::manual_seed(o.seed);
    nlohmann::json config;
    {
      std::ifstream in(cl.data_path);
      try {
        in >> config;
      } catch (const std::exception& e) {
        throw std::runtime_error(cl.data_path + " is not valid JSON: " + e.what());
      }
    }
    // Validate everything before spending time.
    DataSet data = ReadDataConfig(config, fs::path(cl.data_path).parent_path().string());
    size_t n_images = 0;
    for (auto& r : data.routes)
      for (auto& tr : r.traversals) n_images += tr.files.size();
    std::fprintf(stderr, "data: %zu routes, %zu images; loading...\n", data.routes.size(), n_images);
    t.dim = cl.n.dim;  // --dim serves both modes
    if (!cl.compress_model.empty())
      RunCompressRerank(cl.compress_model, t.rerank_keep, t.rerank_subspaces, t.rerank_fit_all, cl.threads, data,
                        cl.out);
    else if (!t.trunk_onnx.empty())
      RunTrunkMode(t, o, data, config, cl.out);
    else
      RunNetworkMode(cl.n, o, data, config, cl.out);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "revisit-train: error: %s\n", e.what());
    return 1;
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  EnsureEnvironment(argv);
  CLI::App app{
      "revisit-train: train an appearance-invariant place descriptor with triplets (ratio loss), "
      "then export it as ONNX plus the JSON sidecar revisitd reads."};
  app.set_version_flag("--version", REVISIT_VERSION);
  CommandLine cl;
  AddDataAndNetworkOptions(app, cl);
  AddTrainingOptions(app, cl);
  AddTrunkOptions(app, cl);
  AddOutputOptions(app, cl);
  CLI11_PARSE(app, argc, argv);
  if (int status = ApplyMode(app, cl)) return status;
  if (int status = CheckOutput(cl)) return status;
  return Run(cl);
}
