#include "train/onnx_blocks.h"

#include <algorithm>
#include <fstream>
#include <limits>
#include <set>
#include <stdexcept>

#include "inference/onnx_graph.h"

namespace revisit::train {

namespace F = torch::nn::functional;

namespace {

torch::Tensor ToTensor(const inference::OnnxTensor& t) {
  return torch::from_blob(const_cast<float*>(t.data.data()), t.dims, torch::kFloat32).clone();
}

}  // namespace

OnnxBlocks::OnnxBlocks(const std::string& onnx_path, const std::string& from, const std::string& to) {
  const inference::OnnxGraph g = inference::OnnxGraph::Read(onnx_path);
  from_ = g.TensorName(from);
  to_ = g.TensorName(to);
  const std::vector<size_t> picked = g.NodesBetween(from_, to_);

  for (size_t i : picked) {
    const inference::OnnxNode& n = g.nodes[i];
    Node node;
    node.op = n.op;
    if (n.outputs.size() != 1) throw std::runtime_error(n.Label() + " has more than one output");
    node.out = n.outputs[0];
    if (node.op == "Conv") {
      if (n.inputs.size() < 2 || !g.Initializer(n.inputs[1]))
        throw std::runtime_error(n.Label() + " has no weight initializer");
      const std::string auto_pad = n.String("auto_pad", "NOTSET");
      if (auto_pad != "NOTSET" && auto_pad != "VALID" && auto_pad != "SAME_UPPER" && auto_pad != "SAME_LOWER")
        throw std::runtime_error(n.Label() + ": auto_pad " + auto_pad + " is not supported");
      for (int64_t d : n.Ints("dilations", {1, 1}))
        if (d != 1) throw std::runtime_error(n.Label() + ": dilation is not supported");
      node.stride = n.Ints("strides", {1, 1});
      node.group = n.Int("group", 1);
      if (node.stride.size() != 2 || n.Ints("pads", {0, 0, 0, 0}).size() != 4)
        throw std::runtime_error(n.Label() + " is not a 2-d convolution");
      node.onnx = n;
      node.in = {n.inputs[0], n.inputs[1]};
      if (n.inputs.size() > 2 && !n.inputs[2].empty()) {
        if (!g.Initializer(n.inputs[2])) throw std::runtime_error(n.Label() + " has no bias initializer");
        node.in.push_back(n.inputs[2]);
      }
      for (size_t k = 1; k < node.in.size(); ++k)
        if (!weights_.count(node.in[k])) weights_[node.in[k]] = ToTensor(*g.Initializer(node.in[k]));
    } else if (node.op == "Clip") {
      node.lo = n.Float("min", -std::numeric_limits<float>::infinity());
      node.hi = n.Float("max", std::numeric_limits<float>::infinity());
      for (size_t k = 1; k < std::min<size_t>(n.inputs.size(), 3); ++k) {  // opset 11+: bounds as inputs
        if (n.inputs[k].empty()) continue;
        const inference::OnnxTensor* b = g.Initializer(n.inputs[k]);
        if (!b || b->data.size() != 1) throw std::runtime_error(n.Label() + ": bounds must be initializers");
        (k == 1 ? node.lo : node.hi) = b->data[0];
      }
      node.in = {n.inputs[0]};
    } else if (node.op == "Relu") {
      node.in = {n.inputs[0]};
    } else if (node.op == "Add") {
      if (n.inputs.size() != 2) throw std::runtime_error(n.Label() + " must have two inputs");
      node.in = {n.inputs[0], n.inputs[1]};
      for (const auto& in : node.in)
        if (g.Initializer(in)) throw std::runtime_error(n.Label() + ": adding a constant is not supported");
    } else {
      throw std::runtime_error(n.Label() + " between '" + from + "' and '" + to +
                               "' cannot be trained (supported: Conv, Clip, Relu, Add)");
    }
    nodes_.push_back(std::move(node));
  }
  // A weight shared with a node outside the stretch could not be trained without changing that
  // node too.
  const std::set<size_t> inside(picked.begin(), picked.end());
  for (size_t i = 0; i < g.nodes.size(); ++i) {
    if (inside.count(i)) continue;
    for (const auto& in : g.nodes[i].inputs)
      if (weights_.count(in))
        throw std::runtime_error("weight '" + in + "' is shared with " + g.nodes[i].Label() +
                                 " outside the trained nodes");
  }
}

torch::Tensor OnnxBlocks::Forward(const torch::Tensor& x) const {
  std::map<std::string, torch::Tensor> values{{from_, x}};
  for (const auto& n : nodes_) {
    const torch::Tensor& a = values.at(n.in[0]);
    torch::Tensor y;
    if (n.op == "Conv") {
      torch::Tensor in = a;
      const torch::Tensor& w = weights_.at(n.in[1]);
      const std::vector<int64_t> pads = inference::ResolvePads(n.onnx, a.size(2), a.size(3), w.size(2), w.size(3));
      int64_t ph = pads[0], pw = pads[1];
      if (pads[0] != pads[2] || pads[1] != pads[3]) {  // asymmetric: pad explicitly
        in = F::pad(a, F::PadFuncOptions({pads[1], pads[3], pads[0], pads[2]}));
        ph = pw = 0;
      }
      y = torch::conv2d(in, weights_.at(n.in[1]), n.in.size() > 2 ? weights_.at(n.in[2]) : torch::Tensor(), n.stride,
                        {ph, pw}, {1, 1}, n.group);
    } else if (n.op == "Clip") {
      y = torch::clamp(a, n.lo, n.hi);
    } else if (n.op == "Relu") {
      y = torch::relu(a);
    } else {  // Add
      y = a + values.at(n.in[1]);
    }
    values[n.out] = y;
  }
  return values.at(to_);
}

std::vector<torch::Tensor> OnnxBlocks::Parameters() const {
  std::vector<torch::Tensor> out;
  for (const auto& [name, t] : weights_) out.push_back(t);
  return out;
}

std::map<std::string, torch::Tensor> OnnxBlocks::Weights() const {
  std::map<std::string, torch::Tensor> out;
  for (const auto& [name, t] : weights_) out[name] = t.detach().clone();
  return out;
}

void OnnxBlocks::SetWeights(const std::map<std::string, torch::Tensor>& w) {
  torch::NoGradGuard no_grad;
  for (auto& [name, t] : weights_) t.copy_(w.at(name));
}

void OnnxBlocks::SetRequiresGrad(bool on) {
  for (auto& [name, t] : weights_) t.set_requires_grad(on);
}

int64_t OnnxBlocks::WeightCount() const {
  int64_t n = 0;
  for (const auto& [name, t] : weights_) n += t.numel();
  return n;
}

std::string OnnxBlocks::Describe() const {
  std::string s;
  for (const auto& n : nodes_) s += (s.empty() ? "" : " ") + n.op;
  return s;
}

}  // namespace revisit::train
