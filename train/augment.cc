#include "train/augment.h"

#include <cmath>

#include <opencv2/imgproc.hpp>

namespace revisit::train {

cv::Mat Augment(const cv::Mat& src, int width, int height, const AugmentOptions& o, std::mt19937& rng) {
  std::uniform_real_distribution<float> u(-1.0f, 1.0f), p(0.0f, 1.0f);
  cv::Mat out;
  if (o.geometric > 0) {
    const float g = o.geometric;
    const double scale = 1.0 + 0.1 * g * u(rng);
    const double angle = 3.0 * g * u(rng);
    const double sx = src.cols / double(width), sy = src.rows / double(height);
    cv::Mat m = cv::getRotationMatrix2D(cv::Point2f(src.cols / 2.0f, src.rows / 2.0f), angle, scale);
    m.at<double>(0, 2) += 0.08 * g * u(rng) * src.cols;
    m.at<double>(1, 2) += 0.08 * g * u(rng) * src.rows;
    // Map into the output size in one warp.
    m.row(0) /= sx;
    m.row(1) /= sy;
    cv::warpAffine(src, out, m, cv::Size(width, height), cv::INTER_LINEAR, cv::BORDER_REFLECT);
  } else {
    cv::resize(src, out, cv::Size(width, height), 0, 0, cv::INTER_AREA);
  }
  if (o.photometric > 0) {
    const float s = o.photometric;
    cv::Mat f;
    out.convertTo(f, CV_32F, 1.0 / 255);
    if (p(rng) < 0.2f * s) {  // colour loss, as in night images
      cv::Mat gray;
      cv::cvtColor(f, gray, cv::COLOR_BGR2GRAY);
      cv::cvtColor(gray, f, cv::COLOR_GRAY2BGR);
    }
    const float gamma = std::pow(2.0f, s * u(rng));
    cv::pow(cv::max(f, 0.0f), gamma, f);
    const float contrast = 1.0f + 0.4f * s * u(rng);
    const float brightness = 0.15f * s * u(rng);
    f.convertTo(f, -1, contrast, 0.5f - 0.5f * contrast + brightness);
    // Per-channel gain: white balance changes.
    std::vector<cv::Mat> ch;
    cv::split(f, ch);
    for (auto& c : ch) c *= 1.0f + 0.1f * s * u(rng);
    cv::merge(ch, f);
    if (p(rng) < 0.25f * s) f.convertTo(f, -1, 0.15f + 0.35f * p(rng));  // low light
    const float sigma = 0.03f * s * p(rng);
    if (sigma > 0) {
      cv::Mat noise(f.size(), f.type());
      cv::RNG local(rng());  // seeded from `rng` so a fixed seed reproduces a run
      local.fill(noise, cv::RNG::NORMAL, 0.0, sigma);
      f += noise;
    }
    f.convertTo(out, CV_8U, 255.0);
  }
  return out;
}

}  // namespace revisit::train
