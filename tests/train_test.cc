// Trainer: LibTorch and OpenCV dnn (reading the exported ONNX) must compute the same function,
// Caffe weights must land in the layers of the same name, and the loss must behave as written.
#include <cstdlib>
#include <filesystem>
#include <fstream>

#include <set>

#include <gtest/gtest.h>
#include <onnx/onnx_pb.h>
#include <opencv2/dnn.hpp>

#include "inference/describer.h"
#include "tests/synthetic_images.h"
#include "tests/test_util.h"
#include "train/frozen_trunk.h"
#include "train/net.h"
#include "train/onnx_blocks.h"
#include "train/onnx_export.h"
#include "train/rerank_compress.h"
#include "train/trainer.h"

namespace fs = std::filesystem;
using namespace revisit::train;

namespace {

void ExpectOpenCvMatchesTorch(const std::string& arch_name) {
  torch::manual_seed(7);
  DescriptorNet net(MakeArchitecture(arch_name, 128));
  {
    // Non-zero biases so that a dropped bias would be noticed.
    torch::NoGradGuard g;
    for (auto& p : net.parameters())
      if (p.dim() == 1) p.uniform_(-0.1, 0.1);
  }
  const fs::path onnx = revisit::testing::FreshTempDir("revisit_train") / (arch_name + ".onnx");
  ExportModel(net, onnx.string(), {{"test", true}});
  revisit::inference::Describer describer({onnx.string(), ""});
  EXPECT_EQ(describer.spec().descriptor_dim, 128);
  const auto& spec = net.arch().spec;
  torch::Tensor x = torch::randn({3, 3, spec.input_height, spec.input_width}) * 50;
  torch::Tensor expected;
  {
    torch::NoGradGuard g;
    expected = net.Embed(x);
  }
  x = x.contiguous();
  std::vector<const float*> inputs;
  for (int i = 0; i < 3; ++i) inputs.push_back(x.data_ptr<float>() + i * x[0].numel());
  cv::Mat got = describer.Describe(inputs);
  ASSERT_EQ(got.rows, 3);
  ASSERT_EQ(got.cols, 128);
  double max_diff = 0;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 128; ++j)
      max_diff = std::max(max_diff, std::abs(double(got.at<float>(i, j)) - expected[i][j].item<double>()));
  EXPECT_LT(max_diff, 1e-4) << arch_name;
}

}  // namespace

TEST(Architecture, caffenet4_has_the_papers_layers_and_shapes) {
  auto shapes = ParamShapes(MakeArchitecture("caffenet4"));
  ASSERT_EQ(shapes.size(), 5u);
  EXPECT_EQ(shapes[0].name, "conv1");
  EXPECT_EQ(shapes[0].weight, (std::vector<int64_t>{96, 3, 11, 11}));
  EXPECT_EQ(shapes[1].weight, (std::vector<int64_t>{256, 48, 5, 5}));   // group 2
  EXPECT_EQ(shapes[3].weight, (std::vector<int64_t>{384, 192, 3, 3}));  // conv4, group 2
  // 120x160 -> conv1 28x38 -> pool 14x19 -> pool 7x9 (Caffe rounds up)
  EXPECT_EQ(shapes[4].weight, (std::vector<int64_t>{128, 384 * 7 * 9}));
}

TEST(Architecture, caffe_pooling_rounds_up) {
  EXPECT_EQ(CaffePoolOut(28, 3, 2), 14);
  EXPECT_EQ(CaffePoolOut(38, 3, 2), 19);
  EXPECT_EQ(CaffePoolOut(57, 3, 2), 28);
  EXPECT_THROW(MakeArchitecture("vgg16"), std::invalid_argument);
}

TEST(OnnxExport, opencv_matches_libtorch_caffenet4) { ExpectOpenCvMatchesTorch("caffenet4"); }
TEST(OnnxExport, opencv_matches_libtorch_squeezenet_fire5) { ExpectOpenCvMatchesTorch("squeezenet_fire5"); }
TEST(OnnxExport, opencv_matches_libtorch_squeezenet_fire9) { ExpectOpenCvMatchesTorch("squeezenet_fire9"); }

