#include "inference/onnx_graph.h"

#include <algorithm>
#include <cstring>
#include <fstream>
#include <set>
#include <stdexcept>

#include <onnx/onnx_pb.h>

namespace revisit::inference {

int64_t OnnxNode::Int(const std::string& key, int64_t fallback) const {
  auto it = ints.find(key);
  return it == ints.end() || it->second.empty() ? fallback : it->second[0];
}

std::vector<int64_t> OnnxNode::Ints(const std::string& key, std::vector<int64_t> fallback) const {
  auto it = ints.find(key);
  return it == ints.end() ? fallback : it->second;
}

float OnnxNode::Float(const std::string& key, float fallback) const {
  auto it = floats.find(key);
  return it == floats.end() ? fallback : it->second;
}

std::string OnnxNode::String(const std::string& key, const std::string& fallback) const {
  auto it = strings.find(key);
  return it == strings.end() ? fallback : it->second;
}

std::string OnnxNode::Label() const {
  return op + " node '" + (name.empty() && !outputs.empty() ? outputs[0] : name) + "'";
}

namespace {

OnnxTensor ToTensor(const onnx::TensorProto& t) {
  OnnxTensor out;
  out.dims.assign(t.dims().begin(), t.dims().end());
  int64_t n = 1;
  for (int64_t d : out.dims) n *= d;
  out.data.resize(static_cast<size_t>(n));
  if (!t.raw_data().empty()) {
    if (t.raw_data().size() != static_cast<size_t>(n) * sizeof(float))
      throw std::runtime_error("initializer " + t.name() + " has the wrong size");
    std::memcpy(out.data.data(), t.raw_data().data(), t.raw_data().size());
  } else {
    if (t.float_data_size() != n) throw std::runtime_error("initializer " + t.name() + " has the wrong size");
    std::copy(t.float_data().begin(), t.float_data().end(), out.data.begin());
  }
  return out;
}

}  // namespace

OnnxGraph OnnxGraph::Read(const std::string& path) {
  onnx::ModelProto model;
  std::ifstream in(path, std::ios::binary);
  if (!in || !model.ParseFromIstream(&in)) throw std::runtime_error("cannot read ONNX file " + path);
  const onnx::GraphProto& g = model.graph();
  OnnxGraph out;
  out.path = path;
  for (const auto& t : g.initializer())
    if (t.data_type() == onnx::TensorProto::FLOAT) out.initializers[t.name()] = ToTensor(t);
  std::set<std::string> init_names;
  for (const auto& t : g.initializer()) init_names.insert(t.name());
  for (const auto& i : g.input())
    if (!init_names.count(i.name()) && out.input.empty()) out.input = i.name();
  for (const auto& o : g.output()) out.outputs.push_back(o.name());
  for (const auto& n : g.node()) {
    OnnxNode node;
    node.op = n.op_type();
    node.name = n.name();
    node.inputs.assign(n.input().begin(), n.input().end());
    node.outputs.assign(n.output().begin(), n.output().end());
    for (const auto& a : n.attribute()) {
      switch (a.type()) {
        case onnx::AttributeProto::INT: node.ints[a.name()] = {a.i()}; break;
        case onnx::AttributeProto::INTS: node.ints[a.name()].assign(a.ints().begin(), a.ints().end()); break;
        case onnx::AttributeProto::FLOAT: node.floats[a.name()] = a.f(); break;
        case onnx::AttributeProto::STRING: node.strings[a.name()] = a.s(); break;
        default: break;  // tensors, graphs: no supported node uses them
      }
    }
    out.nodes.push_back(std::move(node));
  }
  return out;
}

std::string OnnxGraph::TensorName(const std::string& layer) const {
  std::string bare = layer;
  if (layer.rfind("onnx_node", 0) == 0 && layer.find('!') != std::string::npos)
    bare = layer.substr(layer.find('!') + 1);
  for (const auto& n : nodes) {
    if (n.name == layer && !n.outputs.empty()) return n.outputs[0];
    for (const auto& o : n.outputs)
      if (o == bare) return bare;
  }
  if (bare == input) return bare;
  throw std::runtime_error(path + " has no tensor or node named '" + layer + "'");
}

std::vector<size_t> OnnxGraph::NodesBetween(const std::string& from, const std::string& to) const {
  std::set<std::string> needed{to};
  std::set<std::string> produced;
  std::vector<size_t> picked;
  for (size_t i = nodes.size(); i-- > 0;) {
    const auto& n = nodes[i];
    bool produces = false;
    for (const auto& o : n.outputs) produces |= needed.count(o) > 0 && o != from;
    if (!produces) continue;
    picked.push_back(i);
    for (const auto& o : n.outputs) produced.insert(o);
    for (const auto& in : n.inputs)
      if (!in.empty()) needed.insert(in);
  }
  if (from == to || picked.empty()) throw std::runtime_error("no nodes between '" + from + "' and '" + to + "'");
  for (const auto& t : needed)
    if (t != from && !produced.count(t) && !initializers.count(t))
      throw std::runtime_error("'" + to + "' depends on '" + t + "', which is not computed from '" + from + "'");
  if (!needed.count(from)) throw std::runtime_error("'" + to + "' does not depend on '" + from + "'");
  std::reverse(picked.begin(), picked.end());
  return picked;
}

const OnnxTensor* OnnxGraph::Initializer(const std::string& name) const {
  auto it = initializers.find(name);
  return it == initializers.end() ? nullptr : &it->second;
}

std::vector<int64_t> ResolvePads(const OnnxNode& node, int64_t h, int64_t w, int64_t kh, int64_t kw) {
  const std::string mode = node.String("auto_pad", "NOTSET");
  const std::vector<int64_t> stride = node.Ints("strides", {1, 1});
  const std::vector<int64_t> dil = node.Ints("dilations", {1, 1});
  if (stride.size() != 2 || dil.size() != 2) throw std::runtime_error(node.Label() + " is not 2-d");
  constexpr int64_t kMax = 1 << 16;  // far beyond any real window; keeps every value an exact uint32
  for (int64_t v : {stride[0], stride[1], dil[0], dil[1], kh, kw})
    if (v < 1 || v > kMax)
      throw std::runtime_error(node.Label() + ": strides, dilations and kernel must be in 1..65536");
  if (mode == "NOTSET") {
    std::vector<int64_t> pads = node.Ints("pads", {0, 0, 0, 0});
    if (pads.size() != 4) throw std::runtime_error(node.Label() + " is not 2-d");
    for (int64_t p : pads)
      if (p < 0 || p > kMax) throw std::runtime_error(node.Label() + ": pads must be in 0..65536");
    return pads;
  }
  if (mode == "VALID") return {0, 0, 0, 0};
  if (mode != "SAME_UPPER" && mode != "SAME_LOWER")
    throw std::runtime_error(node.Label() + ": auto_pad " + mode + " is not an ONNX padding mode");
  std::vector<int64_t> pads(4);
  const int64_t size[2] = {h, w}, k[2] = {kh, kw};
  for (int d = 0; d < 2; ++d) {
    const int64_t s = stride[static_cast<size_t>(d)], extent = dil[static_cast<size_t>(d)] * (k[d] - 1) + 1;
    const int64_t total = std::max<int64_t>(((size[d] + s - 1) / s - 1) * s + extent - size[d], 0);
    const int64_t small = total / 2, big = total - small;
    pads[static_cast<size_t>(d)] = mode == "SAME_UPPER" ? small : big;
    pads[static_cast<size_t>(d) + 2] = mode == "SAME_UPPER" ? big : small;
  }
  return pads;
}

}  // namespace revisit::inference
