// Synthetic place images for tests that must not need ../shared: deterministic per seed.
#pragma once

#include <random>
#include <string>
#include <vector>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

namespace revisit::testing {

// A synthetic "place": random shapes on a random gradient, deterministic per seed.
inline cv::Mat PlaceImage(int seed) {
  std::mt19937 rng(seed * 7919 + 13);
  std::uniform_int_distribution<int> c(0, 255), x(0, 319), y(0, 239), r(5, 60);
  cv::Mat img(240, 320, CV_8UC3);
  cv::Scalar a(c(rng), c(rng), c(rng)), b(c(rng), c(rng), c(rng));
  for (int row = 0; row < 240; ++row) img.row(row).setTo(a * (1 - row / 240.0) + b * (row / 240.0));
  for (int i = 0; i < 18; ++i) {
    cv::Scalar col(c(rng), c(rng), c(rng));
    switch (rng() % 3) {
      case 0: cv::rectangle(img, {x(rng), y(rng)}, {x(rng), y(rng)}, col, cv::FILLED); break;
      case 1: cv::circle(img, {x(rng), y(rng)}, r(rng), col, cv::FILLED); break;
      default: cv::line(img, {x(rng), y(rng)}, {x(rng), y(rng)}, col, 1 + rng() % 6); break;
    }
  }
  return img;
}

// The same place seen again: other exposure, sensor noise, a small shift.
inline cv::Mat Revisit(const cv::Mat& img, int seed) {
  cv::Mat out;
  img.convertTo(out, -1, 0.8, 12);
  cv::Mat m = (cv::Mat_<double>(2, 3) << 1, 0, 3, 0, 1, -2);
  cv::warpAffine(out, out, m, out.size(), cv::INTER_LINEAR, cv::BORDER_REFLECT);
  cv::Mat noise(out.size(), CV_16SC3);
  cv::RNG rng(seed);
  rng.fill(noise, cv::RNG::NORMAL, 0, 6);
  out.convertTo(out, CV_16SC3);
  out += noise;
  out.convertTo(out, CV_8UC3);
  return out;
}

inline std::string Jpeg(const cv::Mat& img) {
  std::vector<uchar> buf;
  cv::imencode(".jpg", img, buf, {cv::IMWRITE_JPEG_QUALITY, 90});
  return std::string(buf.begin(), buf.end());
}

}  // namespace revisit::testing
