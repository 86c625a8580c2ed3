#include "train/rerank_compress.h"

#include <algorithm>
#include <cstdio>
#include <fstream>
#include <stdexcept>

#include <opencv2/dnn.hpp>
#include <opencv2/imgcodecs.hpp>

#include "index/rerank_projection.h"
#include "inference/describer.h"
#include "inference/model_spec.h"

namespace revisit::train {

namespace {

// The layer's channel count: dimension 1 of its N x C x H x W output for one zero image.
int LayerChannels(const std::string& onnx_path, const inference::ModelSpec& spec, const std::string& layer) {
  cv::dnn::Net net = cv::dnn::readNet(onnx_path);
  std::vector<float> zero(spec.InputFloats(), 0.0f);
  net.setInput(cv::Mat(std::vector<int>{1, 3, spec.input_height, spec.input_width}, CV_32F, zero.data()));
  const cv::Mat out = net.forward(layer);
  if (out.dims != 4 || out.size[0] != 1)
    throw std::runtime_error("rerank layer " + layer + " is not an N x C x H x W map (" + std::to_string(out.dims) +
                             " dimensions); a channel projection needs one");
  return out.size[1];
}

// k-means (OpenCV, k-means++ seeds, a fixed seed) of each group of the projected values over a
// seeded sample of positions of the training images.
void FitCodebooks(const cv::Mat& layers, int layer_dim, const RerankCompressOptions& o,
                  index::ChannelProjection* projection) {
  if (projection->keep % o.subspaces != 0)
    throw std::runtime_error("--rerank-subspaces must divide --rerank-keep (" + std::to_string(projection->keep) + ")");
  const int positions = layer_dim / projection->channels, width = projection->keep / o.subspaces;
  const int out_dim = projection->OutputDim(layer_dim);
  std::vector<std::pair<int, int>> picks;  // (row, position)
  for (int row = 0; row < layers.rows; ++row)
    for (int p = 0; p < positions; ++p) picks.emplace_back(row, p);
  cv::RNG rng(20261224);
  for (size_t i = picks.size(); i > 1; --i) std::swap(picks[i - 1], picks[static_cast<size_t>(rng.uniform(0, int(i)))]);
  if (picks.size() > static_cast<size_t>(o.kmeans_vectors)) picks.resize(static_cast<size_t>(o.kmeans_vectors));
  std::sort(picks.begin(), picks.end());
  if (picks.size() < static_cast<size_t>(index::ChannelProjection::kCentroids))
    throw std::runtime_error("too few training vectors for " + std::to_string(index::ChannelProjection::kCentroids) +
                             " centroids");
  std::vector<cv::Mat> samples;
  for (int m = 0; m < o.subspaces; ++m) samples.emplace_back(static_cast<int>(picks.size()), width, CV_32F);
  std::vector<float> projected(static_cast<size_t>(out_dim));
  int last_row = -1;
  for (size_t k = 0; k < picks.size(); ++k) {
    const auto [row, p] = picks[k];
    if (row != last_row) {
      projection->Apply(layers.ptr<float>(row), layer_dim, projected.data());
      last_row = row;
    }
    for (int m = 0; m < o.subspaces; ++m)
      for (int j = 0; j < width; ++j)
        samples[static_cast<size_t>(m)].at<float>(static_cast<int>(k), j) =
            projected[static_cast<size_t>(m + j * o.subspaces) * positions + p];
  }
  projection->subspaces = o.subspaces;
  projection->codebooks.assign(static_cast<size_t>(index::ChannelProjection::kCentroids) * projection->keep, 0.0f);
  double total_error = 0, total_energy = 0;
  for (int m = 0; m < o.subspaces; ++m) {
    cv::theRNG().state = 1234 + static_cast<uint64_t>(m);
    cv::Mat labels, centres;
    const double error = cv::kmeans(samples[static_cast<size_t>(m)], index::ChannelProjection::kCentroids, labels,
                                    cv::TermCriteria(cv::TermCriteria::COUNT | cv::TermCriteria::EPS, 30, 1e-6), 1,
                                    cv::KMEANS_PP_CENTERS, centres);
    total_error += error;
    total_energy += cv::norm(samples[static_cast<size_t>(m)], cv::NORM_L2SQR);
    std::copy(centres.ptr<float>(), centres.ptr<float>() + centres.total(),
              projection->codebooks.begin() + static_cast<std::ptrdiff_t>(m) * index::ChannelProjection::kCentroids * width);
  }
  std::fprintf(stderr, "rerank codebooks: %d groups of %d values, k-means on %zu vectors: %.4f of the energy left as error\n",
               o.subspaces, width, picks.size(), total_energy > 0 ? total_error / total_energy : 0.0);
}

}  // namespace

void AddRerankProjectionToSidecar(const std::string& onnx_path, const DataSet& data, const RerankCompressOptions& o) {
  const std::string sidecar = inference::SidecarPathFor(onnx_path);
  const inference::ModelSpec spec = inference::ModelSpec::Load(sidecar);
  if (!spec.rerank) throw std::runtime_error(sidecar + " has no rerank block: there is no second stage to compress");
  inference::ModelSpec layer_spec = spec;
  layer_spec.rerank = spec.rerank->Uncompressed();
  const int layer_dim = layer_spec.rerank->dim;
  const int channels = LayerChannels(onnx_path, spec, spec.rerank->layer);
  if (o.keep < 1 || o.keep > channels)
    throw std::runtime_error("--rerank-keep must be 1.." + std::to_string(channels) + " (the channels of " +
                             spec.rerank->layer + ")");
  if (layer_dim % channels != 0)
    throw std::runtime_error("rerank layer " + spec.rerank->layer + " has " + std::to_string(layer_dim) +
                             " floats, not a whole number of " + std::to_string(channels) + "-channel positions");

  inference::Describer describer(onnx_path, layer_spec, {inference::Engine::kAuto, o.threads});
  index::ChannelCovariance covariance(channels);
  nlohmann::json routes = nlohmann::json::array();
  size_t images = 0;
  std::vector<std::vector<float>> inputs;
  std::vector<cv::Mat> layers;  // kept for k-means
  auto flush = [&] {
    if (inputs.empty()) return;
    std::vector<const float*> ptrs;
    for (const auto& in : inputs) ptrs.push_back(in.data());
    cv::Mat layer;
    describer.Describe(ptrs, &layer);
    for (int i = 0; i < layer.rows; ++i) covariance.Add(layer.ptr<float>(i), layer_dim);
    if (o.subspaces > 0) layers.push_back(layer.clone());
    inputs.clear();
  };
  for (const RouteData& route : data.routes) {
    size_t route_images = 0;
    for (const TraversalData& traversal : route.traversals) {
      const int total = static_cast<int>(traversal.files.size());
      const int begin = o.all_images ? 0 : std::max(route.train_begin, 0);
      const int end = o.all_images ? total : std::min(route.train_end, total);
      for (int i = begin; i < end; ++i) {
        const cv::Mat image = cv::imread(traversal.files[static_cast<size_t>(i)], cv::IMREAD_COLOR);
        if (image.empty()) throw std::runtime_error("cannot read image " + traversal.files[static_cast<size_t>(i)]);
        inputs.emplace_back(spec.InputFloats());
        inference::Preprocess(image, spec, inputs.back().data());
        if (static_cast<int>(inputs.size()) >= std::max(o.batch, 1)) flush();
        ++route_images;
      }
    }
    flush();
    routes.push_back({{"name", route.name}, {"images", route_images}, {"frames", o.all_images ? nlohmann::json("all") : nlohmann::json({route.train_begin, route.train_end})}});
    images += route_images;
  }
  double retained = 0;
  index::ChannelProjection projection = covariance.Fit(o.keep, &retained);
  if (o.subspaces > 0) {
    cv::Mat all;
    cv::vconcat(layers, all);
    std::vector<cv::Mat>().swap(layers);
    FitCodebooks(all, layer_dim, o, &projection);
  }
  std::fprintf(stderr, "rerank projection: %d of %d channels at %d positions (%d floats), %.4f of the variance, "
               "fitted on %zu images\n", o.keep, channels, layer_dim / channels, projection.OutputDim(layer_dim),
               retained, images);

  nlohmann::json j = spec.ToJson();
  nlohmann::json& r = j["rerank"];
  r["dim"] = projection.OutputDim(layer_dim);
  r["projection"] = {{"kind", "channel_pca"},
                     {"layer_dim", layer_dim},
                     {"channels", channels},
                     {"keep", o.keep},
                     {"positions", layer_dim / channels},
                     {"retained_variance", retained},
                     {"fitted_on", {{"routes", routes}, {"images", images}, {"data", data.description.is_object() ? data.description.value("comment", "") : std::string()}}},
                     {"fitted_by", "revisit-train --rerank-keep " + std::to_string(o.keep)},
                     {"matrix", projection.matrix}};
  if (projection.Quantised()) {
    r["projection"]["subspaces"] = projection.subspaces;
    r["projection"]["codebooks"] = projection.codebooks;
  }
  // A calibration of the fused scores holds for the second stage it was fitted on, not this one.
  if (j.contains("confidence")) {
    j.erase("confidence");
    std::fprintf(stderr, "rerank projection: the sidecar's confidence block was fitted on the uncompressed second "
                 "stage and is dropped (refit it: eval/fit_confidence.py, docs/model.md)\n");
  }
  inference::ModelSpec::FromJson(j);  // what revisitd will read must parse
  std::ofstream out(sidecar, std::ios::trunc);
  if (!out) throw std::runtime_error("cannot write sidecar " + sidecar);
  out << j.dump(2) << "\n";
}

}  // namespace revisit::train
