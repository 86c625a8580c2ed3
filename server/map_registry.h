// MapRegistry: the maps a server holds — storage rows, search index and place metadata —
// and the only code that writes to the database. Thread-safe.
//
// Writes go to the database first; the in-memory maps then follow the database's change log
// (CatchUp), in change order, whoever wrote: this server, or another replica on the same
// PostgreSQL database. A writer calls CatchUp after its commit and before it answers, so its
// own change is searchable when the client hears of it; Follow() runs CatchUp whenever the
// database announces a change (LISTEN/NOTIFY) and at least every poll interval.
//
// Lock order (a thread holding one may take only those after it):
//   0. catchup_mu_         one CatchUp at a time (changes are applied in order); a writer never
//                          holds a map's write_mu while it calls CatchUp
//   1. MapState::write_mu  one writer per map (index changes, delete of the map, index save)
//   2. mu_                 the name -> map table; held only to look up, insert or erase, never
//                          across SQLite or index work, never while waiting for a map's lock
//   3. MapState::mu        a map's place tables (shared for queries, unique for short updates)
// A deleted map is flagged (MapState::deleted, under its write_mu) before it leaves the table, so a
// writer that found it earlier sees the flag once it holds write_mu.
#pragma once

#include <atomic>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <set>
#include <shared_mutex>
#include <string>
#include <thread>
#include <unordered_map>
#include <vector>

#include <nlohmann/json.hpp>

#include "index/place_index.h"
#include "index/rerank.h"
#include "proto/messages.h"
#include "storage/database.h"

namespace revisit::server {

struct Candidate {
  storage::PlaceRow place;
  float distance;  // Euclidean distance of the descriptors (the first stage)
  float score;     // what ranked it: the fused re-ranking score (index/rerank.h), or `distance` single-stage
};

// The model's second stage (its sidecar's rerank block); dim 0: none, every query is single-stage.
struct RerankSettings {
  std::string layer;    // the model's second-stage tensor (tags the stored vectors)
  int dim = 0;          // floats per second-stage vector
  int shortlist = 50;   // first-stage candidates re-ordered (default; a query may ask for another)
  float weight = 0.7f;  // share of the second stage in the fused score
  bool serve = true;    // false: second-stage vectors are stored with new places but not kept in
                        // memory nor used (revisitd --no-rerank: saves 4 + dim bytes per place)
};

// A position prior: only places whose meta puts them within `radius` metres of a point, given
// as x, y in metres (meta "x", "y") or as lat, lon in degrees (meta "lat", "lon"; great-circle
// distance). Places without those meta fields are left out.
struct NearFilter {
  bool geographic = false;
  double a = 0, b = 0;  // x and y, or lat and lon
  double radius = 0;    // metres
};

// Coordinates from a place's meta (x, y in metres; lat, lon in degrees), for NearFilter.
struct PlacePosition {
  std::optional<double> x, y, lat, lon;
};

struct QuerySpec {
  int k = 10;                                   // candidates wanted
  std::vector<std::string> exclude_traversals;  // places of these traversals are skipped
  float max_distance = -1;                      // < 0: no cut-off
  std::vector<std::string> traversals;          // only places of these traversals (empty: all)
  std::optional<NearFilter> near;               // only places near a point
  std::optional<double> time_from, time_to;     // only places with a timestamp in [from, to]
  bool rerank = true;                           // re-rank where the map and the query have second-stage data
  int shortlist = 0;                            // first-stage candidates re-ranked; 0 = RerankSettings'
};

struct SequenceSpec {
  int k = 10;                                     // candidates wanted
  std::vector<std::string> exclude_traversals;    // places of these traversals are skipped
  std::vector<std::string> traversals;            // only places of these traversals (empty: all)
  double min_velocity = 0.5, max_velocity = 2.0;  // places per frame, 0 <= min <= max
  int shortlist = 50;                             // nearest places per frame whose neighbourhoods are aligned
  std::optional<NearFilter> near;                 // as in QuerySpec
  std::optional<double> time_from, time_to;
};

// A place matched as the end of a sequence: the newest frame's place.
struct SequenceCandidate {
  storage::PlaceRow place;
  float distance = 0;      // the newest frame's Euclidean descriptor distance to it
  float score = 0;         // mean z-scored distance along the best path (lower is better)
  float velocity = 1;      // places per frame of that path
  int frames_matched = 0;  // frames of the window that found a place on that path
};

// A place as it appears in responses: place_id, traversal, seq, name, meta, timestamp.
nlohmann::json PlaceJson(const storage::PlaceRow& place);

enum class LogLevel { kInfo, kWarning };

class MapRegistry {
 public:
  // `log` receives one line per notable event: warnings (index rebuilt, map made by another
  // model, a failed save) and operator actions (places deleted, at info level).
  MapRegistry(storage::Database* db, std::string model_identity, int dim, index::IndexOptions index_options,
              std::function<void(LogLevel, const std::string&)> log, RerankSettings rerank = {});

