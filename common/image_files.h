// Image folders on disk: which files are images, and a folder's images in file-name order. One
// rule for the CLI's uploads, the trainer and the evaluator, so that all three read a folder
// the same way; the extensions are the formats revisitd decodes (inference/image_header.h).
#pragma once

#include <string>
#include <vector>

namespace revisit {

// True for .jpg .jpeg .png .bmp .ppm .pgm .pnm .webp (case-insensitive). Not TIFF: revisitd
// refuses it (its header cannot be bounded before decoding).
bool IsImageFile(const std::string& path);

// Full paths of the image files directly in `dir`, sorted by file name. Throws
// std::runtime_error when `dir` is not a folder. An empty result is not an error.
std::vector<std::string> ListImages(const std::string& dir);

}  // namespace revisit
