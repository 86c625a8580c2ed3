#include "eval/metrics.h"

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <limits>
#include <numeric>
#include <stdexcept>

namespace revisit::eval {

GroundTruth AlignedGroundTruth(size_t num_references, size_t num_queries, int tolerance) {
  GroundTruth gt;
  gt.num_references = num_references;
  gt.positives.resize(num_queries);
  gt.diagonal.resize(num_queries);
  const long n = static_cast<long>(num_references);
  for (size_t q = 0; q < num_queries; ++q) {
    const long i = static_cast<long>(q);
    for (long r = std::max(0L, i - tolerance); r <= std::min(n - 1, i + tolerance); ++r)
      gt.positives[q].push_back(static_cast<int>(r));
    gt.diagonal[q] = i < n ? static_cast<int>(i) : -1;
  }
  return gt;
}

GroundTruth PositionGroundTruth(const std::vector<Position>& references, const std::vector<Position>& queries,
                                double radius) {
  GroundTruth gt;
  gt.num_references = references.size();
  gt.positives.resize(queries.size());
  gt.diagonal.assign(queries.size(), -1);
  for (size_t q = 0; q < queries.size(); ++q) {
    double best = std::numeric_limits<double>::infinity();
    for (size_t r = 0; r < references.size(); ++r) {
      const double d = std::hypot(references[r].x - queries[q].x, references[r].y - queries[q].y);
      if (d <= radius) gt.positives[q].push_back(static_cast<int>(r));
      if (d < best) {
        best = d;
        gt.diagonal[q] = static_cast<int>(r);
      }
    }
  }
  return gt;
}

std::vector<Ranking> RankFromMatrix(const std::vector<float>& distances, size_t num_references, size_t num_queries,
                                    size_t keep) {
  if (distances.size() != num_references * num_queries)
    throw std::invalid_argument("RankFromMatrix: matrix size does not match its dimensions");
  keep = std::min(keep, num_references);
  std::vector<Ranking> out(num_queries);
  std::vector<int> order(num_references);
  for (size_t q = 0; q < num_queries; ++q) {
    std::iota(order.begin(), order.end(), 0);
    auto at = [&](int r) { return distances[static_cast<size_t>(r) * num_queries + q]; };
    auto less = [&](int a, int b) { return at(a) < at(b) || (at(a) == at(b) && a < b); };
    std::partial_sort(order.begin(), order.begin() + static_cast<long>(keep), order.end(), less);
    for (size_t i = 0; i < keep; ++i) out[q].push_back({order[i], at(order[i])});
  }
  return out;
}

namespace {
bool IsPositive(const GroundTruth& gt, size_t q, int ref) {
  const auto& p = gt.positives[q];
  return std::binary_search(p.begin(), p.end(), ref);
}
void CheckSizes(const std::vector<Ranking>& rankings, const GroundTruth& gt) {
  if (rankings.size() != gt.num_queries())
    throw std::invalid_argument("metrics: " + std::to_string(rankings.size()) + " rankings for " +
                                std::to_string(gt.num_queries()) + " queries");
}
}  // namespace

double RecallAtK(const std::vector<Ranking>& rankings, const GroundTruth& gt, size_t k) {
  CheckSizes(rankings, gt);
  size_t with_gt = 0, hits = 0;
  for (size_t q = 0; q < rankings.size(); ++q) {
    if (gt.positives[q].empty()) continue;
    ++with_gt;
    const size_t n = std::min(k, rankings[q].size());
    for (size_t i = 0; i < n; ++i)
      if (IsPositive(gt, q, rankings[q][i].ref)) {
        ++hits;
        break;
      }
  }
  return with_gt == 0 ? std::nan("") : static_cast<double>(hits) / static_cast<double>(with_gt);
}

namespace {
// A query's best match: the value it is accepted by, and whether it is right.
struct Best {
  float key;
  bool correct;
};

// The curve of queries accepted in the order of `best` (already sorted), equal keys together.
std::vector<PrPoint> CurveInOrder(const std::vector<Best>& best, size_t with_gt) {
  std::vector<PrPoint> curve;
  if (with_gt == 0) return curve;
  size_t tp = 0, accepted = 0;
  for (size_t i = 0; i < best.size();) {
    const float t = best[i].key;
    for (; i < best.size() && best[i].key == t; ++i) {
      ++accepted;
      tp += best[i].correct ? 1 : 0;
    }
    curve.push_back({t, static_cast<double>(tp) / static_cast<double>(accepted),
                     static_cast<double>(tp) / static_cast<double>(with_gt)});
  }
  return curve;
}

size_t QueriesWithGroundTruth(const GroundTruth& gt) {
  return static_cast<size_t>(
      std::count_if(gt.positives.begin(), gt.positives.end(), [](const auto& p) { return !p.empty(); }));
}
}  // namespace

std::vector<PrPoint> PrecisionRecallCurve(const std::vector<Ranking>& rankings, const GroundTruth& gt) {
  CheckSizes(rankings, gt);
  std::vector<Best> best;
  for (size_t q = 0; q < rankings.size(); ++q)
    if (!rankings[q].empty()) best.push_back({rankings[q][0].distance, IsPositive(gt, q, rankings[q][0].ref)});
  std::sort(best.begin(), best.end(), [](const Best& a, const Best& b) { return a.key < b.key; });
  return CurveInOrder(best, QueriesWithGroundTruth(gt));
}

std::vector<PrPoint> ConfidencePrCurve(const std::vector<Ranking>& rankings, const std::vector<float>& confidence,
                                       const GroundTruth& gt) {
  CheckSizes(rankings, gt);
  if (confidence.size() != rankings.size())
    throw std::invalid_argument("metrics: " + std::to_string(confidence.size()) + " confidences for " +
                                std::to_string(rankings.size()) + " rankings");
  std::vector<Best> best;
  for (size_t q = 0; q < rankings.size(); ++q)
    if (!rankings[q].empty() && !std::isnan(confidence[q]))
      best.push_back({confidence[q], IsPositive(gt, q, rankings[q][0].ref)});
  std::sort(best.begin(), best.end(), [](const Best& a, const Best& b) { return a.key > b.key; });
  return CurveInOrder(best, QueriesWithGroundTruth(gt));
}

double AucPr(const std::vector<PrPoint>& curve) {
  if (curve.empty()) return 0;
  double area = 0, r0 = 0, p0 = curve.front().precision;
  for (const auto& p : curve) {
    area += (p.recall - r0) * (p.precision + p0) / 2;
    r0 = p.recall;
    p0 = p.precision;
  }
  return area;
}

double RecallAt100Precision(const std::vector<PrPoint>& curve) { return RecallAtPrecision(curve, 1.0); }

double RecallAtPrecision(const std::vector<PrPoint>& curve, double precision) {
  double best = 0;
  for (const auto& p : curve)
    if (p.precision >= precision) best = std::max(best, p.recall);
  return best;
}

std::vector<double> InlierRatio(const std::vector<Ranking>& rankings, const GroundTruth& gt, size_t k, int max_d) {
  CheckSizes(rankings, gt);
  std::vector<double> inliers(static_cast<size_t>(max_d) + 1, 0.0);
  size_t counted = 0;
  for (size_t q = 0; q < rankings.size(); ++q) {
    if (gt.diagonal[q] < 0) continue;
    ++counted;
    const size_t n = std::min(k, rankings[q].size());
    for (size_t i = 0; i < n; ++i) {
      if (rankings[q][i].ref < 0) continue;  // not a reference image: an outlier
      const int off = std::abs(rankings[q][i].ref - gt.diagonal[q]);
      for (int d = off; d <= max_d; ++d) inliers[static_cast<size_t>(d)] += 1;
    }
  }
  for (auto& v : inliers) v = counted == 0 ? 0.0 : v / static_cast<double>(counted * k);
  return inliers;
}

}  // namespace revisit::eval
