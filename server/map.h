// Map: one map held in memory: its stored row, its places by id and by (traversal, seq), their
// positions and second-stage vectors, its search index, what its saved index blob covers and a
// re-describe job's progress. It answers queries on itself, keeps the seq and retry rules,
// applies the place changes the registry reads from the change log, and loads and saves its own
// rows and index blob. MapRegistry (map_registry.h) owns the maps by name, writes places and
// follows the change log.
//
// One class, three files by concern: map.cc (load, the checks and retry rules, applying changes,
// the image quota, index save, summaries and info), map_query.cc (the place filter, Query,
// QuerySequence), map_redescribe.cc (the re-describe job).
//
// Locks, after the registry's (map_registry.h lists the whole order):
//   write_mu_  one writer at a time: index changes, the map's delete, an index save, a
//              re-describe switch. Keeps the index's order equal to place id order. Taken by
//              the methods below that say "(write lock)"; WriteLock() for the registry's own.
//   mu_        the place tables and the model the map is described by: shared for queries and
//              reads, unique for short updates. Never held across database or index-build work,
//              never while waiting for write_mu_.
#pragma once

#include <atomic>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <shared_mutex>
#include <string>
#include <unordered_map>
#include <vector>

#include <nlohmann/json.hpp>

#include "common/status.h"
#include "index/confidence.h"
#include "index/place_index.h"
#include "index/rerank.h"
#include "index/second_stage.h"
#include "index/second_stage_table.h"
#include "index/sequence.h"
#include "proto/replies.h"
#include "proto/requests.h"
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
  bool convert = false;  // store the layer's vectors a map holds as the compact form (--convert-rerank)
  bool serve = true;    // false: second-stage vectors are stored with new places but not kept in
                        // memory nor used (revisitd --no-rerank: saves 4 + dim bytes per place)
  // The model's calibration of the fused scores (its sidecar's confidence block): re-ranked single
  // queries, and sequences scored over both stages. None: answers carry no confidence.
  std::optional<index::ConfidenceModel> confidence_single, confidence_sequence;
  // A compact second stage (the sidecar's rerank.projection): the projection, the layer it
  // projects (name and floats) whose stored vectors a map made before it holds. With codes,
  // places keep codes (index/second_stage.h).
  std::shared_ptr<const index::ChannelProjection> projection;
  std::string layer_name;
  int layer_dim = 0;
};

// A position prior on the places a query may return (proto/requests.h).
using NearFilter = proto::NearFilter;

// Coordinates from a place's meta (x, y in metres; lat, lon in degrees), for NearFilter.
struct PlacePosition {
  std::optional<double> x, y, lat, lon;
};

// Which places a query may answer: traversal lists, a position prior, a time window
// (proto/requests.h).
using PlaceFilters = proto::PlaceFilters;

struct QuerySpec {
  int k = 10;               // candidates wanted
  PlaceFilters filters;     // applied inside the index search
  float max_distance = -1;  // < 0: no cut-off
  bool rerank = true;       // re-rank where the map and the query have second-stage data
  int shortlist = 0;        // first-stage candidates re-ranked; 0 = RerankSettings'
};

struct SequenceSpec {
  int k = 10;                                     // candidates wanted
  PlaceFilters filters;                           // as in QuerySpec
  double min_velocity = 0.5, max_velocity = 2.0;  // places per frame, 0 <= min <= max
  int shortlist = 50;                             // nearest places per frame whose neighbourhoods are aligned
  float velocity_prior = index::kVelocityPrior;   // index/sequence.h
};

// A place matched as the end of a sequence: the newest frame's place.
struct SequenceCandidate {
  storage::PlaceRow place;
  float distance = 0;      // the newest frame's Euclidean descriptor distance to it
  float score = 0;         // mean z-scored distance along the best path (lower is better)
  float velocity = 1;      // places per frame of that path
  int frames_matched = 0;  // frames of the window that found a place on that path
};

// One frame of a sequence: its descriptor and, where the forward pass or the client gave it, its
// second-stage vector, quantised as places' are stored (so that a frame scores the same whether
// it came as an image or was sent back as the reply returned it).
struct SequenceFrame {
  std::vector<float> descriptor;
  std::optional<index::QuantizedVector> second;
};

// How sure an answer is of its best candidate (index/confidence.h): the calibrated probability
// that it is a true revisit, and whether that reaches the model's acceptance threshold.
struct Confidence {
  float probability = 0;
  bool accept = false;
};

// What a sequence search found besides its candidates.
struct SequenceAnswer {
  std::vector<SequenceCandidate> candidates;  // best first, at most k
  int fused_frames = 0;                       // frames scored over both stages (the others by the 128-d alone)
  std::optional<Confidence> confidence;       // of candidates[0], when calibrated
};

// A stored place as replies show it.
proto::Place PlaceOf(const storage::PlaceRow& place);

