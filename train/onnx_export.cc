#include "train/onnx_export.h"

#include <fstream>
#include <map>
#include <set>
#include <stdexcept>

#include <onnx/onnx_pb.h>

#include "inference/describer.h"
#include "inference/model_spec.h"
#include "inference/onnx_graph.h"
#include "train/onnx_blocks.h"

namespace revisit::train {

namespace {

class GraphWriter {
 public:
  explicit GraphWriter(onnx::GraphProto* g) : g_(g) {}

  std::string Fresh(const std::string& hint) { return hint + "_" + std::to_string(counter_++); }

  void Initializer(const std::string& name, const torch::Tensor& t) {
    torch::Tensor c = t.detach().contiguous().to(torch::kFloat32);
    onnx::TensorProto* init = g_->add_initializer();
    init->set_name(name);
    init->set_data_type(onnx::TensorProto::FLOAT);
    for (int64_t d : c.sizes()) init->add_dims(d);
    init->set_raw_data(c.data_ptr<float>(), c.numel() * sizeof(float));
  }

  onnx::NodeProto* Node(const std::string& type, const std::vector<std::string>& in, const std::string& out,
                        const std::string& name) {
    onnx::NodeProto* n = g_->add_node();
    n->set_op_type(type);
    n->set_name(name);
    for (const auto& i : in) n->add_input(i);
    n->add_output(out);
    return n;
  }

  static void Ints(onnx::NodeProto* n, const std::string& name, std::vector<int64_t> v) {
    onnx::AttributeProto* a = n->add_attribute();
    a->set_name(name);
    a->set_type(onnx::AttributeProto::INTS);
    for (int64_t x : v) a->add_ints(x);
  }
  static void Int(onnx::NodeProto* n, const std::string& name, int64_t v) {
    onnx::AttributeProto* a = n->add_attribute();
    a->set_name(name);
    a->set_type(onnx::AttributeProto::INT);
    a->set_i(v);
  }
  static void Float(onnx::NodeProto* n, const std::string& name, float v) {
    onnx::AttributeProto* a = n->add_attribute();
    a->set_name(name);
    a->set_type(onnx::AttributeProto::FLOAT);
    a->set_f(v);
  }

  std::string Conv(DescriptorNet& net, const std::string& x, const std::string& layer, int k, int s, int p, int g) {
    Initializer(layer + "/W", net.weight(layer));
    Initializer(layer + "/B", net.bias(layer));
    std::string y = layer;
    onnx::NodeProto* n = Node("Conv", {x, layer + "/W", layer + "/B"}, y, layer);
    Ints(n, "kernel_shape", {k, k});
    Ints(n, "strides", {s, s});
    Ints(n, "pads", {p, p, p, p});
    Int(n, "group", g);
    return y;
  }
  std::string Relu(const std::string& x) {
    std::string y = Fresh("relu");
    Node("Relu", {x}, y, y);
    return y;
  }

