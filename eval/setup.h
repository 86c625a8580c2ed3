// What a revisit-eval run scores: the two traversals (folders in file-name order, optionally one
// range of both), the ground truth (aligned frames, or positions from CSVs) and the description
// copied into metrics.json; and the thresholds check of the CI quality gate.
#pragma once

#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "eval/report.h"

namespace revisit::eval {

struct SetupOptions {
  std::string reference, query;    // traversal folders
  std::string range;               // "BEGIN:END" of both (file-name order), or "" for all
  int tolerance = 2;               // aligned ground truth: query i matches references i +- tolerance
  std::vector<std::string> poses;  // REF.csv QUERY.csv: position ground truth instead
  double radius = 25;              // with poses: same place within this many metres
};

// Reads both folders and builds the ground truth; throws std::runtime_error naming the problem
// (no images, a range outside a folder, unequal lengths for aligned ground truth, bad CSVs).
EvalContext MakeContext(const SetupOptions& options);

// Compares metrics.json with a thresholds file {"thresholds": {METHOD: {METRIC: MIN}}}, printing
// each comparison to stderr; returns the number of failures.
int CheckThresholds(const nlohmann::json& metrics, const std::string& path);

}  // namespace revisit::eval
