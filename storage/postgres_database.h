// PostgresDatabase: the Database on a PostgreSQL server (libpq), shared by any number of
// revisitd replicas.
//
// Every writing transaction first takes one transaction-level advisory lock (kWriteLock), so
// writes commit one at a time and change ids (and, within a map, place ids) increase in commit
// order: a replica that has read change n has seen every change before it. Each such
// transaction sends NOTIFY revisit_changes, which WaitForChanges listens for on a second
// connection. An index blob is saved under a per-map try-lock: one replica at a time.
//
// Connection loss: an operation reconnects first (connect_timeout 5 s unless the URI says
// otherwise); when the server cannot be reached it fails with kUnavailable, and nothing was
// written (a COMMIT that lost its connection may or may not have committed; the registry's
// retry rule makes a resent upload safe). Thread-safety: as Database, serialised internally.
#pragma once

#include <atomic>
#include <chrono>
#include <mutex>

#include "storage/database.h"

typedef struct pg_conn PGconn;

namespace revisit::storage {

class PgResult;
struct PgParam;

class PostgresDatabase : public Database {
 public:
  // `uri`: a libpq connection URI (postgresql://user@host:port/dbname?...); the password, if
  // any, comes from the URI, PGPASSFILE or PGPASSWORD. Creates the schema on first use.
  static std::unique_ptr<PostgresDatabase> Open(const std::string& uri, Status* status);
  ~PostgresDatabase() override;
  PostgresDatabase(const PostgresDatabase&) = delete;
  PostgresDatabase& operator=(const PostgresDatabase&) = delete;

  bool shared() const override { return true; }
  std::string description() const override { return RedactUri(uri_); }

  Status CreateMap(const std::string& name, const std::string& model_identity, int dim, MapRow* out,
                   bool keep_images = false) override;
  StatusOr<std::vector<MapRow>> ListMaps() override;
  StatusOr<MapRow> GetMap(const std::string& name) override;
  Status DeleteMap(const std::string& name) override;
  Status AddPlace(PlaceRow* place, const float* descriptor, int dim, const std::string* image = nullptr,
                  const std::string* rerank = nullptr) override;
  Status AddPlaces(std::vector<PlaceRow>* places, const float* descriptors, int dim,
                   const std::vector<std::string>* rerank = nullptr,
                   const std::vector<std::string>* images = nullptr) override;
  StatusOr<ImageTotals> ImageStats(int64_t map_id) override;
  Status ForEachImage(int64_t map_id, const std::function<Status(int64_t, const std::string&)>& fn) override;
  Status ReplaceRerank(int64_t map_id, const std::vector<int64_t>& ids, const std::vector<std::string>& rerank,
                       const std::string& from_prefix, size_t from_size) override;
  Status ReplaceDescriptors(int64_t map_id, const std::string& model_identity, int dim, const std::vector<int64_t>& ids,
                            const std::vector<float>& rows, const std::vector<std::string>* rerank = nullptr) override;
  StatusOr<PlaceRows> LoadPlaces(int64_t map_id, int dim, bool with_rerank = false) override;
  StatusOr<PlaceRows> GetPlaces(int64_t map_id, const std::vector<int64_t>& ids, int dim,
                                bool with_rerank = false) override;
  Status DeletePlaces(int64_t map_id, const std::string& traversal, std::optional<int64_t> seq,
                      std::vector<int64_t>* deleted) override;
  StatusOr<std::vector<float>> GetDescriptor(int64_t place_id, int dim) override;
  Status SetImageHash(int64_t place_id, const std::string& image_sha256) override;
  StatusOr<std::vector<TraversalCount>> Traversals(int64_t map_id) override;
  Status SaveIndexBlob(int64_t map_id, const std::string& blob, int64_t change_id = 0) override;
  StatusOr<IndexBlob> LoadIndexBlob(int64_t map_id) override;
  StatusOr<int64_t> IndexBlobChange(int64_t map_id) override;
  StatusOr<int64_t> LatestChange() override;
  StatusOr<std::vector<Change>> ChangesSince(int64_t after, size_t limit) override;
  Status PruneChanges(double max_age_s, int64_t* pruned_through) override;
  bool WaitForChanges(int timeout_ms) override;

  // The advisory lock every writing transaction takes first.
  static constexpr int64_t kWriteLock = 0x5256535457;  // "RVSTW"

 private:
  explicit PostgresDatabase(std::string uri) : uri_(std::move(uri)) {}
  // Connects `*conn` when it is not connected (or lost); kUnavailable when that fails.
  Status Connect(PGconn** conn);
  // Runs one statement on conn_ (binary results); a failure becomes a Status naming `what`.
  Status Run(const char* what, const std::string& sql, const std::vector<PgParam>& params, PgResult* out = nullptr);
  // Run for a statement on its own (not in a transaction): connects first where needed.
  Status RunAlone(const char* what, const std::string& sql, const std::vector<PgParam>& params,
                  PgResult* out = nullptr);
  // BEGIN and the write lock; Rollback is safe to call after any failure.
  Status BeginWrite();
  Status Commit();
  void Rollback();
  Status LogChangeLocked(ChangeKind kind, int64_t map_id, const std::string& map_name, int64_t place_id = 0);
  Status InsertPlaceLocked(PlaceRow* place, const float* descriptor, int dim, const std::string* image,
                           const std::string* rerank);
  Status ReadPlacesLocked(const std::string& sql, const std::vector<PgParam>& params, int64_t map_id,
                          std::vector<PlaceRow>* places, std::vector<float>* descriptors, int dim,
                          std::vector<std::string>* rerank);
  Status Migrate();

  const std::string uri_;
  std::mutex mu_;
  PGconn* conn_ = nullptr;
  std::mutex listen_mu_;
  PGconn* listen_ = nullptr;
  bool listening_ = false;
  // After a failed connect, no new attempt before this (steady_clock ticks; both connections).
  std::atomic<std::chrono::steady_clock::rep> retry_after_{0};
};

}  // namespace revisit::storage
