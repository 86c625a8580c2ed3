#include "common/image_files.h"

#include <algorithm>
#include <cctype>
#include <filesystem>
#include <stdexcept>

namespace revisit {

namespace fs = std::filesystem;

bool IsImageFile(const std::string& path) {
  static const char* kExtensions[] = {".jpg", ".jpeg", ".png", ".bmp", ".ppm", ".pgm", ".pnm", ".webp"};
  std::string ext = fs::path(path).extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(), [](unsigned char c) { return std::tolower(c); });
  return std::any_of(std::begin(kExtensions), std::end(kExtensions), [&](const char* e) { return ext == e; });
}

std::vector<std::string> ListImages(const std::string& dir) {
  if (!fs::is_directory(dir)) throw std::runtime_error("image folder " + dir + " does not exist");
  std::vector<std::string> files;
  for (const auto& e : fs::directory_iterator(dir))
    if (e.is_regular_file() && IsImageFile(e.path().string())) files.push_back(e.path().string());
  std::sort(files.begin(), files.end());
  return files;
}

}  // namespace revisit