TEST(CaffeInit, weights_land_in_layers_of_the_same_name) {
  // OpenCV cannot write a caffemodel, so this uses the pretrained SqueezeNet when ../shared is
  // there (REVISIT_SHARED overrides) and checks values against OpenCV's own reading of it.
  const char* root = std::getenv("REVISIT_SHARED");
  fs::path dir = fs::path(root ? root : "../shared") / "models/squeezenet_v1.0";
  if (!fs::exists(dir / "squeezenet_v1.0.caffemodel")) GTEST_SKIP() << "no pretrained SqueezeNet at " << dir;
  DescriptorNet net(MakeArchitecture("squeezenet_fire5"));
  auto loaded = LoadCaffe(net, (dir / "deploy.prototxt").string(), (dir / "squeezenet_v1.0.caffemodel").string());
  EXPECT_EQ(loaded.size(), 1u + 4 * 3);  // conv1 + fire2..5 x 3 convolutions; fc stays new
  cv::dnn::Net caffe =
      cv::dnn::readNetFromCaffe((dir / "deploy.prototxt").string(), (dir / "squeezenet_v1.0.caffemodel").string());
  for (const std::string name : {"conv1", "fire3/conv3x3_2", "fire5/conv1x1_1"}) {
    cv::Mat w = caffe.getParam(name, 0), b = caffe.getParam(name, 1);
    torch::Tensor tw = net.weight(name).flatten();
    EXPECT_FLOAT_EQ(tw[0].item<float>(), w.ptr<float>()[0]) << name;
    EXPECT_FLOAT_EQ(tw[tw.numel() - 1].item<float>(), w.ptr<float>()[w.total() - 1]) << name;
    EXPECT_FLOAT_EQ(net.bias(name)[3].item<float>(), b.ptr<float>()[3]) << name;
  }
}

TEST(RatioLoss, zero_when_negative_far_and_positive_close) {
  torch::Tensor a = torch::zeros({1, 2}), p = torch::zeros({1, 2}), n = torch::tensor({{3.0f, 0.0f}});
  auto [loss, active] = RatioLoss(a, p, n, torch::Tensor(), 1.0f);
  EXPECT_NEAR(loss.item<float>(), 0.0f, 1e-6);
  EXPECT_EQ(active, 0.0);
}

TEST(RatioLoss, matches_the_papers_formula) {
  // d(a,p) = 1, d(a,n) = 1: 1 - 1/(1+1) = 0.5
  torch::Tensor a = torch::zeros({1, 2}), p = torch::tensor({{1.0f, 0.0f}}), n = torch::tensor({{0.0f, 1.0f}});
  auto [loss, active] = RatioLoss(a, p, n, torch::Tensor(), 1.0f);
  EXPECT_NEAR(loss.item<float>(), 0.5f, 1e-5);
  EXPECT_EQ(active, 1.0);
}

