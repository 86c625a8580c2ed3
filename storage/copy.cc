#include "storage/copy.h"

#include <algorithm>
#include <map>

namespace revisit::storage {

namespace {

// One map's places, in place-id order, written in batches of `batch`.
Status CopyMap(Database* from, const MapRow& row, Database* to, const CopyOptions& options) {
  StatusOr<PlaceRows> loaded = from->LoadPlaces(row.id, row.dim);
  if (!loaded.ok()) return loaded.status();
  const std::vector<PlaceRow>& places = loaded->places;
  const std::vector<float>& rows = loaded->descriptors;
  MapRow made;
  Status s = to->CreateMap(row.name, row.model_identity, row.dim, &made, row.keep_images);
  if (!s.ok()) return s;
  const int64_t total = static_cast<int64_t>(places.size());
  const size_t batch = std::max<size_t>(1, options.batch);
  // Writes places [begin, end) with their second stage (read again here, a batch at a time) and
  // their kept images.
  auto write = [&](size_t begin, size_t end, std::vector<std::string> images) -> Status {
    if (begin == end) return Status::Ok();
    std::vector<int64_t> ids;
    for (size_t i = begin; i < end; ++i) ids.push_back(places[i].id);
    StatusOr<PlaceRows> again = from->GetPlaces(row.id, ids, row.dim, /*with_rerank=*/true);
    if (!again.ok()) return again.status();
    if (again->places.size() != ids.size())
      return Status::Error(StatusCode::kFailed, "places of map '" + row.name + "' were deleted while it was copied");
    std::vector<PlaceRow> out(places.begin() + static_cast<std::ptrdiff_t>(begin),
                              places.begin() + static_cast<std::ptrdiff_t>(end));
    for (auto& p : out) p.map_id = made.id;
    Status st = to->AddPlaces(&out, rows.data() + begin * static_cast<size_t>(row.dim), row.dim, &again->rerank,
                              images.empty() ? nullptr : &images);
    if (st.ok() && options.progress) options.progress(row.name, static_cast<int64_t>(end), total);
    return st;
  };
  if (!row.keep_images) {
    for (size_t begin = 0; s.ok() && begin < places.size(); begin += batch)
      s = write(begin, std::min(places.size(), begin + batch), {});
  } else {
    // Kept images come in place-id order, as the places do: each batch takes the images of its
    // places (empty for a place that has none).
    size_t begin = 0;
    std::map<int64_t, std::string> pending;  // images of the batch being gathered, by place id
    auto flush = [&](size_t end) -> Status {
      std::vector<std::string> images;
      for (size_t i = begin; i < end; ++i) {
        auto it = pending.find(places[i].id);
        images.push_back(it == pending.end() ? std::string() : std::move(it->second));
      }
      pending.clear();
      Status st = write(begin, end, std::move(images));
      begin = end;
      return st;
    };
    s = from->ForEachImage(row.id, [&](int64_t id, const std::string& image) {
      // Batches whose places all come before this image are complete.
      while (begin < places.size() && places[std::min(places.size(), begin + batch) - 1].id < id) {
        Status st = flush(std::min(places.size(), begin + batch));
        if (!st.ok()) return st;
      }
      pending[id] = image;
      return Status::Ok();
    });
    while (s.ok() && begin < places.size()) s = flush(std::min(places.size(), begin + batch));
  }
  if (!s.ok()) {
    const Status removed = to->DeleteMap(row.name);  // no half-copied map is left behind
    return Status::Error(s.code(), "map '" + row.name + "': " + s.message() +
                                     (removed.ok() ? std::string(" (the partial copy was removed)")
                                                 : " (the partial copy could not be removed: " + removed.message() +
                                                       "; delete it before copying again)"));
  }
  return Status::Ok();
}

}  // namespace

Status CopyMaps(Database* from, Database* to, const CopyOptions& options, std::vector<std::string>* copied) {
  copied->clear();
  if (from->description() == to->description())
    return Status::Error(StatusCode::kInvalidArgument, "the source and the destination are the same database");
  std::vector<MapRow> rows;
  if (options.maps.empty()) {
    StatusOr<std::vector<MapRow>> all = from->ListMaps();
    if (!all.ok()) return all.status();  // not "holds no maps"
    rows = std::move(*all);
    if (rows.empty()) return Status::Error(StatusCode::kNotFound, from->description() + " holds no maps to copy");
  } else {
    std::vector<std::string> names = options.maps;
    std::sort(names.begin(), names.end());
    names.erase(std::unique(names.begin(), names.end()), names.end());
    for (const auto& name : names) {
      StatusOr<MapRow> row = from->GetMap(name);
      if (!row.ok())
        return row.status().code() == StatusCode::kNotFound
                   ? Status::Error(StatusCode::kNotFound, "no map named '" + name + "' in " + from->description())
                   : row.status();
      rows.push_back(std::move(*row));
    }
  }
  for (const auto& row : rows) {
    const StatusOr<MapRow> there = to->GetMap(row.name);
    if (there.ok())
      return Status::Error(StatusCode::kAlreadyExists,
                           "map '" + row.name + "' exists in " + to->description() + " already: nothing was copied");
    if (there.status().code() != StatusCode::kNotFound) return there.status();
  }
  for (const auto& row : rows) {
    Status s = CopyMap(from, row, to, options);
    if (!s.ok()) return s;
    copied->push_back(row.name);
  }
  return Status::Ok();
}

}  // namespace revisit::storage
