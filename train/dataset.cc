#include "train/dataset.h"

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <map>
#include <sstream>
#include <stdexcept>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "common/image_files.h"
#include "dataset/positions.h"
#include "inference/image_decoder.h"

namespace revisit::train {

namespace fs = std::filesystem;

namespace {

std::string Resolve(const std::string& path, const std::string& base) {
  if (path.empty() || path[0] == '/') return path;
  return (fs::path(base) / path).lexically_normal().string();
}

std::pair<int, int> Range(const nlohmann::json& r, const char* key, int n) {
  if (!r.contains(key)) return {0, n};
  auto v = r.at(key);
  return {v.at(0).get<int>(), v.at(1).get<int>()};
}

}  // namespace

DataSet ReadDataConfig(const nlohmann::json& config, const std::string& base_dir) {
  DataSet data;
  data.description = config;
  std::vector<std::string> problems;
  if (!config.contains("routes") || !config["routes"].is_array() || config["routes"].empty())
    throw std::runtime_error("data config: needs a non-empty \"routes\" array");
  for (const auto& rj : config["routes"]) {
    RouteData route;
    route.name = rj.value("name", "route" + std::to_string(data.routes.size()));
    const std::string root = Resolve(rj.value("root", std::string(".")), base_dir);
    route.weight = rj.value("weight", 1.0);
    const bool aligned = !rj.contains("positions");
    if (aligned) {
      route.positive_radius = rj.value("tolerance", 2.0);
      route.negative_radius = rj.value("negative_gap", 10.0);
    } else {
      route.positive_radius = rj.value("positive_radius_m", 5.0);
      route.negative_radius = rj.value("negative_radius_m", 25.0);
    }
    if (route.negative_radius <= route.positive_radius)
      problems.push_back(route.name + ": the negative gap must exceed the positive radius");
    const auto& tj = rj.value("traversals", nlohmann::json::array());
    if (tj.size() < 2) problems.push_back(route.name + ": needs at least two traversals");
    for (size_t t = 0; t < tj.size(); ++t) {
      TraversalData trav;
      trav.dir = Resolve(tj[t].get<std::string>(), root);
      trav.name = fs::path(trav.dir).filename().string();
      if (!fs::is_directory(trav.dir)) {
        problems.push_back(route.name + ": traversal folder " + trav.dir + " does not exist");
        route.traversals.push_back(trav);
        continue;
      }
      trav.files = ListImages(trav.dir);
      if (trav.files.empty()) problems.push_back(route.name + ": no images in " + trav.dir);
      if (aligned) {
        for (size_t i = 0; i < trav.files.size(); ++i) trav.positions.push_back({double(i), 0});
      } else {
        const auto& pj = rj["positions"];
        if (!pj.is_array() || pj.size() != tj.size()) {
          problems.push_back(route.name + ": \"positions\" must list one CSV per traversal");
        } else {
          trav.positions = dataset::ReadPositions(Resolve(pj[t].get<std::string>(), root), trav.files, problems);
        }
      }
      route.traversals.push_back(std::move(trav));
    }
    size_t n = route.traversals.empty() ? 0 : route.traversals[0].files.size();
    if (aligned) {
      for (const auto& t : route.traversals)
        if (t.files.size() != n && !t.files.empty())
          problems.push_back(route.name + ": alignment claimed but " + t.dir + " has " +
                             std::to_string(t.files.size()) + " images and " + route.traversals[0].dir + " has " +
                             std::to_string(n));
    }
    for (const auto& t : route.traversals) n = std::min(n, t.files.size());
    std::tie(route.train_begin, route.train_end) = Range(rj, "train", static_cast<int>(n));
    std::tie(route.val_begin, route.val_end) = Range(rj, "validation", 0);
    if (route.train_begin < 0 || route.train_end > static_cast<int>(n) || route.train_begin >= route.train_end)
      problems.push_back(route.name + ": train range is outside the " + std::to_string(n) + " images");
    if (route.val_end > static_cast<int>(n) || route.val_begin > route.val_end)
      problems.push_back(route.name + ": validation range is outside the " + std::to_string(n) + " images");
    if (route.val_begin < route.train_end && route.val_end > route.train_begin && route.val_end > route.val_begin)
      problems.push_back(route.name + ": validation range overlaps the train range");
    for (const auto& pair : rj.value("validation_pairs", nlohmann::json::array())) {
      auto find = [&](const std::string& name) {
        for (size_t i = 0; i < route.traversals.size(); ++i)
          if (route.traversals[i].name == name) return static_cast<int>(i);
        problems.push_back(route.name + ": validation pair names unknown traversal " + name);
        return -1;
      };
      int a = find(pair.at(0).get<std::string>()), b = find(pair.at(1).get<std::string>());
      if (a >= 0 && b >= 0) route.validation_pairs.push_back({a, b});
    }
    data.routes.push_back(std::move(route));
  }
  if (!problems.empty()) {
    std::string msg = "data config has " + std::to_string(problems.size()) + " problem(s):";
    for (const auto& p : problems) msg += "\n  - " + p;
    throw std::runtime_error(msg);
  }
  return data;
}

void LoadImages(DataSet& data, int width, int height) {
  std::vector<std::string> unreadable;
  for (auto& route : data.routes) {
    for (auto& t : route.traversals) {
      t.images.resize(t.files.size());
      t.blank.resize(t.files.size());
      for (size_t i = 0; i < t.files.size(); ++i) {
        cv::Mat img = inference::ReadImageFile(t.files[i]);
        if (img.empty()) {
          unreadable.push_back(t.files[i]);
          continue;
        }
        cv::resize(img, t.images[i], cv::Size(width, height), 0, 0,
                   img.cols > width ? cv::INTER_AREA : cv::INTER_LINEAR);
        cv::Scalar mean, stddev;
        cv::meanStdDev(t.images[i], mean, stddev);
        t.blank[i] = (stddev[0] + stddev[1] + stddev[2]) / 3 < 6.0;
      }
    }
  }
  if (!unreadable.empty()) {
    std::string msg = std::to_string(unreadable.size()) + " unreadable image(s), e.g. " + unreadable.front();
    throw std::runtime_error(msg);
  }
}

bool IsNegative(const DataSet& data, int r, int ta, int a, int r2, int tb, int b) {
  if (r != r2) return true;
  const auto& route = data.routes[r];
  return cv::norm(route.traversals[ta].positions[a] - route.traversals[tb].positions[b]) > route.negative_radius;
}

Triplet SampleTriplet(const DataSet& data, std::mt19937& rng) {
  std::vector<double> w;
  for (const auto& r : data.routes) w.push_back(r.weight);
  std::discrete_distribution<int> pick_route(w.begin(), w.end());
  for (int attempt = 0; attempt < 1000; ++attempt) {
    Triplet t{};
    t.route = pick_route(rng);
    const RouteData& route = data.routes[t.route];
    const int nt = static_cast<int>(route.traversals.size());
    std::uniform_int_distribution<int> pick_t(0, nt - 1), pick_i(route.train_begin, route.train_end - 1);
    t.anchor_traversal = pick_t(rng);
    t.positive_traversal = (t.anchor_traversal + 1 + std::uniform_int_distribution<int>(0, nt - 2)(rng)) % nt;
    t.anchor = pick_i(rng);
    const auto& ta = route.traversals[t.anchor_traversal];
    if (!ta.blank.empty() && ta.blank[t.anchor]) continue;
    // Positive: a random image of the other traversal within the positive radius.
    const auto& tb = route.traversals[t.positive_traversal];
    std::vector<int> pos;
    for (int j = route.train_begin; j < route.train_end; ++j)
      if (cv::norm(tb.positions[j] - ta.positions[t.anchor]) <= route.positive_radius &&
          (tb.blank.empty() || !tb.blank[j]))
        pos.push_back(j);
    if (pos.empty()) continue;
    t.positive = pos[std::uniform_int_distribution<size_t>(0, pos.size() - 1)(rng)];
    for (int k = 0; k < 100; ++k) {
      t.negative_traversal = pick_t(rng);
      t.negative = pick_i(rng);
      if (IsNegative(data, t.route, t.anchor_traversal, t.anchor, t.route, t.negative_traversal, t.negative)) return t;
    }
  }
  throw std::runtime_error("cannot sample a triplet: check the radii and train ranges");
}

}  // namespace revisit::train