enum class LogLevel { kInfo, kWarning };

// What every map of one server shares: the database, the running model and how maps are served.
struct MapContext {
  storage::Database* db = nullptr;
  std::string model_identity;  // the running model's
  int dim = 0;                 // its descriptor length
  index::IndexOptions index_options;
  RerankSettings rerank;
  uint32_t rerank_tag = 0;  // index::RerankTag of the running model's second stage (a frame's int8 form)
  index::SecondStageCodec codec;  // how places keep it
  std::function<void(LogLevel, const std::string&)> log;
  int64_t max_kept_image_bytes = 0;  // per map that keeps images; 0 = no limit
};

// A place stored and about to be applied to its map: its row, descriptor and second stage.
struct NewPlace {
  storage::PlaceRow place;
  std::vector<float> descriptor;
  std::optional<index::QuantizedVector> second;
};

class Map {
 public:
  // Reads a map's places from the database and builds its tables and index: the saved index blob
  // where it is good (loaded on a second thread while the tables are built), else rebuilt and
  // saved. `change`: the change log's position when the read began.
  static Status Load(std::shared_ptr<const MapContext> context, const storage::MapRow& row, int64_t change,
                     std::shared_ptr<Map>* out);

  // What does not change while the map lives: its id, name, whether it keeps images.
  int64_t id() const { return id_; }
  const std::string& name() const { return name_; }
  bool keeps_images() const { return keep_images_; }
  // Reserves `bytes` of kept images within the map's quota (MapContext::max_kept_image_bytes):
  // Ok, or kResourceExhausted with nothing reserved. The map's total is read from the database when
  // not known. An upload whose write then fails gives its reservation back (ReleaseImageBytes).
  Status ReserveImageBytes(size_t bytes);
  void ReleaseImageBytes(size_t bytes);
  // Made by the running model (uploads and queries are served).
  bool compatible() const { return compatible_; }
  // The model that made its descriptors, and their length (they change when it is re-described).
  std::string model_identity() const;
  int dim() const;
  // Its places carry second-stage vectors in memory (a compatible map, a model with a second
  // stage, re-ranking served).
  bool serves_rerank() const;
  // Ok, or kFailedPrecondition naming the model that made it.
  Status CheckUsable() const;
  // Ok when a descriptor of `size` floats fits the map, else kInvalidArgument.
  Status CheckDim(size_t size) const;

  // The retry rule for an upload with a seq (>= 0): the same traversal, seq and image bytes
  // (place.image_sha256) again is a retry. Ok with *duplicate and *stored set when the place is
  // already stored; kAlreadyExists when that seq holds another image. A place stored without a hash
  // (schema 1) is compared by `descriptor` (the retry's, once described): within kSameDescriptor
  // on every component it is the same image, and its hash is recorded. Without `descriptor`
  // such a place passes.
  Status CheckRetry(const storage::PlaceRow& place, storage::PlaceRow* stored, bool* duplicate,
                    const std::vector<float>* descriptor = nullptr);

  // The k nearest places, best first (MapRegistry::Query says how re-ranking is chosen).
  Status Query(const std::vector<float>& descriptor, const QuerySpec& spec, std::vector<Candidate>* out,
               const std::vector<float>* rerank, bool* reranked, std::optional<Confidence>* confidence = nullptr) const;
  // The sequence search (MapRegistry::QuerySequence).
  Status QuerySequence(const std::vector<SequenceFrame>& frames, const SequenceSpec& spec, SequenceAnswer* out) const;

  // Applies places stored since (in id order; ones it has are skipped) and deleted places, as of
  // change-log entry `change` (write lock). Nothing happens to a deleted map.
  void ApplyAdded(std::vector<NewPlace> places, int64_t change);
  void ApplyDeleted(const std::vector<int64_t>& ids, int64_t change);
  // Flags the map deleted (write lock): a writer that found it earlier sees it once it holds the
  // write lock, and gives up.
  void MarkDeleted();
  bool deleted() const { return deleted_; }
  // Ok, or kNotFound when the map was deleted meanwhile (call with the write lock held).
  Status CheckListed() const;
  std::unique_lock<std::mutex> WriteLock() { return std::unique_lock<std::mutex>(write_mu_); }

  // Writes the index blob when the map has changed enough since its last save (write lock).
  // True when it wrote one. Another replica saving it meanwhile, or having saved it as of the
  // same change, counts as saved.
  bool SaveIndex();

