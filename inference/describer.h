// Describer: one loaded network that turns preprocessed inputs into descriptors.
// Not thread-safe (cv::dnn::Net is not); the batch pool gives each worker its own.
#pragma once

#include <string>
#include <vector>

#include <opencv2/dnn.hpp>

#include "inference/model_spec.h"

namespace revisit::inference {

struct ModelFiles {
  std::string model_path;    // .onnx, or .caffemodel (sidecar names the prototxt)
  std::string sidecar_path;  // empty: SidecarPathFor(model_path)
};

class Describer {
 public:
  // Loads the network and checks it against its sidecar: a forward pass on a zero input must
  // give exactly descriptor_dim floats. Throws std::runtime_error with a clear message.
  explicit Describer(const ModelFiles& files);

  // A network described by `spec` instead of a sidecar (e.g. an ImageNet model read for its
  // intermediate features). A Caffe model needs `spec.prototxt` (absolute, or relative to the
  // model's folder). spec.descriptor_dim = 0 takes the named layer's output size, flattened.
  Describer(const std::string& model_path, const ModelSpec& spec);

  const ModelSpec& spec() const { return spec_; }

  // inputs: n pointers to InputFloats() floats each (CHW). Returns n x dim CV_32F, L2-normalised
  // when the sidecar says so.
  cv::Mat Describe(const std::vector<const float*>& inputs);

  // Convenience for one decoded image.
  std::vector<float> DescribeImage(const cv::Mat& image);

 private:
  void Load(const std::string& model_path, const std::string& prototxt_dir, const std::string& described_by);

  ModelSpec spec_;
  cv::dnn::Net net_;
};

// SHA-256 (hex) of the model file and its sidecar's preprocessing/output fields: the identity
// stored with every map so that descriptor spaces are never mixed.
std::string ModelIdentity(const ModelFiles& files, const ModelSpec& spec);

}  // namespace revisit::inference
