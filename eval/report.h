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

// One method's entry of metrics.json: R@1/5/10/20, AUC-PR, R@100P, inlier ratios for k = 5
// and 10 (d = 0..20), sizes and timings. NaN and unknown (< 0) values are written as null.
nlohmann::json MethodMetrics(const MethodResult& result, const GroundTruth& gt);

// {"methods": {label: MethodMetrics}, ...description}.
nlohmann::json MetricsJson(const std::vector<MethodResult>& results, const EvalContext& context);

struct ReportOptions {
  int examples = 6;              // example queries per method in the strip
  size_t max_matrix_side = 400;  // heatmaps are block-averaged down to at most this many cells a side
  bool plots = true;             // false: metrics.json only
};

// Writes metrics.json, the PNGs (and the gnuplot data and scripts beside them, so a plot can
// be redrawn) and report.html into `out_dir` (created). Returns the paths written. Throws
// std::runtime_error when a file cannot be written; a missing gnuplot only skips the plots
// (with a note in the report).
// `metrics` is MetricsJson(results, context).
std::vector<std::string> WriteReport(const std::string& out_dir, const std::vector<MethodResult>& results,
                                     const EvalContext& context, const nlohmann::json& metrics,
                                     const ReportOptions& options);

}  // namespace revisit::eval
