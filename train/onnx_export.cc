#include "train/onnx_export.h"

#include <fstream>
#include <stdexcept>

#include <onnx/onnx_pb.h>

#include "inference/model_spec.h"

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
      case OpType::kConv:
        x = w.Conv(net, x, op.name, op.kernel, op.stride, op.pad, op.group);
        break;
      case OpType::kRelu:
        x = w.Relu(x);
        break;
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

void ExportModel(DescriptorNet& net, const std::string& onnx_path, const nlohmann::json& extra) {
  ExportOnnx(net, onnx_path);
  inference::ModelSpec spec = net.arch().spec;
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

}  // namespace revisit::train
