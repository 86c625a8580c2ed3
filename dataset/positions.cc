#include "dataset/positions.h"

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <map>
#include <sstream>
#include <stdexcept>

#include "common/csv.h"

namespace revisit::dataset {

namespace fs = std::filesystem;

std::vector<cv::Point2d> ReadPositions(const std::string& csv, const std::vector<std::string>& files,
                                       std::vector<std::string>& problems) {
  std::ifstream in(csv);
  if (!in) {
    problems.push_back("cannot open positions file " + csv);
    return {};
  }
  std::string line;
  std::getline(in, line);
  const std::vector<std::string> cols = SplitCsvLine(line);
  auto col = [&](const std::string& n) {
    auto it = std::find(cols.begin(), cols.end(), n);
    return it == cols.end() ? -1 : static_cast<int>(it - cols.begin());
  };
  int ci_name = col("name"), cx = col("x"), cy = col("y"), clat = col("lat"), clon = col("lon");
  bool geo = cx < 0 && clat >= 0 && clon >= 0;
  if (ci_name < 0 || (!geo && (cx < 0 || cy < 0))) {
    problems.push_back(csv + ": header must have 'name' and 'x,y' (metres) or 'lat,lon' (degrees)");
    return {};
  }
  std::map<std::string, cv::Point2d> by_name;
  double lat0 = NAN;
  int lineno = 1;
  while (std::getline(in, line)) {
    ++lineno;
    if (line.find_first_not_of(" \t\r") == std::string::npos) continue;
    const std::vector<std::string> v = SplitCsvLine(line);
    try {
      if (geo) {
        double lat = std::stod(v.at(clat)), lon = std::stod(v.at(clon));
        if (std::isnan(lat0)) lat0 = lat;
        // Equirectangular metres: fine at the scale of a place radius.
        const double r = 6371000.0, k = M_PI / 180.0;
        by_name[v.at(ci_name)] = {lon * k * r * std::cos(lat0 * k), lat * k * r};
      } else {
        by_name[v.at(ci_name)] = {std::stod(v.at(cx)), std::stod(v.at(cy))};
      }
    } catch (...) {
      problems.push_back(csv + ":" + std::to_string(lineno) + ": not a valid row");
    }
  }
  std::vector<cv::Point2d> out;
  for (const auto& f : files) {
    auto it = by_name.find(fs::path(f).filename().string());
    if (it == by_name.end()) {
      problems.push_back(csv + " has no position for " + fs::path(f).filename().string());
      out.push_back({0, 0});
    } else {
      out.push_back(it->second);
    }
  }
  return out;
}

}  // namespace revisit::dataset
