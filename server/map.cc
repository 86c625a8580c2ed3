#include "server/map.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <future>
#include <set>

#include "index/sequence.h"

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

// Great-circle distance in metres (haversine, mean Earth radius).
double Haversine(double lat1, double lon1, double lat2, double lon2) {
  constexpr double kRad = M_PI / 180, kEarth = 6371008.8;
  const double dlat = (lat2 - lat1) * kRad, dlon = (lon2 - lon1) * kRad;
  const double h = std::sin(dlat / 2) * std::sin(dlat / 2) +
                   std::cos(lat1 * kRad) * std::cos(lat2 * kRad) * std::sin(dlon / 2) * std::sin(dlon / 2);
  return 2 * kEarth * std::asin(std::min(1.0, std::sqrt(h)));
}

std::string SecondsSince(std::chrono::steady_clock::time_point t) {
  return std::to_string(std::chrono::duration<double>(std::chrono::steady_clock::now() - t).count()).substr(0, 5);
}

}  // namespace

nlohmann::json PlaceJson(const storage::PlaceRow& p) {
  nlohmann::json meta = nlohmann::json::parse(p.meta_json, nullptr, false);
  if (meta.is_discarded()) meta = nlohmann::json::object();
  nlohmann::json j = {{"place_id", p.id}, {"traversal", p.traversal}, {"seq", p.seq}, {"name", p.name}, {"meta", meta}};
  if (p.timestamp) j["timestamp"] = *p.timestamp;
  return j;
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
      index_(std::make_unique<index::PlaceIndex>(row.dim, ctx_->index_options)) {}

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
  std::vector<storage::PlaceRow> places;
  std::vector<float> rows;
  std::vector<std::string> rerank;  // each place's second-stage data (with a model that has a second stage)
  Status s = ctx.db->LoadPlaces(row.id, &places, &rows, row.dim, m->serves_rerank() ? &rerank : nullptr);
  if (!s.ok()) return Status::Error(s.code(), "map '" + row.name + "': " + s.message());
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
      storage::IndexBlob blob;
      Status bs = ctx.db->LoadIndexBlob(row.id, &blob);
      if (!bs.ok())
        r.why = bs.code() == StatusCode::kNotFound ? "no saved index" : bs.message();
      else {
        const Status st = m->index_->Load(blob.data, ids, &rows, &r.saved_rows);
        r.ok = st.ok();
        r.why = st.message();
      }
      r.seconds = SecondsSince(t);
      return r;
    });
  }
  // Not listed yet: nobody else sees the map, the lock is taken for form's sake.
  {
    std::unique_lock<std::shared_mutex> ml(m->mu_);
    m->places_.reserve(places.size());
    m->positions_.reserve(places.size());
    size_t unreadable = 0;  // rerank data of another size (a model whose second stage changed)
    for (size_t i = 0; i < rerank.size(); ++i) {
      if (rerank[i].empty()) continue;
      index::QuantizedVector q;
      if (index::Decode(rerank[i], static_cast<size_t>(ctx.rerank.dim), ctx.rerank_tag, &q))
        m->rerank_.emplace(places[i].id, std::move(q));
      else
        ++unreadable;
      std::string().swap(rerank[i]);
    }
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
  std::vector<float> old;
  Status s = ctx_->db->GetDescriptor(there.id, dim(), &old);
  if (s.code() == StatusCode::kNotFound) return Status::Ok();  // deleted meanwhile: the seq is free again
  if (!s.ok()) return s;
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

namespace {

// How one frame's distances become the z-scores a sequence is aligned on. A frame with its
// second stage (and a shortlist whose places all have one) is scored as a re-ranked query scores
// its shortlist: both distances z-scored over the frame's shortlist, fused with the model's
// weight (index/rerank.h). Any other frame: its 128-d distance z-scored against a sample of the
// map's places.
struct FrameScale {
  bool fused = false;
  index::FusedScale scale;  // fused: over the shortlist; otherwise only its first stage is used
  const index::QuantizedVector* second = nullptr;  // the frame's second stage (fused only)

  float Z(float d1) const { return (d1 - scale.mean1) / scale.deviation1; }
  float Z(float d1, float d2) const { return scale(d1, d2); }
};

// index/confidence.h's features of a ranked list: scores best first, each with its place.
index::ConfidenceFeatures FeaturesOf(const std::vector<float>& scores, const std::vector<const storage::PlaceRow*>& p) {
  std::vector<int64_t> seqs;
  std::vector<bool> same;
  for (const auto* place : p) {
    seqs.push_back(place->seq);
    same.push_back(place->traversal == p.front()->traversal);
  }
  return index::ConfidenceOf(scores, seqs, same);
}

index::ConfidenceFeatures SequenceConfidenceFeatures(const std::vector<SequenceCandidate>& ranked) {
  std::vector<float> scores;
  std::vector<const storage::PlaceRow*> places;
  for (const auto& c : ranked) {
    scores.push_back(c.score);
    places.push_back(&c.place);
  }
  return FeaturesOf(scores, places);
}

}  // namespace

std::function<bool(int64_t)> Map::PlaceFilter(const PlaceFilters& spec) const {
  const auto& exclude = spec.exclude_traversals;
  const auto& only = spec.traversals;
  if (exclude.empty() && only.empty() && !spec.near && !spec.time_from && !spec.time_to) return {};
  // Called with mu_ held (shared) for as long as the filter is used.
  return [this, excluded = std::set<std::string>(exclude.begin(), exclude.end()),
          included = std::set<std::string>(only.begin(), only.end()), near = spec.near, from = spec.time_from,
          to = spec.time_to](int64_t id) {
    auto it = places_.find(id);
    if (it == places_.end()) return false;
    const storage::PlaceRow& p = it->second;
    if (excluded.count(p.traversal) || (!included.empty() && !included.count(p.traversal))) return false;
    if (from || to) {
      if (!p.timestamp || (from && *p.timestamp < *from) || (to && *p.timestamp > *to)) return false;
    }
    if (near) {
      auto pos = positions_.find(id);
      if (pos == positions_.end()) return false;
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

Status Map::Query(const std::vector<float>& descriptor, const QuerySpec& spec, std::vector<Candidate>* out,
                  const std::vector<float>* rerank, bool* reranked, std::optional<Confidence>* confidence) const {
  if (reranked) *reranked = false;
  Status s = CheckUsable();
  if (s.ok()) s = CheckDim(descriptor.size());
  if (!s.ok()) return s;
  const RerankSettings& settings = ctx_->rerank;
  // The map's shared lock is held for the whole search: the filter reads its place table.
  std::shared_lock<std::shared_mutex> ml(mu_);
  const bool second = spec.rerank && settings.dim > 0 && settings.serve && rerank &&
                      rerank->size() == static_cast<size_t>(settings.dim) && !rerank_.empty();
  const int shortlist = spec.shortlist > 0 ? spec.shortlist : settings.shortlist;
  const int wanted = second ? std::max(spec.k, shortlist) : spec.k;
  const auto keep = PlaceFilter(spec.filters);
  std::vector<index::Neighbor> nn = index_->Search(descriptor.data(), wanted, keep, spec.max_distance);
  // A place an upload has put in the index but not yet in the tables (it takes the map's lock
  // after the index's) is not answered.
  nn.erase(std::remove_if(nn.begin(), nn.end(), [&](const index::Neighbor& n) { return !places_.count(n.id); }),
           nn.end());
  // Re-ranked only when every shortlisted place has its second-stage vector (a map filled
  // partly before the model had a second stage answers single-stage).
  std::vector<float> first, other;
  first.reserve(nn.size());
  for (const auto& n : nn) first.push_back(n.distance);
  if (second) {
    other.reserve(nn.size());
    for (const auto& n : nn) {
      auto it = rerank_.find(n.id);
      if (it == rerank_.end()) break;
      other.push_back(index::Distance(rerank->data(), it->second));
    }
  }
  // Best first by the score that ranks them; only the k kept become candidates.
  const index::Reranking ranked = index::Rerank(first, other, settings.weight);
  out->clear();
  for (size_t i : ranked.order) {
    if (out->size() == static_cast<size_t>(spec.k)) break;
    out->push_back({places_.at(nn[i].id), nn[i].distance, ranked.scores[i]});
  }
  if (reranked) *reranked = ranked.reranked;
  // Calibrated on re-ranked answers of the server's shortlist (not a longer one: its z-scores
  // differ), from the whole re-ranked list.
  if (confidence) {
    confidence->reset();
    if (ranked.reranked && ctx_->rerank.confidence_single && wanted == settings.shortlist) {
      std::vector<float> scores;
      std::vector<const storage::PlaceRow*> ps;
      for (size_t i : ranked.order) {
        scores.push_back(ranked.scores[i]);
        ps.push_back(&places_.at(nn[i].id));
      }
      const float p = ctx_->rerank.confidence_single->Probability(FeaturesOf(scores, ps));
      *confidence = Confidence{p, p >= ctx_->rerank.confidence_single->accept};
    }
  }
  return Status::Ok();
}

Status Map::QuerySequence(const std::vector<SequenceFrame>& frames, const SequenceSpec& spec,
                          SequenceAnswer* answer) const {
  Status s = CheckUsable();
  if (!s.ok()) return s;
  for (const auto& f : frames) {
    s = CheckDim(f.descriptor.size());
    if (!s.ok()) return s;
  }
  *answer = SequenceAnswer{};
  std::vector<SequenceCandidate>* out = &answer->candidates;
  const int n = static_cast<int>(frames.size());
  if (n == 0) return Status::Ok();
  std::shared_lock<std::shared_mutex> ml(mu_);
  const auto keep = PlaceFilter(spec.filters);
  const std::vector<double> velocities = index::VelocityGrid(n, spec.min_velocity, spec.max_velocity);
  // Slots between a frame's place and the window's end at the fastest velocity, plus one for
  // a deleted place next to the path.
  const int64_t reach = static_cast<int64_t>(std::ceil(spec.max_velocity * (n - 1))) + 1;
  const RerankSettings& rr = ctx_->rerank;
  const bool two_stages = rr.dim > 0 && rr.serve && !rerank_.empty();
  const float weight = rr.weight;

  // Each frame's shortlist: it normalises the frame and seeds the alignment (each of its places
  // puts the window's end where the velocity range says, below). The work is bounded: each seed
  // adds at most reach + 1 ends, each scored at every velocity over every frame, so at most
  // kMaxSequenceSteps / ((reach + 1) * velocities * frames) seeds are kept, the nearest first.
  std::vector<FrameScale> scale(n);
  struct Hit {
    float z;
    int64_t id;
    int frame;
    bool operator<(const Hit& o) const { return z < o.z || (z == o.z && id < o.id); }
  };
  std::vector<Hit> hits;
  for (int f = 0; f < n; ++f) {
    FrameScale& sc = scale[f];
    std::vector<index::Neighbor> nb = index_->Search(frames[f].descriptor.data(), spec.shortlist, keep);
    nb.erase(std::remove_if(nb.begin(), nb.end(), [&](const index::Neighbor& x) { return !places_.count(x.id); }),
             nb.end());
    std::vector<float> d1, d2;
    sc.fused = two_stages && frames[f].second && frames[f].second->code.size() == static_cast<size_t>(rr.dim) &&
               nb.size() >= 2;
    if (sc.fused) {
      sc.second = &*frames[f].second;
      for (const auto& x : nb) {
        auto it = rerank_.find(x.id);
        if (it == rerank_.end()) break;
        d1.push_back(x.distance);
        d2.push_back(index::Distance(*sc.second, it->second));
      }
      sc.fused = d2.size() == nb.size();
    }
    if (sc.fused) {
      sc.scale = index::FusedScale::Over(d1, d2, weight);
      for (size_t j = 0; j < nb.size(); ++j) hits.push_back({sc.Z(d1[j], d2[j]), nb[j].id, f});
      ++answer->fused_frames;
    } else {
      sc.second = nullptr;
      index::MeanDeviation(index_->SampleDistances(frames[f].descriptor.data(), kNormalisationSample),
                           &sc.scale.mean1, &sc.scale.deviation1);
      for (const auto& x : nb) hits.push_back({sc.Z(x.distance), x.id, f});
    }
  }
  const double per_seed = double(reach + 1) * velocities.size() * n;
  const double values_per_seed = double(2 * reach + 1) * n *
                                 double(frames.front().descriptor.size() + (answer->fused_frames > 0 ? rr.dim : 0));
  const size_t max_seeds = std::max<size_t>(
      8, static_cast<size_t>(std::min(kMaxSequenceSteps / per_seed, kMaxSequenceValues / values_per_seed)));
  if (hits.size() > max_seeds) {
    std::partial_sort(hits.begin(), hits.begin() + static_cast<std::ptrdiff_t>(max_seeds), hits.end());
    hits.resize(max_seeds);
  }
  // Frame f at seq s puts the window's end at s + v (n - 1 - f) for a velocity v of the range,
  // one place more either way for rounding and for a deleted place's neighbour.
  std::map<std::string, std::vector<std::pair<int64_t, int64_t>>> seeds;  // end ranges by traversal
  for (const Hit& h : hits) {
    const storage::PlaceRow& p = places_.at(h.id);
    const double behind = n - 1 - h.frame;
    seeds[p.traversal].push_back({p.seq + static_cast<int64_t>(std::floor(spec.min_velocity * behind)) - 1,
                                  p.seq + static_cast<int64_t>(std::ceil(spec.max_velocity * behind)) + 1});
  }

  std::vector<index::SequenceMatch> matches;
  std::vector<float> z, raw;
  for (auto& [traversal, ends] : seeds) {
    std::sort(ends.begin(), ends.end());
    const int64_t first_seq = by_seq_.lower_bound({traversal, INT64_MIN})->first.second;
    size_t i = 0;
    while (i < ends.size()) {
      // Merge overlapping end ranges into [a, b].
      const int64_t a = ends[i].first;
      int64_t b = ends[i].second;
      while (++i < ends.size() && ends[i].first <= b + 1) b = std::max(b, ends[i].second);
      // The span reaches back far enough that no path from an end in [a, b] leaves it inside
      // the traversal.
      const int64_t lo = std::max(first_seq, a - reach);
      const int slots = static_cast<int>(b - lo + 1);
      std::vector<int64_t> ids, id_of_slot(slots, -1);
      std::vector<int> slot_of;
      std::vector<const index::QuantizedVector*> second_of;
      for (auto it = by_seq_.lower_bound({traversal, lo});
           it != by_seq_.end() && it->first.first == traversal && it->first.second <= b; ++it) {
        ids.push_back(it->second);
        slot_of.push_back(static_cast<int>(it->first.second - lo));
        id_of_slot[slot_of.back()] = it->second;
        auto r = two_stages ? rerank_.find(it->second) : rerank_.end();
        second_of.push_back(r == rerank_.end() ? nullptr : &r->second);
      }
      z.assign(static_cast<size_t>(n) * slots, NAN);
      raw.assign(ids.size(), NAN);
      std::vector<float> newest(slots, NAN);
      for (int f = 0; f < n; ++f) {
        const FrameScale& sc = scale[f];
        index_->DistancesTo(frames[f].descriptor.data(), ids, raw.data());
        for (size_t j = 0; j < ids.size(); ++j) {
          // A place without a second stage (stored before the model had one) counts by its 128-d alone.
          z[static_cast<size_t>(f) * slots + slot_of[j]] =
              sc.fused && second_of[j] ? sc.Z(raw[j], index::Distance(*sc.second, *second_of[j])) : sc.Z(raw[j]);
          if (f == n - 1) newest[slot_of[j]] = raw[j];
        }
      }
      matches.clear();
      index::ScoreSequenceEnds(z, n, slots, static_cast<int>(a - lo), slots, velocities, &matches, spec.velocity_prior);
      for (const auto& mt : matches) {
        const int64_t id = id_of_slot[mt.end_slot];
        auto it = places_.find(id);
        if (it == places_.end() || (keep && !keep(id))) continue;
        out->push_back({it->second, newest[mt.end_slot], mt.score, mt.velocity, mt.frames_matched});
      }
    }
  }
  std::sort(out->begin(), out->end(), [](const SequenceCandidate& x, const SequenceCandidate& y) {
    if (x.score != y.score) return x.score < y.score;
    if (x.distance != y.distance) return x.distance < y.distance;
    return x.place.id < y.place.id;
  });
  // The confidence is calibrated on windows scored over both stages, from every end scored.
  if (const auto& model = ctx_->rerank.confidence_sequence; model && answer->fused_frames == n && !out->empty()) {
    const float p = model->Probability(SequenceConfidenceFeatures(*out));
    answer->confidence = Confidence{p, p >= model->accept};
  }
  if (out->size() > static_cast<size_t>(spec.k)) out->resize(static_cast<size_t>(spec.k));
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
    if (p.second && with_rerank) rerank_[p.place.id] = std::move(*p.second);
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
      int64_t count = 0, stored = 0;
      if (Status s = ctx_->db->ImageStats(id_, &count, &stored); !s.ok()) return s;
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
    rerank_.erase(id);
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
    int64_t saved_change = 0;
    if (db->IndexBlobChange(id_, &saved_change).ok() && saved_change > 0 && saved_change >= last_change_) {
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

Status Map::BeginRedescribe(int64_t* total, const std::atomic<bool>& stop) {
  if (!keep_images_)
    return Status::Error(StatusCode::kInvalidArgument, "map '" + name_ +
                                                           "' was not created with keep_images, so its images are "
                                                           "gone; re-upload its folders into a new map");
  if (compatible_)
    return Status::Error(StatusCode::kInvalidArgument, "map '" + name_ + "' is already described by the running model");
  if (stop) return Status::Error(StatusCode::kCancelled, "server is shutting down");
  if (redescribing_.exchange(true))
    return Status::Error(StatusCode::kInvalidArgument,
                         "map '" + name_ + "' is being re-described already (see map_info)");
  int64_t count = 0, bytes = 0;
  Status s = ctx_->db->ImageStats(id_, &count, &bytes);
  if (!s.ok()) {
    redescribing_ = false;
    return s;
  }
  *total = count;
  redescribe_total_ = count;
  redescribe_done_ = 0;
  {
    std::unique_lock<std::shared_mutex> ml(mu_);
    redescribe_state_ = "running";
  }
  ctx_->log(LogLevel::kInfo,
            "map '" + name_ + "': re-describing " + std::to_string(count) + " kept images with the running model");
  return Status::Ok();
}

namespace {

// The re-describe state reaches every client that may read the map (map_info): the database's
// own words (its file, host, user) go to the log, not there.
std::string ForClients(const Status& s) {
  if (s.code() != StatusCode::kStorageError && s.code() != StatusCode::kUnavailable) return s.message();
  return s.code() == StatusCode::kUnavailable ? "the database could not be reached (the server's log says why)"
                                            : "the database failed (the server's log says why)";
}

}  // namespace

bool Map::RunRedescribe(const DescribeFn& describe, const std::atomic<bool>& stop) {
  const MapContext& ctx = *ctx_;
  auto finish = [&](const std::string& state) {
    {
      std::unique_lock<std::shared_mutex> ml(mu_);
      redescribe_state_ = state;
    }
    redescribing_ = false;
    ctx.log(LogLevel::kWarning, "map '" + name_ + "': re-describe " + state);
    return false;
  };
  auto fail = [&](const Status& s) {
    if (ForClients(s) != s.message()) ctx.log(LogLevel::kWarning, "map '" + name_ + "': re-describe: " + s.message());
    return finish("failed: " + ForClients(s) + " (nothing was changed)");
  };
  const int dim = ctx.dim;
  std::vector<int64_t> ids;
  std::vector<float> rows;
  std::vector<std::string> seconds;  // per id, encoded (index/rerank.h); empty: none
  Status s = ctx.db->ForEachImage(id_, [&](int64_t id, const std::string& image) {
    if (stop || deleted_) return Status::Error(StatusCode::kCancelled, "stopped");
    std::vector<float> d, second;
    std::string why;
    if (!describe(image, &d, &second, &why))
      return Status::Error(StatusCode::kFailed, "place " + std::to_string(id) + ": " + why);
    if (static_cast<int>(d.size()) != dim) return Status::Error(StatusCode::kFailed, "descriptor of the wrong size");
    ids.push_back(id);
    rows.insert(rows.end(), d.begin(), d.end());
    seconds.push_back(ctx.rerank.dim > 0 && second.size() == static_cast<size_t>(ctx.rerank.dim)
                          ? index::Encode(index::Quantize(second.data(), second.size()), ctx.rerank_tag)
                          : std::string());
    ++redescribe_done_;
    return Status::Ok();
  });
  if (!s.ok())
    return s.code() == StatusCode::kCancelled ? finish("stopped: the server is shutting down or the map was deleted")
                                            : fail(s);
  // The switch, with no writer in between: places deleted meanwhile are left out.
  std::unique_lock<std::mutex> w(write_mu_);
  if (deleted_) return finish("stopped: the map was deleted");
  std::vector<int64_t> keep_ids;
  std::vector<float> keep_rows;
  std::vector<std::string> keep_seconds;
  bool complete = true;
  {
    std::shared_lock<std::shared_mutex> ml(mu_);
    for (size_t i = 0; i < ids.size(); ++i)
      if (places_.count(ids[i])) {
        keep_ids.push_back(ids[i]);
        keep_rows.insert(keep_rows.end(), rows.begin() + i * dim, rows.begin() + (i + 1) * dim);
        keep_seconds.push_back(std::move(seconds[i]));
      }
    complete = keep_ids.size() == places_.size();
  }
  // finish() takes the map's lock itself: called only after the shared lock above is released.
  if (!complete) return finish("failed: some places have no kept image (nothing was changed)");
  std::vector<std::string>().swap(seconds);
  s = ctx.db->ReplaceDescriptors(id_, ctx.model_identity, dim, keep_ids, keep_rows, &keep_seconds);
  if (!s.ok()) return fail(s);
  std::unordered_map<int64_t, index::QuantizedVector> second_table;
  for (size_t i = 0; i < keep_ids.size() && ctx.rerank.serve; ++i) {
    index::QuantizedVector q;
    if (!keep_seconds[i].empty() &&
        index::Decode(keep_seconds[i], static_cast<size_t>(ctx.rerank.dim), ctx.rerank_tag, &q))
      second_table.emplace(keep_ids[i], std::move(q));
    std::string().swap(keep_seconds[i]);
  }
  auto index = std::make_unique<index::PlaceIndex>(dim, ctx.index_options);
  index->Build(keep_ids, std::move(keep_rows));
  {
    std::unique_lock<std::shared_mutex> ml(mu_);
    index_ = std::move(index);
    rerank_ = std::move(second_table);
    model_identity_ = ctx.model_identity;
    dim_ = dim;
    index_state_ = "rebuilt (re-described by the running model)";
    compatible_ = true;
    redescribe_state_ = "done";
  }
  dirty_ = true;
  redescribing_ = false;
  ctx.log(LogLevel::kInfo, "map '" + name_ + "': re-described " + std::to_string(keep_ids.size()) +
                               " places; it is served by the running model now");
  return true;
}

Map::Summary Map::Summarize() const {
  std::shared_lock<std::shared_mutex> ml(mu_);
  // next_seq_ has one entry per traversal that holds places.
  return {name_, places_.size(), next_seq_.size(), index_->size(), compatible_.load(), dirty_.load()};
}

Status Map::Info(nlohmann::json* out) const {
  const MapContext& ctx = *ctx_;
  // A read that fails is the reply (storage_error, unavailable), never zeros.
  int64_t image_count = 0, image_bytes = 0;
  if (keep_images_) {
    const Status s = ctx.db->ImageStats(id_, &image_count, &image_bytes);
    if (!s.ok()) return Status::Error(s.code(), "map '" + name_ + "': " + s.message());
  }
  std::vector<storage::TraversalCount> traversals;
  if (const Status s = ctx.db->Traversals(id_, &traversals); !s.ok())
    return Status::Error(s.code(), "map '" + name_ + "': " + s.message());
  nlohmann::json travs = nlohmann::json::array();
  for (const auto& t : traversals)
    travs.push_back({{"name", t.name}, {"places", t.places}, {"first_seq", t.first_seq}, {"last_seq", t.last_seq}});
  std::shared_lock<std::shared_mutex> ml(mu_);
  *out = {{"name", name_},
          {"places", places_.size()},
          {"traversals", travs},
          {"created_at", created_at_},
          {"model", {{"identity", model_identity_}, {"dim", dim_}, {"compatible", compatible_.load()}}},
          {"images", {{"kept", keep_images_}, {"count", image_count}, {"bytes", image_bytes}}},
          {"rerank",
           {{"places", rerank_.size()},
            {"dim", ctx.rerank.dim},
            {"bytes_per_place", ctx.rerank.dim > 0 ? ctx.rerank.dim + static_cast<int>(index::kEncodedOverhead) : 0}}},
          {"redescribe",
           {{"state", redescribe_state_.empty() ? "never" : redescribe_state_},
            {"done", redescribe_done_.load()},
            {"total", redescribe_total_.load()}}},
          {"index",
           {{"type", "flann_kdtree_forest"},
            {"trees", ctx.index_options.trees},
            {"checks", ctx.index_options.checks},
            {"points", index_->size()},
            {"state", index_state_},
            {"unsaved_changes", dirty_.load()}}}};
  return Status::Ok();
}

}  // namespace revisit::server
