#include "train/trainer.h"

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>

#include <opencv2/imgcodecs.hpp>

#include "inference/image_decoder.h"
#include "inference/model_spec.h"

namespace revisit::train {

namespace fs = std::filesystem;

std::pair<torch::Tensor, double> RatioLoss(const torch::Tensor& a, const torch::Tensor& p, const torch::Tensor& n,
                                           const torch::Tensor& mask, float margin) {
  auto dist = [](const torch::Tensor& x, const torch::Tensor& y) {
    return torch::sqrt((x - y).pow(2).sum(-1) + 1e-12);  // eps: finite gradient at d = 0
  };
  torch::Tensor dp = dist(a, p);                                                        // [B]
  torch::Tensor dn = n.dim() == 3 ? dist(a.unsqueeze(1), n) : dist(a, n).unsqueeze(1);  // [B, K]
  torch::Tensor cost = torch::relu(1.0 - dn / (margin + dp.unsqueeze(1)));
  torch::Tensor m = mask.defined() && mask.numel() > 0 ? mask.to(torch::kFloat32) : torch::ones_like(cost);
  const double valid = m.sum().item<double>();
  torch::Tensor loss = (cost * m).sum() / std::max(valid, 1.0);
  const double active = ((cost > 0).to(torch::kFloat32) * m).sum().item<double>() / std::max(valid, 1.0);
  return {loss, active};
}

std::pair<torch::Tensor, double> BatchLoss(const DataSet& data, const std::vector<ImageRef>& refs,
                                           const torch::Tensor& e, bool batch_negatives, float margin) {
  const int B = static_cast<int>(refs.size() / 3);
  torch::Tensor a = e.slice(0, 0, B), p = e.slice(0, B, 2 * B), n = e.slice(0, 2 * B, 3 * B);
  if (!batch_negatives) return RatioLoss(a, p, n, torch::Tensor(), margin);
  torch::Tensor mask = torch::zeros({B, 3 * B});
  auto ma = mask.accessor<float, 2>();
  for (int b = 0; b < B; ++b)
    for (int k = 0; k < 3 * B; ++k)
      ma[b][k] = IsNegative(data, refs[b].route, refs[b].traversal, refs[b].frame, refs[k].route, refs[k].traversal,
                            refs[k].frame)
                     ? 1.f
                     : 0.f;
  return RatioLoss(a, p, e.unsqueeze(0).expand({B, 3 * B, e.size(1)}), mask, margin);
}

namespace {
std::string Duration(double s) {
  char buf[32];
  if (s >= 3600)
    std::snprintf(buf, sizeof buf, "%dh%02dm", int(s / 3600), int(s / 60) % 60);
  else
    std::snprintf(buf, sizeof buf, "%dm%02ds", int(s / 60), int(s) % 60);
  return buf;
}
}  // namespace

StepLog::StepLog(const TrainOptions& options, int start_iteration) : o_(options), start_(start_iteration) {}

void StepLog::Step(torch::optim::Optimizer& opt, const std::pair<torch::Tensor, double>& loss, int it) {
  opt.zero_grad();
  loss.first.backward();
  opt.step();
  loss_ += loss.first.item<double>();
  active_ += loss.second;
  ++n_;
  if (it % o_.log_every == 0 || it == o_.iterations) {
    const double el = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0_).count();
    const double ips = (it - start_) / el;
    std::fprintf(stderr, "it %d/%d  %.2f it/s  %.0f triplets/s  loss %.4f  active %.2f  ETA %s\n", it, o_.iterations,
                 ips, ips * o_.batch, loss_ / n_, active_ / n_, Duration((o_.iterations - it) / ips).c_str());
    loss_ = active_ = 0;
    n_ = 0;
  }
}

