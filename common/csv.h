// One line of the project's CSV files (place metadata for uploads, positions for the trainer and
// the evaluator): fields split at commas, spaces, tabs and a trailing CR trimmed from each; a
// comma that ends the line adds no empty field. No quoting: a field cannot hold a comma.
#pragma once

#include <string>
#include <vector>

namespace revisit {

std::vector<std::string> SplitCsvLine(const std::string& line);

}  // namespace revisit
