// Database: where every map is stored — a versioned schema with two implementations, SQLite
// (embedded, the default) and PostgreSQL (shared by several revisitd replicas).
//
// Tables: meta (schema version), maps (name, model identity, descriptor dim), traversals,
// places (name, seq, timestamp, metadata JSON, image SHA-256), descriptors (float32 BLOB per place),
// rerank_data (the place's second-stage vector for re-ranked search, index/rerank.h's encoding),
// images (kept uploads) and index_blobs (a map's persisted search index). A place, its
// descriptor and its rerank data are written in one transaction, committed (synchronous=FULL)
// before the upload is acknowledged; changes (the change log: every write appends its changes in
// the same transaction, schema 6).
//
// Thread-safety: all methods may be called from any thread; they are serialised internally.
// Failures of normal running (locked, disk full, corrupt file, a server restarting) come back as
// Status values. Reads return StatusOr<T>: what was read, or the Status that says why there is
// nothing. A read that fails is never "nothing there": kNotFound means the row is missing,
// and a failed statement is kStorageError (kUnavailable for a server that cannot be reached).
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "common/status.h"

namespace revisit::storage {

// The project's one Status (common/status.h); storage returns kNotFound, kAlreadyExists (a map's
// name, a traversal's seq, an index save in progress), kStorageError and kUnavailable.
using revisit::Status;
using revisit::StatusCode;
using revisit::StatusOr;

struct MapRow {
  int64_t id = 0;
  std::string name;
  std::string model_identity;  // hex SHA-256 of the model that made the map's descriptors
  int dim = 0;                 // floats per descriptor
  double created_at = 0;       // Unix seconds
  bool keep_images = false;    // every upload's image is stored too (schema 4), so the map can be re-described
};

struct PlaceRow {
  int64_t id = 0;
  int64_t map_id = 0;
  std::string traversal;
  int64_t seq = 0;
  std::string name;
  std::optional<double> timestamp;
  std::string meta_json = "{}";  // free-form metadata (pose, GPS, ...)
  std::string image_sha256;      // hex SHA-256 of the uploaded image's bytes; empty for places stored before schema 2
};

struct TraversalCount {
  std::string name;
  int64_t places = 0;
  int64_t first_seq = -1, last_seq = -1;  // -1 when it has no places
};

struct IndexBlob {
  std::string data;
};

// Places as LoadPlaces and GetPlaces read them: places[i]'s descriptor is
// descriptors[i * dim, (i + 1) * dim), its rerank data rerank[i] (rerank is empty unless asked for).
struct PlaceRows {
  std::vector<PlaceRow> places;
  std::vector<float> descriptors;
  std::vector<std::string> rerank;
};

// A map's kept images (Database::ImageStats).
struct ImageTotals {
  int64_t count = 0;
  int64_t bytes = 0;  // their total size
};

// A place-map change, in the change log every write appends to in the same transaction. Replicas
// on one shared database (PostgreSQL) follow each other's writes by reading it in id order.
enum class ChangeKind { kMapCreated, kMapDeleted, kPlaceAdded, kPlaceDeleted, kMapRedescribed };
const char* ChangeKindName(ChangeKind kind);  // "map_created", ... (as stored)
bool ParseChangeKind(const std::string& name, ChangeKind* kind);

struct Change {
  int64_t id = 0;  // increasing: a reader that has seen id n has seen every committed change < n
  ChangeKind kind = ChangeKind::kPlaceAdded;
  int64_t map_id = 0;
  std::string map_name;
  int64_t place_id = 0;  // place changes only
};

// The storage interface: two implementations with the same versioned schema, SQLite (a file,
// one process: sqlite_database.h) and PostgreSQL (a server, any number of replicas:
// postgres_database.h).
class Database {
 public:
  static constexpr int kSchemaVersion = 6;

  // `where` is a libpq URI ("postgresql://..." or "postgres://...") or a SQLite file path
  // (":memory:" for tests). Fails when the database cannot be reached, is not a Revisit
  // database, or has a newer schema than this build knows.
  static std::unique_ptr<Database> Open(const std::string& where, Status* status);
  virtual ~Database() = default;

  // True where other processes may write the same database (PostgreSQL): the registry then
  // follows the change log.
  virtual bool shared() const = 0;
  // Where the database is, for logs: the path, or the URI without its password.
  virtual std::string description() const = 0;

  virtual Status CreateMap(const std::string& name, const std::string& model_identity, int dim, MapRow* out,
                           bool keep_images = false) = 0;
  // Every map, in name order.
  virtual StatusOr<std::vector<MapRow>> ListMaps() = 0;
  // kNotFound when no map has that name.
  virtual StatusOr<MapRow> GetMap(const std::string& name) = 0;
  // Deletes the map with its traversals, places, descriptors and index blob.
  virtual Status DeleteMap(const std::string& name) = 0;

