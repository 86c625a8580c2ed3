// Which places a query or query_sequence may answer: the filters of both requests, as the server
// applies them inside its index search and as the client library's options give them. JSON-free,
// so that the client's public header can include it (proto/requests.h reads them from JSON).
#pragma once

#include <optional>
#include <string>
#include <vector>

namespace revisit::proto {

// A position prior ("near"): only places whose upload meta puts them within `radius` metres of
// (x, y) (meta "x", "y", metres) or, with lat_lon, of (x = lat, y = lon) (meta "lat", "lon",
// degrees; great-circle distance). Places without those meta fields are left out.
struct NearFilter {
  double x = 0, y = 0;  // metres, or lat and lon in degrees
  double radius = 0;    // metres
  bool lat_lon = false;
};

struct PlaceFilters {
  std::vector<std::string> exclude_traversals;  // places of these traversals are skipped
  std::vector<std::string> traversals;          // only places of these traversals (empty: all)
  std::optional<NearFilter> near;               // "near": {x, y, radius} or {lat, lon, radius}
  std::optional<double> time_from, time_to;     // "time": {from, to}: a timestamp in [from, to], Unix seconds
};

}  // namespace revisit::proto
