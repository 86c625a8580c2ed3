// Training data: routes, each a group of traversals (folders of images) of the same path.
//
// "Same place" is decided by a position per image: in alignment mode the position of frame i is
// simply i (so the radius is the frame tolerance), in positions mode it comes from a CSV per
// traversal (x,y in metres, or lat,lon in degrees). One code path serves both.
#pragma once

#include <random>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

namespace revisit::train {

struct TraversalData {
  std::string name;
  std::string dir;
  std::vector<std::string> files;      // full paths, file-name order
  std::vector<cv::Point2d> positions;  // one per file (see above)
  std::vector<cv::Mat> images;         // loaded, BGR 8-bit, at the stored size
  std::vector<bool> blank;             // near-uniform frames (tunnels, lens caps): never anchors
};

struct RouteData {
  std::string name;
  std::vector<TraversalData> traversals;
  double positive_radius = 2;                         // same place: position distance <= this
  double negative_radius = 10;                        // other place: position distance > this
  int train_begin = 0, train_end = 0;                 // index range used for training [begin, end)
  int val_begin = 0, val_end = 0;                     // index range held back for validation
  double weight = 1.0;                                // sampling weight among routes
  std::vector<std::pair<int, int>> validation_pairs;  // (reference, query) traversal indices
};

struct DataSet {
  std::vector<RouteData> routes;
  nlohmann::json description;  // the config as read, for the sidecar's provenance
};

// Parses a data config (format: docs/model.md, "Data configs") and checks every folder, file count, alignment
// claim and CSV before anything is loaded. Relative paths resolve against `base_dir`.
// Throws std::runtime_error listing every problem found.
DataSet ReadDataConfig(const nlohmann::json& config, const std::string& base_dir);

// Loads every image, resized to `width` x `height` (BGR). Throws on an unreadable image.
void LoadImages(DataSet& data, int width, int height);

struct Triplet {
  int route;
  int anchor_traversal, anchor;
  int positive_traversal, positive;
  int negative_traversal, negative;
};

// Samples a triplet from the training ranges. Deterministic for a given generator state.
Triplet SampleTriplet(const DataSet& data, std::mt19937& rng);

// True when images (r, ta, a) and (r2, tb, b) are different places (different routes count).
bool IsNegative(const DataSet& data, int r, int ta, int a, int r2, int tb, int b);

}  // namespace revisit::train