 private:
  onnx::GraphProto* g_;
  int counter_ = 0;
};

void ValueInfo(onnx::ValueInfoProto* v, const std::string& name, const std::vector<int64_t>& dims) {
  v->set_name(name);
  auto* tt = v->mutable_type()->mutable_tensor_type();
  tt->set_elem_type(onnx::TensorProto::FLOAT);
  auto* shape = tt->mutable_shape();
  shape->add_dim()->set_dim_param("N");
  for (int64_t d : dims) shape->add_dim()->set_dim_value(d);
}

}  // namespace

void ExportOnnx(DescriptorNet& net, const std::string& path) {
  const Architecture& arch = net.arch();
  onnx::ModelProto model;
  model.set_ir_version(6);
  model.set_producer_name("revisit-train");
  model.set_producer_version("0.1");
  auto* opset = model.add_opset_import();
  opset->set_domain("");
  opset->set_version(11);
  onnx::GraphProto* g = model.mutable_graph();
  g->set_name(arch.name);
  ValueInfo(g->add_input(), "data", {3, arch.spec.input_height, arch.spec.input_width});
  GraphWriter w(g);
  std::string x = "data";
  for (const Op& op : arch.ops) {
    switch (op.type) {
      case OpType::kConv: x = w.Conv(net, x, op.name, op.kernel, op.stride, op.pad, op.group); break;
      case OpType::kRelu: x = w.Relu(x); break;
      case OpType::kMaxPool: {
        std::string y = w.Fresh("pool");
        onnx::NodeProto* n = w.Node("MaxPool", {x}, y, y);
        GraphWriter::Ints(n, "kernel_shape", {op.kernel, op.kernel});
        GraphWriter::Ints(n, "strides", {op.stride, op.stride});
        GraphWriter::Int(n, "ceil_mode", 1);
        x = y;
        break;
      }
      case OpType::kLrn: {
        std::string y = w.Fresh("norm");
        onnx::NodeProto* n = w.Node("LRN", {x}, y, y);
        GraphWriter::Int(n, "size", op.lrn_size);
        GraphWriter::Float(n, "alpha", op.alpha);
        GraphWriter::Float(n, "beta", op.beta);
        GraphWriter::Float(n, "bias", op.bias);
        x = y;
        break;
      }
      case OpType::kFire: {
        std::string s = w.Relu(w.Conv(net, x, op.name + "/conv1x1_1", 1, 1, 0, 1));
        std::string e1 = w.Relu(w.Conv(net, s, op.name + "/conv1x1_2", 1, 1, 0, 1));
        std::string e3 = w.Relu(w.Conv(net, s, op.name + "/conv3x3_2", 3, 1, 1, 1));
        std::string y = op.name + "/concat";
        onnx::NodeProto* n = w.Node("Concat", {e1, e3}, y, y);
        GraphWriter::Int(n, "axis", 1);
        x = y;
        break;
      }
      case OpType::kFlatten: {
        std::string y = "flatten";
        onnx::NodeProto* n = w.Node("Flatten", {x}, y, y);
        GraphWriter::Int(n, "axis", 1);
        x = y;
        break;
      }
      case OpType::kFc: {
        w.Initializer(op.name + "/W", net.weight(op.name));
        w.Initializer(op.name + "/B", net.bias(op.name));
        onnx::NodeProto* n = w.Node("Gemm", {x, op.name + "/W", op.name + "/B"}, "descriptor", op.name);
        GraphWriter::Int(n, "transB", 1);
        x = "descriptor";
        break;
      }
    }
  }
  ValueInfo(g->add_output(), x, {arch.spec.descriptor_dim});
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  if (!out || !model.SerializeToOstream(&out)) throw std::runtime_error("cannot write ONNX file " + path);
}

void ExportTruncatedWithHead(const std::string& trunk_path, const std::string& layer, const torch::Tensor& weight,
                             const torch::Tensor& bias, const std::string& path, int pool_h, int pool_w,
                             const std::map<std::string, torch::Tensor>& replace) {
  onnx::ModelProto model;
  {
    std::ifstream in(trunk_path, std::ios::binary);
    if (!in || !model.ParseFromIstream(&in)) throw std::runtime_error("cannot read ONNX file " + trunk_path);
  }
  onnx::GraphProto* g = model.mutable_graph();
  std::string tensor = inference::OnnxGraph::Read(trunk_path).TensorName(layer);
  // Keep only the nodes the layer's output depends on (walking the graph backwards).
  std::set<std::string> needed{tensor};
  std::vector<bool> keep(static_cast<size_t>(g->node_size()), false);
  bool found = false;
  for (int i = g->node_size() - 1; i >= 0; --i) {
    const auto& n = g->node(i);
    bool produces = false;
    for (const auto& o : n.output()) produces |= needed.count(o) > 0;
    if (!produces) continue;
    keep[static_cast<size_t>(i)] = true;
    for (const auto& o : n.output()) found |= o == tensor;
    for (const auto& in : n.input()) needed.insert(in);
  }
  if (!found) throw std::runtime_error(trunk_path + " has no tensor or node named '" + layer + "'");
  onnx::GraphProto kept;
  kept.set_name(g->name() + "_revisit");
  for (int i = 0; i < g->node_size(); ++i)
    if (keep[static_cast<size_t>(i)]) *kept.add_node() = g->node(i);
  size_t replaced = 0;
  for (const auto& t : g->initializer()) {
    if (!needed.count(t.name())) continue;
    onnx::TensorProto* init = kept.add_initializer();
    *init = t;
    auto it = replace.find(t.name());
    if (it == replace.end()) continue;
    torch::Tensor v = it->second.detach().contiguous().to(torch::kFloat32);
    if (std::vector<int64_t>(t.dims().begin(), t.dims().end()) != v.sizes().vec())
      throw std::runtime_error("new value of initializer " + t.name() + " has the wrong shape");
    init->clear_float_data();
    init->set_data_type(onnx::TensorProto::FLOAT);
    init->set_raw_data(v.data_ptr<float>(), v.numel() * sizeof(float));
    ++replaced;
  }
  if (replaced != replace.size())
    throw std::runtime_error("some replaced weights are not initializers the layer needs");
  for (const auto& in : g->input())
    if (needed.count(in.name())) *kept.add_input() = in;
  GraphWriter w(&kept);
  if (pool_h > 1 || pool_w > 1) {
    onnx::NodeProto* pool = w.Node("AveragePool", {tensor}, "revisit_pool", "revisit_pool");
    GraphWriter::Ints(pool, "kernel_shape", {pool_h, pool_w});
    GraphWriter::Ints(pool, "strides", {pool_h, pool_w});
    tensor = "revisit_pool";
  }
  onnx::NodeProto* flat = w.Node("Flatten", {tensor}, "revisit_flatten", "revisit_flatten");
  GraphWriter::Int(flat, "axis", 1);
  // L2 normalisation as ReduceL2 + Div: OpenCV 4.6 has no LpNormalization layer but reads this
  // pair (tests/train_test.cc checks its output against LibTorch).
  onnx::NodeProto* l2 = w.Node("ReduceL2", {"revisit_flatten"}, "revisit_norm", "revisit_norm");
  GraphWriter::Ints(l2, "axes", {1});
  GraphWriter::Int(l2, "keepdims", 1);
  w.Node("Div", {"revisit_flatten", "revisit_norm"}, "revisit_l2", "revisit_l2");
  w.Initializer("revisit_head/W", weight);
  w.Initializer("revisit_head/B", bias);
  onnx::NodeProto* fc =
      w.Node("Gemm", {"revisit_l2", "revisit_head/W", "revisit_head/B"}, "descriptor", "revisit_head");
  GraphWriter::Int(fc, "transB", 1);
  ValueInfo(kept.add_output(), "descriptor", {weight.size(0)});
  *g = kept;
  model.set_producer_name("revisit-train");
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  if (!out || !model.SerializeToOstream(&out)) throw std::runtime_error("cannot write ONNX file " + path);
}

void WriteSidecar(const inference::ModelSpec& spec_in, const std::string& onnx_path, const nlohmann::json& extra) {
  inference::ModelSpec spec = spec_in;
  spec.output_layer = "";
  spec.extra = extra;
  nlohmann::json j = spec.ToJson();
  j["format"] = "revisit-model";
  j["format_version"] = 1;
  const std::string sidecar = inference::SidecarPathFor(onnx_path);
  std::ofstream out(sidecar, std::ios::trunc);
  if (!out) throw std::runtime_error("cannot write sidecar " + sidecar);
  out << j.dump(2) << "\n";
}

void AddRerankToSidecar(const std::string& onnx_path, const std::string& layer, int shortlist, float weight,
                        const nlohmann::json& provenance) {
  const std::string sidecar = inference::SidecarPathFor(onnx_path);
  inference::ModelSpec spec = inference::ModelSpec::Load(sidecar);
  inference::ModelSpec probe = spec;
  probe.output_layer = layer;
  probe.descriptor_dim = 0;  // the layer's flattened size
  probe.rerank.reset();
  const int dim = inference::Describer(onnx_path, probe, {inference::Engine::kOpenCv, 1}).spec().descriptor_dim;
  nlohmann::json j = spec.ToJson();
  nlohmann::json r = provenance;
  r.update({{"layer", layer}, {"dim", dim}, {"shortlist", shortlist}, {"weight", weight}, {"storage", "int8"}});
  j["rerank"] = r;
  inference::ModelSpec::FromJson(j);  // what revisitd will read must parse
  std::ofstream out(sidecar, std::ios::trunc);
  if (!out) throw std::runtime_error("cannot write sidecar " + sidecar);
  out << j.dump(2) << "\n";
}

void ExportModel(DescriptorNet& net, const std::string& onnx_path, const nlohmann::json& extra) {
  ExportOnnx(net, onnx_path);
  WriteSidecar(net.arch().spec, onnx_path, extra);
}

}  // namespace revisit::train
