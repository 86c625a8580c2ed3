// The inference engines: XNNPACK (inference/xnn_network.h) must give the descriptors OpenCV dnn
// gives, on the shipped model and on a small graph with every layer form the fast path builds;
// a model it cannot run stays on OpenCV dnn, and asking for XNNPACK then fails by name.
#include <fstream>
#include <future>
#include <random>
#include <thread>

#include <gtest/gtest.h>
#include <onnx/onnx_pb.h>
#include <opencv2/core/utility.hpp>

#include "inference/batch_pool.h"
#include "inference/describer.h"
#include "inference/onnx_graph.h"
#include "inference/xnn_network.h"
#include "tests/synthetic_images.h"
#include "tests/test_util.h"

namespace revisit::inference {
namespace {

using revisit::testing::FreshTempDir;
using revisit::testing::PlaceImage;

std::vector<std::vector<float>> Inputs(const ModelSpec& spec, int n) {
  std::vector<std::vector<float>> out;
  for (int i = 0; i < n; ++i) {
    out.emplace_back(spec.InputFloats());
    Preprocess(PlaceImage(100 + i), spec, out.back().data());
  }
  return out;
}

std::vector<const float*> Pointers(const std::vector<std::vector<float>>& inputs) {
  std::vector<const float*> p;
  for (const auto& v : inputs) p.push_back(v.data());
  return p;
}

TEST(Engines, shipped_model_runs_on_xnnpack_within_tolerance_of_opencv) {
  Describer fast({DefaultModelPath(), ""}, {Engine::kXnnpack, 1});
  Describer slow({DefaultModelPath(), ""}, {Engine::kOpenCv, 0});
  ASSERT_EQ(fast.engine(), Engine::kXnnpack);
  ASSERT_EQ(slow.engine(), Engine::kOpenCv);
  EXPECT_LE(fast.engine_difference(), kEngineTolerance);
  EXPECT_GT(fast.macs_per_image(), 10'000'000);  // MobileNet v2 to block 10 at 160x120: ~65M
  const auto inputs = Inputs(fast.spec(), 6);
  const cv::Mat a = fast.Describe(Pointers(inputs)), b = slow.Describe(Pointers(inputs));
  ASSERT_EQ(a.rows, 6);
  ASSERT_EQ(a.cols, fast.spec().descriptor_dim);
  EXPECT_LE(cv::norm(a, b, cv::NORM_INF), kEngineTolerance);
  // One image at a time gives the batch's rows.
  const cv::Mat one = fast.Describe({inputs[3].data()});
  EXPECT_LE(cv::norm(one.row(0), a.row(3), cv::NORM_INF), 1e-6);
  // And different images different descriptors (the comparison above is not between constants).
  EXPECT_GT(cv::norm(a.row(0), a.row(1)), 0.05);
}

TEST(Engines, second_stage_comes_from_the_same_pass_on_both_engines) {
  Describer fast({DefaultModelPath(), ""}, {Engine::kXnnpack, 1});
  Describer slow({DefaultModelPath(), ""}, {Engine::kOpenCv, 0});
  ASSERT_TRUE(fast.spec().rerank.has_value());
  const int dim = fast.spec().rerank->dim;
  EXPECT_EQ(dim, 96 * 8 * 10);  // block 10 before pooling
  const auto inputs = Inputs(fast.spec(), 4);
  cv::Mat ra, rb;
  const cv::Mat a = fast.Describe(Pointers(inputs), &ra), b = slow.Describe(Pointers(inputs), &rb);
  ASSERT_EQ(ra.rows, 4);
  ASSERT_EQ(ra.cols, dim);
  ASSERT_EQ(rb.size(), ra.size());
  EXPECT_LE(cv::norm(ra, rb, cv::NORM_INF), kEngineTolerance);
  for (int i = 0; i < 4; ++i) EXPECT_NEAR(cv::norm(ra.row(i)), 1.0, 1e-5);  // L2-normalised
  EXPECT_GT(cv::norm(ra.row(0), ra.row(1)), 0.05);
  // Asking for it leaves the descriptor as it was.
  EXPECT_LE(cv::norm(a, fast.Describe(Pointers(inputs)), cv::NORM_INF), 1e-6);
  EXPECT_LE(cv::norm(b, slow.Describe(Pointers(inputs)), cv::NORM_INF), 1e-6);
  // It is block 10's own output: the same as that layer read as a descriptor.
  ModelSpec spec = fast.spec();
  spec.output_layer = "onnx_node!t126";
  spec.descriptor_dim = 0;
  spec.rerank.reset();
  Describer layer(DefaultModelPath(), spec, {Engine::kOpenCv, 0});
  EXPECT_LE(cv::norm(layer.Describe(Pointers(inputs)), rb, cv::NORM_INF), 1e-6);
  // A model without a rerank block gives none.
  ModelSpec plain = fast.spec();
  plain.rerank.reset();
  Describer single(DefaultModelPath(), plain, {Engine::kXnnpack, 1});
  cv::Mat none(1, 1, CV_32F);
  single.Describe(Pointers(inputs), &none);
  EXPECT_TRUE(none.empty());
}

// A sidecar's rerank.projection (index/rerank_projection.h): the describer gives the projected
// layer, keep x positions floats, on both engines; the tag names the projection.
TEST(Engines, projected_second_stage_is_the_projection_of_the_layer) {
  Describer plain({DefaultModelPath(), ""}, {Engine::kOpenCv, 0});
  ASSERT_TRUE(plain.spec().rerank.has_value());
  const int layer_dim = plain.spec().rerank->dim, channels = 96, keep = 3;
  index::ChannelProjection projection;
  projection.channels = channels;
  projection.keep = keep;
  projection.matrix.assign(static_cast<size_t>(keep) * channels, 0.0f);
  projection.matrix[0 * channels + 0] = 1;                  // channel 0
  projection.matrix[1 * channels + 5] = 1;                  // channel 5
  for (int c = 0; c < channels; ++c) projection.matrix[2 * channels + c] = 1.0f / std::sqrt(96.0f);
  nlohmann::json j = plain.spec().ToJson();
  j["rerank"]["dim"] = keep * layer_dim / channels;
  j["rerank"]["projection"] = {{"kind", "channel_pca"}, {"layer_dim", layer_dim}, {"channels", channels},
                               {"keep", keep}, {"matrix", projection.matrix}};
  const ModelSpec spec = ModelSpec::FromJson(j);
  ASSERT_TRUE(spec.rerank->projection.has_value());
  EXPECT_EQ(spec.rerank->layer_dim, layer_dim);
  EXPECT_NE(spec.rerank->TagLayer(), plain.spec().rerank->TagLayer());
  EXPECT_EQ(spec.rerank->Uncompressed().dim, layer_dim);
  EXPECT_EQ(spec.rerank->Uncompressed().TagLayer(), plain.spec().rerank->TagLayer());
  EXPECT_EQ(ModelSpec::FromJson(spec.ToJson()).rerank->projection->matrix, projection.matrix);  // round trip

  const auto inputs = Inputs(plain.spec(), 3);
  cv::Mat layer;
  plain.Describe(Pointers(inputs), &layer);
  for (Engine engine : {Engine::kOpenCv, Engine::kXnnpack}) {
    Describer projected(DefaultModelPath(), spec, {engine, 1});
    cv::Mat got;
    const cv::Mat d = projected.Describe(Pointers(inputs), &got);
    ASSERT_EQ(got.rows, 3);
    ASSERT_EQ(got.cols, keep * layer_dim / channels);
    for (int i = 0; i < 3; ++i) {
      std::vector<float> want(static_cast<size_t>(got.cols));
      projection.Apply(layer.ptr<float>(i), layer_dim, want.data());
      EXPECT_LE(cv::norm(cv::Mat(want).t(), got.row(i), cv::NORM_INF), 1e-5) << "engine " << int(engine);
    }
    EXPECT_LE(cv::norm(d, plain.Describe(Pointers(inputs)), cv::NORM_INF), 1e-5);  // the descriptor is untouched
  }
}

TEST(Preprocess, a_shrink_matches_opencv_area_resize_to_within_half_a_grey_level) {
  // Preprocess shrinks by a fractional ratio with INTER_AREA's weights straight into the planes,
  // without OpenCV's rounding to 8 bits (a whole ratio is OpenCV's own): the same input as
  // cv::resize(INTER_AREA) + PreprocessResized to within half a grey level, on noise (every
  // weight shows) and a scene.
  const ModelSpec spec = ModelSpec::Load(SidecarPathFor(DefaultModelPath()));
  const int w = spec.input_width, h = spec.input_height;
  cv::RNG rng(7);
  const float tolerance = 0.5f * std::fabs(spec.scale) + 1e-5f;
  for (const cv::Size size : {cv::Size(960, 540), cv::Size(480, 270), cv::Size(640, 480), cv::Size(320, 240),
                              cv::Size(161, 121), cv::Size(w, h), cv::Size(1000, 130), cv::Size(167, 900)}) {
    for (int kind = 0; kind < 2; ++kind) {
      cv::Mat img(size, CV_8UC3);
      if (kind == 0) {
        rng.fill(img, cv::RNG::UNIFORM, 0, 256);
      } else {
        cv::resize(PlaceImage(size.width), img, size);
      }
      std::vector<float> got(spec.InputFloats()), want(spec.InputFloats());
      Preprocess(img, spec, got.data());
      cv::Mat resized;
      cv::resize(img, resized, cv::Size(w, h), 0, 0, cv::INTER_AREA);
      PreprocessResized(resized, spec, want.data());
      float worst = 0;
      for (size_t i = 0; i < got.size(); ++i) worst = std::max(worst, std::fabs(got[i] - want[i]));
      EXPECT_LE(worst, tolerance) << size << " kind " << kind;
    }
  }
  // An image no wider than the input is still resized by OpenCV (linear, as before: the width
  // decides), exactly: narrower, or exactly as wide and taller by any ratio.
  for (const cv::Size size : {cv::Size(w - 20, h + 40), cv::Size(w, h + 80), cv::Size(w, h + 1)}) {
    const cv::Mat img = PlaceImage(3)(cv::Rect(0, 0, size.width, size.height)).clone();
    std::vector<float> got(spec.InputFloats()), want(spec.InputFloats());
    Preprocess(img, spec, got.data());
    cv::Mat resized;
    cv::resize(img, resized, cv::Size(w, h), 0, 0, cv::INTER_LINEAR);
    PreprocessResized(resized, spec, want.data());
    EXPECT_EQ(got, want) << size;
  }
}

TEST(ModelSpec, refuses_a_projection_that_does_not_fit_its_layer) {
  nlohmann::json j = Describer({DefaultModelPath(), ""}, {Engine::kOpenCv, 0}).spec().ToJson();
  const nlohmann::json good = {{"kind", "channel_pca"}, {"layer_dim", 7680}, {"channels", 96}, {"keep", 1},
                               {"matrix", std::vector<float>(96, 0.1f)}};
  j["rerank"]["dim"] = 80;
  j["rerank"]["projection"] = good;
  EXPECT_NO_THROW(ModelSpec::FromJson(j));
  auto refused = [&](const char* key, const nlohmann::json& value, int dim, const std::string& says) {
    nlohmann::json bad = j;
    bad["rerank"]["dim"] = dim;
    bad["rerank"]["projection"][key] = value;
    try {
      ModelSpec::FromJson(bad);
      ADD_FAILURE() << key << " was accepted";
    } catch (const std::runtime_error& e) {
      EXPECT_NE(std::string(e.what()).find(says), std::string::npos) << e.what();
    }
  };
  refused("kind", "pq", 80, "projection.kind");
  refused("matrix", std::vector<float>(95, 0.1f), 80, "keep x channels");
  refused("layer_dim", 7681, 80, "layer_dim");
  refused("keep", 1, 81, "rerank.dim must be what rerank.projection gives");
  refused("subspaces", 1, 80, "keep x channels");  // codebooks missing
}

TEST(Engines, intermediate_layer_is_flattened_in_onnx_order) {
  // The generic features the evaluator compares against: block 9's output, 64 x 8 x 10.
  ModelSpec spec = ModelSpec::Load(SidecarPathFor(DefaultModelPath()));
  spec.output_layer = "onnx_node!t120";
  spec.descriptor_dim = 0;
  spec.l2_normalize = false;
  spec.rerank.reset();  // block 10, the second stage, lies after this output
  Describer fast(DefaultModelPath(), spec, {Engine::kXnnpack, 2});
  Describer slow(DefaultModelPath(), spec, {Engine::kOpenCv, 0});
  ASSERT_EQ(fast.spec().descriptor_dim, 64 * 8 * 10);
  const auto inputs = Inputs(spec, 2);
  const cv::Mat a = fast.Describe(Pointers(inputs)), b = slow.Describe(Pointers(inputs));
  double peak = 0;
  cv::minMaxLoc(cv::abs(b), nullptr, &peak);
  EXPECT_LE(cv::norm(a, b, cv::NORM_INF) / peak, kEngineTolerance);
}

// A small ONNX graph written here: every Conv form the fast path maps (stride 2 with
// SAME_UPPER, grouped with dilation and asymmetric pads, depthwise with a multiplier), a Relu
// fused into its Conv, a Clip that is not (its input has a second reader), Add, AveragePool,
// then Flatten, ReduceL2, Div and Gemm on the host.
class TestGraph {
 public:
  explicit TestGraph(int opset) {
    model_.set_ir_version(7);
    model_.add_opset_import()->set_version(opset);
    auto* in = g()->add_input();
    in->set_name("input");
    auto* t = in->mutable_type()->mutable_tensor_type();
    t->set_elem_type(onnx::TensorProto::FLOAT);
    for (int d : {1, 3, 24, 32}) t->mutable_shape()->add_dim()->set_dim_value(d);
  }
  onnx::GraphProto* g() { return model_.mutable_graph(); }
  void Weight(const std::string& name, std::vector<int64_t> dims) {
    auto* w = g()->add_initializer();
    w->set_name(name);
    w->set_data_type(onnx::TensorProto::FLOAT);
    int64_t n = 1;
    for (int64_t d : dims) {
      w->add_dims(d);
      n *= d;
    }
    std::normal_distribution<float> dist(0.0f, 0.3f);
    for (int64_t i = 0; i < n; ++i) w->add_float_data(dist(rng_));
  }
  onnx::NodeProto* Node(const std::string& op, std::vector<std::string> in, const std::string& out) {
    auto* n = g()->add_node();
    n->set_op_type(op);
    n->set_name(out);
    for (const auto& i : in) n->add_input(i);
    n->add_output(out);
    return n;
  }
  static void Ints(onnx::NodeProto* n, const std::string& key, std::vector<int64_t> v) {
    auto* a = n->add_attribute();
    a->set_name(key);
    a->set_type(onnx::AttributeProto::INTS);
    for (int64_t x : v) a->add_ints(x);
  }
  static void Int(onnx::NodeProto* n, const std::string& key, int64_t v) {
    auto* a = n->add_attribute();
    a->set_name(key);
    a->set_type(onnx::AttributeProto::INT);
    a->set_i(v);
  }
  static void Float(onnx::NodeProto* n, const std::string& key, float v) {
    auto* a = n->add_attribute();
    a->set_name(key);
    a->set_type(onnx::AttributeProto::FLOAT);
    a->set_f(v);
  }
  static void String(onnx::NodeProto* n, const std::string& key, const std::string& v) {
    auto* a = n->add_attribute();
    a->set_name(key);
    a->set_type(onnx::AttributeProto::STRING);
    a->set_s(v);
  }
  void Output(const std::string& name, std::vector<int64_t> dims) {
    auto* o = g()->add_output();
    o->set_name(name);
    auto* t = o->mutable_type()->mutable_tensor_type();
    t->set_elem_type(onnx::TensorProto::FLOAT);
    for (int64_t d : dims) t->mutable_shape()->add_dim()->set_dim_value(d);
  }
  void Save(const std::string& path) {
    std::ofstream out(path, std::ios::binary);
    ASSERT_TRUE(model_.SerializeToOstream(&out));
  }