  // Loads every map and its index (rebuilding stale or missing indexes). Returns false on a
  // storage failure (message in *error).
  bool LoadAll(std::string* error);

  // All return false and fill *error (code + message) on failure.
  // keep_images: the map stores every upload's image with its place, so that Redescribe can
  // move it to another model later.
  bool Create(const std::string& name, proto::Error* error, bool keep_images = false);
  bool Delete(const std::string& name, proto::Error* error);
  nlohmann::json List();
  bool Info(const std::string& name, nlohmann::json* out, proto::Error* error);
  // Whether the map stores its uploads' images (false for an unknown map).
  bool KeepsImages(const std::string& map);
  // Checks that a map exists and is usable with this model (before any inference is spent).
  bool CheckUsable(const std::string& name, proto::Error* error);
  // An upload with a seq (>= 0) names its place: the same traversal, seq and image bytes
  // (place.image_sha256) again is a retry. Before inference: true with *duplicate set and
  // *stored filled when the place is already stored; false with place_exists when that seq
  // holds another image. A place stored without a hash (schema 1) is compared by descriptor
  // in AddPlace instead.
  bool CheckRetry(const std::string& map, const storage::PlaceRow& place, storage::PlaceRow* stored, bool* duplicate,
                  proto::Error* error);
  // Stores a place (committed before returning) and makes it searchable. seq < 0: next in traversal.
  // Checks again as CheckRetry does (a concurrent upload of the same place): a duplicate is not
  // stored again, *stored is the place already there and *duplicate is set.
  // `image`: the uploaded bytes, stored with the place when the map keeps images. `rerank`: the
  // image's second-stage vector (RerankSettings::dim floats), stored int8 with the place in the
  // same transaction; without it (or with a model without a second stage) the place has none.
  bool AddPlace(const std::string& map, storage::PlaceRow place, const std::vector<float>& descriptor,
                storage::PlaceRow* stored, bool* duplicate, proto::Error* error, const std::string* image = nullptr,
                const std::vector<float>* rerank = nullptr);

