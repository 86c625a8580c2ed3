// A trainable stretch of an ONNX model: the nodes between two of its tensors, run by LibTorch.
//
// The frozen-trunk mode can fine-tune the last blocks of an ImageNet ONNX trunk (MobileNet v2,
// which LibTorch cannot load): features are cached at an earlier tensor, and the nodes from
// there to the trunk's output layer become LibTorch operations whose weights start from the
// file's initializers. The export writes the trained weights back into the same nodes, so the
// shipped model keeps the trunk's own graph.
#pragma once

#include <map>
#include <string>
#include <vector>

#include <torch/torch.h>

#include "inference/onnx_graph.h"

namespace revisit::train {

class OnnxBlocks {
 public:
  // The nodes that `to` depends on, back to tensor `from` (both as inference::OnnxGraph::TensorName
  // accepts).
  // Supported: Conv (any kernel, stride, pads or auto_pad, group; dilation 1), Clip (attributes or
  // inputs), Relu, Add. Throws std::runtime_error naming an unsupported node, or when `to` does
  // not depend on `from` alone (apart from initializers).
  OnnxBlocks(const std::string& onnx_path, const std::string& from, const std::string& to);

  // x: the `from` tensor, [N, C, H, W]; returns the `to` tensor.
  torch::Tensor Forward(const torch::Tensor& x) const;

  // The weights (Conv weights and biases), trainable.
  std::vector<torch::Tensor> Parameters() const;
  // Current values by initializer name, for writing back into the ONNX file.
  std::map<std::string, torch::Tensor> Weights() const;
  // Copies `w` (as Weights() returns) into the weights, in place.
  void SetWeights(const std::map<std::string, torch::Tensor>& w);
  void SetRequiresGrad(bool on);
  int64_t WeightCount() const;  // scalars in all weights

  const std::string& from() const { return from_; }
  const std::string& to() const { return to_; }
  size_t size() const { return nodes_.size(); }
  // Op types in order, e.g. "Conv Clip Conv Clip Conv Add".
  std::string Describe() const;

 private:
  struct Node {
    std::string op;
    std::vector<std::string> in;
    std::string out;
    std::vector<int64_t> stride{1, 1};
    int64_t group = 1;
    inference::OnnxNode onnx;  // Conv: the node as read (its pads or auto_pad, for ResolvePads)
    float lo = 0, hi = 0;      // Clip bounds
  };
  std::string from_, to_;
  std::vector<Node> nodes_;
  std::map<std::string, torch::Tensor> weights_;
};

}  // namespace revisit::train
