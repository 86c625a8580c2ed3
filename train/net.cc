#include "train/net.h"

#include <opencv2/dnn.hpp>
#include <stdexcept>

namespace revisit::train {

namespace F = torch::nn::functional;

namespace {
std::string ParamKey(std::string name) {
  for (char& ch : name)
    if (ch == '/' || ch == '.') ch = '_';
  return name;
}
}  // namespace

DescriptorNet::DescriptorNet(Architecture arch) : arch_(std::move(arch)), shapes_(ParamShapes(arch_)) {
  torch::NoGradGuard no_grad;
  for (const ParamShape& ps : shapes_) {
    torch::Tensor w = torch::empty(ps.weight);
    if (ps.kernel > 0) {
      torch::nn::init::kaiming_normal_(w, 0.0, torch::kFanIn, torch::kReLU);
    } else {
      torch::nn::init::xavier_uniform_(w);
    }
    torch::Tensor b = torch::zeros({ps.bias});
    weights_[ps.name] = register_parameter(ParamKey(ps.name) + "_w", w);
    biases_[ps.name] = register_parameter(ParamKey(ps.name) + "_b", b);
  }
}

torch::Tensor DescriptorNet::Conv(const torch::Tensor& x, const std::string& name, int stride, int pad, int group) {
  return F::conv2d(x, weights_.at(name),
                   F::Conv2dFuncOptions().bias(biases_.at(name)).stride(stride).padding(pad).groups(group));
}

torch::Tensor DescriptorNet::forward(torch::Tensor x) {
  std::unique_ptr<torch::NoGradGuard> guard;
  if (freeze_trunk_) guard = std::make_unique<torch::NoGradGuard>();
  for (const Op& op : arch_.ops) {
    switch (op.type) {
      case OpType::kConv: x = Conv(x, op.name, op.stride, op.pad, op.group); break;
      case OpType::kRelu: x = torch::relu(x); break;
      case OpType::kMaxPool:
        x = F::max_pool2d(x, F::MaxPool2dFuncOptions(op.kernel).stride(op.stride).ceil_mode(true));
        break;
      case OpType::kLrn:
        x = F::local_response_norm(
            x, F::LocalResponseNormFuncOptions(op.lrn_size).alpha(op.alpha).beta(op.beta).k(op.bias));
        break;
      case OpType::kFire: {
        torch::Tensor s = torch::relu(Conv(x, op.name + "/conv1x1_1", 1, 0, 1));
        torch::Tensor e1 = torch::relu(Conv(s, op.name + "/conv1x1_2", 1, 0, 1));
        torch::Tensor e3 = torch::relu(Conv(s, op.name + "/conv3x3_2", 1, 1, 1));
        x = torch::cat({e1, e3}, 1);
        break;
      }
      case OpType::kFlatten:
        x = x.flatten(1);
        guard.reset();  // the head always trains
        break;
      case OpType::kFc: x = F::linear(x, weights_.at(op.name), biases_.at(op.name)); break;
    }
  }
  return x;
}

std::vector<torch::Tensor> DescriptorNet::TrunkParameters() {
  std::vector<torch::Tensor> out;
  for (const ParamShape& ps : shapes_)
    if (ps.trunk) out.push_back(weights_[ps.name]), out.push_back(biases_[ps.name]);
  return out;
}

std::vector<torch::Tensor> DescriptorNet::HeadParameters() {
  std::vector<torch::Tensor> out;
  for (const ParamShape& ps : shapes_)
    if (!ps.trunk) out.push_back(weights_[ps.name]), out.push_back(biases_[ps.name]);
  return out;
}

std::vector<std::string> LoadCaffe(DescriptorNet& net, const std::string& prototxt, const std::string& caffemodel) {
  cv::dnn::Net caffe = cv::dnn::readNetFromCaffe(prototxt, caffemodel);
  std::vector<std::string> loaded;
  torch::NoGradGuard no_grad;
  for (const ParamShape& ps : ParamShapes(net.arch())) {
    if (caffe.getLayerId(ps.name) < 0) continue;
    cv::Mat w = caffe.getParam(ps.name, 0);
    cv::Mat b = caffe.getParam(ps.name, 1);
    int64_t expect = 1;
    for (int64_t d : ps.weight) expect *= d;
    if (static_cast<int64_t>(w.total()) != expect || static_cast<int64_t>(b.total()) != ps.bias) {
      throw std::runtime_error("Caffe layer " + ps.name + " has " + std::to_string(w.total()) +
                               " weights, the architecture expects " + std::to_string(expect));
    }
    net.weight(ps.name).copy_(torch::from_blob(w.ptr<float>(), ps.weight, torch::kFloat32));
    net.bias(ps.name).copy_(torch::from_blob(b.ptr<float>(), {ps.bias}, torch::kFloat32));
    loaded.push_back(ps.name);
  }
  return loaded;
}

}  // namespace revisit::train
