// Training-time augmentation: photometric (brightness, contrast, gamma, colour loss, noise,
// low light) and small geometric (crop, scale, shift, rotation) changes.
#pragma once

#include <random>

#include <opencv2/core.hpp>

namespace revisit::train {

struct AugmentOptions {
  float photometric = 1.0f;  // 0 = off; 1 = default strength (gamma 0.5..2, contrast x0.6..1.4)
  float geometric = 1.0f;    // 0 = off; 1 = up to 8% shift, 0.9..1.1 scale, +-3 degrees
};

// Returns a width x height BGR image derived from `src` (any size, BGR 8-bit).
cv::Mat Augment(const cv::Mat& src, int width, int height, const AugmentOptions& options, std::mt19937& rng);

}  // namespace revisit::train
