#include "server/map_registry.h"

#include <algorithm>
#include <iterator>

#include "proto/messages.h"

namespace revisit::server {

MapRegistry::MapRegistry(storage::Database* db, std::string model_identity, int dim, index::IndexOptions index_options,
                         std::function<void(LogLevel, const std::string&)> log, RerankSettings rerank,
                         int64_t max_kept_image_bytes)
    : db_(db), ctx_([&] {
        auto c = std::make_shared<MapContext>();
        c->db = db;
        c->rerank_tag = index::RerankTag(model_identity, rerank.layer, rerank.dim);
        c->codec = index::SecondStageCodec(
            rerank.dim, c->rerank_tag, rerank.projection, rerank.layer_dim,
            rerank.projection ? index::RerankTag(model_identity, rerank.layer_name, rerank.layer_dim) : 0);
        c->model_identity = std::move(model_identity);
        c->dim = dim;
        c->index_options = index_options;
        c->rerank = std::move(rerank);
        c->log = std::move(log);
        c->max_kept_image_bytes = max_kept_image_bytes;
        return c;
      }()) {}

MapRegistry::~MapRegistry() {
  StopFollowing();
  StopJobs();
}

// ---- Loading ----

Status MapRegistry::LoadAll() {
  std::lock_guard<std::mutex> lock(catchup_mu_);
  return LoadAllLocked();
}

Status MapRegistry::LoadAllLocked(std::set<std::string>* names) {
  // The change log's position first: whatever commits while the maps are read comes after it,
  // and applying a change twice changes nothing.
  const StatusOr<int64_t> latest = db_->LatestChange();
  if (!latest.ok()) return latest.status();
  const int64_t change = *latest;
  const StatusOr<std::vector<storage::MapRow>> rows = db_->ListMaps();
  if (!rows.ok()) return rows.status();  // not "no maps": ReloadAll would unlist every map
  for (const auto& row : *rows) {
    const Status s = LoadMap(row, change);
    if (!s.ok()) return s;
    if (names) names->insert(row.name);
  }
  applied_change_ = change;
  return Status::Ok();
}

Status MapRegistry::LoadMap(const storage::MapRow& row, int64_t change) {
  std::shared_ptr<Map> m;
  Status s = Map::Load(ctx_, row, change, &m);
  if (!s.ok()) return s;
  std::shared_ptr<Map> replaced;
  {
    std::unique_lock<std::shared_mutex> lock(mu_);
    auto& slot = maps_[row.name];
    replaced = std::move(slot);
    slot = std::move(m);
  }
  if (replaced) replaced->MarkDeleted();  // a writer that found it gives up (unknown_map)
  return Status::Ok();
}

// ---- Looking maps up ----

Status MapRegistry::Find(const std::string& name, bool need_compatible, std::shared_ptr<Map>* out) {
  {
    std::shared_lock<std::shared_mutex> lock(mu_);
    auto it = maps_.find(name);
    if (it == maps_.end()) return Status::Error(StatusCode::kNotFound, "no map named '" + name + "'");
    *out = it->second;
  }
  return need_compatible ? (*out)->CheckUsable() : Status::Ok();
}

std::vector<Map::Summary> MapRegistry::Summaries() {
  std::vector<std::shared_ptr<Map>> all;
  {
    std::shared_lock<std::shared_mutex> lock(mu_);
    for (auto& [n, m] : maps_) all.push_back(m);
  }
  std::vector<Map::Summary> out;
  for (auto& m : all) out.push_back(m->Summarize());
  return out;
}

size_t MapRegistry::map_count() {
  std::shared_lock<std::shared_mutex> lock(mu_);
  return maps_.size();
}

Status MapRegistry::Info(const std::string& name, proto::MapInfoReply* out) {
  std::shared_ptr<Map> m;
  Status s = Find(name, false, &m);
  return s.ok() ? m->Info(out) : s;
}

bool MapRegistry::KeepsImages(const std::string& map) {
  std::shared_ptr<Map> m;
  return Find(map, false, &m).ok() && m->keeps_images();
}

Status MapRegistry::CheckUsable(const std::string& name) {
  std::shared_ptr<Map> m;
  return Find(name, true, &m);
}

Status MapRegistry::Query(const std::string& map, const std::vector<float>& descriptor, const QuerySpec& spec,
                          std::vector<Candidate>* out, const std::vector<float>* rerank, bool* reranked,
                          std::optional<Confidence>* confidence) {
  std::shared_ptr<Map> m;
  Status s = Find(map, true, &m);
  return s.ok() ? m->Query(descriptor, spec, out, rerank, reranked, confidence) : s;
}

Status MapRegistry::QuerySequence(const std::string& map, const std::vector<SequenceFrame>& frames,
                                  const SequenceSpec& spec, SequenceAnswer* out) {
  std::shared_ptr<Map> m;
  Status s = Find(map, true, &m);
  return s.ok() ? m->QuerySequence(frames, spec, out) : s;
}

std::string MapRegistry::EncodeSecondStage(const index::QuantizedVector& q) const {
  return index::Encode(q, ctx_->rerank_tag);
}

bool MapRegistry::DecodeSecondStage(const std::string& bytes, index::QuantizedVector* out) const {
  return ctx_->rerank.dim > 0 && index::Decode(bytes, static_cast<size_t>(ctx_->rerank.dim), ctx_->rerank_tag, out);
}

// ---- Writing ----

Status MapRegistry::Create(const std::string& name, bool keep_images) {
  if (!proto::IsValidName(name))
    return Status::Error(StatusCode::kInvalidArgument,
                         "invalid map name '" + name + "' (1-64 characters of A-Z a-z 0-9 _ . -)");
  storage::MapRow row;
  Status s = db_->CreateMap(name, ctx_->model_identity, ctx_->dim, &row, keep_images);
  if (!s.ok()) return s;
  CatchUp().IgnoreError();  // lists it; a failure here is retried by the next CatchUp (the map is stored)
  return Status::Ok();
}

Status MapRegistry::Delete(const std::string& name) {
  std::shared_ptr<Map> m;
  Status s = Find(name, false, &m);
  if (s.ok()) s = db_->DeleteMap(name);
  if (!s.ok()) return s;
  CatchUp().IgnoreError();  // unlists it (a failure is retried by the next CatchUp)
  return Status::Ok();
}

Status MapRegistry::CheckRetry(const std::string& map, const storage::PlaceRow& place, storage::PlaceRow* stored,
                               bool* duplicate) {
  *duplicate = false;
  std::shared_ptr<Map> m;
  Status s = Find(map, true, &m);
  return s.ok() ? m->CheckRetry(place, stored, duplicate) : s;
}

Status MapRegistry::AddPlace(const std::string& map, storage::PlaceRow place, const std::vector<float>& descriptor,
                             storage::PlaceRow* stored, bool* duplicate, const std::string* image,
                             const std::vector<float>* rerank) {
  *duplicate = false;
  std::shared_ptr<Map> m;
  Status s = Find(map, true, &m);
  if (s.ok()) s = m->CheckDim(descriptor.size());
  if (s.ok() && !proto::IsValidName(place.traversal))
    s = Status::Error(StatusCode::kInvalidArgument, "invalid traversal name '" + place.traversal + "'");
  if (s.ok()) s = m->CheckListed();
  if (s.ok()) {
    place.map_id = m->id();
    s = m->CheckRetry(place, stored, duplicate, &descriptor);
  }
  if (!s.ok() || *duplicate) return s;
  const RerankSettings& settings = ctx_->rerank;
  std::optional<index::QuantizedVector> second;
  std::string second_bytes;
  if (settings.dim > 0 && rerank && rerank->size() == static_cast<size_t>(settings.dim)) {
    second = ctx_->codec.Place(rerank->data());
    second_bytes = ctx_->codec.Encode(*second);
  }
  // seq < 0: the database gives the next seq of the traversal. The database keeps one place
  // per (traversal, seq): a concurrent upload of the same place (on this server or another
  // replica) that committed first makes this one a retry, checked against it once applied.
  const std::string* kept = m->keeps_images() ? image : nullptr;
  if (kept) {
    if (s = m->ReserveImageBytes(kept->size()); !s.ok()) return s;
  }
  if (!settings.serve) second.reset();
  PendingCommit c{&place,  &descriptor, m->dim(), kept, second_bytes.empty() ? nullptr : &second_bytes,
                  &second, {},          false,    {}};
  s = Commit(&c);
  if (!s.ok() && kept) m->ReleaseImageBytes(kept->size());
  if (!s.ok() && s.code() == StatusCode::kAlreadyExists) {
    CatchUp().IgnoreError();  // the retry rule below reads what it could apply
    Status retry = m->CheckRetry(place, stored, duplicate, &descriptor);
    if (!retry.ok() || *duplicate) return retry;
  }
  if (!s.ok())
    return s.code() == StatusCode::kNotFound ? Status::Error(StatusCode::kNotFound, "map '" + map + "' was deleted") : s;
  *stored = place;
  return Status::Ok();
}

Status MapRegistry::Commit(PendingCommit* c) {
  std::unique_lock<std::mutex> lock(commit_mu_);
  commits_.push_back(c);
  while (!c->done && c != commits_.front()) c->cv.wait(lock);
  if (c->done) return c->status;  // written by the group of an upload ahead of it
  // At the front: this upload and those queued behind it (with the same descriptor size) are
  // one group. The queue keeps them until they are answered, so that the next group waits.
  std::vector<PendingCommit*> group;
  for (PendingCommit* q : commits_) {
    if (group.size() == kMaxCommitGroup || q->dim != c->dim) break;
    group.push_back(q);
  }
  lock.unlock();
  // Each member's answer until WriteGroup gives it its own. Whatever throws below (bad_alloc
  // copying the group or rebuilding an index) must not leave the queue's front dangling: every
  // member is still answered, and the uploads behind them still get their turn.
  for (PendingCommit* g : group) g->status = Status::Error(StatusCode::kFailed, "the upload was not written");
  try {
    WriteGroup(group);
    bool any = false;
    {
      std::lock_guard<std::mutex> pending(pending_mu_);
      for (PendingCommit* g : group) {
        if (!g->status.ok()) continue;
        pending_[g->place->id] = NewPlace{*g->place, *g->descriptor, std::move(*g->second)};
        any = true;
      }
    }
    // Searchable before the clients hear of them. The places are committed either way: should
    // the change log not be readable now, the next CatchUp (the next write, or the follower)
    // applies them.
    if (any && CatchUp().ok()) {
      // Applied through their changes, by this CatchUp or by another one that read them first:
      // entries left behind (the other read them from the database) are dropped.
      std::lock_guard<std::mutex> pending(pending_mu_);
      for (PendingCommit* g : group)
        if (g->status.ok()) pending_.erase(g->place->id);
    }
  } catch (const std::exception& e) {
    // A member already written keeps its ok (the next CatchUp applies it); the others say why.
    for (PendingCommit* g : group)
      if (!g->status.ok())
        g->status = Status::Error(StatusCode::kFailed, std::string("writing the upload: ") + e.what());
  }
  lock.lock();
  for (PendingCommit* g : group) {
    commits_.pop_front();  // the group is the queue's front, in order
    g->done = true;
    if (g != c) g->cv.notify_one();
  }
  if (!commits_.empty()) commits_.front()->cv.notify_one();
  return c->status;
}

void MapRegistry::WriteGroup(const std::vector<PendingCommit*>& group) {
  if (group.size() > 1) {
    std::vector<storage::PlaceRow> places;
    std::vector<float> descriptors;
    std::vector<std::string> seconds, images;
    bool any_image = false;
    for (const PendingCommit* g : group) {
      places.push_back(*g->place);
      descriptors.insert(descriptors.end(), g->descriptor->begin(), g->descriptor->end());
      seconds.push_back(g->second_bytes ? *g->second_bytes : std::string());
      images.push_back(g->image ? *g->image : std::string());
      any_image = any_image || g->image;
    }
    const Status s = db_->AddPlaces(&places, descriptors.data(), group.front()->dim, &seconds,
                                    any_image ? &images : nullptr);
    if (s.ok()) {
      for (size_t i = 0; i < group.size(); ++i) {
        *group[i]->place = places[i];
        group[i]->status = Status::Ok();
      }
      return;
    }
    // One place the database refuses (a seq another upload took, a map deleted meanwhile) rolls
    // the whole group back: each is written alone below, for its own answer. A failure of the
    // database itself is every member's answer: a COMMIT cut off by a lost connection may have
    // committed, and writing the places again would store those without a seq twice.
    if (s.code() != StatusCode::kAlreadyExists && s.code() != StatusCode::kNotFound &&
        s.code() != StatusCode::kInvalidArgument && s.code() != StatusCode::kResourceExhausted) {
      for (PendingCommit* g : group) g->status = s;
      return;
    }
  }
  for (PendingCommit* g : group)
    g->status = db_->AddPlace(g->place, g->descriptor->data(), g->dim, g->image, g->second_bytes);
}

Status MapRegistry::DeletePlaces(const std::string& map, const std::string& traversal, std::optional<int64_t> seq,
                                 int64_t* deleted, std::optional<std::string>* unmatched) {
  *deleted = 0;
  unmatched->reset();
  std::shared_ptr<Map> m;
  Status s = Find(map, false, &m);
  if (s.ok()) s = m->CheckListed();
  if (!s.ok()) return s;
  std::vector<int64_t> ids;
  s = db_->DeletePlaces(m->id(), traversal, seq, &ids);
  if (!s.ok() && s.code() == StatusCode::kNotFound) {
    // The database's "no traversal named 't'" or "traversal 't' has no place at seq 9".
    *unmatched = "map '" + map + "': " + s.message();
    return Status::Ok();
  }
  if (!s.ok()) return s;
  CatchUp().IgnoreError();  // takes them out of the index (a failure is retried by the next CatchUp)
  *deleted = static_cast<int64_t>(ids.size());
  ctx_->log(LogLevel::kInfo, "map '" + map + "': deleted " + std::to_string(ids.size()) + " place(s) of traversal '" +
                                 traversal + "'" + (seq ? " at seq " + std::to_string(*seq) : std::string()));
  return Status::Ok();
}

int MapRegistry::SaveDirtyIndexes() {
  std::vector<std::shared_ptr<Map>> all;
  {
    std::shared_lock<std::shared_mutex> lock(mu_);
    for (auto& [n, m] : maps_) all.push_back(m);
  }
  int saved = 0;
  for (auto& m : all) saved += m->SaveIndex() ? 1 : 0;
  return saved;
}

// ---- Re-describing ----

void MapRegistry::StopJobs() {
  stopping_jobs_ = true;
  std::vector<std::unique_ptr<Job>> jobs;
  {
    std::lock_guard<std::mutex> lock(jobs_mu_);
    jobs.swap(jobs_);
  }
  for (auto& job : jobs) job->thread.join();
}

void MapRegistry::JoinFinishedJobs() {
  std::vector<std::unique_ptr<Job>> finished;
  {
    std::lock_guard<std::mutex> lock(jobs_mu_);
    auto done = std::stable_partition(jobs_.begin(), jobs_.end(), [](const auto& job) { return !job->done; });
    std::move(done, jobs_.end(), std::back_inserter(finished));
    jobs_.erase(done, jobs_.end());
  }
  for (auto& job : finished) job->thread.join();
}

size_t MapRegistry::job_threads(size_t* running) {
  std::lock_guard<std::mutex> lock(jobs_mu_);
  if (running)
    *running =
        static_cast<size_t>(std::count_if(jobs_.begin(), jobs_.end(), [](const auto& job) { return !job->done; }));
  return jobs_.size();
}

Status MapRegistry::Redescribe(const std::string& map, DescribeFn describe, int64_t* total) {
  JoinFinishedJobs();
  std::shared_ptr<Map> m;
  Status s = Find(map, false, &m);
  if (!s.ok()) return s;
  s = m->BeginRedescribe(total, stopping_jobs_);
  if (!s.ok()) return s;
  auto job = std::make_unique<Job>();
  Job* self = job.get();
  std::lock_guard<std::mutex> lock(jobs_mu_);
  job->thread = std::thread([this, self, m, describe = std::move(describe)] {
    // The change it logged (the switch made here); a failure is retried by the next CatchUp.
    if (m->RunRedescribe(describe, stopping_jobs_)) CatchUp().IgnoreError();
    self->done = true;
  });
  jobs_.push_back(std::move(job));
  return Status::Ok();
}

// ---- Following the change log ----

std::shared_ptr<Map> MapRegistry::Listed(const std::string& name, int64_t id) {
  std::shared_lock<std::shared_mutex> lock(mu_);
  auto it = maps_.find(name);
  if (it == maps_.end() || it->second->id() != id) return nullptr;
  return it->second;
}

void MapRegistry::Unlist(const std::shared_ptr<Map>& m) {
  m->MarkDeleted();
  std::unique_lock<std::shared_mutex> lock(mu_);
  auto it = maps_.find(m->name());
  if (it != maps_.end() && it->second == m) maps_.erase(it);
}

Status MapRegistry::CatchUp() {
  std::lock_guard<std::mutex> lock(catchup_mu_);
  constexpr size_t kPage = 4096;
  // A reload that failed is tried again first, whatever the log says now.
  if (reload_pending_) return ReloadAll();
  for (;;) {
    const StatusOr<std::vector<storage::Change>> changes = db_->ChangesSince(applied_change_, kPage);
    if (changes.status().code() == StatusCode::kNotFound) {
      // The log no longer reaches back to what this server applied (pruned): read everything again.
      ctx_->log(LogLevel::kWarning, "the change log was pruned past this server's position; reloading every map");
      return ReloadAll();
    }
    if (!changes.ok()) return changes.status();
    if (changes->empty()) return Status::Ok();
    const Status s = ApplyChanges(*changes);
    if (!s.ok()) return s;
    if (changes->size() < kPage) return Status::Ok();
  }
}

Status MapRegistry::ReloadAll() {
  // Each map read again replaces its listed state (LoadMap); those no longer stored are unlisted
  // after, and only once every map was read. Should reading fail (the list of maps or any map),
  // nothing is unlisted, queries are answered from what is listed, and the next CatchUp (the
  // follower's next poll, or the next write) reloads again: reload_pending_ stays set until a
  // reload succeeds.
  reload_pending_ = true;
  std::set<std::string> stored;
  Status s = LoadAllLocked(&stored);
  if (!s.ok())
    return Status::Error(s.code(),
                         "cannot reload the maps (those listed are kept; retried at the next catch-up): " + s.message());
  reload_pending_ = false;
  std::vector<std::shared_ptr<Map>> gone;
  {
    std::shared_lock<std::shared_mutex> lock(mu_);
    for (auto& [name, m] : maps_)
      if (!stored.count(name)) gone.push_back(m);
  }
  for (auto& m : gone) Unlist(m);
  return Status::Ok();
}

Status MapRegistry::ApplyChanges(const std::vector<storage::Change>& changes) {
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
          Status s = ApplyPlacesAdded(m, ids, last);
          if (!s.ok()) return s;
        } else {
          m->ApplyDeleted(ids, last);
        }
      }
      applied_change_ = last;
      i = j;
      continue;
    }
    if (c.kind == ChangeKind::kMapDeleted) {
      if (auto m = Listed(c.map_name, c.map_id)) Unlist(m);
    } else {  // created or re-described: read it from the database as it is now
      const StatusOr<storage::MapRow> got = db_->GetMap(c.map_name);
      if (!got.ok() && got.status().code() != StatusCode::kNotFound) return got.status();
      const storage::MapRow row = got.ok() ? *got : storage::MapRow{};
      auto m = Listed(c.map_name, c.map_id);
      // Gone again or replaced by a later map of that name: later changes say so.
      const bool current = got.ok() && row.id == c.map_id;
      const bool switched_here = c.kind == ChangeKind::kMapRedescribed && m && m->compatible() &&
                                 m->model_identity() == row.model_identity;  // this server's job did it
      if (current && (c.kind == ChangeKind::kMapCreated ? !m : !switched_here)) {
        const StatusOr<int64_t> latest = db_->LatestChange();
        const int64_t at = latest.ok() ? *latest : c.id;
        const Status s = LoadMap(row, std::max(at, c.id));
        if (!s.ok()) return s;
      }
    }
    applied_change_ = c.id;
    ++i;
  }
  return Status::Ok();
}

