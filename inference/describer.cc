#include "inference/describer.h"

#include <fstream>
#include <stdexcept>

#include "common/sha256.h"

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

Describer::Describer(const ModelFiles& files) {
  const std::string sidecar = files.sidecar_path.empty() ? SidecarPathFor(files.model_path) : files.sidecar_path;
  spec_ = ModelSpec::Load(sidecar);
  Load(files.model_path, DirOf(sidecar), sidecar);
}

Describer::Describer(const std::string& model_path, const ModelSpec& spec) : spec_(spec) {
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
  std::vector<float> zero(spec_.InputFloats(), 0.0f);
  try {
    if (spec_.descriptor_dim <= 0) {
      net_.setInput(cv::Mat(std::vector<int>{1, 3, spec_.input_height, spec_.input_width}, CV_32F, zero.data()));
      cv::Mat out = spec_.output_layer.empty() ? net_.forward() : net_.forward(spec_.output_layer);
      spec_.descriptor_dim = static_cast<int>(out.total());
    }
    Describe({zero.data()});
  } catch (const cv::Exception& e) {
    throw std::runtime_error("model " + model_path + " does not accept the " + std::to_string(spec_.input_width) +
                             "x" + std::to_string(spec_.input_height) + " input " + described_by +
                             " states: " + e.what());
  }
}

cv::Mat Describer::Describe(const std::vector<const float*>& inputs) {
  const int n = static_cast<int>(inputs.size());
  const int sizes[4] = {n, 3, spec_.input_height, spec_.input_width};
  cv::Mat blob(4, sizes, CV_32F);
  const size_t per = spec_.InputFloats();
  for (int i = 0; i < n; ++i) std::copy(inputs[i], inputs[i] + per, blob.ptr<float>() + i * per);
  net_.setInput(blob);
  cv::Mat out = spec_.output_layer.empty() ? net_.forward() : net_.forward(spec_.output_layer);
  if (out.total() != static_cast<size_t>(n) * spec_.descriptor_dim) {
    throw std::runtime_error("model output has " + std::to_string(out.total() / std::max(n, 1)) +
                             " floats per image but its sidecar states descriptor dim " +
                             std::to_string(spec_.descriptor_dim));
  }
  cv::Mat result = out.reshape(1, n).clone();
  if (spec_.l2_normalize)
    for (int i = 0; i < n; ++i) L2Normalize(result.ptr<float>(i), spec_.descriptor_dim);
  return result;
}

std::vector<float> Describer::DescribeImage(const cv::Mat& image) {
  std::vector<float> input(spec_.InputFloats());
  Preprocess(image, spec_, input.data());
  cv::Mat d = Describe({input.data()});
  return std::vector<float>(d.ptr<float>(), d.ptr<float>() + spec_.descriptor_dim);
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
