#include "train/frozen_trunk.h"

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <functional>
#include <random>
#include <stdexcept>

#include <opencv2/dnn.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "inference/describer.h"
#include "inference/image_decoder.h"
#include "train/onnx_export.h"

namespace revisit::train {

namespace F = torch::nn::functional;
namespace fs = std::filesystem;

FrozenTrunk MobileNetTrunk(const std::string& onnx_path, const std::string& layer) {
  FrozenTrunk t;
  t.onnx_path = onnx_path;
  t.layer = layer;
  t.input.architecture = "frozen_onnx_trunk";
  t.input.input_width = 160;
  t.input.input_height = 120;
  t.input.channel_order = "RGB";
  t.input.mean = {128, 128, 128};
  t.input.scale = 1.0f / 128;
  return t;
}

std::vector<int64_t> TrunkOutputShape(const FrozenTrunk& trunk, const std::string& layer_in) {
  const std::string& layer = layer_in.empty() ? trunk.layer : layer_in;
  cv::dnn::Net net = cv::dnn::readNet(trunk.onnx_path);
  const int size[] = {1, 3, trunk.input.input_height, trunk.input.input_width};
  net.setInput(cv::Mat(4, size, CV_32F, cv::Scalar(0)));
  cv::Mat out = net.forward(layer);
  if (out.dims != 4) throw std::runtime_error(layer + " is not a C x H x W feature map");
  return {out.size[1], out.size[2], out.size[3]};
}

void CheckPooling(const std::vector<int64_t>& shape, const FrozenTrunk& trunk) {
  if (shape.size() != 3) throw std::invalid_argument("trunk feature shape must be {C, H, W}");
  if (trunk.pool_h < 1 || trunk.pool_w < 1 || shape[1] % trunk.pool_h != 0 || shape[2] % trunk.pool_w != 0)
    throw std::invalid_argument("pooling " + std::to_string(trunk.pool_h) + "x" + std::to_string(trunk.pool_w) +
                                " does not tile the trunk's " + std::to_string(shape[1]) + "x" +
                                std::to_string(shape[2]) + " feature map");
}

torch::Tensor PoolFeatures(const torch::Tensor& features, const std::vector<int64_t>& shape, const FrozenTrunk& trunk) {
  CheckPooling(shape, trunk);
  if (trunk.pool_h == 1 && trunk.pool_w == 1) return features;
  if (shape[0] * shape[1] * shape[2] != features.size(1))
    throw std::invalid_argument("trunk feature shape does not match the cached features");
  torch::Tensor x = features.view({features.size(0), shape[0], shape[1], shape[2]});
  x = F::avg_pool2d(x, F::AvgPool2dFuncOptions({trunk.pool_h, trunk.pool_w}));
  return F::normalize(x.flatten(1), F::NormalizeFuncOptions().dim(1)).contiguous();
}

FeatureCache ComputeFeatures(const FrozenTrunk& trunk, const DataSet& data, const std::string& cache_dir, int copies,
                             const AugmentOptions& augment, uint64_t seed, int batch) {
  inference::ModelSpec spec = trunk.input;
  const bool raw = !trunk.tune_from.empty();  // fine-tuning: the raw tensor the trained nodes start from
  spec.output_layer = raw ? trunk.tune_from : trunk.layer;
  spec.descriptor_dim = 0;  // whatever the layer gives, flattened
  spec.l2_normalize = !raw;
  // OpenCV dnn, not XNNPACK: the cached features (and so the trained model) stay bit-identical
  // to those of earlier runs; the engines differ by about 1e-6.
  inference::Describer describer(trunk.onnx_path, spec, {inference::Engine::kOpenCv, 0});
  const int dim = describer.spec().descriptor_dim;

  struct Item {
    int r, t, i;
    const std::string* file;
    int copy;  // 0 = the image itself, 1.. = augmented copies
  };
  std::vector<Item> items;
  for (size_t r = 0; r < data.routes.size(); ++r) {
    const auto& route = data.routes[r];
    for (size_t t = 0; t < route.traversals.size(); ++t)
      for (int i = 0; i < static_cast<int>(route.traversals[t].files.size()); ++i) {
        const bool train = i >= route.train_begin && i < route.train_end;
        if (!train && !(i >= route.val_begin && i < route.val_end)) continue;
        for (int c = 0; c <= (train ? copies : 0); ++c)
          items.push_back(
              {static_cast<int>(r), static_cast<int>(t), i, &route.traversals[t].files[static_cast<size_t>(i)], c});
      }
  }
  FeatureCache cache;
  for (size_t k = 0; k < items.size(); ++k) {
    const auto key = std::make_tuple(items[k].r, items[k].t, items[k].i);
    if (items[k].copy == 0)
      cache.rows[key] = static_cast<int64_t>(k);
    else
      cache.copies[key].push_back(static_cast<int64_t>(k));
  }
  // Reuse features computed before for the same trunk, layer, input and images.
  nlohmann::json key = {{"trunk", fs::absolute(trunk.onnx_path).string()},
                        {"layer", spec.output_layer},
                        {"l2_normalize", spec.l2_normalize},
                        {"input", spec.ToJson()["input"]},
                        {"dim", dim},
                        {"copies", copies},
                        {"seed", seed},
                        {"augment", {augment.photometric, augment.geometric}}};
  for (const auto& it : items) key["files"].push_back(*it.file);
  const std::string key_path = cache_dir + "/features.json", tensor_path = cache_dir + "/features.pt";
  if (!cache_dir.empty() && fs::exists(key_path) && fs::exists(tensor_path)) {
    nlohmann::json old;
    std::ifstream(key_path) >> old;
    if (old == key) {
      torch::load(cache.features, tensor_path);
      std::fprintf(stderr, "features: %zu images (%d-d) reused from %s\n", items.size(), dim, tensor_path.c_str());
      return cache;
    }
  }
  cache.features = torch::empty({static_cast<int64_t>(items.size()), dim});
  const auto t0 = std::chrono::steady_clock::now();
  const size_t per = spec.InputFloats();
  for (size_t b = 0; b < items.size(); b += static_cast<size_t>(batch)) {
    const size_t n = std::min(items.size() - b, static_cast<size_t>(batch));
    std::vector<float> inputs(per * n);
    std::vector<const float*> ptrs;
    for (size_t k = 0; k < n; ++k) {
      const Item& it = items[b + k];
      std::string why;
      cv::Mat img = inference::ReadImageFile(*it.file, &why);
      if (img.empty()) throw std::runtime_error("cannot read " + why);
      if (it.copy == 0) {
        inference::Preprocess(img, describer.spec(), inputs.data() + k * per);
      } else {
        // Deterministic per image and copy, so that a cache rebuilt later holds the same rows.
        std::mt19937 rng(static_cast<uint32_t>(seed * 7919u + (b + k) * 104729u));
        cv::Mat stored;
        cv::resize(img, stored, cv::Size(spec.input_width * 11 / 10, spec.input_height * 11 / 10), 0, 0,
                   cv::INTER_AREA);
        inference::PreprocessResized(Augment(stored, spec.input_width, spec.input_height, augment, rng),
                                     describer.spec(), inputs.data() + k * per);
      }
      ptrs.push_back(inputs.data() + k * per);
    }
    cv::Mat d = describer.Describe(ptrs);
    std::memcpy(cache.features[static_cast<int64_t>(b)].data_ptr<float>(), d.ptr<float>(), d.total() * sizeof(float));
    if ((b / batch) % 50 == 0 || b + n == items.size()) {
      const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      std::fprintf(stderr, "features: %zu/%zu images (%d-d), %.1f images/s\n", b + n, items.size(), dim, (b + n) / s);
    }
  }
  if (!cache_dir.empty()) {
    fs::create_directories(cache_dir);
    torch::save(cache.features, tensor_path);
    std::ofstream(key_path) << key.dump() << "\n";
  }
  return cache;
}

LinearHead PcaHead(const FeatureCache& cache, const DataSet& data, int dim, float whiten_power) {
  // Training rows with per-row weights: every route counts as much as its "weight" says,
  // however many images it has.
  std::vector<int64_t> idx;
  std::vector<float> w;
  double total_weight = 0;
  for (size_t r = 0; r < data.routes.size(); ++r) {
    const auto& route = data.routes[r];
    std::vector<int64_t> rows;
    for (size_t t = 0; t < route.traversals.size(); ++t)
      for (int i = route.train_begin; i < route.train_end; ++i)
        rows.push_back(cache.Row(static_cast<int>(r), static_cast<int>(t), i));
    for (int64_t row : rows) {
      idx.push_back(row);
      w.push_back(static_cast<float>(route.weight / rows.size()));
    }
    total_weight += route.weight;
  }
  torch::Tensor X = cache.features.index_select(0, torch::tensor(idx));
  torch::Tensor W = torch::tensor(w).unsqueeze(1) / total_weight;  // [N, 1], sums to 1
  torch::Tensor mean = (X * W).sum(0);
  torch::Tensor Xw = (X - mean) * W.sqrt();  // covariance = Xw^T Xw
  const int64_t f = X.size(1);
  if (dim > f) throw std::invalid_argument("descriptor dim exceeds the trunk's feature size");
  // Randomised subspace iteration for the top `dim` eigenvectors (a dense eigendecomposition
  // of the F x F covariance takes minutes on two cores; this takes seconds).
  const int64_t k = std::min<int64_t>(f, dim + 64);
  torch::manual_seed(12345);
  torch::Tensor Q = std::get<0>(torch::linalg_qr(torch::randn({f, k})));
  for (int i = 0; i < 8; ++i) Q = std::get<0>(torch::linalg_qr(Xw.t().mm(Xw.mm(Q))));
  torch::Tensor Y = Xw.mm(Q);
  auto [evals_k, evecs_k] = torch::linalg_eigh(Y.t().mm(Y), "L");        // ascending
  torch::Tensor top = Q.mm(evecs_k).slice(1, k - dim, k).flip({1}).t();  // [dim, F], largest first
  torch::Tensor lambda = evals_k.slice(0, k - dim, k).flip({0}).clamp_min(evals_k.max().item<double>() * 1e-9);
  const double total_var = Xw.pow(2).sum().item<double>();
  torch::Tensor scale = lambda.pow(-whiten_power);
  scale = scale / scale[0];  // keep the first component's scale: only the relative weights matter
  LinearHead h;
  h.weight = (top * scale.unsqueeze(1)).contiguous();
  h.bias = (-h.weight.mv(mean)).contiguous();
  const double kept = lambda.sum().item<double>() / total_var;
  std::fprintf(stderr, "pca head: %d of %lld directions keep %.1f%% of the training variance; whitening power %.2f\n",
               dim, static_cast<long long>(f), 100 * kept, whiten_power);
  return h;
}

namespace {

torch::Tensor Describe(const LinearHead& head, const torch::Tensor& x) {
  return F::normalize(head.Apply(x), F::NormalizeFuncOptions().dim(1));
}

// The image or one of its augmented copies, uniformly.
int64_t SampleRow(const FeatureCache& cache, int r, int t, int i, std::mt19937& rng) {
  auto it = cache.copies.find({r, t, i});
  if (it == cache.copies.end() || it->second.empty()) return cache.Row(r, t, i);
  const size_t pick = std::uniform_int_distribution<size_t>(0, it->second.size())(rng);
  return pick == 0 ? cache.Row(r, t, i) : it->second[pick - 1];
}

double Mean(const std::vector<ValidationResult>& v) {
  double s = 0;
  for (const auto& r : v) s += r.recall_at_1;
  return v.empty() ? 0 : s / v.size();
}

void Print(const std::vector<ValidationResult>& v, int it) {
  for (const auto& r : v)
    std::fprintf(stderr, "  val it %d  %s %s->%s  R@1 %.3f (%d queries)\n", it, r.route.c_str(), r.reference.c_str(),
                 r.query.c_str(), r.recall_at_1, r.queries);
  std::fprintf(stderr, "  val it %d  mean R@1 %.3f\n", it, Mean(v));
}

}  // namespace

torch::Tensor TunedStretch::Features(const torch::Tensor& raw_rows) const {
  torch::Tensor x = blocks->Forward(raw_rows.view({raw_rows.size(0), from_shape[0], from_shape[1], from_shape[2]}));
  if (trunk.pool_h * trunk.pool_w > 1) x = F::avg_pool2d(x, F::AvgPool2dFuncOptions({trunk.pool_h, trunk.pool_w}));
  x = F::normalize(x.flatten(1), F::NormalizeFuncOptions().dim(1));
  return basis.weight.defined() ? basis.Apply(x) : x;
}

torch::Tensor TunedStretch::AllFeatures(const FeatureCache& cache) const {
  torch::NoGradGuard no_grad;
  std::vector<torch::Tensor> parts;
  for (int64_t b = 0; b < cache.features.size(0); b += 256)
    parts.push_back(Features(cache.features.slice(0, b, std::min(b + 256, cache.features.size(0)))));
  return torch::cat(parts);
}

namespace {

// Recall@1 of every validation pair; `describe` maps cache rows to descriptors.
std::vector<ValidationResult> ValidateRows(const std::function<torch::Tensor(const torch::Tensor&)>& describe,
                                           const FeatureCache& cache, const DataSet& data) {
  torch::NoGradGuard no_grad;
  std::vector<ValidationResult> out;
  for (size_t r = 0; r < data.routes.size(); ++r) {
    const auto& route = data.routes[r];
    if (route.val_end <= route.val_begin) continue;
    for (auto [ri, qi] : route.validation_pairs) {
      std::vector<int64_t> rr, qq;
      for (int i = route.val_begin; i < route.val_end; ++i) {
        rr.push_back(cache.Row(static_cast<int>(r), ri, i));
        qq.push_back(cache.Row(static_cast<int>(r), qi, i));
      }
      out.push_back(ScoreValidationPair(route, ri, qi, describe(torch::tensor(qq)), describe(torch::tensor(rr))));
    }
  }
  return out;
}

}  // namespace

std::vector<ValidationResult> ValidateHead(const LinearHead& head, const FeatureCache& cache, const DataSet& data) {
  return ValidateRows([&](const torch::Tensor& rows) { return Describe(head, cache.features.index_select(0, rows)); },
                      cache, data);
}

std::vector<ValidationResult> TrainHead(LinearHead& head, const FeatureCache& cache, const DataSet& data,
                                        const TrainOptions& o, bool keep_best, TunedStretch* tuned) {
  torch::Tensor W = head.weight.clone().set_requires_grad(true), b = head.bias.clone().set_requires_grad(true);
  // Rows of the cache -> the head's input: cached features, or the tuned stretch's output.
  auto inputs = [&](const torch::Tensor& rows) {
    torch::Tensor x = cache.features.index_select(0, rows);
    return tuned ? tuned->Features(x) : x;
  };
  auto validate = [&](const LinearHead& h) {
    return ValidateRows([&](const torch::Tensor& rows) { return Describe(h, inputs(rows)); }, cache, data);
  };
  std::vector<torch::optim::OptimizerParamGroup> groups;
  groups.emplace_back(std::vector<torch::Tensor>{W, b});
  if (tuned) {
    tuned->blocks->SetRequiresGrad(true);
    groups.emplace_back(tuned->blocks->Parameters());
  }
  // The pretrained weights train at trunk_lr_mult x lr and are not decayed: decay pulls them
  // toward zero, not toward the pretrained values (at Adam 1e-4 that wrecked Nordland in 1500
  // steps).
  const double trunk_lr = o.lr * o.trunk_lr_mult;
  std::unique_ptr<torch::optim::Optimizer> opt;
  // weight_decay adds wd*w to the gradient: the gradient of lambda*||w||^2 is 2*lambda*w.
  if (o.optimizer == "adam") {
    opt =
        std::make_unique<torch::optim::Adam>(groups, torch::optim::AdamOptions(o.lr).weight_decay(2 * o.weight_decay));
    if (tuned) static_cast<torch::optim::AdamOptions&>(opt->param_groups()[1].options()).lr(trunk_lr).weight_decay(0);
  } else {
    opt = std::make_unique<torch::optim::SGD>(
        groups, torch::optim::SGDOptions(o.lr).momentum(0.9).weight_decay(2 * o.weight_decay));
    if (tuned) static_cast<torch::optim::SGDOptions&>(opt->param_groups()[1].options()).lr(trunk_lr).weight_decay(0);
  }
  auto current = [&] { return LinearHead{W.detach().clone(), b.detach().clone()}; };
  std::vector<ValidationResult> best_val = validate(head);
  Print(best_val, 0);
  LinearHead best = head;
  std::map<std::string, torch::Tensor> best_blocks;
  if (tuned) best_blocks = tuned->blocks->Weights();
  double best_mean = Mean(best_val);
  const int B = o.batch;
  StepLog log(o, 0);
  std::vector<ValidationResult> last = best_val;
  for (int it = 1; it <= o.iterations; ++it) {
    std::mt19937 rng(static_cast<uint32_t>(o.seed * 1000003u + it));
    std::vector<ImageRef> refs(3 * B);
    std::vector<int64_t> rows(3 * B);
    for (int k = 0; k < B; ++k) {
      Triplet t = SampleTriplet(data, rng);
      const ImageRef rr[3] = {{t.route, t.anchor_traversal, t.anchor},
                              {t.route, t.positive_traversal, t.positive},
                              {t.route, t.negative_traversal, t.negative}};
      for (int j = 0; j < 3; ++j) {
        refs[j * B + k] = rr[j];
        rows[j * B + k] = SampleRow(cache, rr[j].route, rr[j].traversal, rr[j].frame, rng);
      }
    }
    torch::Tensor x = inputs(torch::tensor(rows));
    torch::Tensor e = F::normalize(torch::addmm(b, x, W.t()), F::NormalizeFuncOptions().dim(1));
    std::pair<torch::Tensor, double> lr = BatchLoss(data, refs, e, o.batch_negatives, o.margin);
    log.Step(*opt, lr, it);
    if ((o.val_every > 0 && it % o.val_every == 0) || it == o.iterations) {
      last = validate(current());
      Print(last, it);
      if (Mean(last) > best_mean) {
        best_mean = Mean(last);
        best_val = last;
        best = current();
        if (tuned) best_blocks = tuned->blocks->Weights();
      }
    }
  }
  if (tuned) tuned->blocks->SetRequiresGrad(false);
  if (keep_best) {
    head = best;
    if (tuned) tuned->blocks->SetWeights(best_blocks);
    std::fprintf(stderr, "keeping the head with the best mean validation R@1: %.3f\n", best_mean);
    return best_val;
  }
  head = current();
  return last;
}

void ExportFrozenTrunkModel(const FrozenTrunk& trunk, const LinearHead& head, const std::string& onnx_path,
                            const nlohmann::json& extra, const std::map<std::string, torch::Tensor>& tuned_weights) {
  ExportTruncatedWithHead(trunk.onnx_path, trunk.layer, head.weight, head.bias, onnx_path, trunk.pool_h, trunk.pool_w,
                          tuned_weights);
  inference::ModelSpec spec = trunk.input;
  spec.descriptor_dim = static_cast<int>(head.weight.size(0));
  spec.l2_normalize = true;
  WriteSidecar(spec, onnx_path, extra);
}

}  // namespace revisit::train