TEST(FrozenTrunk, exported_trunk_plus_head_matches_opencv_trunk_features_through_libtorch_head) {
  // A small ONNX "ImageNet trunk" made here: SqueezeNet fire5 with random weights, read up to
  // fire3/concat (so the export must drop fire4, fire5 and the fc).
  torch::manual_seed(11);
  DescriptorNet trunk_net(MakeArchitecture("squeezenet_fire5", 128));
  const fs::path dir = revisit::testing::FreshTempDir("revisit_frozen");
  const std::string trunk_path = (dir / "trunk.onnx").string();
  ExportOnnx(trunk_net, trunk_path);
  FrozenTrunk trunk;
  trunk.onnx_path = trunk_path;
  trunk.layer = "onnx_node!fire3/concat";  // OpenCV prefixes every ONNX layer name
  trunk.input = trunk_net.arch().spec;

  revisit::inference::ModelSpec feat_spec = trunk.input;
  feat_spec.output_layer = trunk.layer;
  feat_spec.descriptor_dim = 0;
  feat_spec.l2_normalize = true;
  revisit::inference::Describer features(trunk_path, feat_spec);
  const int64_t f = features.spec().descriptor_dim;
  ASSERT_GT(f, 1000);

  LinearHead head{torch::randn({16, f}) * 0.05, torch::randn({16}) * 0.1};
  const std::string out = (dir / "model.onnx").string();
  ExportFrozenTrunkModel(trunk, head, out, {{"test", true}});
  revisit::inference::Describer model({out, ""});
  ASSERT_EQ(model.spec().descriptor_dim, 16);
  {
    // Later layers and their weights are gone; the head is there.
    onnx::ModelProto m;
    std::ifstream in(out, std::ios::binary);
    ASSERT_TRUE(m.ParseFromIstream(&in));
    for (const auto& n : m.graph().node()) EXPECT_EQ(n.name().rfind("fire4", 0), std::string::npos) << n.name();
    std::set<std::string> inits;
    for (const auto& t : m.graph().initializer()) inits.insert(t.name());
    EXPECT_TRUE(inits.count("fire3/conv3x3_2/W"));
    EXPECT_FALSE(inits.count("fire5/conv3x3_2/W"));
    EXPECT_TRUE(inits.count("revisit_head/W"));
  }

  torch::Tensor x = (torch::randn({3, 3, trunk.input.input_height, trunk.input.input_width}) * 50).contiguous();
  std::vector<const float*> inputs;
  for (int i = 0; i < 3; ++i) inputs.push_back(x.data_ptr<float>() + i * x[0].numel());
  cv::Mat feats = features.Describe(inputs), got = model.Describe(inputs);
  torch::Tensor ft = torch::from_blob(feats.ptr<float>(), {3, f}).clone();
  torch::Tensor expected =
      torch::nn::functional::normalize(head.Apply(ft), torch::nn::functional::NormalizeFuncOptions().dim(1));
  double max_diff = 0;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 16; ++j)
      max_diff = std::max(max_diff, std::abs(double(got.at<float>(i, j)) - expected[i][j].item<double>()));
  EXPECT_LT(max_diff, 1e-4);
  EXPECT_THROW(ExportTruncatedWithHead(trunk_path, "no_such_tensor", head.weight, head.bias, (dir / "x.onnx").string()),
               std::runtime_error);

  // With pooling: OpenCV's AveragePool in the exported file matches LibTorch's pooling of the
  // unpooled features (what the trainer trains on).
  const std::vector<int64_t> shape = TrunkOutputShape(trunk);
  ASSERT_EQ(shape.size(), 3u);
  ASSERT_EQ(shape[0] * shape[1] * shape[2], f);
  auto divisor = [](int64_t n) {
    for (int d = 2; d <= n; ++d)
      if (n % d == 0) return d;
    return 1;
  };
  trunk.pool_h = divisor(shape[1]);
  trunk.pool_w = divisor(shape[2]);
  ASSERT_GT(trunk.pool_h * trunk.pool_w, 1);
  torch::Tensor pooled = PoolFeatures(ft, shape, trunk);
  ASSERT_EQ(pooled.size(1), f / (trunk.pool_h * trunk.pool_w));
  LinearHead pooled_head{torch::randn({16, pooled.size(1)}) * 0.05, torch::randn({16}) * 0.1};
  const std::string pooled_out = (dir / "pooled.onnx").string();
  ExportFrozenTrunkModel(trunk, pooled_head, pooled_out, {{"test", true}});
  cv::Mat got_pooled = revisit::inference::Describer({pooled_out, ""}).Describe(inputs);
  torch::Tensor expected_pooled =
      torch::nn::functional::normalize(pooled_head.Apply(pooled), torch::nn::functional::NormalizeFuncOptions().dim(1));
  max_diff = 0;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 16; ++j)
      max_diff =
          std::max(max_diff, std::abs(double(got_pooled.at<float>(i, j)) - expected_pooled[i][j].item<double>()));
  EXPECT_LT(max_diff, 1e-4);
  // Windows that do not tile the map are refused.
  trunk.pool_w = static_cast<int>(shape[2]) + 1;
  EXPECT_THROW(PoolFeatures(ft, shape, trunk), std::invalid_argument);
}

