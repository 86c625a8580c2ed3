#include "train/modes.h"

#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <map>

#include "train/frozen_trunk.h"
#include "train/net.h"
#include "train/onnx_export.h"
#include "train/rerank_compress.h"

namespace revisit::train {

namespace fs = std::filesystem;

bool ParsePool(const std::string& v, int* h, int* w) {
  char x = 0, rest = 0;
  return std::sscanf(v.c_str(), "%d%c%d%c", h, &x, w, &rest) == 3 && x == 'x' && *h >= 1 && *w >= 1;
}

nlohmann::json Training(const nlohmann::json& config, const TrainOptions& o, double minutes,
                        const nlohmann::json& mode_fields) {
  nlohmann::json j = {{"data", config},
                      {"iterations", o.iterations},
                      {"batch_triplets", o.batch},
                      {"lr", o.lr},
                      {"weight_decay", o.weight_decay},
                      {"margin", o.margin},
                      {"optimizer", o.optimizer},
                      {"batch_negatives", o.batch_negatives},
                      {"seed", o.seed},
                      {"minutes", minutes}};
  j.update(mode_fields);
  return j;
}

void RunTrunkMode(const TrunkModeOptions& t, const TrainOptions& o, const DataSet& data, const nlohmann::json& config,
                  const std::string& out) {
  const auto t0 = std::chrono::steady_clock::now();
  FrozenTrunk trunk = MobileNetTrunk(t.trunk_onnx, t.trunk_layer);
  ParsePool(t.trunk_pool, &trunk.pool_h, &trunk.pool_w);
  const bool pooled = trunk.pool_h * trunk.pool_w > 1;
  trunk.tune_from = t.tune_from;
  if (!t.tune_from.empty() && t.pca_dims <= 0) throw std::runtime_error("--tune-from needs --pca-dims");
  // Pooling and the nodes to fine-tune are checked before the features are computed.
  std::vector<int64_t> shape;
  if (pooled || !t.tune_from.empty()) {
    shape = TrunkOutputShape(trunk);
    CheckPooling(shape, trunk);
  }
  // So is the second stage's compression, which is fitted only after training.
  if (!t.rerank_layer.empty() && t.rerank_keep > 0) {
    const std::vector<int64_t> rerank_shape = TrunkOutputShape(trunk, t.rerank_layer);
    if (t.rerank_keep > rerank_shape.at(0))
      throw std::runtime_error("--rerank-keep must be 1.." + std::to_string(rerank_shape.at(0)) + " (the channels of " +
                               t.rerank_layer + ")");
    if (t.rerank_subspaces > 0 && t.rerank_keep % t.rerank_subspaces != 0)
      throw std::runtime_error("--rerank-subspaces must divide --rerank-keep");
  }
  std::unique_ptr<OnnxBlocks> blocks;
  TunedStretch tuned;
  if (!t.tune_from.empty()) {
    blocks = std::make_unique<OnnxBlocks>(t.trunk_onnx, t.tune_from, t.trunk_layer);
    tuned = {blocks.get(), TrunkOutputShape(trunk, t.tune_from), trunk, {}};
    std::fprintf(stderr, "fine-tuning %zu nodes (%s) from %s to %s, %lld weights, at %g x lr\n", blocks->size(),
                 blocks->Describe().c_str(), t.tune_from.c_str(), t.trunk_layer.c_str(),
                 static_cast<long long>(blocks->WeightCount()), o.trunk_lr_mult);
  }
  FeatureCache cache = ComputeFeatures(trunk, data, o.run_dir, t.aug_copies, o.augment, o.seed);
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
  if (t.pca_dims > 0) {
    // Train a t.dim x t.pca_dims map on the fixed principal subspace (far fewer parameters than
    // a full t.dim x F head), starting from "keep the first t.dim directions".
    if (t.pca_dims < t.dim) throw std::runtime_error("--pca-dims must be at least --t.dim");
    LinearHead basis = PcaHead(at_layer, data, t.pca_dims, t.whiten);
    FeatureCache projected{basis.Apply(at_layer.features).detach(), cache.rows, cache.copies};
    LinearHead map{torch::eye(t.dim, t.pca_dims), torch::zeros({t.dim})};
    untrained = ValidateHead(map, projected, data);
    if (blocks) {
      // The subspace stays fixed while the nodes before it train on the raw cache.
      tuned.basis = basis;
      val = TrainHead(map, cache, data, o, t.keep_best, &tuned);
    } else {
      val = TrainHead(map, projected, data, o, t.keep_best);
    }
    head = {map.weight.mm(basis.weight), map.weight.mv(basis.bias) + map.bias};
  } else {
    if (t.head_init == "pca") {
      head = PcaHead(at_layer, data, t.dim, t.whiten);
    } else {
      const double bound = 1.0 / std::sqrt(static_cast<double>(f));
      head = {torch::rand({t.dim, f}) * 2 * bound - bound, torch::rand({t.dim}) * 2 * bound - bound};
    }
    untrained = ValidateHead(head, at_layer, data);
    val = TrainHead(head, at_layer, data, o, t.keep_best);
  }
  const double minutes = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() / 60;
  nlohmann::json extra = {
      {"trained_by", "revisit-train"},
      {"architecture_detail", std::string(blocks ? "" : "frozen ") + fs::path(t.trunk_onnx).filename().string() +
                                  (blocks ? " fine-tuned after " + t.tune_from : std::string()) + " up to " +
                                  t.trunk_layer + (pooled ? ", average-pooled " + t.trunk_pool : std::string()) + " (" +
                                  std::to_string(f) + " features), L2-normalised, fc to " + std::to_string(t.dim)},
      {"training", Training(config, o, minutes,
                            {{"mode", blocks ? "tuned_trunk" : "frozen_trunk"},
                             {"trunk", fs::path(t.trunk_onnx).filename().string()},
                             {"trunk_layer", t.trunk_layer},
                             {"trunk_pool", {trunk.pool_h, trunk.pool_w}},
                             {"tune_from", blocks ? nlohmann::json(t.tune_from) : nlohmann::json(nullptr)},
                             {"trunk_lr_mult", blocks ? nlohmann::json(o.trunk_lr_mult) : nlohmann::json(nullptr)},
                             {"head_init", t.pca_dims > 0 ? std::string("pca subspace + trained map") : t.head_init},
                             {"pca_dims", t.pca_dims},
                             {"whiten", t.whiten},
                             {"keep_best", t.keep_best},
                             {"augment", t.aug_copies == 0 ? nlohmann::json("none")
                                                           : nlohmann::json({{"copies", t.aug_copies},
                                                                             {"photometric", o.augment.photometric},
                                                                             {"geometric", o.augment.geometric}})}})},
      {"validation", ValidationJson(val)},
      {"validation_head_init", ValidationJson(untrained)}};
  trunk.input.architecture = std::string(blocks ? "tuned_onnx_trunk:" : "frozen_onnx_trunk:") +
                             fs::path(t.trunk_onnx).stem().string() + ":" + t.trunk_layer +
                             (pooled ? ":avgpool" + t.trunk_pool : std::string()) +
                             (blocks ? ":tuned_after:" + t.tune_from : std::string());
  if (fs::path(out).has_parent_path()) fs::create_directories(fs::path(out).parent_path());
  ExportFrozenTrunkModel(trunk, head, out, extra, blocks ? blocks->Weights() : std::map<std::string, torch::Tensor>{});
  if (!t.rerank_layer.empty())
    AddRerankToSidecar(out, t.rerank_layer, t.rerank_shortlist, t.rerank_weight,
                       {{"what", t.rerank_layer + " of the exported graph, flattened and L2-normalised"}});
  if (!t.rerank_layer.empty() && t.rerank_keep > 0)
  {
    RerankCompressOptions c;
    c.keep = t.rerank_keep;
    c.subspaces = t.rerank_subspaces;
    c.all_images = t.rerank_fit_all;
    AddRerankProjectionToSidecar(out, data, c);
  }
  std::fprintf(stderr, "wrote %s and %s\n", out.c_str(), revisit::inference::SidecarPathFor(out).c_str());
}

void RunCompressRerank(const std::string& model, int keep, int subspaces, bool all_images, int threads,
                       const DataSet& data, const std::string& out) {
  if (keep < 1) throw std::runtime_error("--compress-rerank needs --rerank-keep K (channels kept per position)");
  if (fs::path(out).has_parent_path()) fs::create_directories(fs::path(out).parent_path());
  if (fs::weakly_canonical(model) != fs::weakly_canonical(out))
    fs::copy_file(model, out, fs::copy_options::overwrite_existing);
  const std::string sidecar = inference::SidecarPathFor(out);
  if (fs::weakly_canonical(inference::SidecarPathFor(model)) != fs::weakly_canonical(sidecar))
    fs::copy_file(inference::SidecarPathFor(model), sidecar, fs::copy_options::overwrite_existing);
  RerankCompressOptions o;
  o.keep = keep;
  o.subspaces = subspaces;
  o.all_images = all_images;
  o.threads = threads;
  AddRerankProjectionToSidecar(out, data, o);
  std::fprintf(stderr, "wrote %s and %s\n", out.c_str(), sidecar.c_str());
}

void RunNetworkMode(const NetworkModeOptions& n, const TrainOptions& o, DataSet& data, const nlohmann::json& config,
                    const std::string& out) {
  Architecture arch = MakeArchitecture(n.arch_name, n.dim);
  const int store_w = arch.spec.input_width * 11 / 10, store_h = arch.spec.input_height * 11 / 10;
  LoadImages(data, store_w, store_h);
  DescriptorNet net(arch);
  std::vector<std::string> loaded;
  if (!n.caffemodel.empty()) {
    if (n.prototxt.empty()) throw std::runtime_error("--init-caffemodel needs --init-prototxt");
    loaded = LoadCaffe(net, n.prototxt, n.caffemodel);
    if (loaded.empty())
      throw std::runtime_error("no layer of " + n.caffemodel + " matches architecture " + n.arch_name);
    std::fprintf(stderr, "initialised %zu layers from %s\n", loaded.size(), n.caffemodel.c_str());
  }
  const auto t0 = std::chrono::steady_clock::now();
  std::vector<ValidationResult> untrained;
  if (!n.resume) untrained = Validate(net, data);
  auto val = Train(net, data, o, n.resume);
  const double minutes = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() / 60;
  nlohmann::json extra = {
      {"trained_by", "revisit-train"},
      {"training",
       Training(config, o, minutes,
                {{"init", n.caffemodel.empty() ? "random" : fs::path(n.caffemodel).filename().string()},
                 {"layers_initialised", loaded},
                 {"trunk_lr_mult", o.trunk_lr_mult},
                 {"augment", {{"photometric", o.augment.photometric}, {"geometric", o.augment.geometric}}}})},
      {"validation", ValidationJson(val)},
      {"validation_untrained", ValidationJson(untrained)}};
  if (fs::path(out).has_parent_path()) fs::create_directories(fs::path(out).parent_path());
  ExportModel(net, out, extra);
  std::fprintf(stderr, "wrote %s and %s\n", out.c_str(), revisit::inference::SidecarPathFor(out).c_str());
}

}  // namespace revisit::train