  // Describes a kept image with the running model (blocking; called on a job's own thread): its
  // descriptor, and its second-stage vector (empty without one).
  using DescribeFn = std::function<bool(const std::string& image, std::vector<float>* out, std::vector<float>* rerank,
                                        std::string* why)>;
  // Starts moving a map that keeps images to the running model, in the background: every kept
  // image is described again, then, in one transaction, the descriptors are replaced and the
  // map records the running model; the index is rebuilt and the map becomes usable. Until the
  // switch nothing changes (a map made by another model refuses queries and uploads as before).
  // Progress and outcome are in Info ("redescribe"). *total: the images to describe.
  bool Redescribe(const std::string& map, DescribeFn describe, int64_t* total, proto::Error* error);
  // Stops running jobs (they give up; nothing is switched) and waits for them. Called at shutdown.
  void StopJobs();
  ~MapRegistry();
  // Deletes a traversal's places (all, or those at `seq`) from the database and the index.
  // *deleted: how many. unknown_place when the traversal or seq does not exist.
  bool DeletePlaces(const std::string& map, const std::string& traversal, std::optional<int64_t> seq, int64_t* deleted,
                    proto::Error* error);
  // The k nearest places, best first. With spec.rerank, a model with a second stage, the query's
  // second-stage vector `rerank` and a map whose shortlisted places all have theirs, the
  // max(k, shortlist) nearest are re-ordered by the fused score (index/rerank.h) and *reranked
  // is set; otherwise candidates are ordered by distance. max_distance cuts on the first stage.
  bool Query(const std::string& map, const std::vector<float>& descriptor, const QuerySpec& spec,
             std::vector<Candidate>* out, proto::Error* error, const std::vector<float>* rerank = nullptr,
             bool* reranked = nullptr);
  // Sequence query (SeqSLAM-style): `frames` oldest first. Each frame's `shortlist` nearest
  // places seed the neighbourhoods (per traversal, along seq) where the window can end; every
  // place there is scored as the newest frame's place by the best straight path over the
  // velocity range through the frames' z-scored distances (index/sequence.h), normalised
  // against a sample of the map's places. Best score first, at most k.
  bool QuerySequence(const std::string& map, const std::vector<std::vector<float>>& frames, const SequenceSpec& spec,
                     std::vector<SequenceCandidate>* out, proto::Error* error);

  // Writes the index of every map changed since its last save. Returns maps saved. Another
  // replica saving the same map meanwhile (or having saved it as of the same change) counts as
  // saved.
  int SaveDirtyIndexes();

  // Applies every change committed to the database since the last one applied (see the top of
  // this file). False with *error on a storage failure (nothing is lost: the next call resumes).
  bool CatchUp(std::string* error = nullptr);
  // Follows the database on a thread of its own until StopFollowing: CatchUp when woken by a
  // change, and at least every poll_ms (used with a shared database).
  void Follow(int poll_ms);
  void StopFollowing();
  // Deletes change-log entries older than max_age_s (a replica further behind reloads every map).
  void PruneChanges(double max_age_s);

  size_t map_count();

  struct MapSummary {
    std::string name;
    size_t places = 0, traversals = 0, index_points = 0;
    bool compatible = true, unsaved_changes = false;
  };
  // Every map's counts, in name order (list_maps, metrics).
  std::vector<MapSummary> Summaries();