 private:
  onnx::ModelProto model_;
  std::mt19937 rng_{7};
};

// `extra_op` (e.g. "Sigmoid") is put after the pooling when given; `first_pad` is the first
// Conv's auto_pad.
std::string WriteTestGraph(const std::filesystem::path& dir, const std::string& extra_op = "",
                           const std::string& first_pad = "SAME_UPPER") {
  TestGraph t(10);
  t.Weight("w1", {8, 3, 3, 3});
  t.Weight("b1", {8});
  auto* c1 = t.Node("Conv", {"input", "w1", "b1"}, "c1");
  TestGraph::Ints(c1, "kernel_shape", {3, 3});
  TestGraph::Ints(c1, "strides", {2, 2});
  TestGraph::String(c1, "auto_pad", first_pad);
  t.Node("Relu", {"c1"}, "r1");
  t.Weight("w2", {8, 4, 3, 3});
  t.Weight("b2", {8});
  auto* c2 = t.Node("Conv", {"r1", "w2", "b2"}, "c2");
  TestGraph::Ints(c2, "kernel_shape", {3, 3});
  TestGraph::Int(c2, "group", 2);
  TestGraph::Ints(c2, "dilations", {2, 2});
  TestGraph::Ints(c2, "pads", {1, 0, 1, 2});
  auto* clip = t.Node("Clip", {"c2"}, "d");
  TestGraph::Float(clip, "min", 0.0f);
  TestGraph::Float(clip, "max", 0.5f);
  t.Node("Add", {"c2", "d"}, "e");
  t.Weight("w3", {16, 1, 3, 3});
  t.Weight("b3", {16});
  auto* c3 = t.Node("Conv", {"e", "w3", "b3"}, "f");
  TestGraph::Ints(c3, "kernel_shape", {3, 3});
  TestGraph::Int(c3, "group", 8);
  TestGraph::Ints(c3, "pads", {1, 1, 1, 1});
  auto* pool = t.Node("AveragePool", {"f"}, "p");
  TestGraph::Ints(pool, "kernel_shape", {2, 2});
  TestGraph::Ints(pool, "strides", {2, 2});
  std::string last = "p";
  if (!extra_op.empty()) {
    t.Node(extra_op, {"p"}, "x");
    last = "x";
  }
  TestGraph::Int(t.Node("Flatten", {last}, "h"), "axis", 1);
  auto* norm = t.Node("ReduceL2", {"h"}, "n");
  TestGraph::Ints(norm, "axes", {1});
  TestGraph::Int(norm, "keepdims", 1);
  t.Node("Div", {"h", "n"}, "l2");
  t.Weight("wf", {20, 16 * 5 * 7});
  t.Weight("bf", {20});
  TestGraph::Int(t.Node("Gemm", {"l2", "wf", "bf"}, "out"), "transB", 1);
  t.Output("out", {1, 20});
  const std::string path = (dir / ("graph_" + extra_op + first_pad + ".onnx")).string();
  t.Save(path);
  return path;
}

ModelSpec TestSpec() {
  ModelSpec spec;
  spec.input_width = 32;
  spec.input_height = 24;
  spec.descriptor_dim = 20;
  spec.l2_normalize = false;
  return spec;
}

TEST(Engines, every_supported_layer_form_matches_opencv) {
  const auto dir = FreshTempDir("revisit_engines");
  const std::string path = WriteTestGraph(dir);
  Describer fast(path, TestSpec(), {Engine::kXnnpack, 2});
  Describer slow(path, TestSpec(), {Engine::kOpenCv, 0});
  ASSERT_EQ(fast.engine(), Engine::kXnnpack);
  std::mt19937 rng(3);
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  std::vector<std::vector<float>> inputs(3, std::vector<float>(TestSpec().InputFloats()));
  for (auto& v : inputs)
    for (float& x : v) x = u(rng);
  const cv::Mat a = fast.Describe(Pointers(inputs)), b = slow.Describe(Pointers(inputs));
  double peak = 0;
  cv::minMaxLoc(cv::abs(b), nullptr, &peak);
  ASSERT_GT(peak, 0.01);
  EXPECT_LE(cv::norm(a, b, cv::NORM_INF) / peak, kEngineTolerance);
  // Conv MACs: 12x16x8x27 + 10x14x8x36 + 10x14x16x9; Gemm 560x20.
  EXPECT_EQ(fast.macs_per_image(), 12 * 16 * 8 * 27 + 10 * 14 * 8 * 36 + 10 * 14 * 16 * 9 + 560 * 20);
}

// The int8 network (an experiment beside the float engine, docs/benchmarks.md): calibrated on
// some images, it must stay close to the float network on others, through every layer form and
// every conversion between int8 and float tensors the test graph needs.
std::vector<cv::Mat> CalibrationImages(int first, int n) {
  std::vector<cv::Mat> images;
  for (int i = first; i < first + n; ++i) images.push_back(PlaceImage(i));
  return images;
}

TEST(Int8, every_supported_layer_form_stays_close_to_float_once_calibrated) {
  const auto dir = FreshTempDir("revisit_int8");
  const std::string path = WriteTestGraph(dir);
  DescriberOptions options(Engine::kXnnpack, 1);
  options.int8_calibration = CalibrationImages(0, 12);
  Describer q(path, TestSpec(), options);
  Describer slow(path, TestSpec(), {Engine::kOpenCv, 0});
  ASSERT_TRUE(q.int8());
  std::vector<std::vector<float>> inputs;
  for (int i = 50; i < 54; ++i) {  // images it was not calibrated on
    inputs.emplace_back(TestSpec().InputFloats());
    Preprocess(PlaceImage(i), TestSpec(), inputs.back().data());
  }
  const cv::Mat a = q.Describe(Pointers(inputs)), b = slow.Describe(Pointers(inputs));
  double peak = 0;
  cv::minMaxLoc(cv::abs(b), nullptr, &peak);
  ASSERT_GT(peak, 0.01);
  EXPECT_LE(cv::norm(a, b, cv::NORM_INF) / peak, 0.05);
  EXPECT_GT(cv::norm(a, b, cv::NORM_INF), 0.0);  // rounded: not the float network under another name
  for (int r = 0; r < a.rows; ++r) EXPECT_GT(a.row(r).dot(b.row(r)) / cv::norm(a.row(r)) / cv::norm(b.row(r)), 0.99);
}

TEST(Int8, shipped_model_keeps_its_descriptors_direction_and_order) {
  DescriberOptions options(Engine::kXnnpack, 1);
  options.int8_calibration = CalibrationImages(0, 16);
  Describer q({DefaultModelPath(), ""}, options);
  Describer f({DefaultModelPath(), ""}, {Engine::kXnnpack, 1});
  ASSERT_TRUE(q.int8());
  ASSERT_FALSE(f.int8());
  const auto inputs = Inputs(f.spec(), 8);  // PlaceImage(100...): not calibrated on
  cv::Mat qr, fr;
  const cv::Mat a = q.Describe(Pointers(inputs), &qr), b = f.Describe(Pointers(inputs), &fr);
  ASSERT_EQ(qr.rows, 8);
  for (int r = 0; r < a.rows; ++r) {
    EXPECT_GT(a.row(r).dot(b.row(r)), 0.98) << r;  // both L2-normalised
    EXPECT_GT(qr.row(r).dot(fr.row(r)) / cv::norm(qr.row(r)) / cv::norm(fr.row(r)), 0.95) << r;
    // Each int8 descriptor is nearest to its own float descriptor among the eight.
    int nearest = -1;
    double best = 1e9;
    for (int k = 0; k < b.rows; ++k)
      if (const double d = cv::norm(a.row(r), b.row(k)); d < best) best = d, nearest = k;
    EXPECT_EQ(nearest, r);
  }
}

TEST(Int8, calibration_measures_every_tensor_and_a_missing_range_is_named) {
  const auto dir = FreshTempDir("revisit_int8_ranges");
  const OnnxGraph g = OnnxGraph::Read(WriteTestGraph(dir));
  std::vector<std::vector<float>> inputs;
  for (int i = 0; i < 4; ++i) {
    inputs.emplace_back(TestSpec().InputFloats());
    Preprocess(PlaceImage(i), TestSpec(), inputs.back().data());
  }
  const XnnNetwork::TensorRanges r = XnnNetwork::Calibrate(g, "", 24, 32, Pointers(inputs));
  for (const char* name : {"input", "r1", "c2", "d", "e", "f", "p"}) {
    ASSERT_TRUE(r.count(name)) << name;
    EXPECT_LT(r.at(name).first, r.at(name).second) << name;
  }
  EXPECT_GE(r.at("r1").first, 0.0f);  // after the Relu fused into its Conv
  EXPECT_GE(r.at("d").first, 0.0f);
  EXPECT_LE(r.at("d").second, 0.5f);  // the Clip's bounds
  EXPECT_THROW(XnnNetwork::Calibrate(g, "", 24, 32, {}), std::runtime_error);
  XnnNetwork::TensorRanges partial = r;
  partial.erase("e");
  try {
    XnnNetwork net(g, "", 24, 32, 1, "", &partial);
    FAIL() << "built without the range of e";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("tensor e"), std::string::npos) << e.what();
  }
  XnnNetwork net(g, "", 24, 32, 1, "", &r);
  EXPECT_EQ(net.summary().rfind("int8: ", 0), 0u) << net.summary();
}

TEST(Engines, unsupported_layer_keeps_opencv_or_fails_by_name) {
  const auto dir = FreshTempDir("revisit_engines");
  const std::string path = WriteTestGraph(dir, "Sigmoid");
  Describer automatic(path, TestSpec(), {Engine::kAuto, 1});
  EXPECT_EQ(automatic.engine(), Engine::kOpenCv);
  EXPECT_NE(automatic.fallback_reason().find("Sigmoid"), std::string::npos) << automatic.fallback_reason();
  std::vector<float> input(TestSpec().InputFloats(), 0.25f);
  EXPECT_EQ(automatic.Describe({input.data()}).cols, 20);
  try {
    Describer forced(path, TestSpec(), {Engine::kXnnpack, 1});
    FAIL() << "engine xnnpack accepted a Sigmoid";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("Sigmoid"), std::string::npos) << e.what();
  }
  EXPECT_THROW(ParseEngine("tensorrt"), std::invalid_argument);
  EXPECT_EQ(ParseEngine("xnnpack"), Engine::kXnnpack);
}

