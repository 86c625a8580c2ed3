#include "eval/setup.h"

#include <cstdio>
#include <fstream>
#include <stdexcept>

#include <fmt/format.h>

#include "common/image_files.h"
#include "dataset/positions.h"

namespace revisit::eval {

namespace {

// "BEGIN:END" -> [begin, end) of the file-name order.
std::pair<long, long> ParseRange(const std::string& s) {
  const auto c = s.find(':');
  if (c == std::string::npos) throw std::runtime_error("--range must be BEGIN:END, e.g. 70:100");
  try {
    return {std::stol(s.substr(0, c)), std::stol(s.substr(c + 1))};
  } catch (const std::exception&) {
    throw std::runtime_error("--range must be BEGIN:END, e.g. 70:100");
  }
}

std::vector<Position> Positions(const std::string& csv, const std::vector<std::string>& files) {
  std::vector<std::string> problems;
  auto pts = dataset::ReadPositions(csv, files, problems);
  if (!problems.empty()) {
    std::string msg;
    for (const auto& p : problems) msg += "\n  " + p;
    throw std::runtime_error("positions file problems:" + msg);
  }
  std::vector<Position> out;
  for (const auto& p : pts) out.push_back({p.x, p.y});
  return out;
}

}  // namespace

EvalContext MakeContext(const SetupOptions& o) {
  EvalContext c;
  c.reference = {o.reference, ListImages(o.reference)};
  c.query = {o.query, ListImages(o.query)};
  for (auto* t : {&c.reference, &c.query})
    if (t->files.empty()) throw std::runtime_error("no images in " + t->dir);
  c.description = {{"reference", o.reference}, {"query", o.query}};
  if (!o.range.empty()) {
    auto [b, e] = ParseRange(o.range);
    for (auto* t : {&c.reference, &c.query}) {
      if (b < 0 || e <= b || e > static_cast<long>(t->files.size()))
        throw std::runtime_error("--range " + o.range + " is outside " + t->dir + " (" +
                                 std::to_string(t->files.size()) + " images)");
      t->files = std::vector<std::string>(t->files.begin() + b, t->files.begin() + e);
    }
    c.description["range"] = {b, e};
  }
  if (o.poses.empty()) {
    if (c.reference.files.size() != c.query.files.size())
      throw std::runtime_error("alignment ground truth needs equal lengths, but " + o.reference + " has " +
                               std::to_string(c.reference.files.size()) + " images and " + o.query + " has " +
                               std::to_string(c.query.files.size()) + " (use --gt-poses for unaligned traversals)");
    c.gt = AlignedGroundTruth(c.reference.files.size(), c.query.files.size(), o.tolerance);
    c.description["ground_truth"] = "alignment";
    c.description["tolerance"] = o.tolerance;
  } else {
    if (o.poses.size() != 2) throw std::runtime_error("--gt-poses needs REF.csv QUERY.csv");
    c.gt =
        PositionGroundTruth(Positions(o.poses[0], c.reference.files), Positions(o.poses[1], c.query.files), o.radius);
    c.description["ground_truth"] = "positions";
    c.description["radius"] = o.radius;
  }
  c.description["num_references"] = c.reference.files.size();
  c.description["num_queries"] = c.query.files.size();
  return c;
}

int CheckThresholds(const nlohmann::json& metrics, const std::string& path) {
  std::ifstream in(path);
  if (!in) throw std::runtime_error("cannot open thresholds file " + path);
  const auto t = nlohmann::json::parse(in);
  int failures = 0;
  for (const auto& [method, limits] : t.at("thresholds").items()) {
    if (!metrics["methods"].contains(method)) {
      std::fprintf(stderr, "check: method '%s' named in %s was not evaluated\n", method.c_str(), path.c_str());
      ++failures;
      continue;
    }
    for (const auto& [metric, min] : limits.items()) {
      const auto& v = metrics["methods"][method][metric];
      const bool ok = v.is_number() && v.get<double>() >= min.get<double>();
      const std::string value = v.is_number() ? fmt::format("{:.3f}", v.get<double>()) : v.dump();
      std::fprintf(stderr, "check: %s %s = %s (minimum %.3f) %s\n", method.c_str(), metric.c_str(), value.c_str(),
                   min.get<double>(), ok ? "ok" : "FAILED");
      failures += ok ? 0 : 1;
    }
  }
  return failures;
}

}  // namespace revisit::eval
