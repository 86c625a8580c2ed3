#include "common/csv.h"

namespace revisit {

std::vector<std::string> SplitCsvLine(const std::string& line) {
  std::vector<std::string> out;
  size_t start = 0;
  for (;;) {
    const size_t comma = line.find(',', start);
    std::string field = line.substr(start, comma == std::string::npos ? std::string::npos : comma - start);
    const size_t first = field.find_first_not_of(" \t\r");
    field =
        first == std::string::npos ? std::string() : field.substr(first, field.find_last_not_of(" \t\r") - first + 1);
    out.push_back(std::move(field));
    if (comma == std::string::npos) break;
    start = comma + 1;
    // A comma at the very end closes the line (spreadsheets write rows like that).
    if (line.find_first_not_of(" \t\r", start) == std::string::npos) break;
  }
  return out;
}

}  // namespace revisit