TEST(Engines, engines_that_disagree_keep_opencv) {
  // ONNX puts SAME_LOWER's odd pixel of padding first; OpenCV 4.6 puts it last, as for
  // SAME_UPPER. XNNPACK follows ONNX, so the load-time check sees different outputs, and the
  // model stays on OpenCV dnn: descriptors of a map never depend on the engine.
  const auto dir = FreshTempDir("revisit_engines");
  const std::string path = WriteTestGraph(dir, "", "SAME_LOWER");
  Describer automatic(path, TestSpec(), {Engine::kAuto, 1});
  EXPECT_EQ(automatic.engine(), Engine::kOpenCv);
  EXPECT_NE(automatic.fallback_reason().find("differs"), std::string::npos) << automatic.fallback_reason();
  EXPECT_THROW(Describer(path, TestSpec(), {Engine::kXnnpack, 1}), std::runtime_error);
}

TEST(Engines, pool_runs_one_xnnpack_worker_per_core_by_default) {
  BatchPoolOptions o;
  o.max_batch = 4;
  BatchPool pool({DefaultModelPath(), ""}, o);
  EXPECT_EQ(pool.describer().engine(), Engine::kXnnpack);
  EXPECT_EQ(pool.workers(), static_cast<int>(std::min(8u, std::max(1u, std::thread::hardware_concurrency()))));
  o.engine = Engine::kOpenCv;
  BatchPool opencv({DefaultModelPath(), ""}, o);
  EXPECT_EQ(opencv.workers(), 1);
}

