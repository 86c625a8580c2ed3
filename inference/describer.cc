#include "inference/describer.h"

#include <algorithm>
#include <cmath>
#include <fstream>
#include <stdexcept>

#include <opencv2/core/utility.hpp>

#include "common/sha256.h"
#ifdef REVISIT_HAVE_XNNPACK
#include "inference/onnx_graph.h"
#include "inference/xnn_network.h"
#endif

namespace revisit::inference {

namespace {
std::string DirOf(const std::string& path) {
  auto slash = path.find_last_of('/');
  return slash == std::string::npos ? std::string(".") : path.substr(0, slash);
}
bool EndsWith(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}
}  // namespace

Engine ParseEngine(const std::string& name) {
  if (name == "auto") return Engine::kAuto;
  if (name == "xnnpack") return Engine::kXnnpack;
  if (name == "opencv") return Engine::kOpenCv;
  throw std::invalid_argument("unknown inference engine '" + name + "' (auto, xnnpack or opencv)");
}

std::string EngineName(Engine engine) {
  switch (engine) {
    case Engine::kAuto: return "auto";
    case Engine::kXnnpack: return "xnnpack";
    case Engine::kOpenCv: return "opencv";
  }
  return "?";
}

#ifndef REVISIT_HAVE_XNNPACK
class XnnNetwork {};  // built without XNNPACK: the pointer stays empty
#endif

Describer::~Describer() = default;

Describer::Describer(const ModelFiles& files, const DescriberOptions& options) : options_(options) {
  const std::string sidecar = files.sidecar_path.empty() ? SidecarPathFor(files.model_path) : files.sidecar_path;
  spec_ = ModelSpec::Load(sidecar);
  Load(files.model_path, DirOf(sidecar), sidecar);
}

Describer::Describer(const std::string& model_path, const ModelSpec& spec, const DescriberOptions& options)
    : spec_(spec), options_(options) {
  Load(model_path, DirOf(model_path), "the caller");
}

void Describer::Load(const std::string& model_path, const std::string& prototxt_dir, const std::string& described_by) {
  if (!std::ifstream(model_path)) throw std::runtime_error("cannot open model file " + model_path);
  try {
    if (EndsWith(model_path, ".caffemodel")) {
      if (spec_.prototxt.empty()) throw std::runtime_error("a Caffe model needs its \"prototxt\" (deploy file)");
      std::string proto = spec_.prototxt[0] == '/' ? spec_.prototxt : prototxt_dir + "/" + spec_.prototxt;
      net_ = cv::dnn::readNetFromCaffe(proto, model_path);
    } else {
      net_ = cv::dnn::readNet(model_path);
    }
  } catch (const cv::Exception& e) {
    throw std::runtime_error("OpenCV dnn cannot load " + model_path + ": " + e.what());
  }
  if (net_.empty()) throw std::runtime_error("OpenCV dnn loaded an empty network from " + model_path);
  net_.setPreferableBackend(cv::dnn::DNN_BACKEND_OPENCV);
  net_.setPreferableTarget(cv::dnn::DNN_TARGET_CPU);
  if (!spec_.output_layer.empty() && net_.getLayerId(spec_.output_layer) < 0) {
    throw std::runtime_error("model " + model_path + " has no layer '" + spec_.output_layer + "' named as output by " +
                             described_by);
  }
  if (spec_.rerank && net_.getLayerId(spec_.rerank->layer) < 0)
    throw std::runtime_error("model " + model_path + " has no layer '" + spec_.rerank->layer +
                             "' named as rerank.layer by " + described_by);
  std::vector<float> zero(spec_.InputFloats(), 0.0f);
  try {
    if (spec_.descriptor_dim <= 0) {
      net_.setInput(cv::Mat(std::vector<int>{1, 3, spec_.input_height, spec_.input_width}, CV_32F, zero.data()));
      cv::Mat out = spec_.output_layer.empty() ? net_.forward() : net_.forward(spec_.output_layer);
      spec_.descriptor_dim = static_cast<int>(out.total());
    }
    cv::Mat rerank;
    ForwardOpenCv({zero.data()}, &rerank);
  } catch (const cv::Exception& e) {
    throw std::runtime_error("model " + model_path + " does not accept the " + std::to_string(spec_.input_width) + "x" +
                             std::to_string(spec_.input_height) + " input " + described_by + " states: " + e.what());
  }
  if (options_.engine != Engine::kOpenCv) LoadXnnpack(model_path);
}

void Describer::LoadXnnpack(const std::string& model_path) {
  const bool required = options_.engine == Engine::kXnnpack || !options_.int8_calibration.empty();
#ifdef REVISIT_HAVE_XNNPACK
  try {
    if (!EndsWith(model_path, ".onnx")) throw std::runtime_error("XNNPACK runs ONNX models only");
    const int threads = options_.threads > 0 ? options_.threads : cv::getNumThreads();
    const OnnxGraph graph = OnnxGraph::Read(model_path);
    const std::string extra = spec_.rerank ? spec_.rerank->layer : "";
    auto xnn =
        std::make_unique<XnnNetwork>(graph, spec_.output_layer, spec_.input_height, spec_.input_width, threads, extra);
    if (spec_.rerank && xnn->extra_floats() != static_cast<size_t>(spec_.rerank->layer_dim))
      throw std::runtime_error("XNNPACK computes " + std::to_string(xnn->extra_floats()) +
                               " rerank floats, the sidecar " + std::to_string(spec_.rerank->layer_dim));
    if (xnn->output_floats() != static_cast<size_t>(spec_.descriptor_dim))
      throw std::runtime_error("XNNPACK computes " + std::to_string(xnn->output_floats()) + " floats, OpenCV " +
                               std::to_string(spec_.descriptor_dim));
    // The same inputs through both engines, as a batch of three: images (a gradient, stripes,
    // noise; 0..255) through the model's own preprocessing, so that every value range its layers
    // see (clip bounds included) is exercised, and the host part runs on several rows.
    std::vector<std::vector<float>> probes(3, std::vector<float>(spec_.InputFloats()));
    cv::RNG rng(12345);
    for (int k = 0; k < 3; ++k) {
      cv::Mat img(spec_.input_height * 2, spec_.input_width * 2, CV_8UC3);
      for (int y = 0; y < img.rows; ++y)
        for (int x = 0; x < img.cols; ++x) {
          const int v = k == 0 ? 255 * x / img.cols : k == 1 ? ((x / 7 + y / 5) % 2) * 255 : rng.uniform(0, 256);
          img.at<cv::Vec3b>(y, x) = cv::Vec3b(cv::saturate_cast<uchar>(v), cv::saturate_cast<uchar>(255 - v),
                                              cv::saturate_cast<uchar>(y * 255 / img.rows));
        }
      Preprocess(img, spec_, probes[static_cast<size_t>(k)].data());
    }
    const std::vector<const float*> ptrs{probes[0].data(), probes[1].data(), probes[2].data()};
    cv::Mat want_rerank;
    const cv::Mat want = ForwardOpenCv(ptrs, &want_rerank);
    // The largest difference of a network's outputs on the probes from OpenCV's.
    const auto difference = [&](XnnNetwork& net) {
      cv::Mat got(3, spec_.descriptor_dim, CV_32F);
      cv::Mat got_rerank(3, spec_.rerank ? spec_.rerank->layer_dim : 1, CV_32F);
      net.Forward(ptrs, got.ptr<float>(), spec_.rerank ? got_rerank.ptr<float>() : nullptr);
      got = Finish(got, 3);
      double scale = 1.0;
      if (!spec_.l2_normalize) cv::minMaxLoc(cv::abs(want), nullptr, &scale);
      float d = static_cast<float>(cv::norm(want, got, cv::NORM_INF) / std::max(scale, 1e-12));
      if (spec_.rerank) {
        NormalizeRows(&got_rerank);
        d = std::max(d, static_cast<float>(cv::norm(want_rerank, got_rerank, cv::NORM_INF)));
      }
      return d;
    };
    engine_difference_ = difference(*xnn);
    if (!(engine_difference_ <= kEngineTolerance))
      throw std::runtime_error("XNNPACK's output differs from OpenCV's by " + std::to_string(engine_difference_));
    if (!options_.int8_calibration.empty()) {
      std::vector<std::vector<float>> cal(options_.int8_calibration.size(), std::vector<float>(spec_.InputFloats()));
      std::vector<const float*> cal_ptrs;
      for (size_t k = 0; k < cal.size(); ++k) {
        Preprocess(options_.int8_calibration[k], spec_, cal[k].data());
        cal_ptrs.push_back(cal[k].data());
      }
      const XnnNetwork::TensorRanges ranges =
          XnnNetwork::Calibrate(graph, spec_.output_layer, spec_.input_height, spec_.input_width, cal_ptrs, extra);
      xnn = std::make_unique<XnnNetwork>(graph, spec_.output_layer, spec_.input_height, spec_.input_width, threads,
                                         extra, &ranges);
      engine_difference_ = difference(*xnn);  // measured, not held to kEngineTolerance
    }
    xnn_ = std::move(xnn);
  } catch (const std::exception& e) {
    if (required) throw std::runtime_error("engine xnnpack cannot run " + model_path + ": " + e.what());
    fallback_reason_ = e.what();
  }
#else
  if (required) throw std::runtime_error("this build has no XNNPACK (libxnnpack-dev was not found at configure time)");
  fallback_reason_ = "this build has no XNNPACK";
#endif
}

bool Describer::int8() const {
#ifdef REVISIT_HAVE_XNNPACK
  if (xnn_) return xnn_->int8();
#endif
  return false;
}

int64_t Describer::macs_per_image() const {
#ifdef REVISIT_HAVE_XNNPACK
  if (xnn_) return xnn_->macs_per_image();
#endif
  return 0;
}

cv::Mat Describer::Describe(const std::vector<const float*>& inputs, cv::Mat* rerank) {
#ifdef REVISIT_HAVE_XNNPACK
  if (xnn_) {
    const int n = static_cast<int>(inputs.size());
    cv::Mat out(n, spec_.descriptor_dim, CV_32F);
    const bool second = rerank && spec_.rerank;
    if (second) rerank->create(n, spec_.rerank->layer_dim, CV_32F);
    xnn_->Forward(inputs, out.ptr<float>(), second ? rerank->ptr<float>() : nullptr);
    if (second) {
      NormalizeRows(rerank);
      Project(rerank);
    } else if (rerank) {
      rerank->release();
    }
    return Finish(out, n);
  }
#endif
  return DescribeWithOpenCv(inputs, rerank);
}

void Describer::NormalizeRows(cv::Mat* rows) {
  for (int i = 0; i < rows->rows; ++i) L2Normalize(rows->ptr<float>(i), rows->cols);
}

void Describer::Project(cv::Mat* rows) const {
  if (!spec_.rerank || !spec_.rerank->projection || rows->empty()) return;
  const index::ChannelProjection& p = *spec_.rerank->projection;
  cv::Mat out(rows->rows, spec_.rerank->dim, CV_32F);
  for (int i = 0; i < rows->rows; ++i) p.Apply(rows->ptr<float>(i), spec_.rerank->layer_dim, out.ptr<float>(i));
  *rows = out;
}

cv::Mat Describer::DescribeWithOpenCv(const std::vector<const float*>& inputs, cv::Mat* rerank) {
  cv::Mat out = ForwardOpenCv(inputs, rerank);
  if (rerank) Project(rerank);
  return out;
}

cv::Mat Describer::ForwardOpenCv(const std::vector<const float*>& inputs, cv::Mat* rerank) {
  const int n = static_cast<int>(inputs.size());
  const int sizes[4] = {n, 3, spec_.input_height, spec_.input_width};
  cv::Mat blob(4, sizes, CV_32F);
  const size_t per = spec_.InputFloats();
  for (int i = 0; i < n; ++i) std::copy(inputs[i], inputs[i] + per, blob.ptr<float>() + i * per);
  net_.setInput(blob);
  cv::Mat out;
  if (rerank && spec_.rerank) {
    const std::string output =
        spec_.output_layer.empty() ? net_.getUnconnectedOutLayersNames().at(0) : spec_.output_layer;
    std::vector<cv::Mat> outs;
    net_.forward(outs, std::vector<cv::String>{output, spec_.rerank->layer});
    out = outs.at(0);
    if (outs.at(1).total() != static_cast<size_t>(n) * spec_.rerank->layer_dim)
      throw std::runtime_error("model layer " + spec_.rerank->layer + " has " +
                               std::to_string(outs.at(1).total() / std::max(n, 1)) +
                               " floats per image but its sidecar states " +
                               (spec_.rerank->projection ? "rerank.projection.layer_dim " : "rerank dim ") +
                               std::to_string(spec_.rerank->layer_dim));
    *rerank = outs.at(1).reshape(1, n).clone();
    NormalizeRows(rerank);
  } else {
    if (rerank) rerank->release();
    out = spec_.output_layer.empty() ? net_.forward() : net_.forward(spec_.output_layer);
  }
  if (out.total() != static_cast<size_t>(n) * spec_.descriptor_dim) {
    throw std::runtime_error("model output has " + std::to_string(out.total() / std::max(n, 1)) +
                             " floats per image but its sidecar states descriptor dim " +
                             std::to_string(spec_.descriptor_dim));
  }
  return Finish(out.reshape(1, n).clone(), n);
}

cv::Mat Describer::Finish(cv::Mat result, int n) {
  if (spec_.l2_normalize)
    for (int i = 0; i < n; ++i) L2Normalize(result.ptr<float>(i), spec_.descriptor_dim);
  return result;
}

std::string ModelIdentity(const ModelFiles& files, const ModelSpec& spec) {
  Sha256 h;
  std::ifstream in(files.model_path, std::ios::binary);
  std::vector<char> buf(1 << 16);
  while (in) {
    in.read(buf.data(), buf.size());
    if (in.gcount() > 0) h.Update(buf.data(), static_cast<size_t>(in.gcount()));
  }
  nlohmann::json prep = spec.ToJson();
  h.Update(prep["input"].dump() + prep["output"].dump());
  return Hex(h.Final());
}

}  // namespace revisit::inference