 private:
  struct MapState {
    storage::MapRow row;
    std::atomic<bool> compatible{true};  // made by the running model (set under mu_ and this map's mu)
    // A re-describe job (Redescribe): state text under `mu`, progress counters.
    std::string redescribe_state;  // "" (never), "running", "done", "failed: ...", "stopped: ..."
    std::atomic<int64_t> redescribe_done{0}, redescribe_total{0};
    std::atomic<bool> redescribing{false};
    std::unique_ptr<index::PlaceIndex> index;
    std::shared_mutex mu;  // guards places and traversal seq counters
    std::unordered_map<int64_t, storage::PlaceRow> places;
    std::unordered_map<int64_t, PlacePosition> positions;        // from each place's meta, read once
    std::unordered_map<int64_t, index::QuantizedVector> rerank;  // second-stage vectors, where stored
    std::map<std::string, int64_t> next_seq;
    std::map<std::pair<std::string, int64_t>, int64_t> by_seq;  // (traversal, seq) -> first place id
    std::mutex write_mu;  // one writer per map at a time: keeps index order == place id order
    std::atomic<bool> dirty{false};
    // What the saved index blob describes (under write_mu): the forest generation and the rows it
    // covered. A forest that has only gained rows since is not saved again until they pass a tenth
    // of the map: the blob loads with them added (PlaceIndex::Load).
    uint64_t saved_generation = 0;
    size_t saved_rows = 0;
    std::atomic<bool> deleted{false};  // set under write_mu when the map is deleted
    int64_t last_change = 0;           // the last change applied to it (under write_mu)
    std::string index_state;           // "loaded", "rebuilt (<why>)", "empty", "not loaded: model mismatch"
  };
  // Which places a query may return (empty when every place may be): traversal lists, the
  // position prior and the time window, applied inside the index search.
  template <class Spec>
  static std::function<bool(int64_t)> PlaceFilter(const MapState& m, const Spec& spec);
  bool CheckDim(const MapState& m, const std::string& map, size_t size, proto::Error* error);
  std::shared_ptr<MapState> Find(const std::string& name, proto::Error* error, bool need_compatible);
  // Reads a map and its places from the database and lists it (replacing a map of that name).
  // `change`: the change log's position when the read began.
  bool LoadMap(const storage::MapRow& row, std::string* error, int64_t change = 0);
  // CatchUp's steps, with catchup_mu_ held.
  bool ApplyChanges(const std::vector<storage::Change>& changes, std::string* error);
  bool ApplyPlacesAdded(const std::shared_ptr<MapState>& m, const std::vector<int64_t>& ids, int64_t change,
                        std::string* error);
  void ApplyPlacesDeleted(const std::shared_ptr<MapState>& m, const std::vector<int64_t>& ids, int64_t change);
  void Unlist(const std::shared_ptr<MapState>& m);
  // The listed map of that name and id (nullptr when none: deleted, or another map since).
  std::shared_ptr<MapState> Listed(const std::string& name, int64_t id);
  bool ReloadAll(std::string* error);
  // LoadAll's work, with catchup_mu_ held: the log's position, then every map (their names
  // into *names where given).
  bool LoadAllLocked(std::string* error, std::set<std::string>* names = nullptr);
  bool SaveIndex(MapState& m);
  // False (unknown_map) when `m` was deleted meanwhile. Called with m->write_mu held.
  bool StillListed(const std::string& map, const std::shared_ptr<MapState>& m, proto::Error* error);
  // CheckRetry's rule on a found map (takes m.mu). A place stored without a hash is compared
  // by `descriptor` (the retry's, once described): within kSameDescriptor on every component it
  // is the same image, and its hash is recorded. Without `descriptor` such a place passes.
  bool CheckRetryIn(MapState& m, const std::string& map, const storage::PlaceRow& place, storage::PlaceRow* stored,
                    bool* duplicate, proto::Error* error, const std::vector<float>* descriptor = nullptr);
  static constexpr float kSameDescriptor = 1e-4f;
  // Places a sequence frame's distances are normalised against (all of a smaller map).
  static constexpr size_t kNormalisationSample = 4096;
  // Most (end, velocity, frame) steps one sequence query may score (about 0.1 s on one core).
  static constexpr double kMaxSequenceSteps = 3e7;

  storage::Database* db_;
  const std::string model_identity_;
  const int dim_;
  const index::IndexOptions index_options_;
  std::function<void(LogLevel, const std::string&)> log_;
  const RerankSettings rerank_;
  const uint32_t rerank_tag_;  // index::RerankTag of the running model's second stage
  std::shared_mutex mu_;
  std::map<std::string, std::shared_ptr<MapState>> maps_;
  void RunRedescribe(std::shared_ptr<MapState> m, DescribeFn describe);
  // What a writer stored, for CatchUp to apply without reading it back.
  struct Pending {
    storage::PlaceRow place;
    std::vector<float> descriptor;
    std::optional<index::QuantizedVector> second;
  };
  std::mutex pending_mu_;
  std::unordered_map<int64_t, Pending> pending_;  // by place id
  std::mutex catchup_mu_;
  int64_t applied_change_ = 0;  // under catchup_mu_
  std::thread follower_;
  std::atomic<bool> stop_following_{false};
  std::mutex jobs_mu_;
  std::vector<std::thread> jobs_;
  std::atomic<bool> stopping_jobs_{false};
};

}  // namespace revisit::server