TEST(Engines, xnnpack_describes_an_image_the_same_in_any_batch) {
  // The pool's batch size (one image at a time on XNNPACK) must not change a map's
  // descriptors: an image's descriptor and second stage are bit for bit the same alone as in
  // a batch of several.
  Describer d({DefaultModelPath(), ""}, {Engine::kXnnpack, 1});
  ASSERT_TRUE(d.spec().rerank.has_value());
  const auto inputs = Inputs(d.spec(), 5);
  cv::Mat batch_rerank;
  const cv::Mat batch = d.Describe(Pointers(inputs), &batch_rerank);
  ASSERT_EQ(batch.rows, 5);
  for (int i = 0; i < 5; ++i) {
    cv::Mat one_rerank;
    const cv::Mat one = d.Describe({Pointers(inputs)[static_cast<size_t>(i)]}, &one_rerank);
    EXPECT_EQ(cv::norm(one, batch.row(i), cv::NORM_INF), 0.0) << "image " << i;
    EXPECT_EQ(cv::norm(one_rerank, batch_rerank.row(i), cv::NORM_INF), 0.0) << "image " << i;
  }
  EXPECT_GT(cv::norm(batch.row(0), batch.row(1)), 0.01);  // distinct inputs
}

// Submits `n` copies of `input` to `pool` and waits (up to 30 s) until all are described;
// false when one is refused, fails or does not come back.
bool DescribeAll(BatchPool& pool, const std::vector<float>& input, int n) {
  struct State {
    std::atomic<int> done{0}, failed{0};
    std::promise<void> all;
  };
  auto state = std::make_shared<State>();  // outlives this call for callbacks still to come
  for (int i = 0; i < n; ++i)
    if (!pool.Submit(input, [state, n](bool ok, Description, const std::string&) {
          if (!ok) ++state->failed;
          if (++state->done == n) state->all.set_value();
        }))
      return false;
  return state->all.get_future().wait_for(std::chrono::seconds(30)) == std::future_status::ready && state->failed == 0;
}

