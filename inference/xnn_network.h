// XnnNetwork: a model's ONNX graph run by XNNPACK, the fast CPU path of the Describer.
//
// XNNPACK (the operator library under TFLite and PyTorch Mobile) runs convolutions in NHWC
// with kernels tuned per instruction set. The nodes from the graph's input up to the requested
// output that it can run (Conv, depthwise Conv, Clip/Relu fused into the Conv before them, Add,
// AveragePool) become one XNNPACK subgraph; what follows on 2-d tensors (Flatten, ReduceL2,
// Div, Gemm, Clip, Relu) is computed here on the whole batch. Anything else is refused by name
// in the constructor, and the Describer keeps OpenCV dnn for that model.
//
// int8: built with the value ranges of its tensors (Calibrate, on real inputs), the Convs and
// Adds run on int8 tensors (XNNPACK's qs8 operators: per-tensor activations, per-channel
// weights), converted to and from float where a float operator (AveragePool, a lone Clip) or
// an output needs it. Its outputs then differ from the float network's by the rounding of
// every layer: an experiment (docs/benchmarks.md), not the engine revisitd runs.
//
// Not thread-safe: one network per inference worker, as for cv::dnn::Net.
#pragma once

#include <cstdint>
#include <list>
#include <map>
#include <string>
#include <utility>
#include <vector>

#include "inference/onnx_graph.h"

struct xnn_runtime;
struct xnn_subgraph;
struct pthreadpool;

namespace revisit::inference {

class XnnNetwork {
 public:
  // Each tensor's [lowest, highest] value, by ONNX tensor name.
  using TensorRanges = std::map<std::string, std::pair<float, float>>;

  // Builds the network from `graph`'s input to tensor `output` ("" = the graph's first output)
  // for a 3 x height x width input. `threads` > 1 parallelises each forward pass over a
  // thread pool of that size. Throws std::runtime_error naming the first node XNNPACK cannot
  // run here, or when XNNPACK does not support this CPU.
  // `extra` ("" = none) names a second tensor returned by each forward pass (the second stage of
  // re-ranked search): one that XNNPACK computes on the way to `output`, or a host tensor.
  // `int8` (null = float): the ranges Calibrate measured; a Conv or Add whose output has none
  // is an error (std::runtime_error).
  XnnNetwork(const OnnxGraph& graph, const std::string& output, int height, int width, int threads,
             const std::string& extra = "", const TensorRanges* int8 = nullptr);
  // The ranges of the input and of every tensor the XNNPACK part computes, over `inputs`
  // (as Forward takes them) through the float network.
  static TensorRanges Calibrate(const OnnxGraph& graph, const std::string& output, int height, int width,
                                const std::vector<const float*>& inputs, const std::string& extra = "");
  ~XnnNetwork();
  XnnNetwork(const XnnNetwork&) = delete;
  XnnNetwork& operator=(const XnnNetwork&) = delete;

  // inputs: n pointers to 3 x height x width floats (CHW). out: n x output_floats() floats,
  // each row the output tensor in ONNX (NCHW) order.
  // extra_out (with an extra tensor): n x extra_floats() floats, NCHW order, or null.
  void Forward(const std::vector<const float*>& inputs, float* out, float* extra_out = nullptr);

  size_t output_floats() const { return output_floats_; }
  size_t extra_floats() const { return extra_floats_; }
  int64_t macs_per_image() const { return macs_; }  // multiply-accumulates of Conv and Gemm nodes
  bool int8() const { return int8_; }
  // e.g. "33 Conv (22 with a fused Clip), 6 Add, 1 AveragePool; host: Flatten ReduceL2 Div Gemm"
  // (int8: "int8: ..., 3 Convert").
  const std::string& summary() const { return summary_; }

 private:
  struct HostOp {
    std::string op;
    float lo = 0, hi = 0;  // Clip / Relu bounds
    OnnxTensor b;          // Gemm weight, Div constant (empty: none)
    OnnxTensor c;          // Gemm bias (empty: none)
    bool trans_b = false;
    float alpha = 1, beta = 1;
    int in = 0, in2 = -1, out = 0;  // host tensor slots
  };
  struct HostShape {
    int64_t rows_per_image = 1, cols = 0;  // 2-d tensors, [n * rows_per_image, cols]
  };

  // Construction, in the order the constructor runs it: MakePlan splits the graph into an
  // XNNPACK part and a host part; SubgraphBuilder defines the XNNPACK part operator by operator;
  // BuildHostPart (DescribeHostOp per node) lays out the host part's slots; StartRuntime creates
  // the runtime and binds its input and output buffers. All throw std::runtime_error.
  struct Plan;
  class SubgraphBuilder;
  // A tensor returned to Calibrate (every tensor of a calibrating network is an external output).
  struct Recorded {
    std::string name;
    uint32_t id;
    std::vector<float> values;
  };
  struct CalibrateTag {};
  XnnNetwork(const OnnxGraph& graph, const std::string& output, int height, int width, const std::string& extra,
             CalibrateTag);
  void Build(const OnnxGraph& g, const std::string& output, int threads, const std::string& extra,
             const TensorRanges* int8, bool record);
  static Plan MakePlan(const OnnxGraph& g, const std::string& output, const std::string& extra);
  std::map<std::string, int> BuildHostPart(const OnnxGraph& g, const Plan& plan, std::string* names);
  HostShape DescribeHostOp(const OnnxGraph& g, const OnnxNode& n, const std::map<std::string, int>& slots,
                           bool* flattened, HostOp* op);
  void StartRuntime(xnn_subgraph* sub, int threads, bool extra_in_xnn);

  void RunHost(int n, float* out);

  int height_, width_;
  bool int8_ = false;
  int64_t macs_ = 0;
  std::string summary_;
  std::string boundary_name_, extra_name_;                    // the plan's (Calibrate reads them)
  size_t boundary_floats_ = 0;                                // floats of XNNPACK's output per image
  int64_t boundary_c_ = 0, boundary_h_ = 0, boundary_w_ = 0;  // its NHWC shape (h = w = 1 for 2-d)
  size_t output_floats_ = 0;
  // The extra tensor: inside XNNPACK (its NHWC shape and buffer) or a host slot (extra_slot_ >= 0).
  size_t extra_floats_ = 0;
  int64_t extra_c_ = 0, extra_h_ = 0, extra_w_ = 0;
  int extra_slot_ = -1;
  std::vector<float> extra_;
  std::list<std::vector<float>> weights_;  // XNNPACK reads the static weights from here
  std::list<std::vector<int8_t>> int8_weights_;
  std::list<std::vector<int32_t>> int32_biases_;
  std::list<std::vector<float>> channel_scales_;
  std::vector<Recorded> recorded_;         // Calibrate's network only
  std::vector<float> input_, boundary_;    // NHWC input, XNNPACK output of one image
  std::vector<HostOp> host_ops_;
  std::vector<HostShape> host_shapes_;  // per slot; slot 0 is XNNPACK's output, NCHW-flattened
  std::vector<std::vector<float>> host_values_;
  int host_result_ = 0;
  pthreadpool* pool_ = nullptr;
  xnn_runtime* runtime_ = nullptr;
};

}  // namespace revisit::inference
