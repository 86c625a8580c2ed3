#include "train/onnx_blocks.h"

#include <algorithm>
#include <fstream>
#include <limits>
#include <set>
#include <stdexcept>

#include <onnx/onnx_pb.h>

namespace revisit::train {

namespace F = torch::nn::functional;

namespace {

onnx::ModelProto ReadModel(const std::string& path) {
  onnx::ModelProto model;
  std::ifstream in(path, std::ios::binary);
  if (!in || !model.ParseFromIstream(&in)) throw std::runtime_error("cannot read ONNX file " + path);
  return model;
}

torch::Tensor ToTensor(const onnx::TensorProto& t) {
  if (t.data_type() != onnx::TensorProto::FLOAT)
    throw std::runtime_error("initializer " + t.name() + " is not float32");
  std::vector<int64_t> dims(t.dims().begin(), t.dims().end());
  int64_t n = 1;
  for (int64_t d : dims) n *= d;
  torch::Tensor out = torch::empty(dims, torch::kFloat32);
  if (!t.raw_data().empty()) {
    if (t.raw_data().size() != static_cast<size_t>(n) * sizeof(float))
      throw std::runtime_error("initializer " + t.name() + " has the wrong size");
    std::memcpy(out.data_ptr<float>(), t.raw_data().data(), t.raw_data().size());
  } else {
    if (t.float_data_size() != n) throw std::runtime_error("initializer " + t.name() + " has the wrong size");
    std::copy(t.float_data().begin(), t.float_data().end(), out.data_ptr<float>());
  }
  return out;
}

const onnx::AttributeProto* Attr(const onnx::NodeProto& n, const std::string& name) {
  for (const auto& a : n.attribute())
    if (a.name() == name) return &a;
  return nullptr;
}

std::string Label(const onnx::NodeProto& n) {
  return n.op_type() + " node '" + (n.name().empty() ? n.output(0) : n.name()) + "'";
}

}  // namespace

std::string OnnxTensorName(const onnx::GraphProto& g, const std::string& path, const std::string& layer) {
  // OpenCV names an unnamed ONNX node "onnx_node!<its output>" (4.6: also
  // "onnx_node_output_0!<its output>").
  std::string bare = layer;
  if (layer.rfind("onnx_node", 0) == 0 && layer.find('!') != std::string::npos) bare = layer.substr(layer.find('!') + 1);
  for (const auto& n : g.node()) {
    if (n.name() == layer && n.output_size() > 0) return n.output(0);
    for (const auto& o : n.output())
      if (o == bare) return bare;
  }
  for (const auto& in : g.input())
    if (in.name() == bare) return bare;
  throw std::runtime_error(path + " has no tensor or node named '" + layer + "'");
}

OnnxBlocks::OnnxBlocks(const std::string& onnx_path, const std::string& from, const std::string& to) {
  const onnx::ModelProto model = ReadModel(onnx_path);
  const onnx::GraphProto& g = model.graph();
  from_ = OnnxTensorName(g, onnx_path, from);
  to_ = OnnxTensorName(g, onnx_path, to);
  std::map<std::string, const onnx::TensorProto*> inits;
  for (const auto& t : g.initializer()) inits[t.name()] = &t;

  // Walk back from `to`, stopping at `from`.
  std::set<std::string> needed{to_};
  std::vector<int> picked;
  std::set<std::string> produced;
  for (int i = g.node_size() - 1; i >= 0; --i) {
    const auto& n = g.node(i);
    bool produces = false;
    for (const auto& o : n.output()) produces |= needed.count(o) > 0 && o != from_;
    if (!produces) continue;
    picked.push_back(i);
    for (const auto& o : n.output()) produced.insert(o);
    for (const auto& in : n.input())
      if (!in.empty()) needed.insert(in);
  }
  if (from_ == to_ || picked.empty()) throw std::runtime_error("no nodes between '" + from + "' and '" + to + "'");
  for (const auto& t : needed)
    if (t != from_ && !produced.count(t) && !inits.count(t))
      throw std::runtime_error("'" + to + "' depends on '" + t + "', which is not computed from '" + from + "'");
  if (!needed.count(from_)) throw std::runtime_error("'" + to + "' does not depend on '" + from + "'");
  std::reverse(picked.begin(), picked.end());

  for (int i : picked) {
    const auto& n = g.node(i);
    Node node;
    node.op = n.op_type();
    node.out = n.output(0);
    if (n.output_size() != 1) throw std::runtime_error(Label(n) + " has more than one output");
    if (node.op == "Conv") {
      if (n.input_size() < 2 || !inits.count(n.input(1))) throw std::runtime_error(Label(n) + " has no weight initializer");
      if (const auto* a = Attr(n, "auto_pad")) {
        node.auto_pad = a->s() == "NOTSET" ? "" : a->s();
        if (!node.auto_pad.empty() && node.auto_pad != "VALID" && node.auto_pad != "SAME_UPPER" && node.auto_pad != "SAME_LOWER")
          throw std::runtime_error(Label(n) + ": auto_pad " + a->s() + " is not supported");
      }
      if (const auto* a = Attr(n, "dilations"))
        for (int64_t d : a->ints())
          if (d != 1) throw std::runtime_error(Label(n) + ": dilation is not supported");
      if (const auto* a = Attr(n, "strides")) node.stride.assign(a->ints().begin(), a->ints().end());
      if (const auto* a = Attr(n, "pads")) node.pads.assign(a->ints().begin(), a->ints().end());
      if (const auto* a = Attr(n, "group")) node.group = a->i();
      if (node.stride.size() != 2 || node.pads.size() != 4) throw std::runtime_error(Label(n) + " is not a 2-d convolution");
      node.in = {n.input(0), n.input(1)};
      if (n.input_size() > 2 && !n.input(2).empty()) {
        if (!inits.count(n.input(2))) throw std::runtime_error(Label(n) + " has no bias initializer");
        node.in.push_back(n.input(2));
      }
      for (size_t k = 1; k < node.in.size(); ++k)
        if (!weights_.count(node.in[k])) weights_[node.in[k]] = ToTensor(*inits.at(node.in[k]));
    } else if (node.op == "Clip") {
      node.lo = -std::numeric_limits<float>::infinity();
      node.hi = std::numeric_limits<float>::infinity();
      if (const auto* a = Attr(n, "min")) node.lo = a->f();
      if (const auto* a = Attr(n, "max")) node.hi = a->f();
      for (int k = 1; k < std::min(n.input_size(), 3); ++k) {  // opset 11+: bounds as inputs
        if (n.input(k).empty()) continue;
        if (!inits.count(n.input(k))) throw std::runtime_error(Label(n) + ": bounds must be initializers");
        const float v = ToTensor(*inits.at(n.input(k))).item<float>();
        (k == 1 ? node.lo : node.hi) = v;
      }
      node.in = {n.input(0)};
    } else if (node.op == "Relu") {
      node.in = {n.input(0)};
    } else if (node.op == "Add") {
      if (n.input_size() != 2) throw std::runtime_error(Label(n) + " must have two inputs");
      node.in = {n.input(0), n.input(1)};
      for (const auto& in : node.in)
        if (inits.count(in)) throw std::runtime_error(Label(n) + ": adding a constant is not supported");
    } else {
      throw std::runtime_error(Label(n) + " between '" + from + "' and '" + to +
                               "' cannot be trained (supported: Conv, Clip, Relu, Add)");
    }
    nodes_.push_back(std::move(node));
  }
  // A weight shared with a node outside the stretch could not be trained without changing that
  // node too.
  const std::set<int> inside(picked.begin(), picked.end());
  for (int i = 0; i < g.node_size(); ++i) {
    if (inside.count(i)) continue;
    for (const auto& in : g.node(i).input())
      if (weights_.count(in))
        throw std::runtime_error("weight '" + in + "' is shared with " + Label(g.node(i)) + " outside the trained nodes");
  }
}

torch::Tensor OnnxBlocks::Forward(const torch::Tensor& x) const {
  std::map<std::string, torch::Tensor> values{{from_, x}};
  for (const auto& n : nodes_) {
    const torch::Tensor& a = values.at(n.in[0]);
    torch::Tensor y;
    if (n.op == "Conv") {
      torch::Tensor in = a;
      std::vector<int64_t> pads = n.pads;  // {top, left, bottom, right}
      if (n.auto_pad == "VALID") pads = {0, 0, 0, 0};
      if (n.auto_pad.rfind("SAME", 0) == 0) {
        // Output size ceil(in / stride); the odd pixel goes at the end (UPPER) or start (LOWER).
        const torch::Tensor& w = weights_.at(n.in[1]);
        for (int d = 0; d < 2; ++d) {
          const int64_t size = a.size(2 + d), s = n.stride[static_cast<size_t>(d)], k = w.size(2 + d);
          const int64_t total = std::max<int64_t>(((size + s - 1) / s - 1) * s + k - size, 0);
          const int64_t small = total / 2, big = total - small;
          pads[static_cast<size_t>(d)] = n.auto_pad == "SAME_UPPER" ? small : big;
          pads[static_cast<size_t>(d) + 2] = n.auto_pad == "SAME_UPPER" ? big : small;
        }
      }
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
