#include "train/architecture.h"

#include <stdexcept>

namespace revisit::train {

namespace {
Op Conv(const std::string& name, int out, int k, int s = 1, int p = 0, int g = 1) {
  Op op{OpType::kConv, name};
  op.out = out, op.kernel = k, op.stride = s, op.pad = p, op.group = g;
  return op;
}
Op Relu() { return Op{OpType::kRelu, ""}; }
Op Pool(int k, int s) {
  Op op{OpType::kMaxPool, ""};
  op.kernel = k, op.stride = s;
  return op;
}
Op Lrn() { return Op{OpType::kLrn, ""}; }
Op Fire(int n, int sq, int e) {
  Op op{OpType::kFire, "fire" + std::to_string(n)};
  op.squeeze = sq, op.expand1 = e, op.expand3 = e;
  return op;
}
Op Fc(const std::string& name, int out) {
  Op op{OpType::kFc, name};
  op.out = out;
  op.trunk = false;
  return op;
}
}  // namespace

int CaffePoolOut(int in, int kernel, int stride) {
  int out = (in - kernel + stride - 1) / stride + 1;  // ceil((in - k) / s) + 1
  if ((out - 1) * stride >= in) --out;
  return out;
}

Architecture MakeArchitecture(const std::string& name, int dim, int width, int height) {
  Architecture a;
  a.name = name;
  a.spec.architecture = name;
  a.spec.input_width = width;
  a.spec.input_height = height;
  a.spec.channel_order = "BGR";
  a.spec.mean = {104.0f, 117.0f, 123.0f};  // CaffeNet / SqueezeNet ImageNet means (BGR)
  a.spec.scale = 1.0f;
  a.spec.output_layer = "";
  a.spec.descriptor_dim = dim;
  a.spec.l2_normalize = true;
  if (name == "caffenet4") {
    a.ops = {Conv("conv1", 96, 11, 4),
             Relu(),
             Pool(3, 2),
             Lrn(),
             Conv("conv2", 256, 5, 1, 2, 2),
             Relu(),
             Pool(3, 2),
             Lrn(),
             Conv("conv3", 384, 3, 1, 1),
             Relu(),
             Conv("conv4", 384, 3, 1, 1, 2),
             Relu()};
  } else if (name.rfind("squeezenet_fire", 0) == 0) {
    int last = 0;
    try {
      last = std::stoi(name.substr(15));
    } catch (...) {
    }
    if (last < 2 || last > 9) throw std::invalid_argument("squeezenet_fireN needs N in 2..9, got " + name);
    const int squeeze[10] = {0, 0, 16, 16, 32, 32, 48, 48, 64, 64};
    const int expand[10] = {0, 0, 64, 64, 128, 128, 192, 192, 256, 256};
    a.ops = {Conv("conv1", 96, 7, 2), Relu(), Pool(3, 2)};
    for (int n = 2; n <= last; ++n) {
      a.ops.push_back(Fire(n, squeeze[n], expand[n]));
      if (n == 4 || n == 8) a.ops.push_back(Pool(3, 2));  // pool4, pool8 as in SqueezeNet v1.0
    }
    if (last < 8) a.ops.push_back(Pool(3, 2));  // bring the map down to ~7x9 before the fc
  } else {
    throw std::invalid_argument("unknown architecture '" + name + "' (known: caffenet4, squeezenet_fire2..9)");
  }
  a.ops.push_back(Op{OpType::kFlatten, ""});
  a.ops.push_back(Fc("fc_descriptor", dim));
  return a;
}

std::vector<ParamShape> ParamShapes(const Architecture& arch) {
  std::vector<ParamShape> out;
  int c = 3, h = arch.spec.input_height, w = arch.spec.input_width;
  auto conv = [&](const std::string& name, int cin, int cout, int k, int s, int p, int g, int ih, int iw, int* oh,
                  int* ow) {
    ParamShape ps;
    ps.name = name;
    ps.weight = {cout, cin / g, k, k};
    ps.bias = cout;
    ps.kernel = k, ps.stride = s, ps.pad = p, ps.group = g;
    out.push_back(ps);
    *oh = (ih + 2 * p - k) / s + 1;
    *ow = (iw + 2 * p - k) / s + 1;
  };
  for (const Op& op : arch.ops) {
    switch (op.type) {
      case OpType::kConv:
        conv(op.name, c, op.out, op.kernel, op.stride, op.pad, op.group, h, w, &h, &w);
        c = op.out;
        break;
      case OpType::kFire: {
        int oh, ow;
        conv(op.name + "/conv1x1_1", c, op.squeeze, 1, 1, 0, 1, h, w, &oh, &ow);
        conv(op.name + "/conv1x1_2", op.squeeze, op.expand1, 1, 1, 0, 1, h, w, &oh, &ow);
        conv(op.name + "/conv3x3_2", op.squeeze, op.expand3, 3, 1, 1, 1, h, w, &oh, &ow);
        c = op.expand1 + op.expand3;
        break;
      }
      case OpType::kMaxPool:
        h = CaffePoolOut(h, op.kernel, op.stride);
        w = CaffePoolOut(w, op.kernel, op.stride);
        break;
      case OpType::kFc: {
        ParamShape ps;
        ps.name = op.name;
        ps.weight = {op.out, static_cast<int64_t>(c) * h * w};
        ps.bias = op.out;
        ps.kernel = 0;
        ps.trunk = false;
        out.push_back(ps);
        c = op.out, h = 1, w = 1;
        break;
      }
      default: break;
    }
    if (h <= 0 || w <= 0) throw std::invalid_argument("input too small for architecture " + arch.name);
  }
  return out;
}

}  // namespace revisit::train
