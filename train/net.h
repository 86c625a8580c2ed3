// DescriptorNet: the LibTorch model of an Architecture, parameters named as in Caffe.
#pragma once

#include <map>
#include <string>

#include <torch/torch.h>

#include "train/architecture.h"

namespace revisit::train {

class DescriptorNet : public torch::nn::Module {
 public:
  // Parameters start He-initialised (convolutions) and Xavier (fc); call LoadCaffe to fine-tune.
  explicit DescriptorNet(Architecture arch);

  const Architecture& arch() const { return arch_; }

  // x: [N, 3, H, W] preprocessed as arch().spec says. Returns the raw fc output [N, dim]
  // (not normalised); Embed() L2-normalises it as the server does.
  torch::Tensor forward(torch::Tensor x);
  torch::Tensor Embed(torch::Tensor x) {
    return torch::nn::functional::normalize(forward(x),
                                            torch::nn::functional::NormalizeFuncOptions().p(2).dim(1).eps(1e-12));
  }

  // Weight and bias of a layer by its Caffe name.
  torch::Tensor& weight(const std::string& layer) { return weights_.at(layer); }
  torch::Tensor& bias(const std::string& layer) { return biases_.at(layer); }

  std::vector<torch::Tensor> TrunkParameters();
  std::vector<torch::Tensor> HeadParameters();

  // When true, the trunk runs without autograd (fine-tuning multiplier 0): much faster.
  void set_freeze_trunk(bool f) { freeze_trunk_ = f; }

 private:
  torch::Tensor Conv(const torch::Tensor& x, const std::string& name, int stride, int pad, int group);

  Architecture arch_;
  std::vector<ParamShape> shapes_;
  std::map<std::string, torch::Tensor> weights_, biases_;
  bool freeze_trunk_ = false;
};

// Copies weights from a Caffe model (read with OpenCV dnn) into every layer of `net` whose name
// the Caffe model has; returns the names loaded. Throws when a same-named layer's shape differs.
std::vector<std::string> LoadCaffe(DescriptorNet& net, const std::string& prototxt, const std::string& caffemodel);

}  // namespace revisit::train
