#include "inference/xnn_network.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <map>
#include <mutex>
#include <set>
#include <stdexcept>

#include <pthreadpool.h>
#include <xnnpack.h>
#include <Eigen/Core>

namespace revisit::inference {

namespace {

constexpr float kInf = std::numeric_limits<float>::infinity();
constexpr uint32_t kInputId = 0, kOutputId = 1, kExtraId = 2;

void Check(xnn_status s, const std::string& what) {
  if (s != xnn_status_success)
    throw std::runtime_error("XNNPACK: " + what + " failed (status " + std::to_string(s) + ")");
}

void InitializeOnce() {
  static std::once_flag once;
  static xnn_status status = xnn_status_uninitialized;
  std::call_once(once, [] { status = xnn_initialize(nullptr); });
  if (status == xnn_status_unsupported_hardware) throw std::runtime_error("XNNPACK does not support this CPU");
  Check(status, "xnn_initialize");
}

bool IsActivation(const std::string& op) { return op == "Clip" || op == "Relu"; }
bool RunsInXnn(const std::string& op) { return op == "Conv" || op == "Add" || op == "AveragePool" || IsActivation(op); }
bool RunsOnHost(const std::string& op) {
  return op == "Flatten" || op == "ReduceL2" || op == "Div" || op == "Gemm" || IsActivation(op);
}

// Clip's bounds: attributes before opset 11, constant inputs after.
std::pair<float, float> ActivationBounds(const OnnxGraph& g, const OnnxNode& n) {
  if (n.op == "Relu") return {0.0f, kInf};
  float lo = n.Float("min", -kInf), hi = n.Float("max", kInf);
  for (size_t k = 1; k < std::min<size_t>(n.inputs.size(), 3); ++k) {
    if (n.inputs[k].empty()) continue;
    const OnnxTensor* t = g.Initializer(n.inputs[k]);
    if (!t || t->data.size() != 1) throw std::runtime_error(n.Label() + ": bounds must be constant scalars");
    (k == 1 ? lo : hi) = t->data[0];
  }
  return {lo, hi};
}

struct Nhwc {
  int64_t h = 0, w = 0, c = 0;
};

// ONNX's depthwise weight [out_c, 1, kh, kw] as XNNPACK's filter [1, kh, kw, out_c].
std::vector<float> DepthwiseFilter(const std::vector<float>& w, int64_t out_c, int64_t kh, int64_t kw) {
  std::vector<float> f(w.size());
  for (int64_t o = 0; o < out_c; ++o)
    for (int64_t y = 0; y < kh; ++y)
      for (int64_t x = 0; x < kw; ++x)
        f[static_cast<size_t>((y * kw + x) * out_c + o)] = w[static_cast<size_t>((o * kh + y) * kw + x)];
  return f;
}

// ONNX's weight [out_c, group_in, kh, kw] as XNNPACK's filter [out_c, kh, kw, group_in].
std::vector<float> DenseFilter(const std::vector<float>& w, int64_t out_c, int64_t group_in, int64_t kh, int64_t kw) {
  std::vector<float> f(w.size());
  for (int64_t o = 0; o < out_c; ++o)
    for (int64_t i = 0; i < group_in; ++i)
      for (int64_t y = 0; y < kh; ++y)
        for (int64_t x = 0; x < kw; ++x)
          f[static_cast<size_t>(((o * kh + y) * kw + x) * group_in + i)] =
              w[static_cast<size_t>(((o * group_in + i) * kh + y) * kw + x)];
  return f;
}

// A tensor's int8 encoding, real = scale * (q - zero_point) with q in [-128, 127], over a
// calibrated range widened to hold 0 (zero padding and ReLU's floor are then exact).
struct Quantization {
  float scale = 1;
  int32_t zero_point = 0;
};

// `min_scale`: at least this coarse (the range is then held with room to spare).
Quantization QuantizationOf(std::pair<float, float> range, float min_scale = 0) {
  const float lo = std::min(range.first, 0.0f), hi = std::max(range.second, 0.0f);
  Quantization q;
  q.scale = std::max(hi > lo ? (hi - lo) / 255.0f : 1.0f, min_scale);
  q.zero_point = std::clamp(static_cast<int32_t>(std::lround(-128.0f - lo / q.scale)), -128, 127);
  return q;
}

// XNNPACK's qs8 Add takes input scales of at least 2^-10 of its output's.
constexpr float kAddMinInputScale = 0x1.0p-10f;

// Deletes the subgraph when the constructor is done with it (the runtime keeps what it needs).
struct SubgraphDeleter {
  xnn_subgraph_t s;
  ~SubgraphDeleter() { xnn_delete_subgraph(s); }
};

}  // namespace

// Which of the nodes from the input to the output run in XNNPACK and which on the host, and
// which tensors leave XNNPACK.
struct XnnNetwork::Plan {
  std::vector<size_t> order;             // indices into the graph's nodes, in the order they run
  size_t split = 0;                      // order[0, split) run in XNNPACK, the rest on the host
  std::string out_name;                  // the network's output tensor
  std::string boundary;                  // XNNPACK's output: the host part's input (or out_name)
  std::string extra_name;                // the extra tensor ("" = none)
  bool extra_in_xnn = false;             // the extra tensor is a second external output of XNNPACK
  std::map<std::string, int> consumers;  // how many nodes of `order` read each tensor
};

XnnNetwork::Plan XnnNetwork::MakePlan(const OnnxGraph& g, const std::string& output, const std::string& extra) {
  Plan p;
  if (g.input.empty()) throw std::runtime_error(g.path + " has no graph input");
  p.out_name = output.empty() ? (g.outputs.empty() ? "" : g.outputs[0]) : g.TensorName(output);
  if (p.out_name.empty()) throw std::runtime_error(g.path + " has no graph output");
  p.order = g.NodesBetween(g.input, p.out_name);

  // Which tensors each node's outputs feed, within the nodes that compute the output.
  for (size_t i : p.order)
    for (const auto& in : g.nodes[i].inputs) ++p.consumers[in];

  // Nodes up to the first one that XNNPACK cannot run (or that takes a 2-d tensor) go to XNNPACK;
  // the rest must run on the host.
  while (p.split < p.order.size() && RunsInXnn(g.nodes[p.order[p.split]].op)) ++p.split;
  if (p.split == 0) throw std::runtime_error(g.nodes[p.order[0]].Label() + " cannot run in XNNPACK");
  std::set<std::string> xnn_tensors{g.input};
  for (size_t k = 0; k < p.split; ++k)
    for (const auto& o : g.nodes[p.order[k]].outputs) xnn_tensors.insert(o);
  p.boundary = p.out_name;
  for (size_t k = p.split; k < p.order.size(); ++k) {
    const OnnxNode& n = g.nodes[p.order[k]];
    if (!RunsOnHost(n.op))
      throw std::runtime_error(n.Label() + " is not supported by the XNNPACK path (after " +
                               g.nodes[p.order[p.split - 1]].Label() + ")");
    for (const auto& in : n.inputs) {
      if (!xnn_tensors.count(in)) continue;
      if (p.boundary != p.out_name && p.boundary != in)
        throw std::runtime_error("the XNNPACK path needs one tensor between its two parts; " + n.Label() +
                                 " reads a second one");
      p.boundary = in;
    }
  }
  if (p.split == p.order.size()) p.boundary = p.out_name;
  p.extra_name = extra.empty() ? "" : g.TensorName(extra);
  // An extra tensor inside XNNPACK (other than the boundary) is a second external output.
  p.extra_in_xnn = !p.extra_name.empty() && p.extra_name != p.boundary && xnn_tensors.count(p.extra_name);
  return p;
}

// Defines the XNNPACK part of a plan in a subgraph, node by node, with the NHWC shape of every
// tensor it computes. The weights it reorders are kept in the network's weights_ (XNNPACK reads
// them from there), and each Conv's multiply-accumulates are added to its macs_.
class XnnNetwork::SubgraphBuilder {
 public:
  // int8: null for a float subgraph. record: every tensor becomes an external output
  // (Calibrate's network), its buffer in net.recorded_.
  SubgraphBuilder(XnnNetwork& net, const OnnxGraph& g, const Plan& plan, xnn_subgraph_t sub, const TensorRanges* int8,
                  bool record)
      : net_(net), g_(g), plan_(plan), sub_(sub), int8_(int8), record_(record) {}
  // External value ids the subgraph needs: input, output, extra, and with `record` one per tensor.
  static uint32_t ExternalIds(const Plan& plan, bool record) {
    return kExtraId + 1 + (record ? static_cast<uint32_t>(plan.split) + 1 : 0);
  }