  // Re-describes every kept image with `describe`, then, in one transaction, replaces the
  // descriptors and records the running model; the index is rebuilt and the map becomes usable.
  // Gives up (nothing switched) when `stop` becomes true or the map is deleted. Progress and
  // outcome are in Info ("redescribe"). Begin returns kInvalidArgument when the map keeps no
  // images, is described by the running model already or is being re-described; *total is the
  // number of images. Run does the work (on a job's own thread).
  using DescribeFn = std::function<bool(const std::string& image, std::vector<float>* out, std::vector<float>* rerank,
                                        std::string* why)>;
  // `stop` already set: kCancelled (after the checks above).
  Status BeginRedescribe(int64_t* total, const std::atomic<bool>& stop);
  // True when it switched the map to the running model.
  bool RunRedescribe(const DescribeFn& describe, const std::atomic<bool>& stop);

  struct Summary {
    std::string name;
    size_t places = 0, traversals = 0, index_points = 0;
    bool compatible = true, unsaved_changes = false;
  };
  Summary Summarize() const;
  // map_info's reply (PROTOCOL.md): counts, traversals, model, images, rerank, redescribe, index.
  Status Info(proto::MapInfoReply* out) const;

 private:
  friend class SequenceSearch;  // QuerySequence's steps (map_query.cc)
  Map(std::shared_ptr<const MapContext> context, const storage::MapRow& row);
  // Which places a query may return (empty when every place may be): traversal lists, the
  // position prior and the time window, applied inside the index search. Call with mu_ held.
  std::function<bool(int64_t)> PlaceFilter(const PlaceFilters& filters) const;
  // Adds a place to the tables (call with mu_ held, unique).
  void InsertLocked(storage::PlaceRow place);
  // RunRedescribe's first step: every kept image described by `describe`, in the database's
  // order, into *ids, *rows (dim floats each) and *seconds (each encoded, or empty: none).
  // kCancelled once `stop` is set or the map deleted; kFailed when an image does not describe.
  Status DescribeKeptImages(const DescribeFn& describe, const std::atomic<bool>& stop, std::vector<int64_t>* ids,
                            std::vector<float>* rows, std::vector<std::string>* seconds);
  // A place stored without an image hash, compared by descriptor (CheckRetry).
  Status CheckUnhashed(const storage::PlaceRow& place, const storage::PlaceRow& there, const std::string& where,
                       const std::vector<float>& descriptor, storage::PlaceRow* stored, bool* duplicate);

  static constexpr float kSameDescriptor = 1e-4f;
  // Places a sequence frame's distances are normalised against (all of a smaller map).
  static constexpr size_t kNormalisationSample = 4096;
  // Most (end, velocity, frame) steps one sequence query may score (about 0.1 s on one core).
  static constexpr double kMaxSequenceSteps = 3e7;
  // ... and to about this many distance values compared (each seed's neighbourhood, every frame,
  // the 128-d plus a fused frame's second stage): 32 described frames with the widest velocity
  // range would otherwise reach an estimated 7e9 (116 seeds of ~250 places x 32 frames x 7808).
  static constexpr double kMaxSequenceValues = 2e9;

  const std::shared_ptr<const MapContext> ctx_;
  const int64_t id_;
  const std::string name_;
  const bool keep_images_;
  const double created_at_;
  // Bytes of the map's kept images as this server knows them: -1 until read, and again after
  // a delete (read again at the next upload). Places another replica adds are
  // counted once this is read again.
  std::atomic<int64_t> kept_image_bytes_{-1};

  std::mutex write_mu_;
  mutable std::shared_mutex mu_;
  // Under mu_ (and changed only with write_mu_ held too):
  std::string model_identity_;          // the model that made the map's descriptors
  int dim_ = 0;                         // their length
  std::atomic<bool> compatible_{true};  // model_identity_ and dim_ are the running model's
  std::unique_ptr<index::PlaceIndex> index_;
  std::unordered_map<int64_t, storage::PlaceRow> places_;
  std::unordered_map<int64_t, PlacePosition> positions_;        // from each place's meta, read once
  index::SecondStageTable rerank_;  // second-stage vectors, where stored (ctx_->codec's payload wide)
  std::map<std::string, int64_t> next_seq_;
  std::map<std::pair<std::string, int64_t>, int64_t> by_seq_;  // (traversal, seq) -> first place id
  std::string index_state_;  // "empty", "built from uploads", "loaded", "rebuilt (<why>)", "not loaded: model mismatch"
  std::string redescribe_state_;  // "" (never), "running", "done", "failed: ...", "stopped: ..."

  // Under write_mu_: what the saved index blob describes (the forest generation and the rows it
  // covered) and the last change applied. A forest that has only gained rows since is not saved
  // again until they pass a tenth of the map: the blob loads with them added (PlaceIndex::Load).
  uint64_t saved_generation_ = 0;
  size_t saved_rows_ = 0;
  int64_t last_change_ = 0;

  std::atomic<bool> dirty_{false};    // changed since the last save
  std::atomic<bool> deleted_{false};  // set under write_mu_
  std::atomic<bool> redescribing_{false};
  std::atomic<int64_t> redescribe_done_{0}, redescribe_total_{0};
};

}  // namespace revisit::server
