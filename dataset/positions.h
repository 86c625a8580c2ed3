// Traversals on disk: a folder of images in file-name order (common/image_files.h), optionally
// with a CSV of positions per image. Shared by the trainer and the evaluator; not part of the
// server (which gets its positions from each upload's meta).
#pragma once

#include <string>
#include <vector>

#include <opencv2/core.hpp>

namespace revisit::dataset {

// Reads a positions CSV whose header names `name` and either `x,y` (metres) or `lat,lon`
// (degrees, projected equirectangularly to metres about the first row). Returns one position
// per entry of `files`, matched by file name. Every problem (unreadable file, bad header, bad
// row, missing name) is appended to `problems`; positions of missing names are (0, 0).
std::vector<cv::Point2d> ReadPositions(const std::string& csv, const std::vector<std::string>& files,
                                       std::vector<std::string>& problems);

}  // namespace revisit::dataset