TEST(FrozenTrunk, pca_head_finds_the_principal_directions_and_centres_the_data) {
  // 200 training rows in 10-d: large spread along e0, medium along e1, small noise elsewhere,
  // around a non-zero mean.
  DataSet data;
  RouteData route;
  route.traversals.resize(2);
  route.train_begin = 0;
  route.train_end = 100;
  data.routes.push_back(route);
  FeatureCache cache;
  torch::manual_seed(3);
  torch::Tensor X = torch::randn({200, 10}) * 0.01;
  X.select(1, 0) += torch::randn({200}) * 3;
  X.select(1, 1) += torch::randn({200}) * 1;
  X += torch::arange(10).to(torch::kFloat32) * 0.5;
  cache.features = X;
  for (int t = 0; t < 2; ++t)
    for (int i = 0; i < 100; ++i) cache.rows[{0, t, i}] = t * 100 + i;
  LinearHead h = PcaHead(cache, data, 2, 0.0f);
  ASSERT_EQ(h.weight.size(0), 2);
  EXPECT_GT(std::abs(h.weight[0][0].item<double>()), 0.99);
  EXPECT_GT(std::abs(h.weight[1][1].item<double>()), 0.99);
  torch::Tensor centred = h.Apply(X).mean(0);
  EXPECT_LT(centred.abs().max().item<double>(), 1e-3);
  // Whitening scales the second direction up relative to the first (by about 3x at power 0.5).
  LinearHead w = PcaHead(cache, data, 2, 0.5f);
  const double ratio = w.weight[1].norm().item<double>() / w.weight[0].norm().item<double>();
  EXPECT_GT(ratio, 2.0);
  EXPECT_LT(ratio, 4.5);
}

namespace {

// A MobileNet-like ONNX model written here: stem conv -> Clip -> [1x1 expand -> Clip ->
// depthwise 3x3 (auto_pad SAME_UPPER, stride 1) -> Clip -> 1x1 project -> Add] -> depthwise
// 3x3 stride 2 with asymmetric pads -> MaxPool -> 1x1 conv. Tensors: "stem" (after the first
// Clip), "block" (after the Add), "down", "pooled", "out".
std::string WriteBlockModel(const fs::path& dir) {
  onnx::ModelProto model;
  model.set_ir_version(6);
  auto* opset = model.add_opset_import();
  opset->set_domain("");
  opset->set_version(10);
  onnx::GraphProto* g = model.mutable_graph();
  g->set_name("blocks");
  auto value = [](onnx::ValueInfoProto* v, const std::string& name, std::vector<int64_t> dims) {
    v->set_name(name);
    auto* tt = v->mutable_type()->mutable_tensor_type();
    tt->set_elem_type(onnx::TensorProto::FLOAT);
    for (int64_t d : dims) tt->mutable_shape()->add_dim()->set_dim_value(d);
  };
  value(g->add_input(), "data", {1, 3, 24, 32});
  auto init = [&](const std::string& name, const torch::Tensor& t) {
    onnx::TensorProto* p = g->add_initializer();
    p->set_name(name);
    p->set_data_type(onnx::TensorProto::FLOAT);
    for (int64_t d : t.sizes()) p->add_dims(d);
    torch::Tensor c = t.contiguous();
    p->set_raw_data(c.data_ptr<float>(), c.numel() * sizeof(float));
  };
  auto node = [&](const std::string& op, std::vector<std::string> in, const std::string& out) {
    onnx::NodeProto* n = g->add_node();
    n->set_op_type(op);
    for (auto& i : in) n->add_input(i);
    n->add_output(out);
    return n;
  };
  auto ints = [](onnx::NodeProto* n, const std::string& name, std::vector<int64_t> v) {
    auto* a = n->add_attribute();
    a->set_name(name);
    a->set_type(onnx::AttributeProto::INTS);
    for (int64_t x : v) a->add_ints(x);
  };
  auto attr_int = [](onnx::NodeProto* n, const std::string& name, int64_t v) {
    auto* a = n->add_attribute();
    a->set_name(name);
    a->set_type(onnx::AttributeProto::INT);
    a->set_i(v);
  };
  auto attr_float = [](onnx::NodeProto* n, const std::string& name, float v) {
    auto* a = n->add_attribute();
    a->set_name(name);
    a->set_type(onnx::AttributeProto::FLOAT);
    a->set_f(v);
  };
  auto attr_str = [](onnx::NodeProto* n, const std::string& name, const std::string& v) {
    auto* a = n->add_attribute();
    a->set_name(name);
    a->set_type(onnx::AttributeProto::STRING);
    a->set_s(v);
  };
  auto conv = [&](const std::string& name, const std::string& in, int64_t cin, int64_t cout, int64_t k, int64_t group) {
    init(name + "/W", torch::randn({cout, cin / group, k, k}) * (1.0 / std::sqrt(double(cin / group * k * k))));
    init(name + "/B", torch::randn({cout}) * 0.1);
    onnx::NodeProto* n = node("Conv", {in, name + "/W", name + "/B"}, name);
    ints(n, "kernel_shape", {k, k});
    attr_int(n, "group", group);
    return n;
  };
  auto clip = [&](const std::string& in, const std::string& out) {
    onnx::NodeProto* n = node("Clip", {in}, out);
    attr_float(n, "min", 0.0f);
    attr_float(n, "max", 6.0f);
  };
  torch::manual_seed(21);
  ints(conv("stem_conv", "data", 3, 8, 3, 1), "pads", {1, 1, 1, 1});
  clip("stem_conv", "stem");
  conv("expand", "stem", 8, 24, 1, 1);
  clip("expand", "expand_relu");
  attr_str(conv("dw", "expand_relu", 24, 24, 3, 24), "auto_pad", "SAME_UPPER");
  clip("dw", "dw_relu");
  conv("project", "dw_relu", 24, 8, 1, 1);
  node("Add", {"project", "stem"}, "block");
  onnx::NodeProto* down = conv("down", "block", 8, 8, 3, 8);
  ints(down, "strides", {2, 2});
  ints(down, "pads", {0, 0, 1, 1});
  onnx::NodeProto* pool = node("MaxPool", {"down"}, "pooled");
  ints(pool, "kernel_shape", {2, 2});
  ints(pool, "strides", {2, 2});
  conv("out_conv", "pooled", 8, 4, 1, 1);
  value(g->add_output(), "out_conv", {1, 4, 3, 4});
  const std::string path = (dir / "blocks.onnx").string();
  std::ofstream out(path, std::ios::binary);
  EXPECT_TRUE(model.SerializeToOstream(&out));
  return path;
}

// `layer`'s output; fusion is off so that a Clip fused into its Conv stays a layer of its own.
cv::Mat OpenCvTensor(cv::dnn::Net& net, const torch::Tensor& x, const std::string& layer) {
  net.enableFusion(false);
  std::vector<int> size(x.sizes().begin(), x.sizes().end());
  net.setInput(cv::Mat(static_cast<int>(size.size()), size.data(), CV_32F, x.data_ptr<float>()).clone());
  return net.forward(layer).clone();
}

torch::Tensor ToTorch(const cv::Mat& m) {
  std::vector<int64_t> size(m.size.p, m.size.p + m.dims);
  return torch::from_blob(const_cast<float*>(m.ptr<float>()), size).clone();
}

}  // namespace