  void DefineInput(int height, int width);
  void DefineNodes();
  // The NHWC shape of a tensor the subgraph computes (throws std::out_of_range for another).
  const Nhwc& Shape(const std::string& name) const { return shapes_.at(name); }
  bool Computes(const std::string& name) const { return shapes_.count(name) > 0; }
  // e.g. "33 Conv (22 with a fused activation), 6 Add, 1 AveragePool".
  std::string Summary() const;

 private:
  const OnnxNode& Node(size_t k) const { return g_.nodes[plan_.order[k]]; }
  bool External(const std::string& name) const {
    return name == plan_.boundary || (plan_.extra_in_xnn && name == plan_.extra_name);
  }
  void Define(const std::string& name, const Nhwc& s);
  uint32_t Constant(std::vector<float> data, std::vector<size_t> dims);
  // int8: a new qint8 tensor for `name` with its calibrated range (at least min_scale coarse).
  uint32_t NewQuantized(const std::string& name, const Nhwc& s, float min_scale = 0);
  // An operator's result: float, or int8 (and, once ConvertOutputs runs after the operator,
  // converted into the external float tensor when it is an output).
  uint32_t Result(const std::string& name, const Nhwc& s);
  // A tensor as float or as int8 (int8 networks), converting it the first time it is needed so.
  // min_scale: an int8 form at least this coarse (one more, through float, when the first is finer).
  uint32_t Float(const std::string& name);
  uint32_t Quantized(const std::string& name, float min_scale = 0);
  // An operand of a Conv or Add: int8 in an int8 network.
  uint32_t Operand(const std::string& name) { return int8_ ? Quantized(name) : Float(name); }
  void Convert(uint32_t from, uint32_t to, const std::string& what);
  void ConvertOutputs();  // the int8 outputs of the node just defined into their float tensors
  // A Conv's filter (XNNPACK's layout) and bias as constants of the network's type.
  std::pair<uint32_t, uint32_t> ConvConstants(const OnnxNode& n, std::vector<float> filter, std::vector<size_t> dims,
                                              size_t channel_dim, std::vector<float> bias);
  const Nhwc& InputOf(const OnnxNode& n, size_t k) const;
  bool AddConv(size_t k);  // true when it fused the activation after it (node k + 1)
  bool FuseActivation(size_t k, std::string* result, float* lo, float* hi);
  void AddClamp(const OnnxNode& n);
  void AddAdd(const OnnxNode& n);
  void AddAveragePool(const OnnxNode& n);