namespace {

torch::Tensor Inputs(const std::vector<std::vector<float>>& inputs, const inference::ModelSpec& s) {
  torch::Tensor t = torch::empty({static_cast<int64_t>(inputs.size()), 3, s.input_height, s.input_width});
  for (size_t i = 0; i < inputs.size(); ++i)
    std::memcpy(t[i].data_ptr<float>(), inputs[i].data(), s.InputFloats() * sizeof(float));
  return t;
}

torch::Tensor EmbedFiles(DescriptorNet& net, const std::vector<std::string>& files) {
  const auto& spec = net.arch().spec;
  std::vector<torch::Tensor> parts;
  torch::NoGradGuard no_grad;
  for (size_t b = 0; b < files.size(); b += 32) {
    std::vector<std::vector<float>> inputs;
    for (size_t i = b; i < std::min(files.size(), b + 32); ++i) {
      std::string why;
      cv::Mat img = inference::ReadImageFile(files[i], &why);
      if (img.empty()) throw std::runtime_error("cannot read " + why);
      inputs.emplace_back(spec.InputFloats());
      inference::Preprocess(img, spec, inputs.back().data());
    }
    parts.push_back(net.Embed(Inputs(inputs, spec)));
  }
  return torch::cat(parts, 0);
}

}  // namespace

std::vector<ValidationResult> Validate(DescriptorNet& net, const DataSet& data) {
  std::vector<ValidationResult> out;
  for (const auto& route : data.routes) {
    if (route.val_end <= route.val_begin) continue;
    for (auto [ri, qi] : route.validation_pairs) {
      const auto& ref = route.traversals[ri];
      const auto& qry = route.traversals[qi];
      std::vector<std::string> rf(ref.files.begin() + route.val_begin, ref.files.begin() + route.val_end);
      std::vector<std::string> qf(qry.files.begin() + route.val_begin, qry.files.begin() + route.val_end);
      out.push_back(ScoreValidationPair(route, ri, qi, EmbedFiles(net, qf), EmbedFiles(net, rf)));
    }
  }
  return out;
}

ValidationResult ScoreValidationPair(const RouteData& route, int ri, int qi, const torch::Tensor& queries,
                                     const torch::Tensor& references) {
  const auto& ref = route.traversals[static_cast<size_t>(ri)];
  const auto& qry = route.traversals[static_cast<size_t>(qi)];
  const torch::Tensor best = torch::cdist(queries, references).argmin(1);
  ValidationResult v{route.name, ref.name, qry.name, static_cast<int>(queries.size(0)), 0};
  int correct = 0;
  for (int i = 0; i < v.queries; ++i) {
    const int j = best[i].item<int>();
    if (cv::norm(qry.positions[route.val_begin + i] - ref.positions[route.val_begin + j]) <= route.positive_radius)
      ++correct;
  }
  v.recall_at_1 = v.queries ? static_cast<double>(correct) / v.queries : 0;
  return v;
}

nlohmann::json ValidationJson(const std::vector<ValidationResult>& results) {
  nlohmann::json j = nlohmann::json::array();
  for (const auto& v : results)
    j.push_back({{"route", v.route},
                 {"reference", v.reference},
                 {"query", v.query},
                 {"queries", v.queries},
                 {"recall_at_1", v.recall_at_1}});
  return j;
}

static void PrintValidation(const std::vector<ValidationResult>& v, int it) {
  double sum = 0;
  for (const auto& r : v) {
    std::fprintf(stderr, "  val it %d  %s %s->%s  R@1 %.3f (%d queries)\n", it, r.route.c_str(), r.reference.c_str(),
                 r.query.c_str(), r.recall_at_1, r.queries);
    sum += r.recall_at_1;
  }
  if (!v.empty()) std::fprintf(stderr, "  val it %d  mean R@1 %.3f\n", it, sum / v.size());
}

