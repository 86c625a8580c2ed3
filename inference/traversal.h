// Traversals on disk: a folder of images in file-name order, optionally with a CSV of
// positions. Shared by the trainer and the evaluator so that both read a folder the same way.
#pragma once

#include <string>
#include <vector>

#include <opencv2/core.hpp>

namespace revisit::inference {

// True for the image extensions OpenCV's imgcodecs decodes here (case-insensitive).
bool IsImageFile(const std::string& path);

// Full paths of the image files directly in `dir`, sorted by file name. Throws
// std::runtime_error when `dir` is not a folder. An empty result is not an error.
std::vector<std::string> ListImages(const std::string& dir);

// Reads a positions CSV whose header names `name` and either `x,y` (metres) or `lat,lon`
// (degrees, projected equirectangularly to metres about the first row). Returns one position
// per entry of `files`, matched by file name. Every problem (unreadable file, bad header, bad
// row, missing name) is appended to `problems`; positions of missing names are (0, 0).
std::vector<cv::Point2d> ReadPositions(const std::string& csv, const std::vector<std::string>& files,
                                       std::vector<std::string>& problems);

}  // namespace revisit::inference