TEST(BatchPool, xnnpack_workers_take_one_image_at_a_time_without_waiting) {
  // XNNPACK runs a batch's images one after another, so by default its workers take one image
  // at a time even with many queued, and never wait to fill a batch: with a minute's wait
  // configured, a lone image is still answered at once (the test would take a minute and fail).
  BatchPoolOptions o;
  o.workers = 1;
  o.engine = Engine::kXnnpack;
  o.max_wait_ms = 60000;
  BatchPool pool({DefaultModelPath(), ""}, o);
  EXPECT_EQ(pool.max_batch(), kXnnpackBatch);
  std::vector<float> input(pool.spec().InputFloats(), 0.5f);
  std::promise<bool> lone;
  ASSERT_TRUE(pool.Submit(input, [&](bool ok, Description, const std::string&) { lone.set_value(ok); }));
  auto answer = lone.get_future();
  ASSERT_EQ(answer.wait_for(std::chrono::seconds(30)), std::future_status::ready) << "the worker waited for a batch";
  EXPECT_TRUE(answer.get());

  constexpr int kImages = 12;
  ASSERT_TRUE(DescribeAll(pool, input, kImages));
  const BatchPoolStats stats = pool.stats();
  ASSERT_EQ(stats.batch_sizes.size(), 2u);
  EXPECT_EQ(stats.batch_sizes[1], static_cast<uint64_t>(kImages + 1));
  EXPECT_EQ(stats.batches, static_cast<uint64_t>(kImages + 1));
}

