// Architecture: a descriptor network as a flat list of operations. The LibTorch model, the
// Caffe weight loader and the ONNX exporter all walk the same list, so they cannot disagree
// about layer names, shapes or order.
#pragma once

#include <string>
#include <vector>

#include "inference/model_spec.h"

namespace revisit::train {

enum class OpType { kConv, kRelu, kMaxPool, kLrn, kFire, kFlatten, kFc };

struct Op {
  OpType type;
  std::string name;  // Caffe layer name (conv, fc) or prefix (fire); loads weights by name
  // kConv / kMaxPool
  int out = 0, kernel = 0, stride = 1, pad = 0, group = 1;
  // kFire: squeeze 1x1, then expand 1x1 and 3x3, concatenated
  int squeeze = 0, expand1 = 0, expand3 = 0;
  // kLrn (Caffe across-channel)
  int lrn_size = 5;
  float alpha = 1e-4f, beta = 0.75f, bias = 1.0f;
  bool trunk = true;  // false for the new head (trained at the full learning rate)
};

// One convolution's weights as they are named in Caffe and in the exported ONNX file.
struct ParamShape {
  std::string name;             // e.g. "conv2" or "fire3/conv1x1_1"
  std::vector<int64_t> weight;  // OIHW, or [out, in] for fc
  int64_t bias = 0;
  bool trunk = true;
  int kernel = 1, stride = 1, pad = 0, group = 1;  // conv geometry (fc: kernel 0)
};

struct Architecture {
  std::string name;
  inference::ModelSpec spec;  // input size, preprocessing, descriptor dim
  std::vector<Op> ops;
};

// Known names: "caffenet4" (the paper's network: CaffeNet conv1-4 + fc to dim) and
// "squeezenet_fireN" (SqueezeNet v1.0 up to fire module N, 2..9, max-pooled to about 7x9,
// + fc to dim). Throws std::invalid_argument for any other name.
Architecture MakeArchitecture(const std::string& name, int dim = 128, int width = 160, int height = 120);

// Every learnable layer in order, with shapes worked out from the input size (the fc layer's
// input length is the flattened size of the last feature map).
std::vector<ParamShape> ParamShapes(const Architecture& arch);

// Caffe's pooling output size (rounds up, last window must start inside the input).
int CaffePoolOut(int in, int kernel, int stride);

}  // namespace revisit::train
