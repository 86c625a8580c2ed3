// revisit-shortlist-bench: is the true place still in the 128-d shortlist when the map is padded
// with distractor places? (Issue 28, item 2.)
//
// Real reference and query traversals (index-aligned: query i is reference i ± --tolerance, as
// revisit-eval aligns them) are described by the shipped model. The map is the reference
// traversal plus distractors: first descriptors of real frames of other routes and environments
// (--distractors folders, shuffled), then synthetic ones drawn from a Gaussian with the real
// distractors' mean and covariance, L2-normalised as the model's are (--perturb: real ones plus
// noise instead). --range cuts both traversals and DIR@BEGIN:END one distractor folder, so that
// frames of the pair's own route far from its places can be distractors. For each map size it
// records, for every query, whether a true place is among the first 1, 10, 50 and 100 returned
// by the server's forest (its default trees and checks) and by exact search, so that the loss
// from the forest and the loss from distractors are told apart.
//
// The synthetic distractors are checked against the real ones: the query-to-distractor distances
// (nearest and median), the distractors' nearest-neighbour distances and the exact recall with as
// many synthetic as real distractors are printed side by side.
//
// Needs image folders at run time only (e.g. ../shared/datasets); nothing at build time.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <numeric>
#include <random>
#include <thread>

#include <fmt/format.h>
#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "index/place_index.h"
#include "inference/describer.h"
#include "inference/image_decoder.h"
#include "inference/model_spec.h"
#include "server/options.h"

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

