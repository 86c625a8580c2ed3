#include "server/map_registry.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <future>
#include <set>

#include "index/sequence.h"

namespace revisit::server {

using proto::Error;
namespace errc = proto::errc;

namespace {
// The one table from Status codes to protocol error codes. kNotFound means an unknown map unless
// the caller knows better (DeletePlaces: an unknown place).
Error FromStatus(const Status& s) {
  switch (s.code) {
    case StatusCode::kNotFound: return {errc::kUnknownMap, s.message};
    case StatusCode::kExists: return {errc::kMapExists, s.message};
    case StatusCode::kSeqTaken: return {errc::kPlaceExists, s.message};
    case StatusCode::kCancelled: return {errc::kShuttingDown, s.message};
    case StatusCode::kStorageError: return {errc::kStorage, s.message};
    case StatusCode::kUnavailable: return {errc::kUnavailable, s.message};
    case StatusCode::kOk:
    case StatusCode::kCorrupt:
    case StatusCode::kFailed: break;
  }
  return {errc::kInternal, s.message};
}

PlacePosition PositionOf(const storage::PlaceRow& p) {
  PlacePosition pos;
  const auto meta = nlohmann::json::parse(p.meta_json, nullptr, false);
  if (!meta.is_object()) return pos;
  auto number = [&](const char* key) -> std::optional<double> {
    auto it = meta.find(key);
    if (it == meta.end() || !it->is_number()) return std::nullopt;
    return it->get<double>();
  };
  pos.x = number("x");
  pos.y = number("y");
  pos.lat = number("lat");
  pos.lon = number("lon");
  return pos;
}

// Great-circle distance in metres (haversine, mean Earth radius).
double Haversine(double lat1, double lon1, double lat2, double lon2) {
  constexpr double kRad = M_PI / 180, kEarth = 6371008.8;
  const double dlat = (lat2 - lat1) * kRad, dlon = (lon2 - lon1) * kRad;
  const double h = std::sin(dlat / 2) * std::sin(dlat / 2) +
                   std::cos(lat1 * kRad) * std::cos(lat2 * kRad) * std::sin(dlon / 2) * std::sin(dlon / 2);
  return 2 * kEarth * std::asin(std::min(1.0, std::sqrt(h)));
}

}  // namespace

nlohmann::json PlaceJson(const storage::PlaceRow& p) {
  nlohmann::json meta = nlohmann::json::parse(p.meta_json, nullptr, false);
  if (meta.is_discarded()) meta = nlohmann::json::object();
  nlohmann::json j = {{"place_id", p.id}, {"traversal", p.traversal}, {"seq", p.seq}, {"name", p.name}, {"meta", meta}};
  if (p.timestamp) j["timestamp"] = *p.timestamp;
  return j;
}

MapRegistry::MapRegistry(storage::Database* db, std::string model_identity, int dim, index::IndexOptions index_options,
                         std::function<void(LogLevel, const std::string&)> log, RerankSettings rerank)
    : db_(db),
      model_identity_(std::move(model_identity)),
      dim_(dim),
      index_options_(index_options),
      log_(std::move(log)),
      rerank_(rerank),
      rerank_tag_(index::RerankTag(model_identity_, rerank.layer, rerank.dim)) {}

bool MapRegistry::LoadAll(std::string* error) {
  std::lock_guard<std::mutex> lock(catchup_mu_);
  return LoadAllLocked(error);
}

bool MapRegistry::LoadAllLocked(std::string* error, std::set<std::string>* names) {
  // The change log's position first: whatever commits while the maps are read comes after it,
  // and applying a change twice changes nothing.
  int64_t change = 0;
  Status s = db_->LatestChange(&change);
  if (!s.ok) {
    if (error) *error = s.message;
    return false;
  }
  std::string why;
  for (const auto& row : db_->ListMaps()) {
    if (!LoadMap(row, &why, change)) {
      if (error) *error = why;
      return false;
    }
    if (names) names->insert(row.name);
  }
  applied_change_ = change;
  return true;
}

bool MapRegistry::LoadMap(const storage::MapRow& row, std::string* error, int64_t change) {
  const auto started = std::chrono::steady_clock::now();
  auto since = [](std::chrono::steady_clock::time_point t) {
    return std::to_string(std::chrono::duration<double>(std::chrono::steady_clock::now() - t).count()).substr(0, 5);
  };
  auto m = std::make_shared<MapState>();
  m->row = row;
  m->last_change = change;
  m->compatible = row.model_identity == model_identity_ && row.dim == dim_;
  m->index = std::make_unique<index::PlaceIndex>(row.dim, index_options_);
  std::vector<storage::PlaceRow> places;
  std::vector<float> rows;
  std::vector<std::string> rerank;  // each place's second-stage data (with a model that has a second stage)
  const bool with_rerank = m->compatible && rerank_.dim > 0 && rerank_.serve;
  storage::Status s = db_->LoadPlaces(row.id, &places, &rows, row.dim, with_rerank ? &rerank : nullptr);
  if (!s.ok) {
    *error = "map '" + row.name + "': " + s.message;
    return false;
  }
  const std::string read_s = since(started);
  std::vector<int64_t> ids;
  ids.reserve(places.size());
  for (const auto& p : places) ids.push_back(p.id);
  // The saved forest is checked and loaded on a second thread while this one builds the map's
  // tables (about 1.9 s and 0.9 s at a million places, docs/benchmarks.md).
  struct Loaded {
    bool ok = false;
    size_t saved_rows = 0;  // places the blob covered (the rest were added to it)
    std::string why, seconds;
  };
  std::future<Loaded> loading;
  if (m->compatible && !places.empty()) {
    loading = std::async(std::launch::async, [&] {
      const auto t = std::chrono::steady_clock::now();
      Loaded r;
      storage::IndexBlob blob;
      storage::Status bs = db_->LoadIndexBlob(row.id, &blob);
      if (!bs.ok)
        r.why = bs.code == StatusCode::kNotFound ? "no saved index" : bs.message;
      else {
        const Status st = m->index->Load(blob.data, ids, &rows, &r.saved_rows);
        r.ok = st.ok;
        r.why = st.message;
      }
      r.seconds = since(t);
      return r;
    });
  }
  m->places.reserve(places.size());
  m->positions.reserve(places.size());
  size_t unreadable = 0;  // rerank data of another size (a model whose second stage changed)
  for (size_t i = 0; i < rerank.size(); ++i) {
    if (rerank[i].empty()) continue;
    index::QuantizedVector q;
    if (index::Decode(rerank[i], static_cast<size_t>(rerank_.dim), rerank_tag_, &q))
      m->rerank.emplace(places[i].id, std::move(q));
    else
      ++unreadable;
    std::string().swap(rerank[i]);
  }
  if (unreadable)
    log_(LogLevel::kWarning, "map '" + row.name + "': " + std::to_string(unreadable) +
                                 " places have rerank data this model cannot use (another second stage, or corrupt); "
                                 "queries whose shortlist holds one are single-stage");
  for (auto& p : places) {
    auto& next = m->next_seq[p.traversal];
    next = std::max(next, p.seq + 1);
    m->by_seq.emplace(std::make_pair(p.traversal, p.seq), p.id);
    m->positions[p.id] = PositionOf(p);
    m->places.emplace(p.id, std::move(p));
  }
  if (!m->compatible) {
    log_(LogLevel::kWarning,
         "map '" + row.name + "' was made by another model (" + row.model_identity.substr(0, 12) +
             "…, this server runs " + model_identity_.substr(0, 12) +
             "…): it stays stored but refuses uploads and queries (model_mismatch) until served by its own model");
    m->index_state = "not loaded: model mismatch";
  } else if (places.empty()) {
    m->index_state = "empty";
  } else {
    const Loaded r = loading.get();
    if (r.ok) {
      m->index_state = "loaded";
      m->saved_generation = m->index->generation();
      m->saved_rows = r.saved_rows;
      if (ids.size() > r.saved_rows) m->dirty = true;  // places after the blob: SaveIndex decides
      log_(LogLevel::kInfo, "map '" + row.name + "': " + std::to_string(ids.size()) + " places read in " + read_s +
                                " s, saved index loaded in " + r.seconds + " s (" + since(started) + " s in all)");
    } else {
      m->index->Build(ids, std::move(rows));
      m->index_state = "rebuilt (" + r.why + ")";
      log_(LogLevel::kWarning, "map '" + row.name + "': index rebuilt from " + std::to_string(ids.size()) +
                                   " stored descriptors (" + r.why + ")");
      m->dirty = true;
      SaveIndex(*m);
    }
  }
  std::shared_ptr<MapState> replaced;
  {
    std::unique_lock<std::shared_mutex> lock(mu_);
    auto& slot = maps_[row.name];
    replaced = std::move(slot);
    slot = std::move(m);
  }
  if (replaced) replaced->deleted = true;  // a writer that found it gives up (unknown_map)
  return true;
}

std::shared_ptr<MapRegistry::MapState> MapRegistry::Find(const std::string& name, Error* error, bool need_compatible) {
  std::shared_lock<std::shared_mutex> lock(mu_);
  auto it = maps_.find(name);
  if (it == maps_.end()) {
    *error = {errc::kUnknownMap, "no map named '" + name + "'"};
    return nullptr;
  }
  if (need_compatible && !it->second->compatible) {
    *error = {errc::kModelMismatch, "map '" + name + "' was made by another model (" +
                                        it->second->row.model_identity.substr(0, 12) +
                                        "…); serve it with that model or delete and re-upload it"};
    return nullptr;
  }
  return it->second;
}

bool MapRegistry::Create(const std::string& name, Error* error, bool keep_images) {
  if (!proto::IsValidName(name)) {
    *error = {errc::kBadRequest, "invalid map name '" + name + "' (1-64 characters of A-Z a-z 0-9 _ . -)"};
    return false;
  }
  storage::MapRow row;
  storage::Status s = db_->CreateMap(name, model_identity_, dim_, &row, keep_images);
  if (!s.ok) {
    *error = FromStatus(s);
    return false;
  }
  CatchUp();  // lists it; a failure here is retried by the next CatchUp (the map is stored)
  return true;
}

bool MapRegistry::Delete(const std::string& name, Error* error) {
  auto m = Find(name, error, false);
  if (!m) return false;
  storage::Status s = db_->DeleteMap(name);
  if (!s.ok) {
    *error = FromStatus(s);
    return false;
  }
  CatchUp();  // unlists it
  return true;
}

std::vector<MapRegistry::MapSummary> MapRegistry::Summaries() {
  std::vector<std::shared_ptr<MapState>> all;
  {
    std::shared_lock<std::shared_mutex> lock(mu_);
    for (auto& [n, m] : maps_) all.push_back(m);
  }
  std::vector<MapSummary> out;
  for (auto& m : all) {
    std::shared_lock<std::shared_mutex> ml(m->mu);
    // next_seq has one entry per traversal that holds places.
    out.push_back(
        {m->row.name, m->places.size(), m->next_seq.size(), m->index->size(), m->compatible.load(), m->dirty.load()});
  }
  return out;
}

size_t MapRegistry::map_count() {
  std::shared_lock<std::shared_mutex> lock(mu_);
  return maps_.size();
}

nlohmann::json MapRegistry::List() {
  nlohmann::json maps = nlohmann::json::array();
  for (const auto& s : Summaries())
    maps.push_back(
        {{"name", s.name}, {"places", s.places}, {"traversals", s.traversals}, {"model_compatible", s.compatible}});
  return maps;
}

bool MapRegistry::Info(const std::string& name, nlohmann::json* out, Error* error) {
  auto m = Find(name, error, false);
  if (!m) return false;
  int64_t image_count = 0, image_bytes = 0;
  if (m->row.keep_images) db_->ImageStats(m->row.id, &image_count, &image_bytes);
  nlohmann::json travs = nlohmann::json::array();
  for (const auto& t : db_->Traversals(m->row.id))
    travs.push_back({{"name", t.name}, {"places", t.places}, {"first_seq", t.first_seq}, {"last_seq", t.last_seq}});
  std::shared_lock<std::shared_mutex> ml(m->mu);
  *out = {{"name", name},
          {"places", m->places.size()},
          {"traversals", travs},
          {"created_at", m->row.created_at},
          {"model", {{"identity", m->row.model_identity}, {"dim", m->row.dim}, {"compatible", m->compatible.load()}}},
          {"images", {{"kept", m->row.keep_images}, {"count", image_count}, {"bytes", image_bytes}}},
          {"rerank",
           {{"places", m->rerank.size()},
            {"dim", rerank_.dim},
            {"bytes_per_place", rerank_.dim > 0 ? rerank_.dim + static_cast<int>(index::kEncodedOverhead) : 0}}},
          {"redescribe",
           {{"state", m->redescribe_state.empty() ? "never" : m->redescribe_state},
            {"done", m->redescribe_done.load()},
            {"total", m->redescribe_total.load()}}},
          {"index",
           {{"type", "flann_kdtree_forest"},
            {"trees", index_options_.trees},
            {"checks", index_options_.checks},
            {"points", m->index->size()},
            {"state", m->index_state},
            {"unsaved_changes", m->dirty.load()}}}};
  return true;
}

bool MapRegistry::StillListed(const std::string& map, const std::shared_ptr<MapState>& m, Error* error) {
  if (!m->deleted) return true;
  *error = {errc::kUnknownMap, "map '" + map + "' was deleted"};
  return false;
}

bool MapRegistry::KeepsImages(const std::string& map) {
  Error ignored;
  auto m = Find(map, &ignored, false);
  return m && m->row.keep_images;
}

bool MapRegistry::CheckUsable(const std::string& name, Error* error) { return Find(name, error, true) != nullptr; }

bool MapRegistry::CheckRetryIn(MapState& m, const std::string& map, const storage::PlaceRow& place,
                               storage::PlaceRow* stored, bool* duplicate, Error* error,
                               const std::vector<float>* descriptor) {
  *duplicate = false;
  if (place.seq < 0) return true;
  storage::PlaceRow there;
  {
    std::shared_lock<std::shared_mutex> ml(m.mu);
    auto it = m.by_seq.find({place.traversal, place.seq});
    if (it == m.by_seq.end()) return true;
    there = m.places.at(it->second);
  }
  const std::string where = "traversal '" + place.traversal + "' of map '" + map + "' already has seq " +
                            std::to_string(place.seq) + " (place " + std::to_string(there.id) + ", '" + there.name +
                            "')";
  if (there.image_sha256.empty()) {
    // Stored before image hashes were kept: the same bytes give the same descriptor (the map's
    // model is the running one), so the retry is recognised once it has been described.
    if (!descriptor) return true;
    std::vector<float> old;
    storage::Status s = db_->GetDescriptor(there.id, m.row.dim, &old);
    if (!s.ok) {
      *error = FromStatus(s);
      return false;
    }
    float diff = 0;
    for (size_t i = 0; i < old.size() && i < descriptor->size(); ++i)
      diff = std::max(diff, std::abs(old[i] - (*descriptor)[i]));
    if (old.size() != descriptor->size() || diff > kSameDescriptor) {
      *error = {errc::kPlaceExists,
                where + " from another image (its descriptor differs); upload this one under another seq"};
      return false;
    }
    if (db_->SetImageHash(there.id, place.image_sha256).ok) {  // later retries need no inference
      std::unique_lock<std::shared_mutex> ml(m.mu);
      m.places[there.id].image_sha256 = place.image_sha256;
    }
    *duplicate = true;
    *stored = there;
    return true;
  }
  if (there.image_sha256 == place.image_sha256) {
    *duplicate = true;
    *stored = there;
    return true;
  }
  *error = {errc::kPlaceExists, where + " from another image; upload this one under another seq"};
  return false;
}

bool MapRegistry::CheckRetry(const std::string& map, const storage::PlaceRow& place, storage::PlaceRow* stored,
                             bool* duplicate, Error* error) {
  auto m = Find(map, error, true);
  if (!m) return false;
  return CheckRetryIn(*m, map, place, stored, duplicate, error);
}

bool MapRegistry::AddPlace(const std::string& map, storage::PlaceRow place, const std::vector<float>& descriptor,
                           storage::PlaceRow* stored, bool* duplicate, Error* error, const std::string* image,
                           const std::vector<float>* rerank) {
  *duplicate = false;
  auto m = Find(map, error, true);
  if (!m) return false;
  if (!CheckDim(*m, map, descriptor.size(), error)) return false;
  if (!proto::IsValidName(place.traversal)) {
    *error = {errc::kBadRequest, "invalid traversal name '" + place.traversal + "'"};
    return false;
  }
  if (!StillListed(map, m, error)) return false;
  place.map_id = m->row.id;
  if (!CheckRetryIn(*m, map, place, stored, duplicate, error, &descriptor)) return false;
  if (*duplicate) return true;
  std::optional<index::QuantizedVector> second;
  std::string second_bytes;
  if (rerank_.dim > 0 && rerank && rerank->size() == static_cast<size_t>(rerank_.dim)) {
    second = index::Quantize(rerank->data(), rerank->size());
    second_bytes = index::Encode(*second, rerank_tag_);
  }
  // seq < 0: the database gives the next seq of the traversal. The database keeps one place
  // per (traversal, seq): a concurrent upload of the same place (on this server or another
  // replica) that committed first makes this one a retry, checked against it once applied.
  storage::Status s = db_->AddPlace(&place, descriptor.data(), m->row.dim, m->row.keep_images ? image : nullptr,
                                    second ? &second_bytes : nullptr);
  if (!s.ok && s.code == StatusCode::kSeqTaken) {
    CatchUp();
    if (!CheckRetryIn(*m, map, place, stored, duplicate, error, &descriptor)) return false;
    if (*duplicate) return true;
  }
  if (!s.ok) {
    *error =
        s.code == StatusCode::kNotFound ? Error{errc::kUnknownMap, "map '" + map + "' was deleted"} : FromStatus(s);
    return false;
  }
  {
    std::lock_guard<std::mutex> lock(pending_mu_);
    pending_[place.id] = Pending{place, descriptor, rerank_.serve ? std::move(second) : std::nullopt};
  }
  // Searchable before the client hears of it. The place is committed either way: should the
  // change log not be readable now, the next CatchUp (the next write, or the follower) applies it.
  if (CatchUp()) {
    // Applied through its change, by this CatchUp or by another one that read it first: an
    // entry left behind (the other read it from the database) is dropped.
    std::lock_guard<std::mutex> lock(pending_mu_);
    pending_.erase(place.id);
  }
  *stored = place;
  return true;
}

bool MapRegistry::DeletePlaces(const std::string& map, const std::string& traversal, std::optional<int64_t> seq,
                               int64_t* deleted, Error* error) {
  auto m = Find(map, error, false);
  if (!m) return false;
  if (!StillListed(map, m, error)) return false;
  std::vector<int64_t> ids;
  storage::Status s = db_->DeletePlaces(m->row.id, traversal, seq, &ids);
  if (!s.ok) {
    *error =
        s.code == StatusCode::kNotFound ? Error{errc::kUnknownPlace, "map '" + map + "': " + s.message} : FromStatus(s);
    return false;
  }
  CatchUp();  // takes them out of the index
  *deleted = static_cast<int64_t>(ids.size());
  log_(LogLevel::kInfo, "map '" + map + "': deleted " + std::to_string(ids.size()) + " place(s) of traversal '" +
                            traversal + "'" + (seq ? " at seq " + std::to_string(*seq) : std::string()));
  return true;
}

template <class Spec>
std::function<bool(int64_t)> MapRegistry::PlaceFilter(const MapState& m, const Spec& spec) {
  const auto& exclude = spec.exclude_traversals;
  const auto& only = spec.traversals;
  if (exclude.empty() && only.empty() && !spec.near && !spec.time_from && !spec.time_to) return {};
  // Called with m.mu held (shared) for as long as the filter is used.
  return [&m, excluded = std::set<std::string>(exclude.begin(), exclude.end()),
          included = std::set<std::string>(only.begin(), only.end()), near = spec.near, from = spec.time_from,
          to = spec.time_to](int64_t id) {
    auto it = m.places.find(id);
    if (it == m.places.end()) return false;
    const storage::PlaceRow& p = it->second;
    if (excluded.count(p.traversal) || (!included.empty() && !included.count(p.traversal))) return false;
    if (from || to) {
      if (!p.timestamp || (from && *p.timestamp < *from) || (to && *p.timestamp > *to)) return false;
    }
    if (near) {
      auto pos = m.positions.find(id);
      if (pos == m.positions.end()) return false;
      const auto& q = pos->second;
      if (near->geographic) {
        if (!q.lat || !q.lon || Haversine(near->a, near->b, *q.lat, *q.lon) > near->radius) return false;
      } else {
        if (!q.x || !q.y || std::hypot(*q.x - near->a, *q.y - near->b) > near->radius) return false;
      }
    }
    return true;
  };
}

bool MapRegistry::CheckDim(const MapState& m, const std::string& map, size_t size, Error* error) {
  if (static_cast<int>(size) == m.row.dim) return true;
  *error = {errc::kBadDescriptor,
            "descriptor has " + std::to_string(size) + " floats, map '" + map + "' holds " + std::to_string(m.row.dim)};
  return false;
}

bool MapRegistry::Query(const std::string& map, const std::vector<float>& descriptor, const QuerySpec& spec,
                        std::vector<Candidate>* out, Error* error, const std::vector<float>* rerank, bool* reranked) {
  if (reranked) *reranked = false;
  auto m = Find(map, error, true);
  if (!m) return false;
  if (!CheckDim(*m, map, descriptor.size(), error)) return false;
  // The map's shared lock is held for the whole search: the filter reads its place table.
  std::shared_lock<std::shared_mutex> ml(m->mu);
  const bool second = spec.rerank && rerank_.dim > 0 && rerank_.serve && rerank &&
                      rerank->size() == static_cast<size_t>(rerank_.dim) && !m->rerank.empty();
  const int shortlist = spec.shortlist > 0 ? spec.shortlist : rerank_.shortlist;
  const int wanted = second ? std::max(spec.k, shortlist) : spec.k;
  const auto keep = PlaceFilter(*m, spec);
  std::vector<index::Neighbor> nn = m->index->Search(descriptor.data(), wanted, keep, spec.max_distance);
  // A place an upload has put in the index but not yet in the tables (it takes the map's lock
  // after the index's) is not answered.
  nn.erase(std::remove_if(nn.begin(), nn.end(), [&](const index::Neighbor& n) { return !m->places.count(n.id); }),
           nn.end());
  // Re-ranked only when every shortlisted place has its second-stage vector (a map filled
  // partly before the model had a second stage answers single-stage).
  std::vector<float> first, other;
  first.reserve(nn.size());
  for (const auto& n : nn) first.push_back(n.distance);
  if (second) {
    other.reserve(nn.size());
    for (const auto& n : nn) {
      auto it = m->rerank.find(n.id);
      if (it == m->rerank.end()) break;
      other.push_back(index::Distance(rerank->data(), it->second));
    }
  }
  // Best first by the score that ranks them; only the k kept become candidates.
  const index::Reranking ranked = index::Rerank(first, other, rerank_.weight);
  out->clear();
  for (size_t i : ranked.order) {
    if (out->size() == static_cast<size_t>(spec.k)) break;
    out->push_back({m->places.at(nn[i].id), nn[i].distance, ranked.scores[i]});
  }
  if (reranked) *reranked = ranked.reranked;
  return true;
}

bool MapRegistry::QuerySequence(const std::string& map, const std::vector<std::vector<float>>& frames,
                                const SequenceSpec& spec, std::vector<SequenceCandidate>* out, Error* error) {
  auto m = Find(map, error, true);
  if (!m) return false;
  for (const auto& f : frames)
    if (!CheckDim(*m, map, f.size(), error)) return false;
  out->clear();
  const int n = static_cast<int>(frames.size());
  if (n == 0) return true;
  std::shared_lock<std::shared_mutex> ml(m->mu);
  const auto keep = PlaceFilter(*m, spec);
  const std::vector<double> velocities = index::VelocityGrid(n, spec.min_velocity, spec.max_velocity);
  // Slots between a frame's place and the window's end at the fastest velocity, plus one for
  // a deleted place next to the path.
  const int64_t reach = static_cast<int64_t>(std::ceil(spec.max_velocity * (n - 1))) + 1;

  // Each frame is normalised against its distances to a sample of the map's places.
  std::vector<float> mean(n), deviation(n);
  for (int f = 0; f < n; ++f)
    index::MeanDeviation(m->index->SampleDistances(frames[f].data(), kNormalisationSample), &mean[f], &deviation[f]);

  // Seeds: the frames' nearest places, by traversal. A frame's place at seq s puts the window's
  // end in [s, s + reach] (velocities are >= 0). The work is bounded: each seed adds up to
  // reach + 1 ends, each scored at every velocity over every frame, so at most
  // kMaxSequenceSteps / ((reach + 1) * velocities * frames) seeds are kept, the nearest first.
  std::vector<std::pair<float, int64_t>> hits;  // (normalised distance, place id)
  for (int f = 0; f < n; ++f)
    for (const auto& nb : m->index->Search(frames[f].data(), spec.shortlist, keep))
      hits.push_back({(nb.distance - mean[f]) / deviation[f], nb.id});
  const double per_seed = double(reach + 1) * velocities.size() * n;
  const size_t max_seeds = std::max<size_t>(8, static_cast<size_t>(kMaxSequenceSteps / per_seed));
  if (hits.size() > max_seeds) {
    std::partial_sort(hits.begin(), hits.begin() + static_cast<std::ptrdiff_t>(max_seeds), hits.end());
    hits.resize(max_seeds);
  }
  std::map<std::string, std::vector<int64_t>> seeds;
  for (const auto& [z, id] : hits) {
    auto it = m->places.find(id);
    if (it != m->places.end()) seeds[it->second.traversal].push_back(it->second.seq);
  }

  std::vector<index::SequenceMatch> matches;
  std::vector<float> z, raw;
  for (auto& [traversal, seqs] : seeds) {
    std::sort(seqs.begin(), seqs.end());
    const int64_t first_seq = m->by_seq.lower_bound({traversal, INT64_MIN})->first.second;
    size_t i = 0;
    while (i < seqs.size()) {
      // Merge overlapping end ranges into [a, b].
      const int64_t a = seqs[i];
      int64_t b = seqs[i] + reach;
      while (++i < seqs.size() && seqs[i] <= b + 1) b = std::max(b, seqs[i] + reach);
      // The span reaches back far enough that no path from an end in [a, b] leaves it inside
      // the traversal.
      const int64_t lo = std::max(first_seq, a - reach);
      const int slots = static_cast<int>(b - lo + 1);
      std::vector<int64_t> ids, id_of_slot(slots, -1);
      std::vector<int> slot_of;
      for (auto it = m->by_seq.lower_bound({traversal, lo});
           it != m->by_seq.end() && it->first.first == traversal && it->first.second <= b; ++it) {
        ids.push_back(it->second);
        slot_of.push_back(static_cast<int>(it->first.second - lo));
        id_of_slot[slot_of.back()] = it->second;
      }
      z.assign(static_cast<size_t>(n) * slots, NAN);
      raw.assign(ids.size(), NAN);
      std::vector<float> newest(slots, NAN);
      for (int f = 0; f < n; ++f) {
        m->index->DistancesTo(frames[f].data(), ids, raw.data());
        for (size_t j = 0; j < ids.size(); ++j) {
          z[static_cast<size_t>(f) * slots + slot_of[j]] = (raw[j] - mean[f]) / deviation[f];
          if (f == n - 1) newest[slot_of[j]] = raw[j];
        }
      }
      matches.clear();
      index::ScoreSequenceEnds(z, n, slots, static_cast<int>(a - lo), slots, velocities, &matches);
      for (const auto& mt : matches) {
        const int64_t id = id_of_slot[mt.end_slot];
        auto it = m->places.find(id);
        if (it == m->places.end() || (keep && !keep(id))) continue;
        out->push_back({it->second, newest[mt.end_slot], mt.score, mt.velocity, mt.frames_matched});
      }
    }
  }
  std::sort(out->begin(), out->end(), [](const SequenceCandidate& x, const SequenceCandidate& y) {
    if (x.score != y.score) return x.score < y.score;
    if (x.distance != y.distance) return x.distance < y.distance;
    return x.place.id < y.place.id;
  });
  if (out->size() > static_cast<size_t>(spec.k)) out->resize(static_cast<size_t>(spec.k));
  return true;
}

bool MapRegistry::SaveIndex(MapState& m) {
  if (!m.compatible || !m.dirty.exchange(false)) return false;
  // Saving a forest of a million places takes seconds (docs/benchmarks.md): when it has only
  // gained places at its end since the saved blob, and not many, the blob is still good.
  constexpr size_t kUnsavedTail = 1000;
  const uint64_t generation = m.index->generation();
  const size_t rows = m.index->size();
  if (generation == m.saved_generation && rows >= m.saved_rows &&
      rows - m.saved_rows <= std::max(kUnsavedTail, m.saved_rows / 10))
    return false;
  if (db_->shared()) {
    // Another replica may have saved this map as of the same change: nothing to do.
    int64_t saved_change = 0;
    if (db_->IndexBlobChange(m.row.id, &saved_change).ok && saved_change > 0 && saved_change >= m.last_change) {
      m.saved_generation = generation;
      m.saved_rows = rows;
      return false;
    }
  }
  std::string blob;
  try {
    blob = m.index->Serialize();
  } catch (const std::exception& e) {
    m.dirty = true;
    log_(LogLevel::kWarning, "map '" + m.row.name + "': cannot serialise index: " + e.what());
    return false;
  }
  storage::Status s = db_->SaveIndexBlob(m.row.id, blob, m.last_change);
  if (!s.ok && s.code == StatusCode::kExists) {
    m.dirty = true;  // another replica is saving it now; checked again at the next save
    return false;
  }
  if (!s.ok) {
    m.dirty = true;
    log_(LogLevel::kWarning, "map '" + m.row.name + "': cannot save index: " + s.message);
    return false;
  }
  m.saved_generation = generation;
  m.saved_rows = rows;
  return true;
}

int MapRegistry::SaveDirtyIndexes() {
  std::vector<std::shared_ptr<MapState>> all;
  {
    std::shared_lock<std::shared_mutex> lock(mu_);
    for (auto& [n, m] : maps_) all.push_back(m);
  }
  int saved = 0;
  for (auto& m : all) {
    std::lock_guard<std::mutex> w(m->write_mu);  // index rows and stored rows agree while saving
    if (m->deleted) continue;
    saved += SaveIndex(*m) ? 1 : 0;
  }
  return saved;
}

MapRegistry::~MapRegistry() {
  StopFollowing();
  StopJobs();
}

void MapRegistry::StopJobs() {
  stopping_jobs_ = true;
  std::vector<std::thread> jobs;
  {
    std::lock_guard<std::mutex> lock(jobs_mu_);
    jobs.swap(jobs_);
  }
  for (auto& t : jobs)
    if (t.joinable()) t.join();
}

bool MapRegistry::Redescribe(const std::string& map, DescribeFn describe, int64_t* total, Error* error) {
  auto m = Find(map, error, false);
  if (!m) return false;
  if (!m->row.keep_images) {
    *error = {errc::kBadRequest, "map '" + map +
                                     "' was not created with keep_images, so its images are gone; "
                                     "re-upload its folders into a new map"};
    return false;
  }
  if (m->compatible) {
    *error = {errc::kBadRequest, "map '" + map + "' is already described by the running model"};
    return false;
  }
  if (stopping_jobs_) {
    *error = {errc::kShuttingDown, "server is shutting down"};
    return false;
  }
  if (m->redescribing.exchange(true)) {
    *error = {errc::kBadRequest, "map '" + map + "' is being re-described already (see map_info)"};
    return false;
  }
  int64_t count = 0, bytes = 0;
  storage::Status s = db_->ImageStats(m->row.id, &count, &bytes);
  if (!s.ok) {
    m->redescribing = false;
    *error = FromStatus(s);
    return false;
  }
  *total = count;
  m->redescribe_total = count;
  m->redescribe_done = 0;
  {
    std::unique_lock<std::shared_mutex> ml(m->mu);
    m->redescribe_state = "running";
  }
  log_(LogLevel::kInfo,
       "map '" + map + "': re-describing " + std::to_string(count) + " kept images with the running model");
  std::lock_guard<std::mutex> lock(jobs_mu_);
  jobs_.emplace_back([this, m, describe = std::move(describe)] { RunRedescribe(m, describe); });
  return true;
}

void MapRegistry::RunRedescribe(std::shared_ptr<MapState> m, DescribeFn describe) {
  auto finish = [&](const std::string& state) {
    {
      std::unique_lock<std::shared_mutex> ml(m->mu);
      m->redescribe_state = state;
    }
    m->redescribing = false;
    log_(state == "done" ? LogLevel::kInfo : LogLevel::kWarning, "map '" + m->row.name + "': re-describe " + state);
  };
  std::vector<int64_t> ids;
  std::vector<float> rows;
  std::vector<std::string> seconds;  // per id, encoded (index/rerank.h); empty: none
  storage::Status s = db_->ForEachImage(m->row.id, [&](int64_t id, const std::string& image) {
    if (stopping_jobs_ || m->deleted) return Status::Error(StatusCode::kCancelled, "stopped");
    std::vector<float> d, second;
    std::string why;
    if (!describe(image, &d, &second, &why))
      return Status::Error(StatusCode::kFailed, "place " + std::to_string(id) + ": " + why);
    if (static_cast<int>(d.size()) != dim_) return Status::Error(StatusCode::kFailed, "descriptor of the wrong size");
    ids.push_back(id);
    rows.insert(rows.end(), d.begin(), d.end());
    seconds.push_back(rerank_.dim > 0 && second.size() == static_cast<size_t>(rerank_.dim)
                          ? index::Encode(index::Quantize(second.data(), second.size()), rerank_tag_)
                          : std::string());
    ++m->redescribe_done;
    return storage::Status::Ok();
  });
  if (!s.ok)
    return finish(s.code == StatusCode::kCancelled ? "stopped: the server is shutting down or the map was deleted"
                                                   : "failed: " + s.message + " (nothing was changed)");
  // The switch, with no writer in between: places deleted meanwhile are left out.
  std::unique_lock<std::mutex> w(m->write_mu);
  if (m->deleted) return finish("stopped: the map was deleted");
  std::vector<int64_t> keep_ids;
  std::vector<float> keep_rows;
  std::vector<std::string> keep_seconds;
  bool complete = true;
  {
    std::shared_lock<std::shared_mutex> ml(m->mu);
    for (size_t i = 0; i < ids.size(); ++i)
      if (m->places.count(ids[i])) {
        keep_ids.push_back(ids[i]);
        keep_rows.insert(keep_rows.end(), rows.begin() + i * dim_, rows.begin() + (i + 1) * dim_);
        keep_seconds.push_back(std::move(seconds[i]));
      }
    complete = keep_ids.size() == m->places.size();
  }
  // finish() takes the map's lock itself: called only after the shared lock above is released.
  if (!complete) return finish("failed: some places have no kept image (nothing was changed)");
  std::vector<std::string>().swap(seconds);
  s = db_->ReplaceDescriptors(m->row.id, model_identity_, dim_, keep_ids, keep_rows, &keep_seconds);
  if (!s.ok) return finish("failed: " + s.message + " (nothing was changed)");
  std::unordered_map<int64_t, index::QuantizedVector> second_table;
  for (size_t i = 0; i < keep_ids.size() && rerank_.serve; ++i) {
    index::QuantizedVector q;
    if (!keep_seconds[i].empty() && index::Decode(keep_seconds[i], static_cast<size_t>(rerank_.dim), rerank_tag_, &q))
      second_table.emplace(keep_ids[i], std::move(q));
    std::string().swap(keep_seconds[i]);
  }
  auto index = std::make_unique<index::PlaceIndex>(dim_, index_options_);
  index->Build(keep_ids, std::move(keep_rows));
  {
    // Lock order: write_mu (held), mu_, then the map's mu.
    std::unique_lock<std::shared_mutex> table(mu_);
    std::unique_lock<std::shared_mutex> ml(m->mu);
    m->index = std::move(index);
    m->rerank = std::move(second_table);
    m->row.model_identity = model_identity_;
    m->row.dim = dim_;
    m->index_state = "rebuilt (re-described by the running model)";
    m->compatible = true;
    m->redescribe_state = "done";
  }
  m->dirty = true;
  m->redescribing = false;
  log_(LogLevel::kInfo, "map '" + m->row.name + "': re-described " + std::to_string(keep_ids.size()) +
                            " places; it is served by the running model now");
  w.unlock();  // CatchUp takes catchup_mu_, which comes before write_mu
  CatchUp();   // the change it logged (the switch above already made here)
}

// ---- Following the change log ----

std::shared_ptr<MapRegistry::MapState> MapRegistry::Listed(const std::string& name, int64_t id) {
  std::shared_lock<std::shared_mutex> lock(mu_);
  auto it = maps_.find(name);
  if (it == maps_.end() || it->second->row.id != id) return nullptr;
  return it->second;
}

void MapRegistry::Unlist(const std::shared_ptr<MapState>& m) {
  std::lock_guard<std::mutex> w(m->write_mu);  // no index save or re-describe switch half-way
  m->deleted = true;
  std::unique_lock<std::shared_mutex> lock(mu_);
  auto it = maps_.find(m->row.name);
  if (it != maps_.end() && it->second == m) maps_.erase(it);
}

bool MapRegistry::CatchUp(std::string* error) {
  std::lock_guard<std::mutex> lock(catchup_mu_);
  constexpr size_t kPage = 4096;
  std::vector<storage::Change> changes;
  for (;;) {
    Status s = db_->ChangesSince(applied_change_, kPage, &changes);
    if (!s.ok && s.code == StatusCode::kNotFound) {
      // The log no longer reaches back to what this server applied (pruned): read everything again.
      log_(LogLevel::kWarning, "the change log was pruned past this server's position; reloading every map");
      return ReloadAll(error);
    }
    if (!s.ok) {
      if (error) *error = s.message;
      return false;
    }
    if (changes.empty()) return true;
    if (!ApplyChanges(changes, error)) return false;
    if (changes.size() < kPage) return true;
  }
}

bool MapRegistry::ReloadAll(std::string* error) {
  // Each map read again replaces its listed state (LoadMap); those no longer stored are unlisted
  // after. Until then, and should reading fail, queries are answered from what is listed.
  std::set<std::string> stored;
  if (!LoadAllLocked(error, &stored)) return false;
  std::vector<std::shared_ptr<MapState>> gone;
  {
    std::shared_lock<std::shared_mutex> lock(mu_);
    for (auto& [name, m] : maps_)
      if (!stored.count(name)) gone.push_back(m);
  }
  for (auto& m : gone) Unlist(m);
  return true;
}

bool MapRegistry::ApplyChanges(const std::vector<storage::Change>& changes, std::string* error) {
  using storage::ChangeKind;
  // Consecutive place changes of one map are applied together: one read of the added places,
  // one index rebuild for the deleted ones.
  size_t i = 0;
  while (i < changes.size()) {
    const storage::Change& c = changes[i];
    if (c.kind == ChangeKind::kPlaceAdded || c.kind == ChangeKind::kPlaceDeleted) {
      size_t j = i;
      std::vector<int64_t> ids;
      while (j < changes.size() && changes[j].kind == c.kind && changes[j].map_id == c.map_id)
        ids.push_back(changes[j++].place_id);
      const int64_t last = changes[j - 1].id;
      if (auto m = Listed(c.map_name, c.map_id)) {
        if (c.kind == ChangeKind::kPlaceAdded) {
          if (!ApplyPlacesAdded(m, ids, last, error)) return false;
        } else {
          ApplyPlacesDeleted(m, ids, last);
        }
      }
      applied_change_ = last;
      i = j;
      continue;
    }
    std::string why;
    if (c.kind == ChangeKind::kMapDeleted) {
      if (auto m = Listed(c.map_name, c.map_id)) Unlist(m);
    } else {  // created or re-described: read it from the database as it is now
      storage::MapRow row;
      Status s = db_->GetMap(c.map_name, &row);
      if (!s.ok && s.code != StatusCode::kNotFound) {
        if (error) *error = s.message;
        return false;
      }
      auto m = Listed(c.map_name, c.map_id);
      // Gone again or replaced by a later map of that name: later changes say so.
      const bool current = s.ok && row.id == c.map_id;
      const bool switched_here = c.kind == ChangeKind::kMapRedescribed && m && m->compatible &&
                                 m->row.model_identity == row.model_identity;  // this server's job did it
      if (current && (c.kind == ChangeKind::kMapCreated ? !m : !switched_here)) {
        int64_t at = 0;
        if (!db_->LatestChange(&at).ok) at = c.id;
        if (!LoadMap(row, &why, std::max(at, c.id))) {
          if (error) *error = why;
          return false;
        }
      }
    }
    applied_change_ = c.id;
    ++i;
  }
  return true;
}

bool MapRegistry::ApplyPlacesAdded(const std::shared_ptr<MapState>& m, const std::vector<int64_t>& ids, int64_t change,
                                   std::string* error) {
  // What this server stored itself is in pending_; the rest is read from the database.
  std::vector<Pending> found;
  std::vector<int64_t> missing;
  {
    std::lock_guard<std::mutex> lock(pending_mu_);
    for (int64_t id : ids) {
      auto it = pending_.find(id);
      if (it == pending_.end() || it->second.place.map_id != m->row.id) {
        missing.push_back(id);
        continue;
      }
      found.push_back(std::move(it->second));
      pending_.erase(it);
    }
  }
  const bool with_rerank = m->compatible && rerank_.dim > 0 && rerank_.serve;
  if (!missing.empty()) {
    std::vector<storage::PlaceRow> places;
    std::vector<float> rows;
    std::vector<std::string> seconds;
    Status s = db_->GetPlaces(m->row.id, missing, &places, &rows, m->row.dim, with_rerank ? &seconds : nullptr);
    if (!s.ok) {
      if (error) *error = "map '" + m->row.name + "': " + s.message;
      std::lock_guard<std::mutex> lock(pending_mu_);  // put back what was taken, for the next try
      for (auto& p : found) pending_[p.place.id] = std::move(p);
      return false;
    }
    for (size_t i = 0; i < places.size(); ++i) {
      Pending p{std::move(places[i]),
                std::vector<float>(rows.begin() + i * m->row.dim, rows.begin() + (i + 1) * m->row.dim), std::nullopt};
      index::QuantizedVector q;
      if (i < seconds.size() && !seconds[i].empty() &&
          index::Decode(seconds[i], static_cast<size_t>(rerank_.dim), rerank_tag_, &q))
        p.second = std::move(q);
      found.push_back(std::move(p));
    }
  }
  // In id order (a place deleted since it was added is absent: its delete follows).
  std::sort(found.begin(), found.end(), [](const Pending& a, const Pending& b) { return a.place.id < b.place.id; });
  std::lock_guard<std::mutex> w(m->write_mu);
  if (m->deleted) return true;
  for (auto& p : found) {
    {
      std::shared_lock<std::shared_mutex> ml(m->mu);
      if (m->places.count(p.place.id)) continue;  // read with the map already
    }
    if (m->compatible) m->index->Add(p.place.id, p.descriptor.data());
    std::unique_lock<std::shared_mutex> ml(m->mu);
    if (p.second && with_rerank) m->rerank[p.place.id] = std::move(*p.second);
    auto& next = m->next_seq[p.place.traversal];
    next = std::max(next, p.place.seq + 1);
    m->by_seq.emplace(std::make_pair(p.place.traversal, p.place.seq), p.place.id);
    m->positions[p.place.id] = PositionOf(p.place);
    const int64_t id = p.place.id;
    m->places[id] = std::move(p.place);
  }
  m->last_change = change;
  m->dirty = true;
  return true;
}

void MapRegistry::ApplyPlacesDeleted(const std::shared_ptr<MapState>& m, const std::vector<int64_t>& ids,
                                     int64_t change) {
  std::lock_guard<std::mutex> w(m->write_mu);
  if (m->deleted) return;
  const std::set<int64_t> gone(ids.begin(), ids.end());
  if (m->compatible) m->index->Remove([&](int64_t id) { return gone.count(id) > 0; });
  std::unique_lock<std::shared_mutex> ml(m->mu);
  std::set<std::string> traversals;
  for (int64_t id : ids) {
    auto it = m->places.find(id);
    if (it == m->places.end()) continue;
    traversals.insert(it->second.traversal);
    auto bs = m->by_seq.find({it->second.traversal, it->second.seq});
    if (bs != m->by_seq.end() && bs->second == id) m->by_seq.erase(bs);
    m->places.erase(it);
    m->positions.erase(id);
    m->rerank.erase(id);
  }
  // A traversal's next seq follows its last remaining place.
  for (const auto& traversal : traversals) {
    auto last = m->by_seq.lower_bound({traversal, INT64_MAX});
    if (last != m->by_seq.begin() && std::prev(last)->first.first == traversal)
      m->next_seq[traversal] = std::prev(last)->first.second + 1;
    else
      m->next_seq.erase(traversal);
  }
  m->last_change = change;
  m->dirty = true;
}

void MapRegistry::Follow(int poll_ms) {
  StopFollowing();
  stop_following_ = false;
  follower_ = std::thread([this, poll_ms] {
    std::string error, reported;
    while (!stop_following_) {
      db_->WaitForChanges(poll_ms);
      if (stop_following_) break;
      if (!CatchUp(&error)) {
        if (error != reported) log_(LogLevel::kWarning, "cannot follow the database's changes: " + error);
        reported = error;
      } else if (!reported.empty()) {
        log_(LogLevel::kInfo, "following the database's changes again");
        reported.clear();
      }
    }
  });
}

void MapRegistry::StopFollowing() {
  stop_following_ = true;
  if (follower_.joinable()) follower_.join();
}

void MapRegistry::PruneChanges(double max_age_s) {
  int64_t through = 0;
  Status s = db_->PruneChanges(max_age_s, &through);
  if (!s.ok) log_(LogLevel::kWarning, "cannot prune the change log: " + s.message);
}

}  // namespace revisit::server