TEST(OnnxBlocks, libtorch_runs_the_nodes_between_two_tensors_as_opencv_does) {
  const fs::path dir = revisit::testing::FreshTempDir("revisit_blocks");
  const std::string path = WriteBlockModel(dir);
  cv::dnn::Net net = cv::dnn::readNet(path);
  torch::manual_seed(5);
  torch::Tensor x = torch::randn({1, 3, 24, 32}).contiguous();
  // OpenCV 4.6 calls these unnamed nodes "onnx_node_output_0!<tensor>"; OnnxBlocks takes that,
  // "onnx_node!<tensor>" (how it calls MobileNet v2's nodes) and bare tensor names.
  torch::Tensor stem = ToTorch(OpenCvTensor(net, x, "onnx_node_output_0!stem"));
  torch::Tensor down = ToTorch(OpenCvTensor(net, x, "onnx_node_output_0!down"));
  OnnxBlocks blocks(path, "onnx_node!stem", "down");
  EXPECT_EQ(blocks.Describe(), "Conv Clip Conv Clip Conv Add Conv");
  EXPECT_EQ(blocks.Parameters().size(), 8u);  // four convolutions, weight and bias each
  EXPECT_EQ(blocks.WeightCount(), (24 * 8 + 24) + (24 * 9 + 24) + (8 * 24 + 8) + (8 * 9 + 8));
  torch::Tensor got = blocks.Forward(stem);
  ASSERT_EQ(got.sizes(), down.sizes());
  EXPECT_LT((got - down).abs().max().item<double>(), 1e-4);

  // Gradients reach every weight; SetWeights restores saved values.
  const auto saved = blocks.Weights();
  blocks.SetRequiresGrad(true);
  blocks.Forward(stem).pow(2).sum().backward();
  for (const auto& p : blocks.Parameters()) {
    ASSERT_TRUE(p.grad().defined());
    EXPECT_GT(p.grad().abs().sum().item<double>(), 0);
  }
  {
    torch::NoGradGuard g;
    for (auto& p : blocks.Parameters()) p.add_(0.05);
  }
  blocks.SetRequiresGrad(false);
  EXPECT_GT((blocks.Forward(stem) - down).abs().max().item<double>(), 1e-3);
  blocks.SetWeights(saved);
  EXPECT_LT((blocks.Forward(stem) - down).abs().max().item<double>(), 1e-4);

  // Unsupported or ill-posed stretches are refused before any training.
  EXPECT_THROW(OnnxBlocks(path, "stem", "out_conv"), std::runtime_error);      // MaxPool in between
  EXPECT_THROW(OnnxBlocks(path, "block", "stem"), std::runtime_error);         // stem does not depend on block
  EXPECT_THROW(OnnxBlocks(path, "expand_relu", "block"), std::runtime_error);  // the Add also needs "stem"
  EXPECT_THROW(OnnxBlocks(path, "stem", "no_such_tensor"), std::runtime_error);
}