TEST(BatchPool, opencv_batches_and_an_explicit_size_is_kept) {
  // OpenCV dnn computes a batch in one pass: by default its worker waits to fill 16, so 16
  // inputs queued within the (long) wait run as one forward pass.
  BatchPoolOptions o;
  o.workers = 1;
  o.engine = Engine::kOpenCv;
  o.max_wait_ms = 60000;
  BatchPool opencv({DefaultModelPath(), ""}, o);
  EXPECT_EQ(opencv.max_batch(), kOpenCvBatch);
  std::vector<float> input(opencv.spec().InputFloats(), 0.5f);
  ASSERT_TRUE(DescribeAll(opencv, input, kOpenCvBatch));
  const BatchPoolStats stats = opencv.stats();
  EXPECT_EQ(stats.batches, 1u);
  EXPECT_EQ(stats.batch_sizes.at(kOpenCvBatch), 1u);

  // An explicit size is kept on either engine, up to the queue's capacity.
  o.engine = Engine::kXnnpack;
  o.max_batch = 5;
  BatchPool given({DefaultModelPath(), ""}, o);
  EXPECT_EQ(given.max_batch(), 5);
  EXPECT_EQ(given.stats().batch_sizes.size(), 6u);
  o.max_batch = 1000;
  o.queue_capacity = 32;
  BatchPool capped({DefaultModelPath(), ""}, o);
  EXPECT_EQ(capped.max_batch(), 32);
}

