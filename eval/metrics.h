// Place-recognition metrics over ranked candidates: pure functions, no images, no I/O.
//
// Conventions (the tests in tests/eval_test.cc pin each one down with hand-computed values):
// - A query's ranking lists reference indices, best (smallest distance) first. Rankings made
//   from a distance matrix break ties by the smaller reference index, so results never depend
//   on sort stability.
// - Only queries with at least one ground-truth reference count in a recall denominator; a
//   query with an empty ranking is a miss.
// - Precision-recall (VPR-Bench / VPR tutorial "single best match"): every query with a
//   non-empty ranking is accepted when its best distance <= a threshold; a true positive is an
//   accepted query whose best match is correct, a false positive any other accepted query
//   (including one with no ground truth at all). recall = TP / (queries with ground truth),
//   precision = TP / accepted. One curve point per distinct best distance, in ascending order;
//   queries tied at one distance enter together.
// - AUC-PR: trapezoids over recall from (0, first precision) through every curve point.
// - R@100P: the largest recall among points with precision exactly 1 (0 when none); R@99P (and
//   RecallAtPrecision generally) the largest recall among points with precision >= 0.99.
// - Precision-recall by confidence (a per-query probability that the best match is right, e.g.
//   index/confidence.h's): the same TP / FP / recall conventions, but a query is accepted when
//   its confidence >= a threshold, swept in descending order, one point per distinct confidence
//   (ties enter together). A query with an empty ranking or a NaN confidence is never accepted.
// - Inlier ratio (the paper's measure): of each query's k best candidates, the fraction lying
//   within d of the diagonal, i.e. |reference index - diagonal(query)| <= d, over all queries,
//   for d = 0..max_d. A missing candidate (ranking shorter than k) counts as an outlier.
// - A candidate with ref = -1 (an image outside the reference set, e.g. from a server map) is
//   never correct and never an inlier.
#pragma once

#include <cstddef>
#include <vector>

namespace revisit::eval {

struct Candidate {
  int ref = 0;         // reference index
  float distance = 0;  // smaller is more similar
};
using Ranking = std::vector<Candidate>;

struct GroundTruth {
  std::vector<std::vector<int>> positives;  // per query: correct reference indices, ascending
  std::vector<int> diagonal;                // per query: the reference at its place; -1 when unknown
  size_t num_references = 0;

  size_t num_queries() const { return positives.size(); }
};

// Index alignment: query i matches references i - tolerance .. i + tolerance. Needs equal
// lengths (the caller checks); diagonal(i) = i.
GroundTruth AlignedGroundTruth(size_t num_references, size_t num_queries, int tolerance);

// Positions: query q matches every reference within `radius` (same units); its diagonal is the
// nearest reference.
struct Position {
  double x = 0, y = 0;
};
GroundTruth PositionGroundTruth(const std::vector<Position>& references, const std::vector<Position>& queries,
                                double radius);

// The `keep` best references of every query from a column-per-query distance matrix
// (`distances[r * num_queries + q]`, num_references x num_queries). Ties: smaller index first.
std::vector<Ranking> RankFromMatrix(const std::vector<float>& distances, size_t num_references, size_t num_queries,
                                    size_t keep);

// Fraction of queries (with ground truth) that have a correct reference among their first k.
// Returns NaN when no query has ground truth.
double RecallAtK(const std::vector<Ranking>& rankings, const GroundTruth& gt, size_t k);

struct PrPoint {
  double threshold, precision, recall;
};
std::vector<PrPoint> PrecisionRecallCurve(const std::vector<Ranking>& rankings, const GroundTruth& gt);
double AucPr(const std::vector<PrPoint>& curve);  // 0 for an empty curve
double RecallAt100Precision(const std::vector<PrPoint>& curve);
// The largest recall among points with precision >= `precision` (0 when none).
double RecallAtPrecision(const std::vector<PrPoint>& curve, double precision);

// The curve by confidence: `confidence[q]` for every query (one per ranking, else
// std::invalid_argument); thresholds descending.
std::vector<PrPoint> ConfidencePrCurve(const std::vector<Ranking>& rankings, const std::vector<float>& confidence,
                                       const GroundTruth& gt);

// ratio[d] for d = 0..max_d (max_d + 1 values). Queries whose diagonal is -1 are skipped.
std::vector<double> InlierRatio(const std::vector<Ranking>& rankings, const GroundTruth& gt, size_t k, int max_d);

}  // namespace revisit::eval