TEST(OnnxBlocks, export_writes_the_tuned_weights_back_into_the_trunk) {
  const fs::path dir = revisit::testing::FreshTempDir("revisit_blocks_export");
  const std::string path = WriteBlockModel(dir);
  cv::dnn::Net net = cv::dnn::readNet(path);
  torch::manual_seed(6);
  torch::Tensor x = torch::randn({2, 3, 24, 32}).contiguous();
  torch::Tensor stem = ToTorch(OpenCvTensor(net, x, "onnx_node_output_0!stem"));
  OnnxBlocks blocks(path, "stem", "block");
  {
    torch::NoGradGuard g;
    for (auto& p : blocks.Parameters()) p.mul_(1.5).add_(0.02);  // "fine-tuned"
  }
  LinearHead head{torch::randn({6, 8 * 24 * 16}) * 0.05, torch::randn({6}) * 0.1};
  const std::string out = (dir / "tuned.onnx").string();
  ExportTruncatedWithHead(path, "block", head.weight, head.bias, out, 1, 2, blocks.Weights());
  cv::dnn::Net tuned = cv::dnn::readNet(out);
  torch::Tensor got = ToTorch(OpenCvTensor(tuned, x, "descriptor"));
  torch::Tensor y =
      torch::nn::functional::avg_pool2d(blocks.Forward(stem), torch::nn::functional::AvgPool2dFuncOptions({1, 2}));
  y = torch::nn::functional::normalize(y.flatten(1), torch::nn::functional::NormalizeFuncOptions().dim(1));
  EXPECT_LT((got - head.Apply(y)).abs().max().item<double>(), 1e-4);
  // A replacement of the wrong shape, or for a weight the layer does not need, is refused.
  auto bad = blocks.Weights();
  bad.begin()->second = torch::zeros({1});
  EXPECT_THROW(ExportTruncatedWithHead(path, "block", head.weight, head.bias, out, 1, 2, bad), std::runtime_error);
  EXPECT_THROW(ExportTruncatedWithHead(path, "block", head.weight, head.bias, out, 1, 2,
                                       {{"out_conv/W", torch::zeros({4, 8, 1, 1})}}),
               std::runtime_error);
}

namespace {
// A copy of the shipped model and its sidecar in `dir`, and a route of `n` synthetic images.
std::string ShippedCopy(const fs::path& dir) {
  const std::string model = (dir / "model.onnx").string();
  fs::copy_file(revisit::inference::DefaultModelPath(), model);
  fs::copy_file(revisit::inference::SidecarPathFor(revisit::inference::DefaultModelPath()),
                revisit::inference::SidecarPathFor(model));
  return model;
}
DataSet SyntheticRoute(const fs::path& dir, int n, int train_end) {
  DataSet data;
  RouteData route;
  route.name = "synthetic";
  route.train_begin = 0;
  route.train_end = train_end;
  TraversalData t;
  t.name = "a";
  t.dir = dir.string();
  for (int i = 0; i < n; ++i) {
    t.files.push_back((dir / ("img" + std::to_string(100 + i) + ".png")).string());
    cv::imwrite(t.files.back(), revisit::testing::PlaceImage(i));
  }
  route.traversals.push_back(t);
  data.routes.push_back(route);
  return data;
}
}  // namespace