TEST(BatchPool, counts_only_forward_passes_that_ran) {
  // Issue 29: two workers woken for two inputs both waited to fill a batch; one took both and
  // the other ran (and counted) an empty batch. Pairs of inputs, each pair awaited, make it likely.
  BatchPoolOptions o;
  o.workers = 2;
  o.max_batch = 16;
  o.max_wait_ms = 20;
  o.engine = Engine::kXnnpack;
  BatchPool pool({DefaultModelPath(), ""}, o);
  std::vector<float> input(pool.spec().InputFloats(), 0.5f);
  constexpr int kPairs = 20;
  for (int round = 0; round < kPairs; ++round) {
    std::promise<void> first, second;
    ASSERT_TRUE(pool.Submit(input, [&](bool ok, Description, const std::string&) { first.set_value(); }));
    ASSERT_TRUE(pool.Submit(input, [&](bool ok, Description, const std::string&) { second.set_value(); }));
    first.get_future().wait();
    second.get_future().wait();
  }
  const BatchPoolStats stats = pool.stats();
  EXPECT_EQ(stats.images, 2u * kPairs);
  EXPECT_EQ(stats.batch_sizes[0], 0u) << "empty forward passes counted";
  uint64_t passes = 0, images = 0;
  for (size_t n = 0; n < stats.batch_sizes.size(); ++n) passes += stats.batch_sizes[n], images += n * stats.batch_sizes[n];
  EXPECT_EQ(passes, stats.batches);
  EXPECT_EQ(images, stats.images);
}

