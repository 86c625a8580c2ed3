// revisit-amos-split: turns the AMOS webcam folders (one static camera per folder, day and night
// frames) into a reference and a query traversal that revisit-eval scores with position ground
// truth: each camera is a place (x = its index), references are a few well-lit frames of every
// camera, queries are its dark frames. Day and night are told apart by brightness within each
// camera (capture times are UTC, so clock hours do not say which is night); flat frames (black,
// or a camera showing one colour) and frames identical to the previous one (a frozen camera)
// are left out. Writes OUT/reference/ and OUT/query/ (symbolic links named CAMERA_FILE) and
// OUT/reference.csv, OUT/query.csv (name,x,y).
//
// With --train N it also writes a training route for revisit-train: OUT/day/ and OUT/night/ with
// N frames of every camera each (spread in time over its bright and its dark frames), so that
// index i of both folders belongs to camera i / N, and OUT/day.csv, OUT/night.csv giving camera c
// the position x = 100 c (a data config's train and validation ranges then split by camera).
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <string>
#include <tuple>
#include <vector>

#include <CLI/CLI.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

#include "common/image_files.h"

namespace fs = std::filesystem;

namespace {

struct Frame {
  std::string path, link;
  double mean = 0;
};

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{
      "revisit-amos-split: reference (well-lit) and query (dark) traversals of the AMOS webcams, one place "
      "per camera, for revisit-eval --gt-poses OUT/reference.csv OUT/query.csv --radius 0.5"};
  std::string root, out;
  int per_camera = 3;
  double night_share = 0.25, day_share = 0.5;
  int train_per_camera = 0;
  app.add_option("root", root, "the amos_webcams folder (one folder per camera)")
      ->required()
      ->check(CLI::ExistingDirectory);
  app.add_option("out", out, "output folder (created; its reference/ and query/ are replaced)")->required();
  app.add_option("--references", per_camera, "well-lit frames per camera, spread over its bright frames")
      ->default_val(3)
      ->check(CLI::PositiveNumber);
  app.add_option("--night", night_share, "share of each camera's frames, darkest first, that are queries")
      ->default_val(0.25)
      ->check(CLI::Range(0.01, 0.5));
  app.add_option("--day", day_share, "share of each camera's frames, brightest first, references are drawn from")
      ->default_val(0.5)
      ->check(CLI::Range(0.01, 0.5));
  app.add_option("--train", train_per_camera,
                 "also write the training route OUT/day, OUT/night (+ .csv) with this many frames per camera each")
      ->check(CLI::NonNegativeNumber);
  CLI11_PARSE(app, argc, argv);
  try {
    std::vector<fs::path> cameras;
    for (const auto& e : fs::directory_iterator(root))
      if (e.is_directory()) cameras.push_back(e.path());
    std::sort(cameras.begin(), cameras.end());
    if (cameras.empty()) throw std::runtime_error(root + " has no camera folders");
    for (const char* sub : {"reference", "query"}) {
      fs::remove_all(fs::path(out) / sub);
      fs::create_directories(fs::path(out) / sub);
    }
    std::ofstream ref_csv(fs::path(out) / "reference.csv"), query_csv(fs::path(out) / "query.csv");
    ref_csv << "name,x,y\n";
    query_csv << "name,x,y\n";
    std::ofstream day_csv, night_csv;
    if (train_per_camera > 0) {
      for (const char* sub : {"day", "night"}) {
        fs::remove_all(fs::path(out) / sub);
        fs::create_directories(fs::path(out) / sub);
      }
      day_csv.open(fs::path(out) / "day.csv");
      night_csv.open(fs::path(out) / "night.csv");
      day_csv << "name,x,y\n";
      night_csv << "name,x,y\n";
    }
    size_t skipped = 0, refs = 0, queries = 0;
    for (size_t c = 0; c < cameras.size(); ++c) {
      std::vector<Frame> frames;
      cv::Mat previous;
      for (const auto& path : revisit::ListImages(cameras[c].string())) {
        cv::Mat gray = cv::imread(path, cv::IMREAD_REDUCED_GRAYSCALE_4);
        if (gray.empty()) throw std::runtime_error("cannot read " + path);
        cv::Scalar mean, deviation;
        cv::meanStdDev(gray, mean, deviation);
        const bool frozen =
            !previous.empty() && previous.size == gray.size && cv::norm(previous, gray, cv::NORM_L1) == 0;
        previous = gray;
        if (deviation[0] < 4 || frozen) {
          ++skipped;
          continue;
        }
        frames.push_back({path, cameras[c].filename().string() + "_" + fs::path(path).filename().string(), mean[0]});
      }
      if (frames.size() < 4) throw std::runtime_error(cameras[c].string() + " has fewer than 4 usable frames");
      std::vector<Frame> by_light = frames;
      std::stable_sort(by_light.begin(), by_light.end(),
                       [](const Frame& a, const Frame& b) { return a.mean < b.mean; });
      const size_t nights = std::max<size_t>(1, static_cast<size_t>(std::lround(night_share * frames.size())));
      // Never the same frame as reference and query.
      const size_t days = std::min(frames.size() - nights,
                                   std::max<size_t>(1, static_cast<size_t>(std::lround(day_share * frames.size()))));
      // References spread evenly in time over the bright frames (not the brightest few, which
      // are often one afternoon).
      std::vector<Frame> bright(by_light.end() - static_cast<long>(days), by_light.end());
      std::sort(bright.begin(), bright.end(), [](const Frame& a, const Frame& b) { return a.path < b.path; });
      const size_t take = std::min<size_t>(static_cast<size_t>(per_camera), bright.size());
      for (size_t i = 0; i < take; ++i) {
        const Frame& f = bright[(2 * i + 1) * bright.size() / (2 * take)];
        fs::create_symlink(fs::absolute(f.path), fs::path(out) / "reference" / f.link);
        ref_csv << f.link << "," << c << ",0\n";
        ++refs;
      }
      for (size_t i = 0; i < nights; ++i) {
        const Frame& f = by_light[i];
        fs::create_symlink(fs::absolute(f.path), fs::path(out) / "query" / f.link);
        query_csv << f.link << "," << c << ",0\n";
        ++queries;
      }
      if (train_per_camera > 0) {
        std::vector<Frame> dark(by_light.begin(), by_light.begin() + static_cast<long>(nights));
        std::sort(dark.begin(), dark.end(), [](const Frame& a, const Frame& b) { return a.path < b.path; });
        const size_t n = static_cast<size_t>(train_per_camera);
        if (bright.size() < n || dark.size() < n)
          throw std::runtime_error(cameras[c].string() + " has fewer than " + std::to_string(n) +
                                   " bright or dark frames for --train");
        for (const auto& [set, sub, csv] :
             {std::tuple{&bright, "day", &day_csv}, std::tuple{&dark, "night", &night_csv}})
          for (size_t i = 0; i < n; ++i) {
            const Frame& f = (*set)[(2 * i + 1) * set->size() / (2 * n)];
            fs::create_symlink(fs::absolute(f.path), fs::path(out) / sub / f.link);
            *csv << f.link << "," << 100 * c << ",0\n";
          }
      }
    }
    std::printf("%zu cameras: %zu references, %zu queries (%zu flat or frozen frames left out)\n", cameras.size(), refs,
                queries, skipped);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "revisit-amos-split: %s\n", e.what());
    return 1;
  }
  return 0;
}