Status MapRegistry::ApplyPlacesAdded(const std::shared_ptr<Map>& m, const std::vector<int64_t>& ids, int64_t change) {
  // What this server stored itself is in pending_; the rest is read from the database.
  std::vector<NewPlace> found;
  std::vector<int64_t> missing;
  {
    std::lock_guard<std::mutex> lock(pending_mu_);
    for (int64_t id : ids) {
      auto it = pending_.find(id);
      if (it == pending_.end() || it->second.place.map_id != m->id()) {
        missing.push_back(id);
        continue;
      }
      found.push_back(std::move(it->second));
      pending_.erase(it);
    }
  }
  if (!missing.empty()) {
    const int dim = m->dim();
    StatusOr<storage::PlaceRows> read = db_->GetPlaces(m->id(), missing, dim, m->serves_rerank());
    if (!read.ok()) {
      std::lock_guard<std::mutex> lock(pending_mu_);  // put back what was taken, for the next try
      for (auto& p : found) pending_[p.place.id] = std::move(p);
      return Status::Error(read.status().code(), "map '" + m->name() + "': " + read.status().message());
    }
    std::vector<storage::PlaceRow>& places = read->places;
    const std::vector<float>& rows = read->descriptors;
    const std::vector<std::string>& seconds = read->rerank;
    for (size_t i = 0; i < places.size(); ++i) {
      NewPlace p{std::move(places[i]), std::vector<float>(rows.begin() + i * dim, rows.begin() + (i + 1) * dim),
                 std::nullopt};
      index::QuantizedVector q;
      if (i < seconds.size() && !seconds[i].empty() &&
          (ctx_->codec.Decode(seconds[i], &q) || (ctx_->rerank.convert && ctx_->codec.Convert(seconds[i], &q))))
        p.second = std::move(q);
      found.push_back(std::move(p));
    }
  }
  m->ApplyAdded(std::move(found), change);
  return Status::Ok();
}

void MapRegistry::Follow(int poll_ms) {
  StopFollowing();
  stop_following_ = false;
  follower_ = std::thread([this, poll_ms] {
    std::string reported;
    while (!stop_following_) {
      db_->WaitForChanges(poll_ms);
      if (stop_following_) break;
      const Status s = CatchUp();
      if (!s.ok()) {
        if (s.message() != reported) ctx_->log(LogLevel::kWarning, "cannot follow the database's changes: " + s.message());
        reported = s.message();
      } else if (!reported.empty()) {
        ctx_->log(LogLevel::kInfo, "following the database's changes again");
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
  if (!s.ok()) ctx_->log(LogLevel::kWarning, "cannot prune the change log: " + s.message());
}

}  // namespace revisit::server