TEST(OnnxGraph, same_padding_puts_the_odd_pixel_where_onnx_says) {
  OnnxNode n;
  n.op = "Conv";
  n.ints["strides"] = {2, 2};
  n.strings["auto_pad"] = "SAME_UPPER";
  // 7 wide, stride 2 -> 4 outputs; a 3-wide window needs (4-1)*2+3-7 = 2 pixels of padding.
  EXPECT_EQ(ResolvePads(n, 8, 7, 3, 3), (std::vector<int64_t>{0, 1, 1, 1}));
  n.strings["auto_pad"] = "SAME_LOWER";
  // 8 high needs none; 7 wide with a 2-wide window needs 1, which SAME_LOWER puts first.
  EXPECT_EQ(ResolvePads(n, 8, 7, 2, 2), (std::vector<int64_t>{0, 1, 0, 0}));
  EXPECT_EQ(ResolvePads(n, 9, 9, 4, 4), (std::vector<int64_t>{2, 2, 1, 1}));
  n.strings["auto_pad"] = "NOTSET";
  n.ints["pads"] = {1, 2, 3, 4};
  EXPECT_EQ(ResolvePads(n, 8, 8, 3, 3), (std::vector<int64_t>{1, 2, 3, 4}));
  n.strings["auto_pad"] = "SOMETIMES";
  EXPECT_THROW(ResolvePads(n, 8, 8, 3, 3), std::runtime_error);
}

}  // namespace
}  // namespace revisit::inference
