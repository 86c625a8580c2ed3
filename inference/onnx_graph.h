// OnnxGraph: an ONNX file read into plain structs (nodes in file order, which ONNX requires to
// be topological; float initializers with their shapes). The XNNPACK path builds its network
// from it, and the trainer's fine-tuned blocks read their nodes and weights through it.
#pragma once

#include <cstdint>
#include <map>
#include <string>
#include <vector>

namespace revisit::inference {

struct OnnxTensor {
  std::vector<int64_t> dims;
  std::vector<float> data;  // row-major, product(dims) floats
};

struct OnnxNode {
  std::string op;                   // op_type, e.g. "Conv"
  std::string name;                 // may be empty
  std::vector<std::string> inputs;  // "" for an omitted optional input
  std::vector<std::string> outputs;
  std::map<std::string, std::vector<int64_t>> ints;  // INT and INTS attributes
  std::map<std::string, float> floats;               // FLOAT attributes
  std::map<std::string, std::string> strings;        // STRING attributes

  int64_t Int(const std::string& key, int64_t fallback) const;
  std::vector<int64_t> Ints(const std::string& key, std::vector<int64_t> fallback) const;
  float Float(const std::string& key, float fallback) const;
  std::string String(const std::string& key, const std::string& fallback) const;
  // "Conv node 't56_pre'": for error messages.
  std::string Label() const;
};

struct OnnxGraph {
  std::string path;
  std::string input;  // the first graph input that is not an initializer
  std::vector<OnnxNode> nodes;
  std::vector<std::string> outputs;
  std::map<std::string, OnnxTensor> initializers;  // float32 initializers only

  // Throws std::runtime_error when the file cannot be read or parsed.
  static OnnxGraph Read(const std::string& path);

  // The tensor that `layer` names: a tensor name, a node name, or OpenCV's layer name
  // "onnx_node!<tensor>" (4.6 also "onnx_node_output_0!<tensor>"). Throws when there is none.
  std::string TensorName(const std::string& layer) const;

  // Indices into `nodes`, in order, of every node that `to` depends on back to tensor `from`
  // (excluding nodes that produce `from`). Throws when `to` needs a tensor that is neither
  // computed from `from` nor an initializer, or does not depend on `from` at all.
  std::vector<size_t> NodesBetween(const std::string& from, const std::string& to) const;

  const OnnxTensor* Initializer(const std::string& name) const;
};

// Padding {top, left, bottom, right} of a 2-d Conv or pooling node over an h x w input with a
// kh x kw window: its "pads", or what "auto_pad" SAME_UPPER / SAME_LOWER / VALID implies
// (SAME: output ceil(size / stride); the odd pixel at the end for UPPER, the start for LOWER).
// Throws for an auto_pad value ONNX does not define, and for strides, dilations or a kernel
// outside 1..65536 or pads outside 0..65536 (so that no caller divides by zero or truncates).
std::vector<int64_t> ResolvePads(const OnnxNode& node, int64_t h, int64_t w, int64_t kh, int64_t kw);

}  // namespace revisit::inference