  XnnNetwork& net_;
  const OnnxGraph& g_;
  const Plan& plan_;
  xnn_subgraph_t sub_;
  const TensorRanges* int8_;
  bool record_;
  uint32_t next_external_ = kExtraId + 1;
  std::map<std::string, uint32_t> ids_;   // float tensors
  std::map<std::string, uint32_t> qids_;  // int8 tensors
  std::map<std::string, Quantization> quantization_;
  std::vector<std::string> outputs_to_convert_;
  std::map<std::string, Nhwc> shapes_;
  int convs_ = 0, fused_ = 0, adds_ = 0, pools_ = 0, clamps_ = 0, converts_ = 0;
};

void XnnNetwork::SubgraphBuilder::Define(const std::string& name, const Nhwc& s) {
  const size_t dims[4] = {1, static_cast<size_t>(s.h), static_cast<size_t>(s.w), static_cast<size_t>(s.c)};
  const bool is_extra = plan_.extra_in_xnn && name == plan_.extra_name;
  const bool external = External(name) || record_;
  const uint32_t external_id = is_extra                 ? kExtraId
                               : name == plan_.boundary ? kOutputId
                               : record_                ? next_external_++
                                                        : XNN_INVALID_VALUE_ID;
  uint32_t id = 0;
  Check(xnn_define_tensor_value(sub_, xnn_datatype_fp32, 4, dims, nullptr, external_id,
                                external ? XNN_VALUE_FLAG_EXTERNAL_OUTPUT : 0, &id),
        "defining tensor " + name);
  ids_[name] = id;
  shapes_[name] = s;
  if (record_ && !External(name))
    net_.recorded_.push_back(
        Recorded{name, id, std::vector<float>(static_cast<size_t>(s.h * s.w * s.c) + XNN_EXTRA_BYTES / sizeof(float))});
}

uint32_t XnnNetwork::SubgraphBuilder::NewQuantized(const std::string& name, const Nhwc& s, float min_scale) {
  const auto range = int8_->find(name);
  if (range == int8_->end()) throw std::runtime_error("no calibrated range for tensor " + name);
  const Quantization q = QuantizationOf(range->second, min_scale);
  const size_t dims[4] = {1, static_cast<size_t>(s.h), static_cast<size_t>(s.w), static_cast<size_t>(s.c)};
  uint32_t id = 0;
  Check(xnn_define_quantized_tensor_value(sub_, xnn_datatype_qint8, q.zero_point, q.scale, 4, dims, nullptr,
                                          XNN_INVALID_VALUE_ID, 0, &id),
        "defining int8 tensor " + name);
  if (!qids_.count(name)) {  // the first int8 form is the one operands read
    qids_[name] = id;
    quantization_[name] = q;
  }
  shapes_[name] = s;
  return id;
}

uint32_t XnnNetwork::SubgraphBuilder::Result(const std::string& name, const Nhwc& s) {
  if (!int8_) {
    Define(name, s);
    return ids_.at(name);
  }
  const uint32_t id = NewQuantized(name, s);
  if (External(name)) {
    Define(name, s);
    outputs_to_convert_.push_back(name);  // after the node that computes it: XNNPACK runs nodes in order
  }
  return id;
}

void XnnNetwork::SubgraphBuilder::ConvertOutputs() {
  for (const std::string& name : outputs_to_convert_) Convert(qids_.at(name), ids_.at(name), name);
  outputs_to_convert_.clear();
}

uint32_t XnnNetwork::SubgraphBuilder::Float(const std::string& name) {
  if (const auto it = ids_.find(name); it != ids_.end()) return it->second;
  Define(name, shapes_.at(name));
  Convert(qids_.at(name), ids_.at(name), name);
  return ids_.at(name);
}

uint32_t XnnNetwork::SubgraphBuilder::Quantized(const std::string& name, float min_scale) {
  if (const auto it = qids_.find(name); it != qids_.end() && quantization_.at(name).scale >= min_scale)
    return it->second;
  // From the float tensor (converting an int8 one that is too fine back to float first).
  const uint32_t from = Float(name);
  const uint32_t id = NewQuantized(name, shapes_.at(name), min_scale);
  Convert(from, id, name);
  return id;
}

void XnnNetwork::SubgraphBuilder::Convert(uint32_t from, uint32_t to, const std::string& what) {
  Check(xnn_define_convert(sub_, from, to, 0), "converting " + what);
  ++converts_;
}

std::pair<uint32_t, uint32_t> XnnNetwork::SubgraphBuilder::ConvConstants(const OnnxNode& n, std::vector<float> filter,
                                                                         std::vector<size_t> dims, size_t channel_dim,
                                                                         std::vector<float> bias) {
  const size_t out_c = bias.size();
  if (!int8_) {
    const uint32_t f = Constant(std::move(filter), std::move(dims));
    return {f, Constant(std::move(bias), {out_c})};
  }
  // Per output channel: the filter's scale puts its largest weight at 127; the bias is int32 at
  // the scale of the products (input scale x filter scale), as XNNPACK's qc8 convolution takes it.
  const size_t inner = channel_dim == 0 ? filter.size() / out_c : 1;  // dense: [out_c, ...]; depthwise: [..., out_c]
  const auto channel = [&](size_t i) { return channel_dim == 0 ? i / inner : i % out_c; };
  std::vector<float> scale(out_c, 0.0f);
  for (size_t i = 0; i < filter.size(); ++i) scale[channel(i)] = std::max(scale[channel(i)], std::abs(filter[i]));
  for (float& v : scale) v = v > 0 ? v / 127.0f : 1.0f;
  std::vector<int8_t> q(filter.size());
  for (size_t i = 0; i < filter.size(); ++i)
    q[i] = static_cast<int8_t>(std::clamp(std::lround(filter[i] / scale[channel(i)]), -127L, 127L));
  const float in_scale = quantization_.at(n.inputs[0]).scale;
  std::vector<float> bias_scale(out_c);
  std::vector<int32_t> qb(out_c);
  for (size_t o = 0; o < out_c; ++o) {
    bias_scale[o] = in_scale * scale[o];
    qb[o] = static_cast<int32_t>(std::lround(bias[o] / bias_scale[o]));
  }
  net_.channel_scales_.push_back(std::move(scale));
  net_.int8_weights_.push_back(std::move(q));
  uint32_t f = 0, b = 0;
  Check(xnn_define_channelwise_quantized_tensor_value(sub_, xnn_datatype_qcint8, net_.channel_scales_.back().data(),
                                                      dims.size(), channel_dim, dims.data(),
                                                      net_.int8_weights_.back().data(), XNN_INVALID_VALUE_ID, 0, &f),
        n.Label() + ": int8 filter");
  net_.channel_scales_.push_back(std::move(bias_scale));
  net_.int32_biases_.push_back(std::move(qb));
  const size_t bias_dims[1] = {out_c};
  Check(xnn_define_channelwise_quantized_tensor_value(sub_, xnn_datatype_qcint32, net_.channel_scales_.back().data(), 1,
                                                      0, bias_dims, net_.int32_biases_.back().data(),
                                                      XNN_INVALID_VALUE_ID, 0, &b),
        n.Label() + ": int32 bias");
  return {f, b};
}

uint32_t XnnNetwork::SubgraphBuilder::Constant(std::vector<float> data, std::vector<size_t> dims) {
  net_.weights_.push_back(std::move(data));
  uint32_t id = 0;
  Check(xnn_define_tensor_value(sub_, xnn_datatype_fp32, dims.size(), dims.data(), net_.weights_.back().data(),
                                XNN_INVALID_VALUE_ID, 0, &id),
        "defining a weight");
  return id;
}

const Nhwc& XnnNetwork::SubgraphBuilder::InputOf(const OnnxNode& n, size_t k) const {
  if (k >= n.inputs.size() || !shapes_.count(n.inputs[k]))
    throw std::runtime_error(n.Label() + ": input " + std::to_string(k) + " is not a computed 4-d tensor");
  return shapes_.at(n.inputs[k]);
}

void XnnNetwork::SubgraphBuilder::DefineInput(int height, int width) {
  const size_t dims[4] = {1, static_cast<size_t>(height), static_cast<size_t>(width), 3};
  uint32_t id = 0;
  Check(
      xnn_define_tensor_value(sub_, xnn_datatype_fp32, 4, dims, nullptr, kInputId, XNN_VALUE_FLAG_EXTERNAL_INPUT, &id),
      "defining the input");
  ids_[g_.input] = id;
  shapes_[g_.input] = Nhwc{height, width, 3};
}

void XnnNetwork::SubgraphBuilder::DefineNodes() {
  for (size_t k = 0; k < plan_.split; ++k) {
    const OnnxNode& n = Node(k);
    if (n.outputs.size() != 1) throw std::runtime_error(n.Label() + " has more than one output");
    if (n.op == "Conv") {
      if (AddConv(k)) ++k;  // the activation fused into it
    } else if (IsActivation(n.op)) {
      AddClamp(n);
    } else if (n.op == "Add") {
      AddAdd(n);
    } else {
      AddAveragePool(n);
    }
    ConvertOutputs();
  }
}

// A Clip or Relu that alone reads the Conv's output runs inside the Conv (unless that output is
// itself returned, as the extra tensor).
bool XnnNetwork::SubgraphBuilder::FuseActivation(size_t k, std::string* result, float* lo, float* hi) {
  const auto readers = plan_.consumers.find(*result);
  if (k + 1 >= plan_.split || *result == plan_.boundary || *result == plan_.extra_name ||
      readers == plan_.consumers.end() || readers->second != 1)
    return false;
  const OnnxNode& next = Node(k + 1);
  if (!IsActivation(next.op) || next.inputs[0] != *result) return false;
  std::tie(*lo, *hi) = ActivationBounds(g_, next);
  *result = next.outputs[0];
  ++fused_;
  return true;
}

bool XnnNetwork::SubgraphBuilder::AddConv(size_t k) {
  const OnnxNode& n = Node(k);
  const Nhwc& in = InputOf(n, 0);
  const OnnxTensor* w = n.inputs.size() > 1 ? g_.Initializer(n.inputs[1]) : nullptr;
  if (!w || w->dims.size() != 4) throw std::runtime_error(n.Label() + " has no 4-d float weight initializer");
  const int64_t out_c = w->dims[0], group_in = w->dims[1], kh = w->dims[2], kw = w->dims[3];
  const int64_t group = n.Int("group", 1);
  if (group < 1 || group_in * group != in.c || out_c % group != 0)
    throw std::runtime_error(n.Label() + ": weight shape does not match " + std::to_string(in.c) + " input channels");
  const std::vector<int64_t> stride = n.Ints("strides", {1, 1}), dil = n.Ints("dilations", {1, 1});
  const std::vector<int64_t> pads = ResolvePads(n, in.h, in.w, kh, kw);  // top, left, bottom, right
  Nhwc out;
  out.c = out_c;
  out.h = (in.h + pads[0] + pads[2] - (dil[0] * (kh - 1) + 1)) / stride[0] + 1;
  out.w = (in.w + pads[1] + pads[3] - (dil[1] * (kw - 1) + 1)) / stride[1] + 1;
  if (out.h < 1 || out.w < 1) throw std::runtime_error(n.Label() + ": the input is too small for the kernel");
  std::vector<float> bias(static_cast<size_t>(out_c), 0.0f);
  if (n.inputs.size() > 2 && !n.inputs[2].empty()) {
    const OnnxTensor* b = g_.Initializer(n.inputs[2]);
    if (!b || b->data.size() != bias.size())
      throw std::runtime_error(n.Label() + " has no bias initializer of its size");
    bias = b->data;
  }
  std::string result = n.outputs[0];
  float lo = -kInf, hi = kInf;
  const bool fused = FuseActivation(k, &result, &lo, &hi);
  const uint32_t in_id = Operand(n.inputs[0]);
  const uint32_t out_id = Result(result, out);
  const auto u32 = [](int64_t v) { return static_cast<uint32_t>(v); };
  const auto z = [](int64_t v) { return static_cast<size_t>(v); };
  if (group > 1 && group == in.c && group_in == 1) {
    const auto [f_id, bias_id] =
        ConvConstants(n, DepthwiseFilter(w->data, out_c, kh, kw), {1, z(kh), z(kw), z(out_c)}, 3, std::move(bias));
    Check(xnn_define_depthwise_convolution_2d(sub_, u32(pads[0]), u32(pads[3]), u32(pads[2]), u32(pads[1]), u32(kh),
                                              u32(kw), u32(stride[0]), u32(stride[1]), u32(dil[0]), u32(dil[1]),
                                              u32(out_c / in.c), static_cast<size_t>(in.c), lo, hi, in_id, f_id,
                                              bias_id, out_id, 0),
          n.Label());
  } else {
    const auto [f_id, bias_id] = ConvConstants(n, DenseFilter(w->data, out_c, group_in, kh, kw),
                                               {z(out_c), z(kh), z(kw), z(group_in)}, 0, std::move(bias));
    Check(xnn_define_convolution_2d(sub_, u32(pads[0]), u32(pads[3]), u32(pads[2]), u32(pads[1]), u32(kh), u32(kw),
                                    u32(stride[0]), u32(stride[1]), u32(dil[0]), u32(dil[1]), u32(group),
                                    static_cast<size_t>(group_in), static_cast<size_t>(out_c / group), lo, hi, in_id,
                                    f_id, bias_id, out_id, 0),
          n.Label());
  }
  net_.macs_ += out.h * out.w * out_c * group_in * kh * kw;
  ++convs_;
  return fused;
}

void XnnNetwork::SubgraphBuilder::AddClamp(const OnnxNode& n) {
  const Nhwc in = InputOf(n, 0);
  const auto [lo, hi] = ActivationBounds(g_, n);
  const uint32_t in_id = Float(n.inputs[0]);
  Define(n.outputs[0], in);
  Check(xnn_define_clamp(sub_, lo, hi, in_id, ids_.at(n.outputs[0]), 0), n.Label());
  ++clamps_;
}

void XnnNetwork::SubgraphBuilder::AddAdd(const OnnxNode& n) {
  const Nhwc a = InputOf(n, 0), b = InputOf(n, 1);
  if (a.h != b.h || a.w != b.w || a.c != b.c) throw std::runtime_error(n.Label() + ": broadcasting is not supported");
  const uint32_t out_id = Result(n.outputs[0], a);
  const float min_scale = int8_ ? quantization_.at(n.outputs[0]).scale * kAddMinInputScale : 0;
  const uint32_t a_id = int8_ ? Quantized(n.inputs[0], min_scale) : Float(n.inputs[0]);
  const uint32_t b_id = int8_ ? Quantized(n.inputs[1], min_scale) : Float(n.inputs[1]);
  Check(xnn_define_add2(sub_, -kInf, kInf, a_id, b_id, out_id, 0), n.Label());
  ++adds_;
}

void XnnNetwork::SubgraphBuilder::AddAveragePool(const OnnxNode& n) {
  const Nhwc in = InputOf(n, 0);
  const std::vector<int64_t> kernel = n.Ints("kernel_shape", {});
  const std::vector<int64_t> stride = n.Ints("strides", {1, 1});
  if (kernel.size() != 2 || stride.size() != 2) throw std::runtime_error(n.Label() + " is not 2-d");
  const std::vector<int64_t> pads = ResolvePads(n, in.h, in.w, kernel[0], kernel[1]);
  if (std::any_of(pads.begin(), pads.end(), [](int64_t p) { return p != 0; }) || n.Int("ceil_mode", 0) != 0 ||
      n.Ints("dilations", {1, 1}) != std::vector<int64_t>{1, 1})
    throw std::runtime_error(n.Label() + ": padding, dilation and ceil_mode are not supported");
  Nhwc out{(in.h - kernel[0]) / stride[0] + 1, (in.w - kernel[1]) / stride[1] + 1, in.c};
  if (out.h < 1 || out.w < 1) throw std::runtime_error(n.Label() + ": the input is smaller than the window");
  const uint32_t in_id = Float(n.inputs[0]);
  Define(n.outputs[0], out);
  Check(xnn_define_average_pooling_2d(sub_, 0, 0, 0, 0, static_cast<uint32_t>(kernel[0]),
                                      static_cast<uint32_t>(kernel[1]), static_cast<uint32_t>(stride[0]),
                                      static_cast<uint32_t>(stride[1]), -kInf, kInf, in_id, ids_.at(n.outputs[0]), 0),
        n.Label());
  ++pools_;
}

std::string XnnNetwork::SubgraphBuilder::Summary() const {
  std::string s = std::to_string(convs_) + " Conv (" + std::to_string(fused_) + " with a fused activation), " +
                  std::to_string(adds_) + " Add, " + std::to_string(pools_) + " AveragePool";
  if (clamps_) s += ", " + std::to_string(clamps_) + " Clip/Relu";
  if (int8_) s = "int8: " + s + ", " + std::to_string(converts_) + " Convert";
  return s;
}

XnnNetwork::XnnNetwork(const OnnxGraph& g, const std::string& output, int height, int width, int threads,
                       const std::string& extra, const TensorRanges* int8)
    : height_(height), width_(width), int8_(int8 != nullptr) {
  Build(g, output, threads, extra, int8, false);
}

XnnNetwork::XnnNetwork(const OnnxGraph& g, const std::string& output, int height, int width, const std::string& extra,
                       CalibrateTag)
    : height_(height), width_(width) {
  Build(g, output, 1, extra, nullptr, true);
}

XnnNetwork::TensorRanges XnnNetwork::Calibrate(const OnnxGraph& g, const std::string& output, int height, int width,
                                               const std::vector<const float*>& inputs, const std::string& extra) {
  if (inputs.empty()) throw std::runtime_error("calibrating needs at least one input");
  XnnNetwork net(g, output, height, width, extra, CalibrateTag{});
  TensorRanges ranges;
  const auto widen = [&](const std::string& name, const float* v, size_t n) {
    auto [it, fresh] = ranges.try_emplace(name, kInf, -kInf);
    for (size_t i = 0; i < n; ++i) {
      it->second.first = std::min(it->second.first, v[i]);
      it->second.second = std::max(it->second.second, v[i]);
    }
  };
  std::vector<float> out(net.output_floats());  // one image's; only the tensors are read
  const size_t plane = static_cast<size_t>(height) * width;
  for (const float* in : inputs) {
    net.Forward({in}, out.data());
    widen(g.input, net.input_.data(), plane * 3);
    widen(net.boundary_name_, net.boundary_.data(), net.boundary_floats_);
    if (!net.extra_.empty()) widen(net.extra_name_, net.extra_.data(), net.extra_floats_);
    for (const Recorded& r : net.recorded_)
      widen(r.name, r.values.data(), r.values.size() - XNN_EXTRA_BYTES / sizeof(float));
  }
  return ranges;
}

void XnnNetwork::Build(const OnnxGraph& g, const std::string& output, int threads, const std::string& extra,
                       const TensorRanges* int8, bool record) {
  InitializeOnce();
  const Plan plan = MakePlan(g, output, extra);
  boundary_name_ = plan.boundary;
  extra_name_ = plan.extra_name;

  xnn_subgraph_t sub = nullptr;
  Check(xnn_create_subgraph(SubgraphBuilder::ExternalIds(plan, record), 0, &sub), "xnn_create_subgraph");
  const SubgraphDeleter sub_guard{sub};
  SubgraphBuilder xnn(*this, g, plan, sub, int8, record);
  xnn.DefineInput(height_, width_);
  xnn.DefineNodes();
  if (!xnn.Computes(plan.boundary))
    throw std::runtime_error("the XNNPACK part does not compute '" + plan.boundary + "'");
  const Nhwc bs = xnn.Shape(plan.boundary);
  boundary_h_ = bs.h;
  boundary_w_ = bs.w;
  boundary_c_ = bs.c;
  boundary_floats_ = static_cast<size_t>(bs.h * bs.w * bs.c);

  std::string host_names;
  const std::map<std::string, int> slots = BuildHostPart(g, plan, &host_names);
  host_result_ = slots.at(plan.out_name);
  if (plan.extra_in_xnn) {
    const Nhwc& es = xnn.Shape(plan.extra_name);
    extra_c_ = es.c, extra_h_ = es.h, extra_w_ = es.w;
    extra_floats_ = static_cast<size_t>(es.c * es.h * es.w);
  } else if (!plan.extra_name.empty()) {
    if (!slots.count(plan.extra_name))
      throw std::runtime_error("tensor '" + extra + "' is not computed on the way to the output");
    extra_slot_ = slots.at(plan.extra_name);
    extra_floats_ = static_cast<size_t>(host_shapes_[static_cast<size_t>(extra_slot_)].cols *
                                        host_shapes_[static_cast<size_t>(extra_slot_)].rows_per_image);
  }
  output_floats_ = static_cast<size_t>(host_shapes_[static_cast<size_t>(host_result_)].cols);
  host_values_.resize(host_shapes_.size());

  summary_ = xnn.Summary();
  if (!host_names.empty()) summary_ += "; host:" + host_names;
  StartRuntime(sub, threads, plan.extra_in_xnn);
}

// The host part, on [n, features] tensors in ONNX order: one slot per tensor, slot 0 the
// boundary. Returns the slot of each tensor it computes; appends " <op>" per node to *names.
std::map<std::string, int> XnnNetwork::BuildHostPart(const OnnxGraph& g, const Plan& plan, std::string* names) {
  std::map<std::string, int> slots{{plan.boundary, 0}};
  host_shapes_.push_back(HostShape{1, static_cast<int64_t>(boundary_floats_)});
  bool flattened = plan.split == plan.order.size();  // a 4-d output is returned NCHW-flattened
  for (size_t k = plan.split; k < plan.order.size(); ++k) {
    const OnnxNode& n = g.nodes[plan.order[k]];
    HostOp op;
    const HostShape shape = DescribeHostOp(g, n, slots, &flattened, &op);
    op.out = static_cast<int>(host_shapes_.size());
    host_shapes_.push_back(shape);
    slots[n.outputs[0]] = op.out;
    host_ops_.push_back(op);
    *names += " " + n.op;
  }
  return slots;
}

// Fills *op for node n (its inputs among `slots`) and returns the shape of its output.
XnnNetwork::HostShape XnnNetwork::DescribeHostOp(const OnnxGraph& g, const OnnxNode& n,
                                                 const std::map<std::string, int>& slots, bool* flattened, HostOp* op) {
  auto slot_of = [&](size_t i) {
    if (i >= n.inputs.size() || !slots.count(n.inputs[i]))
      throw std::runtime_error(n.Label() + ": input " + std::to_string(i) + " is not computed before it");
    return slots.at(n.inputs[i]);
  };
  op->op = n.op;
  op->in = slot_of(0);
  HostShape shape = host_shapes_[static_cast<size_t>(op->in)];
  if (!*flattened && n.op != "Flatten")
    throw std::runtime_error(n.Label() + " on a 4-d tensor is not supported on the host");
  if (n.op == "Flatten") {
    if (n.Int("axis", 1) != 1) throw std::runtime_error(n.Label() + ": only axis 1 is supported");
    *flattened = true;
  } else if (IsActivation(n.op)) {
    std::tie(op->lo, op->hi) = ActivationBounds(g, n);
  } else if (n.op == "ReduceL2") {
    const std::vector<int64_t> axes = n.Ints("axes", {1});
    if (axes.size() != 1 || (axes[0] != 1 && axes[0] != -1) || shape.rows_per_image != 1)
      throw std::runtime_error(n.Label() + ": only a reduction over the features of a 2-d tensor is supported");
    shape.cols = 1;  // keepdims or not, one value per row
  } else if (n.op == "Div") {
    if (const OnnxTensor* c = g.Initializer(n.inputs.size() > 1 ? n.inputs[1] : "")) {
      if (c->data.size() != 1) throw std::runtime_error(n.Label() + ": only a scalar constant divisor is supported");
      op->b = *c;
    } else {
      op->in2 = slot_of(1);
      const HostShape& d = host_shapes_[static_cast<size_t>(op->in2)];
      if (d.cols != 1 && d.cols != shape.cols) throw std::runtime_error(n.Label() + ": unsupported broadcast");
    }
  } else if (n.op == "Gemm") {
    const OnnxTensor* b = g.Initializer(n.inputs.size() > 1 ? n.inputs[1] : "");
    const OnnxTensor* c = n.inputs.size() > 2 && !n.inputs[2].empty() ? g.Initializer(n.inputs[2]) : nullptr;
    op->trans_b = n.Int("transB", 0) != 0;
    op->alpha = n.Float("alpha", 1.0f);
    op->beta = n.Float("beta", 1.0f);
    if (n.Int("transA", 0) != 0 || !b || b->dims.size() != 2)
      throw std::runtime_error(n.Label() + ": needs a constant 2-d B and no transA");
    const int64_t kdim = op->trans_b ? b->dims[1] : b->dims[0];
    const int64_t ndim = op->trans_b ? b->dims[0] : b->dims[1];
    if (kdim != shape.cols)
      throw std::runtime_error(n.Label() + ": B does not match " + std::to_string(shape.cols) + " inputs");
    if (n.inputs.size() > 2 && !n.inputs[2].empty() && (!c || c->data.size() != static_cast<size_t>(ndim)))
      throw std::runtime_error(n.Label() + ": only a constant bias of one value per output is supported");
    op->b = *b;
    if (c) op->c = *c;
    macs_ += kdim * ndim;
    shape.cols = ndim;
  }
  return shape;
}

// Creates the thread pool (threads > 1) and the runtime, and binds the input, boundary and extra
// buffers to it. The destructor does not run for a constructor that throws, so on failure this
// releases what it created itself.
void XnnNetwork::StartRuntime(xnn_subgraph* sub, int threads, bool extra_in_xnn) {
  if (threads > 1) {
    pool_ = pthreadpool_create(static_cast<size_t>(threads));
    if (!pool_) throw std::runtime_error("cannot create a thread pool of " + std::to_string(threads));
  }
  xnn_runtime_t runtime = nullptr;
  const xnn_status s = xnn_create_runtime_v2(sub, pool_, 0, &runtime);
  if (s != xnn_status_success) {
    if (pool_) pthreadpool_destroy(pool_);
    pool_ = nullptr;
    Check(s, "creating the runtime");
  }
  runtime_ = runtime;
  input_.assign(static_cast<size_t>(height_) * width_ * 3 + XNN_EXTRA_BYTES / sizeof(float), 0.0f);
  boundary_.assign(boundary_floats_ + XNN_EXTRA_BYTES / sizeof(float), 0.0f);
  extra_.assign(extra_in_xnn ? extra_floats_ + XNN_EXTRA_BYTES / sizeof(float) : 0, 0.0f);
  std::vector<xnn_external_value> ext{{kInputId, input_.data()}, {kOutputId, boundary_.data()}};
  if (extra_in_xnn) ext.push_back({kExtraId, extra_.data()});
  for (Recorded& r : recorded_) ext.push_back({r.id, r.values.data()});
  const xnn_status setup = xnn_setup_runtime(runtime_, ext.size(), ext.data());
  if (setup != xnn_status_success) {
    xnn_delete_runtime(runtime_);
    runtime_ = nullptr;
    if (pool_) pthreadpool_destroy(pool_);
    pool_ = nullptr;
    Check(setup, "setting up the runtime");
  }
}

XnnNetwork::~XnnNetwork() {
  if (runtime_) xnn_delete_runtime(runtime_);
  if (pool_) pthreadpool_destroy(pool_);
}

void XnnNetwork::Forward(const std::vector<const float*>& inputs, float* out, float* extra_out) {
  const int n = static_cast<int>(inputs.size());
  const size_t plane = static_cast<size_t>(height_) * width_;
  std::vector<float>& first = host_values_[0];
  first.resize(static_cast<size_t>(n) * boundary_floats_);
  for (int i = 0; i < n; ++i) {
    const float* chw = inputs[static_cast<size_t>(i)];
    for (size_t p = 0; p < plane; ++p)
      for (size_t c = 0; c < 3; ++c) input_[p * 3 + c] = chw[c * plane + p];
    Check(xnn_invoke_runtime(runtime_), "forward pass");
    // NHWC -> NCHW, the order ONNX flattens in.
    float* dst = first.data() + static_cast<size_t>(i) * boundary_floats_;
    const size_t hw = static_cast<size_t>(boundary_h_ * boundary_w_), ch = static_cast<size_t>(boundary_c_);
    for (size_t p = 0; p < hw; ++p)
      for (size_t c = 0; c < ch; ++c) dst[c * hw + p] = boundary_[p * ch + c];
    if (extra_out && !extra_.empty()) {
      float* e = extra_out + static_cast<size_t>(i) * extra_floats_;
      const size_t ehw = static_cast<size_t>(extra_h_ * extra_w_), ech = static_cast<size_t>(extra_c_);
      for (size_t p = 0; p < ehw; ++p)
        for (size_t c = 0; c < ech; ++c) e[c * ehw + p] = extra_[p * ech + c];
    }
  }
  RunHost(n, out);
  if (extra_out && extra_slot_ >= 0) {
    const std::vector<float>& v = host_values_[static_cast<size_t>(extra_slot_)];
    std::copy(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(static_cast<size_t>(n) * extra_floats_), extra_out);
  }
}

void XnnNetwork::RunHost(int n, float* out) {
  for (const HostOp& op : host_ops_) {
    const std::vector<float>& a = host_values_[static_cast<size_t>(op.in)];
    const int64_t a_cols = host_shapes_[static_cast<size_t>(op.in)].cols;
    const int64_t cols = host_shapes_[static_cast<size_t>(op.out)].cols;
    std::vector<float>& y = host_values_[static_cast<size_t>(op.out)];
    y.resize(static_cast<size_t>(n * cols));
    if (op.op == "Flatten") {
      y = a;
    } else if (IsActivation(op.op)) {
      for (size_t i = 0; i < y.size(); ++i) y[i] = std::min(std::max(a[i], op.lo), op.hi);
    } else if (op.op == "ReduceL2") {
      for (int r = 0; r < n; ++r) {
        double s = 0;
        for (int64_t j = 0; j < a_cols; ++j)
          s += static_cast<double>(a[static_cast<size_t>(r * a_cols + j)]) * a[static_cast<size_t>(r * a_cols + j)];
        y[static_cast<size_t>(r)] = static_cast<float>(std::sqrt(s));
      }
    } else if (op.op == "Div") {
      if (!op.b.data.empty()) {
        for (size_t i = 0; i < y.size(); ++i) y[i] = a[i] / op.b.data[0];
      } else {
        const std::vector<float>& d = host_values_[static_cast<size_t>(op.in2)];
        const int64_t d_cols = host_shapes_[static_cast<size_t>(op.in2)].cols;
        for (int r = 0; r < n; ++r)
          for (int64_t j = 0; j < cols; ++j)
            y[static_cast<size_t>(r * cols + j)] =
                a[static_cast<size_t>(r * cols + j)] / d[static_cast<size_t>(r * d_cols + (d_cols == 1 ? 0 : j))];
      }
    } else {  // Gemm: y = alpha * a * B(^T) + beta * c
      // Row by row (matrix-vector products): the head's 3840 x 128 takes 25 us an image this way
      // on one core of the benchmark machine, against 137 us through cv::gemm and 25-57 us as
      // one Eigen matrix product (which packs B again for every batch).
      using RowMajor = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
      const Eigen::Map<const RowMajor> B(op.b.data.data(), op.b.dims[0], op.b.dims[1]);
      for (int r = 0; r < n; ++r) {
        const Eigen::Map<const Eigen::RowVectorXf> x(a.data() + static_cast<size_t>(r * a_cols), a_cols);
        Eigen::Map<Eigen::RowVectorXf> row(y.data() + static_cast<size_t>(r * cols), cols);
        if (op.trans_b)
          row.noalias() = op.alpha * (x * B.transpose());
        else
          row.noalias() = op.alpha * (x * B);
      }
      if (!op.c.data.empty())
        for (int r = 0; r < n; ++r)
          for (int64_t j = 0; j < cols; ++j)
            y[static_cast<size_t>(r * cols + j)] += op.beta * op.c.data[static_cast<size_t>(j)];
    }
  }
  const std::vector<float>& result = host_values_[static_cast<size_t>(host_result_)];
  std::copy(result.begin(), result.begin() + static_cast<std::ptrdiff_t>(static_cast<size_t>(n) * output_floats_), out);
}

}  // namespace revisit::inference
