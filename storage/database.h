// Database: the SQLite file that holds every map (WAL mode, versioned schema).
//
// Tables: meta (schema version), maps (name, model identity, descriptor dim), traversals,
// places (name, seq, timestamp, metadata JSON, image SHA-256), descriptors (float32 BLOB per place),
// rerank_data (the place's second-stage vector for re-ranked search, index/rerank.h's encoding),
// images (kept uploads) and index_blobs (a map's persisted search index). A place, its
// descriptor and its rerank data are written in one transaction, committed (synchronous=FULL)
// before the upload is acknowledged.
//
// Thread-safety: all methods may be called from any thread; they are serialised internally.
// Failures of normal running (locked, disk full, corrupt file) come back as Status values.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include "common/status.h"

struct sqlite3;

namespace revisit::storage {

// The project's one Status (common/status.h); storage returns kNotFound, kExists, kSeqTaken and
// kStorageError.
using revisit::Status;
using revisit::StatusCode;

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

class Database {
 public:
  static constexpr int kSchemaVersion = 5;

  // Opens (creating if needed) the database at `path` (":memory:" for tests). Fails when the
  // file is not a SQLite database or has a newer schema than this build knows.
  static std::unique_ptr<Database> Open(const std::string& path, Status* status);
  ~Database();
  Database(const Database&) = delete;
  Database& operator=(const Database&) = delete;

  Status CreateMap(const std::string& name, const std::string& model_identity, int dim, MapRow* out,
                   bool keep_images = false);
  std::vector<MapRow> ListMaps();
  Status GetMap(const std::string& name, MapRow* out);
  // Deletes the map with its traversals, places, descriptors and index blob.
  Status DeleteMap(const std::string& name);

  // Inserts a place and its descriptor (dim floats) atomically, with its kept image and its rerank
  // data where given; creates the traversal on first use.
  Status AddPlace(PlaceRow* place, const float* descriptor, int dim, const std::string* image = nullptr,
                  const std::string* rerank = nullptr);
  // Inserts places[i] with descriptors[i * dim ...] (and (*rerank)[i] where given and not
  // empty) for every i in one transaction (all or none), setting their ids: a bulk import, one
  // commit for the lot.
  Status AddPlaces(std::vector<PlaceRow>* places, const float* descriptors, int dim,
                   const std::vector<std::string>* rerank = nullptr);
  // Kept images of a map (keep_images): their count and total bytes.
  Status ImageStats(int64_t map_id, int64_t* count, int64_t* bytes);
  // Calls fn(place_id, image bytes) for each kept image of the map, in place-id order; stops
  // (and returns fn's status) at the first failure.
  Status ForEachImage(int64_t map_id, const std::function<Status(int64_t, const std::string&)>& fn);
  // In one transaction: the descriptors of `ids` (rows: ids.size() x dim floats) replace the
  // stored ones, the map records the model that made them, and its saved index is dropped. The
  // map's rerank data is replaced by `rerank` (rerank[i] for ids[i]; an empty string or no
  // `rerank`: none).
  Status ReplaceDescriptors(int64_t map_id, const std::string& model_identity, int dim, const std::vector<int64_t>& ids,
                            const std::vector<float>& rows, const std::vector<std::string>* rerank = nullptr);
  // Places of a map in insertion order (place id ascending) and their descriptors, row by row;
  // with `rerank`, each place's rerank data too (empty for a place without).
  Status LoadPlaces(int64_t map_id, std::vector<PlaceRow>* places, std::vector<float>* descriptors, int dim,
                    std::vector<std::string>* rerank = nullptr);
  // Deletes the places of one traversal: all of them, or those at `seq` (an older file may hold
  // more than one place per seq), with their descriptors, in one transaction. A traversal left
  // empty is deleted too. *deleted receives their ids. Status "not_found" when nothing matched.
  Status DeletePlaces(int64_t map_id, const std::string& traversal, std::optional<int64_t> seq,
                      std::vector<int64_t>* deleted);
  // One place's descriptor (dim floats).
  Status GetDescriptor(int64_t place_id, int dim, std::vector<float>* out);
  // Records the image hash of a place stored without one (before schema 2).
  Status SetImageHash(int64_t place_id, const std::string& image_sha256);
  std::vector<TraversalCount> Traversals(int64_t map_id);
  // Highest seq in a traversal, or -1 when it has no places.
  int64_t MaxSeq(int64_t map_id, const std::string& traversal);

  Status SaveIndexBlob(int64_t map_id, const std::string& blob);
  // not_found when the map has no saved index.
  Status LoadIndexBlob(int64_t map_id, IndexBlob* out);

  // Runs a WAL checkpoint so the main file holds everything (used at clean shutdown).
  void Checkpoint();

  // Places the last migration to schema 3 moved to the end of their traversal because another
  // place already held their seq (0 for most files).
  int64_t migrated_duplicates() const { return migrated_duplicates_; }

 private:
  explicit Database(sqlite3* db) : db_(db) {}
  Status Exec(const char* sql);
  Status InsertPlaceLocked(PlaceRow* place, const float* descriptor, int dim, const std::string* image,
                           const std::string* rerank);
  Status Migrate();

  std::mutex mu_;
  sqlite3* db_;
  int64_t migrated_duplicates_ = 0;
};

}  // namespace revisit::storage