// revisit-train --compress-rerank's fit: the sidecar gets a projection of block 10's 96 channels
// fitted on the training range alone, and the model then describes with it.
TEST(RerankCompress, writes_a_projection_the_describer_applies) {
  const fs::path dir = revisit::testing::FreshTempDir("revisit_rerank_compress");
  const std::string model = ShippedCopy(dir);
  const DataSet data = SyntheticRoute(dir, 12, 8);
  RerankCompressOptions o;
  o.keep = 4;
  o.threads = 1;
  AddRerankProjectionToSidecar(model, data, o);
  const auto spec = revisit::inference::ModelSpec::Load(revisit::inference::SidecarPathFor(model));
  ASSERT_TRUE(spec.rerank && spec.rerank->projection);
  EXPECT_EQ(spec.rerank->layer_dim, 7680);
  EXPECT_EQ(spec.rerank->dim, 4 * 80);
  EXPECT_EQ(spec.rerank->projection->channels, 96);
  EXPECT_FALSE(spec.rerank->projection->Quantised());
  EXPECT_EQ(spec.extra["rerank"]["projection"]["fitted_on"]["images"], 8);  // the training range only
  EXPECT_FALSE(spec.extra.contains("confidence"));  // calibrated on the uncompressed second stage
  EXPECT_FALSE(spec.rerank->confidence_single.has_value());
  const double retained = spec.extra["rerank"]["projection"]["retained_variance"];
  EXPECT_GT(retained, 0);
  EXPECT_LE(retained, 1);
  revisit::inference::Describer d(model, spec);
  std::vector<float> in(spec.InputFloats());
  revisit::inference::Preprocess(revisit::testing::PlaceImage(3), spec, in.data());
  cv::Mat second;
  d.Describe({in.data()}, &second);
  EXPECT_EQ(second.cols, 320);
  // A second fit on the same data writes the same matrix (a fit starts from the layer itself).
  const std::vector<float> first = spec.rerank->projection->matrix;
  AddRerankProjectionToSidecar(model, data, o);
  EXPECT_EQ(revisit::inference::ModelSpec::Load(revisit::inference::SidecarPathFor(model)).rerank->projection->matrix,
            first);
  // keep outside the layer's channels is refused by name.
  o.keep = 97;
  try {
    AddRerankProjectionToSidecar(model, data, o);
    ADD_FAILURE() << "keep 97 was accepted";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("--rerank-keep must be 1..96"), std::string::npos) << e.what();
  }
}

TEST(RerankCompress, product_quantisation_writes_codebooks_that_encode_the_training_vectors) {
  const fs::path dir = revisit::testing::FreshTempDir("revisit_rerank_pq");
  const std::string model = ShippedCopy(dir);
  const DataSet data = SyntheticRoute(dir, 8, 8);  // 8 images x 80 positions: 640 vectors
  RerankCompressOptions o;
  o.keep = 8;
  o.subspaces = 4;
  o.threads = 1;
  AddRerankProjectionToSidecar(model, data, o);
  const auto spec = revisit::inference::ModelSpec::Load(revisit::inference::SidecarPathFor(model));
  ASSERT_TRUE(spec.rerank && spec.rerank->projection && spec.rerank->projection->Quantised());
  const revisit::index::ChannelProjection& p = *spec.rerank->projection;
  EXPECT_EQ(p.CodeBytes(7680), 80u * 4);
  // A training image's codes decode closer to its projected values than zeros are.
  revisit::inference::Describer d(model, spec);
  std::vector<float> in(spec.InputFloats());
  revisit::inference::Preprocess(cv::imread(data.routes[0].traversals[0].files[2]), spec, in.data());
  cv::Mat second;
  d.Describe({in.data()}, &second);
  std::vector<uint8_t> codes(p.CodeBytes(7680));
  std::vector<float> back(static_cast<size_t>(second.cols));
  p.Encode(second.ptr<float>(0), 7680, codes.data());
  p.Decode(codes.data(), 7680, back.data());
  const double error = cv::norm(second, cv::Mat(back).t()), energy = cv::norm(second);
  EXPECT_LT(error, 0.5 * energy);
  o.subspaces = 3;  // does not divide keep
  EXPECT_THROW(AddRerankProjectionToSidecar(model, data, o), std::runtime_error);
}