namespace {

constexpr int kDim = 128;
const std::vector<int> kAt{1, 10, 50, 100};

double Seconds(Clock::time_point since) { return std::chrono::duration<double>(Clock::now() - since).count(); }

std::vector<std::string> ImagesUnder(const std::string& dir) {
  std::vector<std::string> out;
  for (const auto& e : fs::recursive_directory_iterator(dir)) {
    if (!e.is_regular_file()) continue;
    std::string ext = e.path().extension().string();
    std::transform(ext.begin(), ext.end(), ext.begin(), [](unsigned char c) { return std::tolower(c); });
    if (ext == ".jpg" || ext == ".jpeg" || ext == ".png") out.push_back(e.path().string());
  }
  std::sort(out.begin(), out.end());
  return out;
}

// Descriptors of every image under `dir` (file-name order), n x kDim; cached in `cache_dir`
// (a binary file of count, then floats) when given, keyed by the folder's path.
std::vector<float> Describe(revisit::inference::Describer& d, const std::string& dir, const std::string& cache_dir,
                            size_t* count) {
  const std::vector<std::string> files = ImagesUnder(dir);
  *count = files.size();
  fs::path cache;
  if (!cache_dir.empty()) {
    std::string key = fs::weakly_canonical(dir).string();
    for (char& c : key)
      if (!std::isalnum(static_cast<unsigned char>(c))) c = '_';
    cache = fs::path(cache_dir) / (key + ".f32");
    std::ifstream in(cache, std::ios::binary);
    uint64_t n = 0;
    if (in.read(reinterpret_cast<char*>(&n), sizeof n) && n == files.size()) {
      std::vector<float> out(n * kDim);
      if (in.read(reinterpret_cast<char*>(out.data()), static_cast<std::streamsize>(out.size() * sizeof(float))))
        return out;
    }
  }
  const auto t0 = Clock::now();
  const size_t per = d.spec().InputFloats();
  std::vector<float> out(files.size() * kDim);
  constexpr size_t kBatch = 16;
  for (size_t i = 0; i < files.size(); i += kBatch) {
    const size_t n = std::min(kBatch, files.size() - i);
    std::vector<float> inputs(per * n);
    std::vector<const float*> ptrs;
    for (size_t j = 0; j < n; ++j) {
      std::string why;
      const cv::Mat image = revisit::inference::ReadImageFile(files[i + j], &why);
      if (image.empty()) throw std::runtime_error(why);
      revisit::inference::Preprocess(image, d.spec(), inputs.data() + j * per);
      ptrs.push_back(inputs.data() + j * per);
    }
    const cv::Mat m = d.Describe(ptrs);
    std::copy(m.ptr<float>(), m.ptr<float>() + m.total(), out.begin() + static_cast<std::ptrdiff_t>(i * kDim));
  }
  fmt::print("  described {} images under {} in {:.1f} s\n", files.size(), dir, Seconds(t0));
  if (!cache.empty()) {
    fs::create_directories(cache.parent_path());
    std::ofstream o(cache, std::ios::binary);
    const uint64_t n = files.size();
    o.write(reinterpret_cast<const char*>(&n), sizeof n);
    o.write(reinterpret_cast<const char*>(out.data()), static_cast<std::streamsize>(out.size() * sizeof(float)));
  }
  return out;
}

// Rows [begin, end) of n x kDim descriptors (end clipped to n); *n becomes the rows kept.
void Cut(std::vector<float>* rows, size_t* n, size_t begin, size_t end) {
  end = std::min(end, *n);
  begin = std::min(begin, end);
  rows->erase(rows->begin() + static_cast<std::ptrdiff_t>(end * kDim), rows->end());
  rows->erase(rows->begin(), rows->begin() + static_cast<std::ptrdiff_t>(begin * kDim));
  *n = end - begin;
}

// "BEGIN:END" into two numbers; false when it is not that.
bool ParseRange(const std::string& s, size_t* begin, size_t* end) {
  const auto colon = s.find(':');
  if (colon == std::string::npos) return false;
  *begin = std::stoul(s.substr(0, colon));
  *end = std::stoul(s.substr(colon + 1));
  return true;
}

float Dist2(const float* a, const float* b) {
  float acc[8] = {};  // eight lanes, so that the loop vectorises
  for (int j = 0; j < kDim; j += 8)
    for (int l = 0; l < 8; ++l) {
      const float t = a[j + l] - b[j + l];
      acc[l] += t * t;
    }
  return ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
}

void Normalise(float* v) {
  double s = 0;
  for (int j = 0; j < kDim; ++j) s += double(v[j]) * v[j];
  const float inv = static_cast<float>(1.0 / std::sqrt(std::max(s, 1e-30)));
  for (int j = 0; j < kDim; ++j) v[j] *= inv;
}

// n perturbed copies of rows of `real` (m x kDim), each a random row plus isotropic Gaussian
// noise of expected norm `sigma`, L2-normalised.
std::vector<float> Perturb(const std::vector<float>& real, size_t m, size_t n, double sigma, uint32_t seed) {
  std::vector<float> out(n * kDim);
  std::mt19937 rng(seed);
  std::normal_distribution<float> g(0.0f, static_cast<float>(sigma / std::sqrt(double(kDim))));
  std::uniform_int_distribution<size_t> pick(0, m - 1);
  for (size_t i = 0; i < n; ++i) {
    const float* r = &real[pick(rng) * kDim];
    float* x = &out[i * kDim];
    for (int j = 0; j < kDim; ++j) x[j] = r[j] + g(rng);
    Normalise(x);
  }
  return out;
}

// n Gaussian samples with the mean and covariance of `real` (m x kDim), each L2-normalised;
// sigma > 0: Perturb instead.
std::vector<float> Synthesise(const std::vector<float>& real, size_t m, size_t n, uint32_t seed, double sigma = 0) {
  if (sigma > 0) return Perturb(real, m, n, sigma, seed);
  cv::Mat samples(static_cast<int>(m), kDim, CV_64F);
  for (size_t i = 0; i < m; ++i)
    for (int j = 0; j < kDim; ++j) samples.at<double>(static_cast<int>(i), j) = real[i * kDim + j];
  cv::Mat cov, mean;
  cv::calcCovarMatrix(samples, cov, mean, cv::COVAR_NORMAL | cv::COVAR_ROWS | cv::COVAR_SCALE, CV_64F);
  cv::Mat values, vectors;  // rows of `vectors` are eigenvectors
  cv::eigen(cov, values, vectors);
  std::vector<double> a(static_cast<size_t>(kDim) * kDim);  // x = mean + A z, A = V^T sqrt(L)
  for (int k = 0; k < kDim; ++k) {
    const double s = std::sqrt(std::max(values.at<double>(k), 0.0));
    for (int j = 0; j < kDim; ++j) a[static_cast<size_t>(j) * kDim + k] = vectors.at<double>(k, j) * s;
  }
  std::vector<float> out(n * kDim);
  std::mt19937 rng(seed);
  std::normal_distribution<double> g(0.0, 1.0);
  std::vector<double> z(kDim);
  for (size_t i = 0; i < n; ++i) {
    for (double& v : z) v = g(rng);
    float* x = &out[i * kDim];
    for (int j = 0; j < kDim; ++j) {
      double s = mean.at<double>(j);
      const double* row = &a[static_cast<size_t>(j) * kDim];
      for (int k = 0; k < kDim; ++k) s += row[k] * z[static_cast<size_t>(k)];
      x[j] = static_cast<float>(s);
    }
    Normalise(x);
  }
  return out;
}

std::vector<double> Quantiles(std::vector<float> v, const std::vector<double>& qs) {
  std::sort(v.begin(), v.end());
  std::vector<double> out;
  for (double q : qs) out.push_back(v.empty() ? NAN : v[std::min(v.size() - 1, size_t(q * double(v.size())))]);
  return out;
}

struct Pair {
  std::vector<float> refs, queries;
  size_t nref = 0, nq = 0;
  int tolerance = 0;
  size_t held_begin = 0, held_end = 0;  // queries reported separately (not trained on)
  bool True(size_t q, int64_t id) const {
    return id >= 0 && static_cast<size_t>(id) < nref && std::llabs(id - static_cast<int64_t>(q)) <= tolerance;
  }
  bool Held(size_t q) const { return q >= held_begin && q < held_end; }
};

// Per query: the exact rank of the best true place in a map of the references plus the first
// `sizes[s] - nref` distractors (rows closer than it), for every size at once.
std::vector<std::vector<size_t>> ExactRanks(const Pair& p, const std::vector<float>& distractors,
                                            const std::vector<size_t>& sizes) {
  std::vector<std::vector<size_t>> ranks(p.nq, std::vector<size_t>(sizes.size()));
  for (size_t q = 0; q < p.nq; ++q) {
    const float* x = &p.queries[q * kDim];
    float best = INFINITY;
    for (size_t r = 0; r < p.nref; ++r)
      if (p.True(q, static_cast<int64_t>(r))) best = std::min(best, Dist2(x, &p.refs[r * kDim]));
    size_t closer = 0;
    for (size_t r = 0; r < p.nref; ++r)
      if (!p.True(q, static_cast<int64_t>(r)) && Dist2(x, &p.refs[r * kDim]) < best) ++closer;
    size_t done = 0;
    for (size_t s = 0; s < sizes.size(); ++s) {
      const size_t upto = sizes[s] - p.nref;
      for (; done < upto; ++done) closer += Dist2(x, &distractors[done * kDim]) < best;
      ranks[q][s] = closer;
    }
  }
  return ranks;
}

// Recall@k over the queries `use` selects, from per-query ranks (hit at k when rank < k).
nlohmann::json RecallFromRanks(const Pair& p, const std::vector<size_t>& rank, bool held_only) {
  nlohmann::json out;
  for (int k : kAt) {
    size_t hit = 0, n = 0;
    for (size_t q = 0; q < p.nq; ++q) {
      if (held_only && !p.Held(q)) continue;
      ++n;
      hit += rank[q] < static_cast<size_t>(k);
    }
    out["r@" + std::to_string(k)] = n ? double(hit) / double(n) : NAN;
  }
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  std::string reference, query, cache_dir, json_path, held = "0:0", label, range;
  std::vector<std::string> distractor_dirs;
  std::vector<size_t> sizes{10000, 100000, 300000, 1000000};
  int tolerance = 2;
  const revisit::server::ServerOptions server_defaults;
  int trees = server_defaults.index.trees;
  std::vector<int> checks{server_defaults.index.checks};
  uint32_t seed = 7;
  double sigma = 0;
  CLI::App app{
      "revisit-shortlist-bench: the true place's presence in the 128-d shortlist (R@1/10/50/100) for real queries "
      "against a map padded with distractor places (real frames of other environments, then synthetic), with the "
      "server's forest and with exact search"};
  app.add_option("--reference", reference, "reference traversal folder (the map's own places)")
      ->required()
      ->check(CLI::ExistingDirectory);
  app.add_option("--query", query, "query traversal folder, index-aligned with --reference")
      ->required()
      ->check(CLI::ExistingDirectory);
  app.add_option("--tolerance", tolerance, "query i matches references i±tolerance")->capture_default_str();
  app.add_option("--range", range, "BEGIN:END: use only these frames (file-name order) of both traversals");
  app.add_option("--held-out", held, "BEGIN:END: also report the queries of these frames alone (not trained on)")
      ->capture_default_str();
  app.add_option(
      "--distractors", distractor_dirs,
      "folder of other routes' images (recursive; repeatable); DIR@BEGIN:END takes only those files (file-name order)");
  app.add_option("--sizes", sizes, "map sizes in places (comma-separated; the reference alone is always measured)")
      ->delimiter(',')
      ->capture_default_str();
  app.add_option("--trees", trees, "forest size (default: the server's)")->capture_default_str();
  app.add_option("--checks", checks,
                 "leaves checked per query, each measured (comma-separated; default: the server's; 0 = the default "
                 "rule, growing with the map and with k = 100, shown as a<checks used>)")
      ->delimiter(',')
      ->capture_default_str();
  app.add_option("--seed", seed, "seed of the shuffle and of the synthetic distractors")->capture_default_str();
  app.add_option("--perturb", sigma,
                 "synthetic distractors as real distractors plus Gaussian noise of this expected norm, instead of a "
                 "Gaussian of their mean and covariance (0)")
      ->capture_default_str();
  app.add_option("--cache", cache_dir, "keep each folder's descriptors here (re-runs skip inference)");
  app.add_option("--label", label, "name of this pair in the output");
  app.add_option("--json", json_path, "also write the results here");
  CLI11_PARSE(app, argc, argv);

  revisit::inference::Describer describer(revisit::inference::ModelFiles{revisit::inference::DefaultModelPath(), ""});
  if (describer.spec().descriptor_dim != kDim) throw std::runtime_error("the shipped model's descriptor is not 128-d");
  fmt::print("shipped model {}, l2_normalize {}\n", revisit::inference::DefaultModelPath(),
             describer.spec().l2_normalize);

  Pair p;
  p.tolerance = tolerance;
  p.refs = Describe(describer, reference, cache_dir, &p.nref);
  p.queries = Describe(describer, query, cache_dir, &p.nq);
  if (size_t b = 0, e = 0; !range.empty()) {
    if (!ParseRange(range, &b, &e)) throw std::runtime_error("--range wants BEGIN:END");
    Cut(&p.refs, &p.nref, b, e);
    Cut(&p.queries, &p.nq, b, e);
  }
  if (p.nref != p.nq) fmt::print("note: {} references, {} queries (aligned by index)\n", p.nref, p.nq);
  p.nq = std::min(p.nq, p.nref);
  p.queries.resize(p.nq * kDim);
  if (const auto colon = held.find(':'); colon != std::string::npos) {
    p.held_begin = std::stoul(held.substr(0, colon));
    p.held_end = std::min(std::stoul(held.substr(colon + 1)), p.nq);
  }

  std::vector<float> real;
  size_t nreal = 0;
  for (const auto& spec : distractor_dirs) {
    size_t n = 0, b = 0, e = 0;
    const auto at = spec.rfind('@');
    const bool cut = at != std::string::npos && ParseRange(spec.substr(at + 1), &b, &e);
    std::vector<float> d = Describe(describer, cut ? spec.substr(0, at) : spec, cache_dir, &n);
    if (cut) Cut(&d, &n, b, e);
    real.insert(real.end(), d.begin(), d.end());
    nreal += n;
  }
  {  // shuffle the real distractors so that any prefix mixes their environments
    std::vector<size_t> order(nreal);
    std::iota(order.begin(), order.end(), 0);
    std::shuffle(order.begin(), order.end(), std::mt19937(seed));
    std::vector<float> shuffled(real.size());
    for (size_t i = 0; i < nreal; ++i) std::copy_n(&real[order[i] * kDim], kDim, &shuffled[i * kDim]);
    real.swap(shuffled);
  }
  auto norms = [](const std::vector<float>& v) {
    std::vector<float> out;
    for (size_t i = 0; i < v.size() / kDim; ++i)
      out.push_back(std::sqrt(Dist2(&v[i * kDim], std::vector<float>(kDim).data())));
    return Quantiles(out, {0.0, 0.5, 0.999});
  };
  const auto rn = norms(p.refs);
  fmt::print(
      "references {}, queries {} (held-out {}:{}), real distractors {}; reference norms min {:.4f} median {:.4f} "
      "max {:.4f}\n",
      p.nref, p.nq, p.held_begin, p.held_end, nreal, rn[0], rn[1], rn[2]);

  std::sort(sizes.begin(), sizes.end());
  sizes.erase(std::remove_if(sizes.begin(), sizes.end(), [&](size_t s) { return s <= p.nref; }), sizes.end());
  sizes.insert(sizes.begin(), p.nref);
  const size_t max_distractors = sizes.back() - p.nref;
  const size_t nsynth = max_distractors > nreal ? max_distractors - nreal : 0;
  nlohmann::json out = {{"label", label},
                        {"reference", reference},
                        {"query", query},
                        {"tolerance", tolerance},
                        {"references", p.nref},
                        {"queries", p.nq},
                        {"held_out", {p.held_begin, p.held_end}},
                        {"range", range},
                        {"distractor_folders", distractor_dirs},
                        {"real_distractors", nreal},
                        {"trees", trees},
                        {"checks", checks},
                        {"seed", seed},
                        {"perturb", sigma},
                        {"cores", std::thread::hardware_concurrency()}};

  // The check of the synthetic distractors: as many synthetic as real, side by side.
  auto t0 = Clock::now();
  const std::vector<float> check_synth = nreal ? Synthesise(real, nreal, nreal, seed + 1, sigma) : std::vector<float>{};
  if (nreal) {
    const std::vector<double> qs{0.05, 0.25, 0.5, 0.75, 0.95};
    std::vector<float> to_true;  // each query's distance to its nearest true place
    for (size_t q = 0; q < p.nq; ++q) {
      float best = INFINITY;
      for (size_t r = 0; r < p.nref; ++r)
        if (p.True(q, static_cast<int64_t>(r))) best = std::min(best, Dist2(&p.queries[q * kDim], &p.refs[r * kDim]));
      to_true.push_back(std::sqrt(best));
    }
    const auto t = Quantiles(to_true, qs);
    fmt::print("\nquery->nearest true place p5/25/50/75/95 {:.3f} {:.3f} {:.3f} {:.3f} {:.3f}\n", t[0], t[1], t[2],
               t[3], t[4]);
    out["query_to_true"] = t;
    auto stats = [&](const std::vector<float>& set, const char* name) {
      std::vector<float> nearest, median, nn;
      std::vector<float> d(nreal);
      for (size_t q = 0; q < p.nq; ++q) {
        for (size_t i = 0; i < nreal; ++i) d[i] = std::sqrt(Dist2(&p.queries[q * kDim], &set[i * kDim]));
        nearest.push_back(*std::min_element(d.begin(), d.end()));
        std::nth_element(d.begin(), d.begin() + static_cast<std::ptrdiff_t>(nreal / 2), d.end());
        median.push_back(d[nreal / 2]);
      }
      const size_t step = std::max<size_t>(1, nreal / 1000);
      for (size_t i = 0; i < nreal; i += step) {
        float best = INFINITY;
        for (size_t j = 0; j < nreal; ++j)
          if (j != i) best = std::min(best, Dist2(&set[i * kDim], &set[j * kDim]));
        nn.push_back(std::sqrt(best));
      }
      const auto a = Quantiles(nearest, qs), b = Quantiles(median, qs), c = Quantiles(nn, qs);
      fmt::print(
          "  {:<9} query->nearest p5/25/50/75/95 {:.3f} {:.3f} {:.3f} {:.3f} {:.3f} | query->median {:.3f} "
          "{:.3f} {:.3f} {:.3f} {:.3f} | distractor NN {:.3f} {:.3f} {:.3f} {:.3f} {:.3f}\n",
          name, a[0], a[1], a[2], a[3], a[4], b[0], b[1], b[2], b[3], b[4], c[0], c[1], c[2], c[3], c[4]);
      const auto r = ExactRanks(p, set, {p.nref + nreal});
      std::vector<size_t> rank;
      for (const auto& v : r) rank.push_back(v[0]);
      const auto rec = RecallFromRanks(p, rank, false);
      fmt::print("  {:<9} exact recall with {} of them: R@1 {:.3f} R@10 {:.3f} R@50 {:.3f} R@100 {:.3f}\n", name, nreal,
                 rec["r@1"].get<double>(), rec["r@10"].get<double>(), rec["r@50"].get<double>(),
                 rec["r@100"].get<double>());
      return nlohmann::json{{"query_to_nearest", a},
                            {"query_to_median", b},
                            {"distractor_nn", c},
                            {"exact_recall", rec},
                            {"quantiles", qs}};
    };
    fmt::print("\nsynthetic distractors against the {} real ones ({}):\n", nreal,
               sigma > 0 ? fmt::format("real ones plus noise of norm {}, normalised", sigma)
                         : std::string("Gaussian of their mean and covariance, normalised"));
    out["distance_check"] = {{"real", stats(real, "real")}, {"synthetic", stats(check_synth, "synthetic")}};
  }

  std::vector<float> rows = p.refs;
  rows.reserve(sizes.back() * kDim);
  rows.insert(rows.end(), real.begin(),
              real.begin() + static_cast<std::ptrdiff_t>(std::min(nreal, max_distractors) * kDim));
  if (nsynth) {
    const std::vector<float> s = Synthesise(real, nreal, nsynth, seed + 2, sigma);
    rows.insert(rows.end(), s.begin(), s.end());
  }
  fmt::print("\n{} distractors ({} real, {} synthetic) ready in {:.1f} s\n", max_distractors,
             std::min(nreal, max_distractors), nsynth, Seconds(t0));
  const std::vector<float> distractors(rows.begin() + static_cast<std::ptrdiff_t>(p.nref * kDim), rows.end());

  t0 = Clock::now();
  const auto exact = ExactRanks(p, distractors, sizes);
  fmt::print("exact ranks for {} sizes in {:.1f} s\n", sizes.size(), Seconds(t0));

  fmt::print("\n{:>9} {:>7} {:>8} | {:>6} {:>6} {:>6} {:>6} | {:>6} | {:>6} {:>6} {:>6} {:>6} | {:>8} {:>9}\n",
             "places", "real", "synth", "ex@1", "ex@10", "ex@50", "ex@100", "checks", "fo@1", "fo@10", "fo@50",
             "fo@100", "build_s", "queries/s");
  std::vector<int64_t> ids(sizes.back());
  std::iota(ids.begin(), ids.end(), 0);
  for (size_t s = 0; s < sizes.size(); ++s) {
    const size_t n = sizes[s];
    revisit::index::PlaceIndex index(kDim, {trees, revisit::index::kAutoChecks});  // checks 0: the default rule
    t0 = Clock::now();
    index.Build(std::vector<int64_t>(ids.begin(), ids.begin() + static_cast<std::ptrdiff_t>(n)), rows.data(), n);
    const double build_s = Seconds(t0);
    std::vector<size_t> exact_rank(p.nq);
    for (size_t q = 0; q < p.nq; ++q) exact_rank[q] = exact[q][s];
    nlohmann::json row = {{"places", n},
                          {"real_distractors", std::min(nreal, n - p.nref)},
                          {"synthetic_distractors", n - p.nref - std::min(nreal, n - p.nref)},
                          {"build_s", build_s}};
    for (bool held_only : {false, true})
      if (!held_only || p.held_end > p.held_begin)
        row["exact"][held_only ? "held_out" : "all"] = RecallFromRanks(p, exact_rank, held_only);
    for (int c : checks) {
      std::vector<size_t> forest_rank(p.nq);
      t0 = Clock::now();
      for (size_t q = 0; q < p.nq; ++q) {
        const auto got = index.Search(&p.queries[q * kDim], 100, {}, -1, c);
        size_t r = 100;  // "not in the first 100"
        for (size_t i = 0; i < got.size(); ++i)
          if (p.True(q, got[i].id)) {
            r = i;
            break;
          }
        forest_rank[q] = r;
      }
      const double qps = double(p.nq) / Seconds(t0);
      const int used = c == 0 ? index.checks(100) : c;  // the rule for a search of 100
      nlohmann::json f = {{"checks", c}, {"checks_used", used}, {"queries_per_s", qps}};
      for (bool held_only : {false, true}) {
        if (held_only && p.held_end <= p.held_begin) continue;
        const char* which = held_only ? "held_out" : "all";
        const auto& ex = row["exact"][which];
        const auto fo = RecallFromRanks(p, forest_rank, held_only);
        fmt::print(
            "{:>9} {:>7} {:>8} | {:>6.3f} {:>6.3f} {:>6.3f} {:>6.3f} | {:>6} | {:>6.3f} {:>6.3f} {:>6.3f} {:>6.3f} | "
            "{:>8.1f} {:>9.0f}{}\n",
            n, row["real_distractors"].get<size_t>(), row["synthetic_distractors"].get<size_t>(),
            ex["r@1"].get<double>(), ex["r@10"].get<double>(), ex["r@50"].get<double>(), ex["r@100"].get<double>(),
            c == 0 ? fmt::format("a{}", used) : std::to_string(c), fo["r@1"].get<double>(), fo["r@10"].get<double>(),
            fo["r@50"].get<double>(), fo["r@100"].get<double>(), build_s, qps, held_only ? "  (held-out queries)" : "");
        f[which] = fo;
      }
      row["forest"].push_back(f);
    }
    out["sizes"].push_back(row);
    std::cout.flush();
  }
  if (!json_path.empty()) std::ofstream(json_path) << out.dump(2) << "\n";
  return 0;
}