std::vector<ValidationResult> Train(DescriptorNet& net, const DataSet& data, const TrainOptions& o, bool resume) {
  const auto& spec = net.arch().spec;
  const bool frozen = o.trunk_lr_mult <= 0;
  net.set_freeze_trunk(frozen);
  std::vector<torch::optim::OptimizerParamGroup> groups;
  auto make_options = [&](float lr) -> std::unique_ptr<torch::optim::OptimizerOptions> {
    // weight_decay adds wd*w to the gradient: the gradient of lambda*||w||^2 is 2*lambda*w.
    if (o.optimizer == "adam")
      return std::make_unique<torch::optim::AdamOptions>(
          torch::optim::AdamOptions(lr).weight_decay(2 * o.weight_decay));
    return std::make_unique<torch::optim::SGDOptions>(
        torch::optim::SGDOptions(lr).momentum(0.9).weight_decay(2 * o.weight_decay));
  };
  if (!frozen)
    groups.emplace_back(net.TrunkParameters(), make_options(o.lr * o.trunk_lr_mult));
  else
    for (auto& t : net.TrunkParameters()) t.set_requires_grad(false);
  groups.emplace_back(net.HeadParameters(), make_options(o.lr));
  std::unique_ptr<torch::optim::Optimizer> opt;
  if (o.optimizer == "adam")
    opt = std::make_unique<torch::optim::Adam>(groups, torch::optim::AdamOptions(o.lr));
  else if (o.optimizer == "sgd")
    opt = std::make_unique<torch::optim::SGD>(groups, torch::optim::SGDOptions(o.lr));
  else
    throw std::invalid_argument("optimizer must be sgd or adam");

  fs::create_directories(o.run_dir);
  const std::string ck_model = o.run_dir + "/checkpoint.pt", ck_opt = o.run_dir + "/optimizer.pt",
                    ck_state = o.run_dir + "/state.json";
  int start = 0;
  if (resume && fs::exists(ck_state)) {
    torch::serialize::InputArchive am, ao;
    am.load_from(ck_model);
    net.load(am);
    ao.load_from(ck_opt);
    opt->load(ao);
    nlohmann::json st;
    std::ifstream(ck_state) >> st;
    start = st.at("iteration").get<int>();
    std::fprintf(stderr, "resumed from %s at iteration %d\n", o.run_dir.c_str(), start);
  }
  auto checkpoint = [&](int it) {
    torch::serialize::OutputArchive am, ao;
    net.save(am);
    am.save_to(ck_model + ".tmp");
    opt->save(ao);
    ao.save_to(ck_opt + ".tmp");
    fs::rename(ck_model + ".tmp", ck_model);
    fs::rename(ck_opt + ".tmp", ck_opt);
    std::ofstream(ck_state) << nlohmann::json{{"iteration", it}, {"seed", o.seed}}.dump() << "\n";
  };

  std::vector<ValidationResult> last;
  if (start == 0 && o.val_every > 0) PrintValidation(last = Validate(net, data), 0);
  StepLog log(o, start);
  const int B = o.batch;
  for (int it = start + 1; it <= o.iterations; ++it) {
    // Per-step generator: a resumed run samples exactly what an uninterrupted one would.
    std::mt19937 rng(static_cast<uint32_t>(o.seed * 1000003u + it));
    std::vector<std::vector<float>> inputs(3 * B, std::vector<float>(spec.InputFloats()));
    std::vector<ImageRef> refs(3 * B);
    for (int b = 0; b < B; ++b) {
      Triplet t = SampleTriplet(data, rng);
      const auto& route = data.routes[t.route];
      const ImageRef rr[3] = {{t.route, t.anchor_traversal, t.anchor},
                              {t.route, t.positive_traversal, t.positive},
                              {t.route, t.negative_traversal, t.negative}};
      for (int k = 0; k < 3; ++k) {
        refs[k * B + b] = rr[k];
        cv::Mat img = Augment(route.traversals[rr[k].traversal].images[rr[k].frame], spec.input_width,
                              spec.input_height, o.augment, rng);
        inference::PreprocessResized(img, spec, inputs[k * B + b].data());
      }
    }
    torch::Tensor e = net.Embed(Inputs(inputs, spec));
    std::pair<torch::Tensor, double> lr = BatchLoss(data, refs, e, o.batch_negatives, o.margin);
    log.Step(*opt, lr, it);
    if (o.checkpoint_every > 0 && it % o.checkpoint_every == 0) checkpoint(it);
    if (o.val_every > 0 && it % o.val_every == 0 && it != o.iterations) PrintValidation(last = Validate(net, data), it);
  }
  checkpoint(o.iterations);
  PrintValidation(last = Validate(net, data), o.iterations);
  return last;
}

}  // namespace revisit::train
