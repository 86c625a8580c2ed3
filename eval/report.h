// What revisit-eval writes into its output folder: metrics.json, PNG plots (gnuplot) and
// report.html, a single self-contained page with every plot embedded.
#pragma once

#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "eval/methods.h"
#include "eval/metrics.h"

namespace revisit::eval {

struct EvalContext {
  TraversalSet reference, query;
  GroundTruth gt;
  nlohmann::json description;  // reference, query, tolerance / radius, range: copied into metrics.json
};

// One method's entry of metrics.json: R@1/5/10/20/50, AUC-PR, R@100P, R@99P, inlier ratios for
// k = 5 and 10 (d = 0..20), sizes and timings. NaN and unknown (< 0) values are written as null.
// A method with a confidence per query also gets
//   "confidence": {"AUC-PR", "R@100P", "R@99P" (of ConfidencePrCurve), "Brier" (mean squared
//                  error of the probability against "the best candidate is right", over queries
//                  with a non-empty ranking), "accepted_at_0.5": {"share" (of all queries),
//                  "precision", "recall"} (queries accepted at probability >= 0.5)}.
nlohmann::json MethodMetrics(const MethodResult& result, const GroundTruth& gt);

// {"methods": {label: MethodMetrics}, ...description}.
nlohmann::json MetricsJson(const std::vector<MethodResult>& results, const EvalContext& context);

// confidence_samples.json, what eval/fit_confidence.py fits the confidence model on: for every
// method with confidence features, one row per query, {"LABEL": [[best, margin, correct,
// has_ground_truth], ...]} (correct: the best candidate is a true match; 0/1). A query with an
// empty ranking, or with features that are not finite (no second stage), has null features.
// "" when no method has features; std::runtime_error when a method's features do not cover its
// queries.
std::string ConfidenceSamplesJson(const std::vector<MethodResult>& results, const GroundTruth& gt);

struct ReportOptions {
  int examples = 6;              // example queries per method in the strip
  size_t max_matrix_side = 400;  // heatmaps are block-averaged down to at most this many cells a side
  bool plots = true;             // false: metrics.json only
};

// Writes metrics.json, confidence_samples.json (when some method has confidence features), the
// PNGs (and the gnuplot data and scripts beside them, so a plot can be redrawn) and report.html
// into `out_dir` (created). Returns the paths written. Throws std::runtime_error when a file
// cannot be written; a missing gnuplot only skips the plots (with a note in the report).
// `metrics` is MetricsJson(results, context).
std::vector<std::string> WriteReport(const std::string& out_dir, const std::vector<MethodResult>& results,
                                     const EvalContext& context, const nlohmann::json& metrics,
                                     const ReportOptions& options);

}  // namespace revisit::eval
