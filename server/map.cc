#include "server/map.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <future>
#include <set>

namespace revisit::server {

namespace {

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

std::string SecondsSince(std::chrono::steady_clock::time_point t) {
  return std::to_string(std::chrono::duration<double>(std::chrono::steady_clock::now() - t).count()).substr(0, 5);
}

}  // namespace

proto::Place PlaceOf(const storage::PlaceRow& p) {
  return {p.id, p.traversal, p.seq, p.name, p.meta_json, p.timestamp};
}

Map::Map(std::shared_ptr<const MapContext> context, const storage::MapRow& row)
    : ctx_(std::move(context)),
      id_(row.id),
      name_(row.name),
      keep_images_(row.keep_images),
      created_at_(row.created_at),
      model_identity_(row.model_identity),
      dim_(row.dim),
      compatible_(row.model_identity == ctx_->model_identity && row.dim == ctx_->dim),
      index_(std::make_unique<index::PlaceIndex>(row.dim, ctx_->index_options)),
      rerank_(ctx_->codec.dim() > 0 ? ctx_->codec.payload_bytes() : 0) {}

std::string Map::model_identity() const {
  std::shared_lock<std::shared_mutex> lock(mu_);
  return model_identity_;
}

int Map::dim() const {
  std::shared_lock<std::shared_mutex> lock(mu_);
  return dim_;
}

bool Map::serves_rerank() const { return compatible_ && ctx_->rerank.dim > 0 && ctx_->rerank.serve; }

Status Map::Load(std::shared_ptr<const MapContext> context, const storage::MapRow& row, int64_t change,
                 std::shared_ptr<Map>* out) {
  const auto started = std::chrono::steady_clock::now();
  std::shared_ptr<Map> m(new Map(std::move(context), row));
  const MapContext& ctx = *m->ctx_;
  m->last_change_ = change;
  StatusOr<storage::PlaceRows> loaded = ctx.db->LoadPlaces(row.id, row.dim, m->serves_rerank());
  if (!loaded.ok())
    return Status::Error(loaded.status().code(), "map '" + row.name + "': " + loaded.status().message());
  std::vector<storage::PlaceRow>& places = loaded->places;
  std::vector<float>& rows = loaded->descriptors;
  std::vector<std::string>& rerank = loaded->rerank;  // each place's second-stage data (with a model that has one)
  const std::string read_s = SecondsSince(started);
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
  if (m->compatible_ && !places.empty()) {
    loading = std::async(std::launch::async, [&] {
      const auto t = std::chrono::steady_clock::now();
      Loaded r;
      const StatusOr<storage::IndexBlob> blob = ctx.db->LoadIndexBlob(row.id);
      if (!blob.ok())
        r.why = blob.status().code() == StatusCode::kNotFound ? "no saved index" : blob.status().message();
      else {
        const Status st = m->index_->Load(blob->data, ids, &rows, &r.saved_rows);
        r.ok = st.ok();
        r.why = st.message();
      }
      r.seconds = SecondsSince(t);
      return r;
    });
  }
  // Second stages stored as the layer's own vectors (a map stored before the model's second stage
  // was compressed): with --convert-rerank projected and coded here (index::SecondStageCodec) and
  // stored in batches, only where the row is still the layer's vector; otherwise counted.
  constexpr size_t kConvertBatch = 4096;
  std::vector<int64_t> converted_ids;
  std::vector<std::string> converted;
  size_t converted_total = 0, unconverted = 0;
  bool stored_ok = true;
  std::string store_error;
  const auto convert_started = std::chrono::steady_clock::now();
  auto store_converted = [&] {
    if (converted.empty()) return;
    converted_total += converted.size();
    if (stored_ok) {
      const Status w = ctx.db->ReplaceRerank(row.id, converted_ids, converted, ctx.codec.layer_prefix(),
                                             ctx.codec.layer_bytes());
      if (!w.ok()) stored_ok = false, store_error = w.message();
    }
    converted_ids.clear();
    converted.clear();
  };
  // Not listed yet: nobody else sees the map, the lock is taken for form's sake.
  {
    std::unique_lock<std::shared_mutex> ml(m->mu_);
    m->places_.reserve(places.size());
    m->positions_.reserve(places.size());
    size_t unreadable = 0;  // rerank data of another size (a model whose second stage changed)
    index::QuantizedVector q;  // one, reused: its buffer is not allocated again per place
    for (size_t i = 0; i < rerank.size(); ++i) {
      if (rerank[i].empty()) continue;
      if (ctx.codec.Decode(rerank[i], &q)) {
        m->rerank_.Put(places[i].id, q);
      } else if (ctx.codec.IsLayerVector(rerank[i])) {  // the layer's own vector, stored before the projection
        if (!ctx.rerank.convert || !ctx.codec.Convert(rerank[i], &q)) {
          ++unconverted;
        } else {
          converted_ids.push_back(places[i].id);
          converted.push_back(ctx.codec.Encode(q));
          m->rerank_.Put(places[i].id, q);
          if (converted.size() == kConvertBatch) store_converted();
        }
      } else {
        ++unreadable;
      }
      std::string().swap(rerank[i]);
    }
    store_converted();
    if (converted_total > 0)
      ctx.log(stored_ok ? LogLevel::kInfo : LogLevel::kWarning,
              "map '" + row.name + "': " + std::to_string(converted_total) +
                  " places' second stages were the layer's own vectors: converted to the model's compact second "
                  "stage (" + std::to_string(ctx.codec.stored_bytes()) + " bytes per place; all second stages read in " +
                  SecondsSince(convert_started) + " s)" +
                  (stored_ok ? " and stored (--convert-rerank)"
                             : ", in memory only (storing them failed: " + store_error + ")"));
    if (unconverted > 0)
      ctx.log(LogLevel::kWarning,
              "map '" + row.name + "': " + std::to_string(unconverted) +
                  " places hold the layer's own second stage, stored before the model's was compressed: queries "
                  "whose shortlist holds one are single-stage; start with --convert-rerank to convert and store them "
                  "(one way)");
    if (unreadable)
      ctx.log(LogLevel::kWarning,
              "map '" + row.name + "': " + std::to_string(unreadable) +
                  " places have rerank data this model cannot use (another second stage, or corrupt); "
                  "queries whose shortlist holds one are single-stage");
    for (auto& p : places) m->InsertLocked(std::move(p));
  }
  if (!m->compatible_) {
    ctx.log(LogLevel::kWarning,
            "map '" + row.name + "' was made by another model (" + row.model_identity.substr(0, 12) +
                "…, this server runs " + ctx.model_identity.substr(0, 12) +
                "…): it stays stored but refuses uploads and queries (model_mismatch) until served by its own model");
    m->index_state_ = "not loaded: model mismatch";
  } else if (ids.empty()) {
    m->index_state_ = "empty";
  } else {
    const Loaded r = loading.get();
    if (r.ok) {
      m->index_state_ = "loaded";
      m->saved_generation_ = m->index_->generation();
      m->saved_rows_ = r.saved_rows;
      if (ids.size() > r.saved_rows) m->dirty_ = true;  // places after the blob: SaveIndex decides
      ctx.log(LogLevel::kInfo, "map '" + row.name + "': " + std::to_string(ids.size()) + " places read in " + read_s +
                                   " s, saved index loaded in " + r.seconds + " s (" + SecondsSince(started) +
                                   " s in all)");
    } else {
      m->index_->Build(ids, std::move(rows));
      m->index_state_ = "rebuilt (" + r.why + ")";
      ctx.log(LogLevel::kWarning, "map '" + row.name + "': index rebuilt from " + std::to_string(ids.size()) +
                                      " stored descriptors (" + r.why + ")");
      m->dirty_ = true;
      m->SaveIndex();
    }
  }
  *out = m;
  return Status::Ok();
}

void Map::InsertLocked(storage::PlaceRow p) {
  auto& next = next_seq_[p.traversal];
  next = std::max(next, p.seq + 1);
  by_seq_.emplace(std::make_pair(p.traversal, p.seq), p.id);
  positions_[p.id] = PositionOf(p);
  const int64_t id = p.id;
  places_[id] = std::move(p);
}

Status Map::CheckUsable() const {
  if (compatible_) return Status::Ok();
  // A map that keeps its images can be moved to the running model without re-driving it.
  const std::string remedy = keep_images_ ? "serve it with that model, or move it to this one with `revisit map "
                                            "redescribe " + name_ + "` (it keeps its images)"
                                          : "serve it with that model or delete and re-upload it";
  return Status::Error(StatusCode::kFailedPrecondition, "map '" + name_ + "' was made by another model (" +
                                                            model_identity().substr(0, 12) + "…); " + remedy);
}

Status Map::CheckDim(size_t size) const {
  const int dim = this->dim();
  if (static_cast<int>(size) == dim) return Status::Ok();
  return Status::Error(StatusCode::kInvalidArgument, "descriptor has " + std::to_string(size) + " floats, map '" +
                                                         name_ + "' holds " + std::to_string(dim));
}

Status Map::CheckListed() const {
  if (!deleted_) return Status::Ok();
  return Status::Error(StatusCode::kNotFound, "map '" + name_ + "' was deleted");
}

Status Map::CheckRetry(const storage::PlaceRow& place, storage::PlaceRow* stored, bool* duplicate,
                       const std::vector<float>* descriptor) {
  *duplicate = false;
  if (place.seq < 0) return Status::Ok();
  storage::PlaceRow there;
  {
    std::shared_lock<std::shared_mutex> ml(mu_);
    auto it = by_seq_.find({place.traversal, place.seq});
    if (it == by_seq_.end()) return Status::Ok();
    there = places_.at(it->second);
  }
  const std::string where = "traversal '" + place.traversal + "' of map '" + name_ + "' already has seq " +
                            std::to_string(place.seq) + " (place " + std::to_string(there.id) + ", '" + there.name +
                            "')";
  if (there.image_sha256.empty()) {
    // Stored before image hashes were kept: the same bytes give the same descriptor (the map's
    // model is the running one), so the retry is recognised once it has been described.
    if (!descriptor) return Status::Ok();
    return CheckUnhashed(place, there, where, *descriptor, stored, duplicate);
  }
  if (there.image_sha256 == place.image_sha256) {
    *duplicate = true;
    *stored = there;
    return Status::Ok();
  }
  return Status::Error(StatusCode::kAlreadyExists, where + " from another image; upload this one under another seq");
}

Status Map::CheckUnhashed(const storage::PlaceRow& place, const storage::PlaceRow& there, const std::string& where,
                          const std::vector<float>& descriptor, storage::PlaceRow* stored, bool* duplicate) {
  const StatusOr<std::vector<float>> got = ctx_->db->GetDescriptor(there.id, dim());
  if (got.status().code() == StatusCode::kNotFound) return Status::Ok();  // deleted meanwhile: the seq is free again
  if (!got.ok()) return got.status();
  const std::vector<float>& old = *got;
  float diff = 0;
  for (size_t i = 0; i < old.size() && i < descriptor.size(); ++i)
    diff = std::max(diff, std::abs(old[i] - descriptor[i]));
  if (old.size() != descriptor.size() || diff > kSameDescriptor)
    return Status::Error(StatusCode::kAlreadyExists,
                         where + " from another image (its descriptor differs); upload this one under another seq");
  const bool hashed = ctx_->db->SetImageHash(there.id, place.image_sha256).ok();  // later retries need no inference
  {
    std::unique_lock<std::shared_mutex> ml(mu_);
    auto it = places_.find(there.id);
    // Deleted since it was looked up: not a duplicate of anything (and not re-created here).
    if (it == places_.end()) return Status::Ok();
    if (hashed) it->second.image_sha256 = place.image_sha256;
  }
  *duplicate = true;
  *stored = there;
  return Status::Ok();
}

void Map::ApplyAdded(std::vector<NewPlace> found, int64_t change) {
  // In id order (a place deleted since it was added is absent: its delete follows).
  std::sort(found.begin(), found.end(), [](const NewPlace& a, const NewPlace& b) { return a.place.id < b.place.id; });
  const bool with_rerank = serves_rerank();
  std::lock_guard<std::mutex> w(write_mu_);
  if (deleted_) return;
  for (auto& p : found) {
    {
      std::shared_lock<std::shared_mutex> ml(mu_);
      if (places_.count(p.place.id)) continue;  // read with the map already
    }
    if (compatible_) index_->Add(p.place.id, p.descriptor.data());
    std::unique_lock<std::shared_mutex> ml(mu_);
    if (p.second && with_rerank) rerank_.Put(p.place.id, *p.second);
    if (compatible_ && index_state_ == "empty") index_state_ = "built from uploads";
    InsertLocked(std::move(p.place));
  }
  last_change_ = change;
  dirty_ = true;
}

Status Map::ReserveImageBytes(size_t bytes) {
  const int64_t quota = ctx_->max_kept_image_bytes;
  if (!keep_images_ || quota <= 0) return Status::Ok();
  const int64_t want = static_cast<int64_t>(bytes);
  int64_t used = kept_image_bytes_.load();
  for (;;) {
    if (used < 0) {
      const StatusOr<storage::ImageTotals> images = ctx_->db->ImageStats(id_);
      if (!images.ok()) return images.status();
      const int64_t stored = images->bytes;
      // Another upload may have read (and reserved) first: only an unknown total is replaced.
      if (!kept_image_bytes_.compare_exchange_strong(used, stored)) continue;
      used = stored;
    }
    if (used + want > quota)
      return Status::Error(StatusCode::kResourceExhausted,
                           "map '" + name_ + "' keeps " + std::to_string(used) + " bytes of images; this one (" +
                               std::to_string(bytes) + " bytes) would pass its quota of " + std::to_string(quota) +
                               " (--max-kept-image-bytes): delete places first, or upload to another map");
    // Reserved before the write, so that concurrent uploads cannot pass the quota together.
    if (kept_image_bytes_.compare_exchange_weak(used, used + want)) return Status::Ok();
  }
}

void Map::ReleaseImageBytes(size_t bytes) {
  if (!keep_images_ || ctx_->max_kept_image_bytes <= 0) return;
  int64_t used = kept_image_bytes_.load();
  while (used >= 0 && !kept_image_bytes_.compare_exchange_weak(used, std::max<int64_t>(0, used - int64_t(bytes)))) {
  }
}

void Map::ApplyDeleted(const std::vector<int64_t>& ids, int64_t change) {
  kept_image_bytes_ = -1;  // read again: the deleted places' images are gone
  std::lock_guard<std::mutex> w(write_mu_);
  if (deleted_) return;
  const std::set<int64_t> gone(ids.begin(), ids.end());
  if (compatible_) index_->Remove([&](int64_t id) { return gone.count(id) > 0; });
  std::unique_lock<std::shared_mutex> ml(mu_);
  std::set<std::string> traversals;
  for (int64_t id : ids) {
    auto it = places_.find(id);
    if (it == places_.end()) continue;
    traversals.insert(it->second.traversal);
    auto bs = by_seq_.find({it->second.traversal, it->second.seq});
    if (bs != by_seq_.end() && bs->second == id) by_seq_.erase(bs);
    places_.erase(it);
    positions_.erase(id);
    rerank_.Erase(id);
  }
  // A traversal's next seq follows its last remaining place.
  for (const auto& traversal : traversals) {
    auto last = by_seq_.lower_bound({traversal, INT64_MAX});
    if (last != by_seq_.begin() && std::prev(last)->first.first == traversal)
      next_seq_[traversal] = std::prev(last)->first.second + 1;
    else
      next_seq_.erase(traversal);
  }
  last_change_ = change;
  dirty_ = true;
}

void Map::MarkDeleted() {
  std::lock_guard<std::mutex> w(write_mu_);  // no index save or re-describe switch half-way
  deleted_ = true;
}

bool Map::SaveIndex() {
  std::lock_guard<std::mutex> w(write_mu_);  // index rows and stored rows agree while saving
  if (deleted_ || !compatible_ || !dirty_.exchange(false)) return false;
  // Saving a forest of a million places takes seconds (docs/benchmarks.md): when it has only
  // gained places at its end since the saved blob, and not many, the blob is still good.
  constexpr size_t kUnsavedTail = 1000;
  const uint64_t generation = index_->generation();
  const size_t rows = index_->size();
  if (generation == saved_generation_ && rows >= saved_rows_ &&
      rows - saved_rows_ <= std::max(kUnsavedTail, saved_rows_ / 10))
    return false;
  storage::Database* db = ctx_->db;
  if (db->shared()) {
    // Another replica may have saved this map as of the same change: nothing to do.
    const StatusOr<int64_t> saved_change = db->IndexBlobChange(id_);
    if (saved_change.ok() && *saved_change > 0 && *saved_change >= last_change_) {
      saved_generation_ = generation;
      saved_rows_ = rows;
      return false;
    }
  }
  std::string blob;
  try {
    blob = index_->Serialize();
  } catch (const std::exception& e) {
    dirty_ = true;
    ctx_->log(LogLevel::kWarning, "map '" + name_ + "': cannot serialise index: " + e.what());
    return false;
  }
  Status s = db->SaveIndexBlob(id_, blob, last_change_);
  if (!s.ok() && s.code() == StatusCode::kAlreadyExists) {
    dirty_ = true;  // another replica is saving it now; checked again at the next save
    return false;
  }
  if (!s.ok()) {
    dirty_ = true;
    ctx_->log(LogLevel::kWarning, "map '" + name_ + "': cannot save index: " + s.message());
    return false;
  }
  saved_generation_ = generation;
  saved_rows_ = rows;
  return true;
}

Map::Summary Map::Summarize() const {
  std::shared_lock<std::shared_mutex> ml(mu_);
  // next_seq_ has one entry per traversal that holds places.
  return {name_, places_.size(), next_seq_.size(), index_->size(), compatible_.load(), dirty_.load()};
}

Status Map::Info(proto::MapInfoReply* out) const {
  const MapContext& ctx = *ctx_;
  // A read that fails is the reply (storage_error, unavailable), never zeros.
  storage::ImageTotals images;
  if (keep_images_) {
    StatusOr<storage::ImageTotals> got = ctx.db->ImageStats(id_);
    if (!got.ok()) return Status::Error(got.status().code(), "map '" + name_ + "': " + got.status().message());
    images = *got;
  }
  const StatusOr<std::vector<storage::TraversalCount>> traversals = ctx.db->Traversals(id_);
  if (!traversals.ok())
    return Status::Error(traversals.status().code(), "map '" + name_ + "': " + traversals.status().message());
  proto::MapInfoReply& r = *out;
  r = {};
  for (const auto& t : *traversals) r.traversals.push_back({t.name, t.places, t.first_seq, t.last_seq});
  std::shared_lock<std::shared_mutex> ml(mu_);
  r.name = name_;
  r.places = static_cast<int64_t>(places_.size());
  r.created_at = created_at_;
  r.model = {model_identity_, dim_, compatible_.load()};
  r.images = {keep_images_, images.count, images.bytes};
  r.rerank = {static_cast<int64_t>(rerank_.size()), ctx.rerank.dim,
              ctx.rerank.dim > 0 ? static_cast<int>(ctx.codec.stored_bytes()) : 0};
  r.redescribe = proto::RedescribeProgress{redescribe_state_.empty() ? "never" : redescribe_state_,
                                           redescribe_done_.load(), redescribe_total_.load()};
  // The checks a query visits now (the rule at this size under --checks 0), not the setting.
  r.index = {"flann_kdtree_forest", ctx.index_options.trees,
             index_->checks(),      static_cast<int64_t>(index_->size()),
             index_state_,          dirty_.load()};
  return Status::Ok();
}

}  // namespace revisit::server