  // Inserts a place and its descriptor (dim floats) atomically, with its kept image and its rerank
  // data where given; creates the traversal on first use. place->seq < 0: the next seq of the
  // traversal (one past its highest), set on return. kNotFound when the map is gone, kAlreadyExists
  // when the traversal holds that seq.
  virtual Status AddPlace(PlaceRow* place, const float* descriptor, int dim, const std::string* image = nullptr,
                          const std::string* rerank = nullptr) = 0;
  // Inserts places[i] with descriptors[i * dim ...] (and (*rerank)[i], (*images)[i] where given
  // and not empty) for every i in one transaction (all or none), setting their ids: a bulk
  // import, one commit for the lot.
  virtual Status AddPlaces(std::vector<PlaceRow>* places, const float* descriptors, int dim,
                           const std::vector<std::string>* rerank = nullptr,
                           const std::vector<std::string>* images = nullptr) = 0;
  // Kept images of a map (keep_images): their count and total bytes.
  virtual StatusOr<ImageTotals> ImageStats(int64_t map_id) = 0;
  // Calls fn(place_id, image bytes) for each kept image of the map, in place-id order; stops
  // (and returns fn's status) at the first failure.
  virtual Status ForEachImage(int64_t map_id, const std::function<Status(int64_t, const std::string&)>& fn) = 0;
  // In one transaction: the descriptors of `ids` (rows: ids.size() x dim floats) replace the
  // stored ones, the map records the model that made them, and its saved index is dropped. The
  // map's rerank data is replaced by `rerank` (rerank[i] for ids[i]; an empty string or no
  // `rerank`: none).
  virtual Status ReplaceDescriptors(int64_t map_id, const std::string& model_identity, int dim,
                                    const std::vector<int64_t>& ids, const std::vector<float>& rows,
                                    const std::vector<std::string>* rerank = nullptr) = 0;
  // The stored rerank data of the places `ids` (of map `map_id`) becomes rerank[i] for ids[i],
  // where it is still of the form it was read in: `from_size` bytes starting with `from_prefix`
  // (a place without rerank data, no longer there, or whose data another writer replaced
  // meanwhile is left as it is). In transactions of some hundreds of places, each taking no lock
  // beyond its rows; nothing else changes (the descriptors, the saved index, the change log): what
  // a server does when it converts a map's second stages to its model's compact form
  // (index/second_stage.h).
  virtual Status ReplaceRerank(int64_t map_id, const std::vector<int64_t>& ids, const std::vector<std::string>& rerank,
                               const std::string& from_prefix, size_t from_size) = 0;
  // Places of a map in insertion order (place id ascending) and their descriptors (dim floats
  // each), row by row; with_rerank: each place's rerank data too (empty for a place without).
  virtual StatusOr<PlaceRows> LoadPlaces(int64_t map_id, int dim, bool with_rerank = false) = 0;
  // The same for the places of `ids` that still exist (id ascending): what a replica reads of
  // the places another one added.
  virtual StatusOr<PlaceRows> GetPlaces(int64_t map_id, const std::vector<int64_t>& ids, int dim,
                                        bool with_rerank = false) = 0;
  // Deletes the places of one traversal: all of them, or those at `seq` (an older file may hold
  // more than one place per seq), with their descriptors, in one transaction. A traversal left
  // empty is deleted too. *deleted receives their ids. kNotFound when nothing matched.
  virtual Status DeletePlaces(int64_t map_id, const std::string& traversal, std::optional<int64_t> seq,
                              std::vector<int64_t>* deleted) = 0;
  // One place's descriptor (dim floats); kNotFound, naming the place, when there is no such place
  // (deleted).
  virtual StatusOr<std::vector<float>> GetDescriptor(int64_t place_id, int dim) = 0;
  // Records the image hash of a place stored without one (before schema 2).
  virtual Status SetImageHash(int64_t place_id, const std::string& image_sha256) = 0;
  // A map's traversals with their place counts, in creation order.
  virtual StatusOr<std::vector<TraversalCount>> Traversals(int64_t map_id) = 0;

  // Saves a map's index blob, which describes the map as of change `change_id` (the last change
  // of the map its rows include). PostgreSQL: one replica at a time (an advisory lock); another
  // replica saving the same map meanwhile gives kAlreadyExists and nothing is written.
  virtual Status SaveIndexBlob(int64_t map_id, const std::string& blob, int64_t change_id = 0) = 0;
  // not_found when the map has no saved index.
  virtual StatusOr<IndexBlob> LoadIndexBlob(int64_t map_id) = 0;
  // The change id the map's saved blob describes (0 without one, or for a blob saved before schema 6).
  virtual StatusOr<int64_t> IndexBlobChange(int64_t map_id) = 0;

  // The change log. LatestChange: the highest committed change id (0 for none).
  virtual StatusOr<int64_t> LatestChange() = 0;
  // Up to `limit` changes with id > after, in id order; kNotFound when the log was pruned past
  // `after`.
  virtual StatusOr<std::vector<Change>> ChangesSince(int64_t after, size_t limit) = 0;
  // Deletes changes older than `max_age_s` seconds, keeping the newest; a replica that has not
  // read past *pruned_through (the highest id deleted so far, 0 for none) must reload everything.
  virtual Status PruneChanges(double max_age_s, int64_t* pruned_through) = 0;
  // Blocks up to timeout_ms for a change committed by anyone (PostgreSQL's LISTEN/NOTIFY): true
  // when woken by one. Where nobody else writes (SQLite), it waits and returns false.
  virtual bool WaitForChanges(int timeout_ms) = 0;

  // Runs a WAL checkpoint so the main file holds everything (SQLite, at clean shutdown).
  virtual void Checkpoint() {}

  // Places the last migration to schema 3 moved to the end of their traversal because another
  // place already held their seq (0 for most files).
  virtual int64_t migrated_duplicates() const { return 0; }
};

// Whether `where` names a PostgreSQL database (a libpq URI) rather than a SQLite file.
bool IsPostgresUri(const std::string& where);
// The URI with any password replaced by "***" (for logs and errors).
std::string RedactUri(const std::string& uri);

}  // namespace revisit::storage
