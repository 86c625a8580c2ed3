#include "storage/postgres_database.h"

#include <endian.h>
#include <libpq-fe.h>
#include <poll.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <thread>

#include "storage/place_query.h"

namespace revisit::storage {

namespace {

double Now() { return std::chrono::duration<double>(std::chrono::system_clock::now().time_since_epoch()).count(); }

// SQLSTATE codes the storage maps to its own.
constexpr const char* kUniqueViolation = "23505";
constexpr const char* kForeignKeyViolation = "23503";

const char* kSchema = R"sql(
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS maps (
  id BIGSERIAL PRIMARY KEY,
  name TEXT NOT NULL UNIQUE,
  model_identity TEXT NOT NULL,
  dim INTEGER NOT NULL,
  created_at DOUBLE PRECISION NOT NULL,
  keep_images BOOLEAN NOT NULL DEFAULT FALSE);
CREATE TABLE IF NOT EXISTS traversals (
  id BIGSERIAL PRIMARY KEY,
  map_id BIGINT NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
  name TEXT NOT NULL,
  UNIQUE (map_id, name));
CREATE TABLE IF NOT EXISTS places (
  id BIGSERIAL PRIMARY KEY,
  map_id BIGINT NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
  traversal_id BIGINT NOT NULL REFERENCES traversals(id) ON DELETE CASCADE,
  seq BIGINT NOT NULL,
  name TEXT NOT NULL,
  timestamp DOUBLE PRECISION,
  meta TEXT NOT NULL DEFAULT '{}',
  image_sha256 TEXT);
CREATE INDEX IF NOT EXISTS places_by_map ON places(map_id, id);
CREATE UNIQUE INDEX IF NOT EXISTS places_one_per_seq ON places(traversal_id, seq);
CREATE TABLE IF NOT EXISTS descriptors (
  place_id BIGINT PRIMARY KEY REFERENCES places(id) ON DELETE CASCADE,
  data BYTEA NOT NULL);
CREATE TABLE IF NOT EXISTS rerank_data (
  place_id BIGINT PRIMARY KEY REFERENCES places(id) ON DELETE CASCADE,
  data BYTEA NOT NULL);
CREATE TABLE IF NOT EXISTS images (
  place_id BIGINT PRIMARY KEY REFERENCES places(id) ON DELETE CASCADE,
  data BYTEA NOT NULL);
CREATE TABLE IF NOT EXISTS index_blobs (
  map_id BIGINT PRIMARY KEY REFERENCES maps(id) ON DELETE CASCADE,
  data BYTEA NOT NULL,
  saved_at DOUBLE PRECISION NOT NULL,
  change_id BIGINT NOT NULL DEFAULT 0);
CREATE TABLE IF NOT EXISTS changes (
  id BIGSERIAL PRIMARY KEY,
  at DOUBLE PRECISION NOT NULL,
  kind TEXT NOT NULL,
  map_id BIGINT NOT NULL,
  map_name TEXT NOT NULL,
  place_id BIGINT NOT NULL DEFAULT 0);
)sql";

// Lock keys besides kWriteLock: the migration, and (kSaveLockClass, map id) for index saves.
constexpr int64_t kMigrateLock = 0x525653544d;  // "RVSTM"
constexpr int kSaveLockClass = 0x5256;

}  // namespace

// A statement parameter: text, or binary bytes (bytea), or NULL.
struct PgParam {
  std::string data;
  bool binary = false;
  bool null = false;
  static PgParam Text(std::string s) { return {std::move(s), false, false}; }
  static PgParam Int(int64_t v) { return {std::to_string(v), false, false}; }
  static PgParam Double(double v) {
    char buf[32];
    std::snprintf(buf, sizeof buf, "%.17g", v);
    return {buf, false, false};
  }
  static PgParam Bytes(const void* p, size_t n) { return {std::string(static_cast<const char*>(p), n), true, false}; }
  static PgParam Null() { return {std::string(), false, true}; }
};

// A result in binary format; columns are read as the SQL casts them (bigint, float8, text,
// bytea, boolean).
class PgResult {
 public:
  PgResult() = default;
  explicit PgResult(PGresult* r) : r_(r) {}
  ~PgResult() { PQclear(r_); }
  PgResult(const PgResult&) = delete;
  PgResult& operator=(PgResult&& o) noexcept {
    std::swap(r_, o.r_);
    return *this;
  }
  int rows() const { return r_ ? PQntuples(r_) : 0; }
  bool IsNull(int row, int col) const { return PQgetisnull(r_, row, col); }
  int64_t Int(int row, int col) const {
    uint64_t v = 0;
    std::memcpy(&v, PQgetvalue(r_, row, col), 8);
    return static_cast<int64_t>(be64toh(v));
  }
  double Double(int row, int col) const {
    uint64_t v = 0;
    std::memcpy(&v, PQgetvalue(r_, row, col), 8);
    v = be64toh(v);
    double d;
    std::memcpy(&d, &v, 8);
    return d;
  }
  bool Bool(int row, int col) const { return PQgetvalue(r_, row, col)[0] != 0; }
  std::string Text(int row, int col) const {
    return std::string(PQgetvalue(r_, row, col), static_cast<size_t>(PQgetlength(r_, row, col)));
  }
  const char* Data(int row, int col, size_t* size) const {
    *size = static_cast<size_t>(PQgetlength(r_, row, col));
    return PQgetvalue(r_, row, col);
  }
  PGresult* get() const { return r_; }

 private:
  PGresult* r_ = nullptr;
};

namespace {

// Parameters as libpq takes them (pointers into `params`, which must outlive this).
struct ParamArrays {
  explicit ParamArrays(const std::vector<PgParam>& params)
      : values(params.size()), lengths(params.size()), formats(params.size()) {
    for (size_t i = 0; i < params.size(); ++i) {
      values[i] = params[i].null ? nullptr : params[i].data.data();
      lengths[i] = static_cast<int>(params[i].data.size());
      formats[i] = params[i].binary ? 1 : 0;
    }
  }
  int count() const { return static_cast<int>(values.size()); }
  std::vector<const char*> values;
  std::vector<int> lengths, formats;
};

// Runs `sql` with `params` and binary results on `conn`.
PGresult* Execute(PGconn* conn, const std::string& sql, const std::vector<PgParam>& params) {
  const ParamArrays a(params);
  return PQexecParams(conn, sql.c_str(), a.count(), nullptr, a.values.data(), a.lengths.data(), a.formats.data(), 1);
}

bool Succeeded(PGresult* r) {
  const ExecStatusType st = PQresultStatus(r);
  return st == PGRES_COMMAND_OK || st == PGRES_TUPLES_OK || st == PGRES_SINGLE_TUPLE;
}

std::string SqlState(PGresult* r) {
  const char* s = r ? PQresultErrorField(r, PG_DIAG_SQLSTATE) : nullptr;
  return s ? s : "";
}

std::string Trim(std::string s) {
  while (!s.empty() && (s.back() == '\n' || s.back() == ' ')) s.pop_back();
  return s;
}

// A failure of `r` (or of the connection) as a Status.
Status Failure(PGconn* conn, PGresult* r, const std::string& what) {
  if (!conn || PQstatus(conn) != CONNECTION_OK)
    return Status::Error(StatusCode::kUnavailable,
                         what + ": the database is unreachable (" + Trim(conn ? PQerrorMessage(conn) : "") + ")");
  return Status::Error(StatusCode::kStorageError,
                       what + ": " + Trim(r ? PQresultErrorMessage(r) : PQerrorMessage(conn)));
}

std::string IdArray(const std::vector<int64_t>& ids) {
  std::string s = "{";
  for (size_t i = 0; i < ids.size(); ++i) s += (i ? "," : "") + std::to_string(ids[i]);
  return s + "}";
}

}  // namespace

std::unique_ptr<PostgresDatabase> PostgresDatabase::Open(const std::string& uri, Status* status) {
  // A URI libpq cannot parse: its message may quote the URI, password included; say less.
  char* parse_error = nullptr;
  PQconninfoOption* parsed = PQconninfoParse(uri.c_str(), &parse_error);
  PQfreemem(parse_error);
  if (!parsed) {
    *status = Status::Error(StatusCode::kStorageError, "invalid PostgreSQL URI " + RedactUri(uri));
    return nullptr;
  }
  PQconninfoFree(parsed);
  std::unique_ptr<PostgresDatabase> d(new PostgresDatabase(uri));
  *status = d->Connect(&d->conn_);
  if (!status->ok()) return nullptr;
  *status = d->Migrate();
  if (!status->ok()) return nullptr;
  return d;
}

PostgresDatabase::~PostgresDatabase() {
  if (conn_) PQfinish(conn_);
  if (listen_) PQfinish(listen_);
}

Status PostgresDatabase::Connect(PGconn** conn) {
  if (*conn && PQstatus(*conn) == CONNECTION_OK) return Status::Ok();
  if (*conn) {
    PQreset(*conn);
    if (PQstatus(*conn) == CONNECTION_OK) return Status::Ok();
    PQfinish(*conn);
    *conn = nullptr;
  }
  // After a failed attempt, operations fail at once for a while instead of each waiting for
  // its own connect timeout (the work threads would all be waiting).
  if (std::chrono::steady_clock::now().time_since_epoch().count() < retry_after_)
    return Status::Error(StatusCode::kUnavailable, "the database " + description() +
                                                       " is unreachable (the last attempt failed; retrying shortly)");
  // The URI's own settings override these defaults (they come after them). Keepalives and
  // tcp_user_timeout end a connection whose server vanished instead of waiting forever.
  const char* keys[] = {"connect_timeout",
                        "application_name",
                        "keepalives",
                        "keepalives_idle",
                        "keepalives_interval",
                        "keepalives_count",
                        "tcp_user_timeout",
                        "dbname",
                        nullptr};
  const char* values[] = {"5", "revisitd", "1", "10", "5", "3", "15000", uri_.c_str(), nullptr};
  *conn = PQconnectdbParams(keys, values, 1);
  if (!*conn) return Status::Error(StatusCode::kUnavailable, "cannot connect to " + description() + ": out of memory");
  if (PQstatus(*conn) != CONNECTION_OK) {
    // libpq's message names the host and port, never the password.
    const std::string why = Trim(PQerrorMessage(*conn));
    PQfinish(*conn);
    *conn = nullptr;
    retry_after_ = (std::chrono::steady_clock::now() + std::chrono::seconds(1)).time_since_epoch().count();
    return Status::Error(StatusCode::kUnavailable, "cannot connect to " + description() + ": " + why);
  }
  PGresult* r = PQexec(*conn, "SET client_min_messages = warning");
  PQclear(r);
  return Status::Ok();
}

Status PostgresDatabase::Run(const char* what, const std::string& sql, const std::vector<PgParam>& params,
                             PgResult* out) {
  // Outside a transaction a statement can be sent again on a new connection: a connection the
  // server ended since its last use (a restart, a failover) is replaced without an error.
  const bool idle = conn_ && PQtransactionStatus(conn_) == PQTRANS_IDLE;
  PgResult r(Execute(conn_, sql, params));
  if (!Succeeded(r.get()) && idle && PQstatus(conn_) != CONNECTION_OK && Connect(&conn_).ok())
    r = PgResult(Execute(conn_, sql, params));
  if (!Succeeded(r.get())) {
    Status s = Failure(conn_, r.get(), what);
    const std::string state = SqlState(r.get());
    if (state == kUniqueViolation) s = Status::Error(StatusCode::kAlreadyExists, s.message());
    if (state == kForeignKeyViolation) s = Status::Error(StatusCode::kNotFound, s.message());
    return s;
  }
  if (out) *out = std::move(r);
  return Status::Ok();
}

Status PostgresDatabase::RunAlone(const char* what, const std::string& sql, const std::vector<PgParam>& params,
                                  PgResult* out) {
  Status s = Connect(&conn_);
  if (!s.ok()) return s;
  return Run(what, sql, params, out);
}

Status PostgresDatabase::BeginWrite() {
  Status s = RunAlone("cannot start transaction", "BEGIN", {});
  if (!s.ok()) return s;
  return Run("cannot take the write lock", "SELECT pg_advisory_xact_lock($1::bigint)", {PgParam::Int(kWriteLock)});
}

Status PostgresDatabase::Commit() {
  Status s = Run("cannot notify", "NOTIFY revisit_changes", {});
  if (!s.ok()) return s;
  PgResult r(Execute(conn_, "COMMIT", {}));
  // A COMMIT of a failed transaction answers ROLLBACK as its command tag.
  if (!Succeeded(r.get()) || std::strcmp(PQcmdStatus(r.get()), "COMMIT") != 0)
    return Failure(conn_, r.get(), "commit failed");
  return Status::Ok();
}

void PostgresDatabase::Rollback() {
  if (conn_ && PQstatus(conn_) == CONNECTION_OK && PQtransactionStatus(conn_) != PQTRANS_IDLE)
    PQclear(PQexec(conn_, "ROLLBACK"));
}

Status PostgresDatabase::Migrate() {
  std::lock_guard<std::mutex> lock(mu_);
  Status s = Run("cannot start migration", "BEGIN", {});
  if (s.ok())
    s = Run("cannot lock for migration", "SELECT pg_advisory_xact_lock($1::bigint)", {PgParam::Int(kMigrateLock)});
  if (s.ok()) {
    // kSchema holds several statements: the simple query protocol (no parameters).
    PgResult r(PQexec(conn_, kSchema));
    if (!Succeeded(r.get())) s = Failure(conn_, r.get(), "cannot create the schema");
  }
  PgResult v;
  if (s.ok()) s = Run("cannot read the schema version", "SELECT value FROM meta WHERE key = 'schema_version'", {}, &v);
  if (s.ok() && v.rows() > 0) {
    const int version = std::stoi(v.Text(0, 0));
    if (version > kSchemaVersion)
      s = Status::Error(StatusCode::kStorageError, "database schema version " + std::to_string(version) +
                                                       " is newer than this build supports (" +
                                                       std::to_string(kSchemaVersion) + ")");
  }
  // Schema 6 is this backend's first: later steps go here, in order, as in SqliteDatabase.
  if (s.ok())
    s = Run("cannot record the schema version",
            "INSERT INTO meta(key, value) VALUES ('schema_version', $1) ON CONFLICT (key) DO UPDATE SET value = "
            "EXCLUDED.value",
            {PgParam::Text(std::to_string(kSchemaVersion))});
  if (s.ok()) {
    PgResult r(Execute(conn_, "COMMIT", {}));
    if (!Succeeded(r.get())) s = Failure(conn_, r.get(), "migration commit failed");
  }
  if (!s.ok()) {
    Rollback();
    s = Status::Error(s.code(), description() + ": " + s.message());
  }
  return s;
}

Status PostgresDatabase::LogChangeLocked(ChangeKind kind, int64_t map_id, const std::string& map_name,
                                         int64_t place_id) {
  return Run("cannot log the change",
             "INSERT INTO changes(at, kind, map_id, map_name, place_id) VALUES ($1::float8, $2, $3::bigint, $4, "
             "$5::bigint)",
             {PgParam::Double(Now()), PgParam::Text(ChangeKindName(kind)), PgParam::Int(map_id),
              PgParam::Text(map_name), PgParam::Int(place_id)});
}

Status PostgresDatabase::CreateMap(const std::string& name, const std::string& model_identity, int dim, MapRow* out,
                                   bool keep_images) {
  std::lock_guard<std::mutex> lock(mu_);
  Status s = BeginWrite();
  const double now = Now();
  PgResult r;
  if (s.ok())
    s = Run("cannot create map",
            "INSERT INTO maps(name, model_identity, dim, created_at, keep_images) VALUES ($1, $2, $3::int, "
            "$4::float8, $5::boolean) RETURNING id",
            {PgParam::Text(name), PgParam::Text(model_identity), PgParam::Int(dim), PgParam::Double(now),
             PgParam::Text(keep_images ? "true" : "false")},
            &r);
  if (!s.ok() && s.code() == StatusCode::kAlreadyExists)
    s = Status::Error(s.code(), "map '" + name + "' already exists");
  if (s.ok()) s = LogChangeLocked(ChangeKind::kMapCreated, r.Int(0, 0), name);
  if (s.ok()) s = Commit();
  if (!s.ok()) {
    Rollback();
    return s;
  }
  if (out) *out = MapRow{r.Int(0, 0), name, model_identity, dim, now, keep_images};
  return Status::Ok();
}

namespace {
constexpr const char* kMapColumns = "SELECT id, name, model_identity, dim::bigint, created_at, keep_images FROM maps";
MapRow MapAt(const PgResult& r, int i) {
  return {r.Int(i, 0), r.Text(i, 1), r.Text(i, 2), static_cast<int>(r.Int(i, 3)), r.Double(i, 4), r.Bool(i, 5)};
}
}  // namespace

StatusOr<std::vector<MapRow>> PostgresDatabase::ListMaps() {
  std::lock_guard<std::mutex> lock(mu_);
  PgResult r;
  Status s = RunAlone("cannot list maps", std::string(kMapColumns) + " ORDER BY name", {}, &r);
  if (!s.ok()) return s;  // not an empty list: a replica would unlist every map
  std::vector<MapRow> out;
  for (int i = 0; i < r.rows(); ++i) out.push_back(MapAt(r, i));
  return out;
}

StatusOr<MapRow> PostgresDatabase::GetMap(const std::string& name) {
  std::lock_guard<std::mutex> lock(mu_);
  PgResult r;
  const std::string what = "cannot read map '" + name + "'";
  Status s = RunAlone(what.c_str(), std::string(kMapColumns) + " WHERE name = $1", {PgParam::Text(name)}, &r);
  if (!s.ok()) return s;
  if (r.rows() == 0) return Status::Error(StatusCode::kNotFound, "no map named '" + name + "'");
  return MapAt(r, 0);
}

Status PostgresDatabase::DeleteMap(const std::string& name) {
  std::lock_guard<std::mutex> lock(mu_);
  Status s = BeginWrite();
  PgResult r;
  if (s.ok()) s = Run("cannot delete map", "DELETE FROM maps WHERE name = $1 RETURNING id", {PgParam::Text(name)}, &r);
  if (s.ok() && r.rows() == 0) s = Status::Error(StatusCode::kNotFound, "no map named '" + name + "'");
  if (s.ok()) s = LogChangeLocked(ChangeKind::kMapDeleted, r.Int(0, 0), name);
  if (s.ok()) s = Commit();
  if (!s.ok()) Rollback();
  return s;
}

Status PostgresDatabase::InsertPlaceLocked(PlaceRow* place, const float* descriptor, int dim, const std::string* image,
                                           const std::string* rerank) {
  PgResult m;
  Status s = Run("cannot find map", "SELECT name FROM maps WHERE id = $1::bigint", {PgParam::Int(place->map_id)}, &m);
  if (!s.ok()) return s;
  if (m.rows() == 0) return Status::Error(StatusCode::kNotFound, "the map was deleted");
  PgResult t;
  s = Run("cannot create traversal",
          "INSERT INTO traversals(map_id, name) VALUES ($1::bigint, $2) ON CONFLICT (map_id, name) DO UPDATE SET "
          "name = EXCLUDED.name RETURNING id",
          {PgParam::Int(place->map_id), PgParam::Text(place->traversal)}, &t);
  if (!s.ok()) return s;
  const int64_t traversal_id = t.Int(0, 0);
  if (place->seq < 0) {
    PgResult q;
    s = Run("cannot find the next seq",
            "SELECT COALESCE(MAX(seq) + 1, 0)::bigint FROM places WHERE traversal_id = $1::bigint",
            {PgParam::Int(traversal_id)}, &q);
    if (!s.ok()) return s;
    place->seq = q.Int(0, 0);
  }
  PgResult id;
  s = Run(
      "cannot insert place",
      "INSERT INTO places(map_id, traversal_id, seq, name, timestamp, meta, image_sha256) VALUES ($1::bigint, "
      "$2::bigint, $3::bigint, $4, $5::float8, $6, $7) RETURNING id",
      {PgParam::Int(place->map_id), PgParam::Int(traversal_id), PgParam::Int(place->seq), PgParam::Text(place->name),
       place->timestamp ? PgParam::Double(*place->timestamp) : PgParam::Null(), PgParam::Text(place->meta_json),
       place->image_sha256.empty() ? PgParam::Null() : PgParam::Text(place->image_sha256)},
      &id);
  if (!s.ok() && s.code() == StatusCode::kAlreadyExists)
    return Status::Error(StatusCode::kAlreadyExists,
                         "traversal '" + place->traversal + "' already has seq " + std::to_string(place->seq));
  if (!s.ok()) return s;
  place->id = id.Int(0, 0);
  s = Run("cannot insert descriptor", "INSERT INTO descriptors(place_id, data) VALUES ($1::bigint, $2::bytea)",
          {PgParam::Int(place->id), PgParam::Bytes(descriptor, sizeof(float) * size_t(dim))});
  if (s.ok() && image)
    s = Run("cannot insert image", "INSERT INTO images(place_id, data) VALUES ($1::bigint, $2::bytea)",
            {PgParam::Int(place->id), PgParam::Bytes(image->data(), image->size())});
  if (s.ok() && rerank)
    s = Run("cannot insert rerank data", "INSERT INTO rerank_data(place_id, data) VALUES ($1::bigint, $2::bytea)",
            {PgParam::Int(place->id), PgParam::Bytes(rerank->data(), rerank->size())});
  if (s.ok()) s = LogChangeLocked(ChangeKind::kPlaceAdded, place->map_id, m.Text(0, 0), place->id);
  return s;
}

Status PostgresDatabase::AddPlace(PlaceRow* place, const float* descriptor, int dim, const std::string* image,
                                  const std::string* rerank) {
  std::lock_guard<std::mutex> lock(mu_);
  Status s = BeginWrite();
  if (s.ok()) s = InsertPlaceLocked(place, descriptor, dim, image, rerank);
  if (s.ok()) s = Commit();
  if (!s.ok()) Rollback();
  return s;
}

Status PostgresDatabase::AddPlaces(std::vector<PlaceRow>* places, const float* descriptors, int dim,
                                   const std::vector<std::string>* rerank, const std::vector<std::string>* images) {
  std::lock_guard<std::mutex> lock(mu_);
  Status s = BeginWrite();
  for (size_t i = 0; s.ok() && i < places->size(); ++i) {
    const std::string* second = rerank && i < rerank->size() && !(*rerank)[i].empty() ? &(*rerank)[i] : nullptr;
    s = InsertPlaceLocked(&(*places)[i], descriptors + i * static_cast<size_t>(dim), dim,
                          images && i < images->size() && !(*images)[i].empty() ? &(*images)[i] : nullptr, second);
  }
  if (s.ok()) s = Commit();
  if (!s.ok()) Rollback();
  return s;
}

StatusOr<ImageTotals> PostgresDatabase::ImageStats(int64_t map_id) {
  std::lock_guard<std::mutex> lock(mu_);
  PgResult r;
  Status s = RunAlone(
      "cannot count images",
      "SELECT COUNT(*)::bigint, COALESCE(SUM(LENGTH(i.data)), 0)::bigint FROM images i JOIN places p ON p.id = "
      "i.place_id WHERE p.map_id = $1::bigint",
      {PgParam::Int(map_id)}, &r);
  if (!s.ok()) return s;
  return ImageTotals{r.Int(0, 0), r.Int(0, 1)};
}

Status PostgresDatabase::ForEachImage(int64_t map_id, const std::function<Status(int64_t, const std::string&)>& fn) {
  int64_t after = 0;
  for (;;) {
    int64_t id = 0;
    std::string data;
    {
      std::lock_guard<std::mutex> lock(mu_);
      PgResult r;
      Status s = RunAlone(
          "cannot read an image",
          "SELECT i.place_id, i.data FROM images i JOIN places p ON p.id = i.place_id WHERE p.map_id = $1::bigint "
          "AND i.place_id > $2::bigint ORDER BY i.place_id LIMIT 1",
          {PgParam::Int(map_id), PgParam::Int(after)}, &r);
      if (!s.ok()) return s;
      if (r.rows() == 0) return Status::Ok();
      id = r.Int(0, 0);
      data = r.Text(0, 1);
    }
    Status st = fn(id, data);
    if (!st.ok()) return st;
    after = id;
  }
}

Status PostgresDatabase::ReplaceDescriptors(int64_t map_id, const std::string& model_identity, int dim,
                                            const std::vector<int64_t>& ids, const std::vector<float>& rows,
                                            const std::vector<std::string>* rerank) {
  std::lock_guard<std::mutex> lock(mu_);
  Status s = BeginWrite();
  PgResult others;
  if (s.ok())
    s = Run("cannot count places",
            "SELECT COUNT(*)::bigint FROM places WHERE map_id = $1::bigint AND NOT (id = ANY($2::bigint[]))",
            {PgParam::Int(map_id), PgParam::Text(IdArray(ids))}, &others);
  // A replica on the old model may have added places since the job listed them.
  if (s.ok() && others.Int(0, 0) > 0)
    s = Status::Error(StatusCode::kFailed, std::to_string(others.Int(0, 0)) +
                                               " places were added meanwhile (by a replica on the map's old model)");
  if (s.ok())
    s = Run("cannot drop the rerank data",
            "DELETE FROM rerank_data WHERE place_id IN (SELECT id FROM places WHERE map_id = $1::bigint)",
            {PgParam::Int(map_id)});
  for (size_t i = 0; s.ok() && i < ids.size(); ++i) {
    s = Run("cannot replace a descriptor", "UPDATE descriptors SET data = $1::bytea WHERE place_id = $2::bigint",
            {PgParam::Bytes(rows.data() + i * size_t(dim), sizeof(float) * size_t(dim)), PgParam::Int(ids[i])});
    if (s.ok() && rerank && i < rerank->size() && !(*rerank)[i].empty())
      s = Run("cannot store rerank data", "INSERT INTO rerank_data(place_id, data) VALUES ($1::bigint, $2::bytea)",
              {PgParam::Int(ids[i]), PgParam::Bytes((*rerank)[i].data(), (*rerank)[i].size())});
  }
  PgResult m;
  if (s.ok())
    s = Run("cannot record the map's model",
            "UPDATE maps SET model_identity = $1, dim = $2::int WHERE id = $3::bigint RETURNING name",
            {PgParam::Text(model_identity), PgParam::Int(dim), PgParam::Int(map_id)}, &m);
  if (s.ok() && m.rows() == 0) s = Status::Error(StatusCode::kNotFound, "the map was deleted");
  if (s.ok())
    s = Run("cannot drop the saved index", "DELETE FROM index_blobs WHERE map_id = $1::bigint", {PgParam::Int(map_id)});
  if (s.ok()) s = LogChangeLocked(ChangeKind::kMapRedescribed, map_id, m.Text(0, 0));
  if (s.ok()) s = Commit();
  if (!s.ok()) Rollback();
  return s;
}

Status PostgresDatabase::ReplaceRerank(int64_t map_id, const std::vector<int64_t>& ids,
                                       const std::vector<std::string>& rerank, const std::string& from_prefix,
                                       size_t from_size) {
  // Some hundreds of places per statement and transaction, without the write lock: no change is
  // logged, and each row is replaced only if it is still what was read.
  constexpr size_t kPerStatement = 256;
  const size_t n = std::min(ids.size(), rerank.size());
  for (size_t begin = 0; begin < n; begin += kPerStatement) {
    const size_t end = std::min(n, begin + kPerStatement);
    std::vector<PgParam> params{PgParam::Int(map_id), PgParam::Int(static_cast<int64_t>(from_size)),
                                PgParam::Bytes(from_prefix.data(), from_prefix.size())};
    std::string values;
    for (size_t i = begin; i < end; ++i) {
      values += (i == begin ? "" : ", ");
      values += "($" + std::to_string(params.size() + 1) + "::bigint, $" + std::to_string(params.size() + 2) + "::bytea)";
      params.push_back(PgParam::Int(ids[i]));
      params.push_back(PgParam::Bytes(rerank[i].data(), rerank[i].size()));
    }
    std::lock_guard<std::mutex> lock(mu_);
    const Status s = RunAlone(
        "cannot replace rerank data",
        "UPDATE rerank_data AS r SET data = v.d FROM (VALUES " + values +
            ") AS v(id, d) WHERE r.place_id = v.id AND length(r.data) = $2::int "
            "AND substring(r.data from 1 for length($3::bytea)) = $3::bytea "
            "AND r.place_id IN (SELECT id FROM places WHERE map_id = $1::bigint)",
        params);
    if (!s.ok()) return s;
  }
  return Status::Ok();
}

Status PostgresDatabase::ReadPlacesLocked(const std::string& sql, const std::vector<PgParam>& params, int64_t map_id,
                                          std::vector<PlaceRow>* places, std::vector<float>* descriptors, int dim,
                                          std::vector<std::string>* rerank) {
  // Row by row (libpq's single-row mode): a million places are not held twice in memory.
  const ParamArrays a(params);
  if (!PQsendQueryParams(conn_, sql.c_str(), a.count(), nullptr, a.values.data(), a.lengths.data(), a.formats.data(),
                         1))
    return Failure(conn_, nullptr, "cannot read places");
  PQsetSingleRowMode(conn_);
  Status s = Status::Ok();
  for (;;) {
    PgResult r(PQgetResult(conn_));
    if (!r.get()) break;
    if (!Succeeded(r.get())) {
      if (s.ok()) s = Failure(conn_, r.get(), "cannot read places");
      continue;
    }
    for (int i = 0; s.ok() && i < r.rows(); ++i) {
      PlaceRow p;
      p.id = r.Int(i, 0);
      p.map_id = map_id;
      p.traversal = r.Text(i, 1);
      p.seq = r.Int(i, 2);
      p.name = r.Text(i, 3);
      if (!r.IsNull(i, 4)) p.timestamp = r.Double(i, 4);
      p.meta_json = r.Text(i, 5);
      if (!r.IsNull(i, 7)) p.image_sha256 = r.Text(i, 7);
      size_t bytes = 0;
      const char* data = r.Data(i, 6, &bytes);
      if (bytes != sizeof(float) * size_t(dim)) {
        s = Status::Error(StatusCode::kStorageError, "descriptor of place " + std::to_string(p.id) + " has " +
                                                         std::to_string(bytes) + " bytes, expected " +
                                                         std::to_string(4 * dim));
        break;
      }
      const size_t at = descriptors->size();
      descriptors->resize(at + static_cast<size_t>(dim));
      std::memcpy(descriptors->data() + at, data, bytes);
      if (rerank) rerank->push_back(r.IsNull(i, 8) ? std::string() : r.Text(i, 8));
      places->push_back(std::move(p));
    }
  }
  return s;
}

StatusOr<PlaceRows> PostgresDatabase::LoadPlaces(int64_t map_id, int dim, bool with_rerank) {
  std::lock_guard<std::mutex> lock(mu_);
  PlaceRows out;
  std::vector<PlaceRow>* places = &out.places;
  std::vector<float>* descriptors = &out.descriptors;
  std::vector<std::string>* rerank = with_rerank ? &out.rerank : nullptr;
  // One snapshot for the count and the rows.
  Status s = RunAlone("cannot start transaction", "BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY", {});
  PgResult count;
  if (s.ok())
    s = Run("cannot count places", "SELECT COUNT(*)::bigint FROM places WHERE map_id = $1::bigint",
            {PgParam::Int(map_id)}, &count);
  if (s.ok()) {
    places->reserve(static_cast<size_t>(count.Int(0, 0)));
    descriptors->reserve(static_cast<size_t>(count.Int(0, 0)) * static_cast<size_t>(dim));
    s = ReadPlacesLocked(PlaceQuery(rerank != nullptr, "p.map_id = $1::bigint"), {PgParam::Int(map_id)}, map_id, places,
                         descriptors, dim, rerank);
  }
  if (s.ok()) s = Run("cannot end transaction", "COMMIT", {});
  if (!s.ok()) {
    Rollback();
    return s;
  }
  return out;
}

StatusOr<PlaceRows> PostgresDatabase::GetPlaces(int64_t map_id, const std::vector<int64_t>& ids, int dim,
                                                bool with_rerank) {
  std::lock_guard<std::mutex> lock(mu_);
  PlaceRows out;
  PgResult ping;  // ReadPlacesLocked's streamed query is not resent: reconnect first if needed
  Status s = RunAlone("cannot read places", "SELECT 1", {}, &ping);
  if (!s.ok()) return s;
  s = ReadPlacesLocked(PlaceQuery(with_rerank, "p.map_id = $1::bigint AND p.id = ANY($2::bigint[])"),
                       {PgParam::Int(map_id), PgParam::Text(IdArray(ids))}, map_id, &out.places, &out.descriptors, dim,
                       with_rerank ? &out.rerank : nullptr);
  if (!s.ok()) return s;
  return out;
}

Status PostgresDatabase::DeletePlaces(int64_t map_id, const std::string& traversal, std::optional<int64_t> seq,
                                      std::vector<int64_t>* deleted) {
  std::lock_guard<std::mutex> lock(mu_);
  deleted->clear();
  Status s = BeginWrite();
  PgResult t;
  if (s.ok())
    s = Run("cannot find traversal",
            "SELECT t.id, m.name FROM traversals t JOIN maps m ON m.id = t.map_id WHERE t.map_id = $1::bigint AND "
            "t.name = $2",
            {PgParam::Int(map_id), PgParam::Text(traversal)}, &t);
  if (s.ok() && t.rows() == 0) s = Status::Error(StatusCode::kNotFound, "no traversal named '" + traversal + "'");
  PgResult d;
  if (s.ok())
    s = seq ? Run("cannot delete places",
                  "DELETE FROM places WHERE traversal_id = $1::bigint AND seq = $2::bigint RETURNING id",
                  {PgParam::Int(t.Int(0, 0)), PgParam::Int(*seq)}, &d)
            : Run("cannot delete places", "DELETE FROM places WHERE traversal_id = $1::bigint RETURNING id",
                  {PgParam::Int(t.Int(0, 0))}, &d);
  if (s.ok() && d.rows() == 0 && seq)
    s = Status::Error(StatusCode::kNotFound,
                      "traversal '" + traversal + "' has no place at seq " + std::to_string(*seq));
  std::vector<int64_t> ids;
  for (int i = 0; s.ok() && i < d.rows(); ++i) ids.push_back(d.Int(i, 0));
  std::sort(ids.begin(), ids.end());
  for (size_t i = 0; s.ok() && i < ids.size(); ++i)
    s = LogChangeLocked(ChangeKind::kPlaceDeleted, map_id, t.Text(0, 1), ids[i]);
  if (s.ok())
    s = Run("cannot delete traversal",
            "DELETE FROM traversals WHERE id = $1::bigint AND NOT EXISTS (SELECT 1 FROM places WHERE traversal_id = "
            "$1::bigint)",
            {PgParam::Int(t.Int(0, 0))});
  if (s.ok()) s = Commit();
  if (!s.ok()) {
    Rollback();
    return s;
  }
  *deleted = std::move(ids);
  return Status::Ok();
}

StatusOr<std::vector<float>> PostgresDatabase::GetDescriptor(int64_t place_id, int dim) {
  std::lock_guard<std::mutex> lock(mu_);
  PgResult r;
  const std::string what = "cannot read the descriptor of place " + std::to_string(place_id);
  Status s =
      RunAlone(what.c_str(), "SELECT data FROM descriptors WHERE place_id = $1::bigint", {PgParam::Int(place_id)}, &r);
  if (!s.ok()) return s;
  if (r.rows() == 0)
    return Status::Error(StatusCode::kNotFound, "no place " + std::to_string(place_id) + " (deleted, or never stored)");
  size_t bytes = 0;
  const char* data = r.Data(0, 0, &bytes);
  if (bytes != sizeof(float) * size_t(dim))
    return Status::Error(StatusCode::kStorageError, "descriptor of place " + std::to_string(place_id) + " has " +
                                                        std::to_string(bytes) + " bytes, expected " +
                                                        std::to_string(4 * dim));
  std::vector<float> out(static_cast<size_t>(dim));
  std::memcpy(out.data(), data, bytes);
  return out;
}

Status PostgresDatabase::SetImageHash(int64_t place_id, const std::string& image_sha256) {
  std::lock_guard<std::mutex> lock(mu_);
  Status s = RunAlone("cannot record image hash",
                      "UPDATE places SET image_sha256 = $1 WHERE id = $2::bigint AND image_sha256 IS NULL",
                      {PgParam::Text(image_sha256), PgParam::Int(place_id)});
  return s;
}

StatusOr<std::vector<TraversalCount>> PostgresDatabase::Traversals(int64_t map_id) {
  std::lock_guard<std::mutex> lock(mu_);
  PgResult r;
  Status s =
      RunAlone("cannot list traversals",
               "SELECT t.name, COUNT(p.id)::bigint, MIN(p.seq)::bigint, MAX(p.seq)::bigint FROM traversals t LEFT JOIN "
               "places p ON p.traversal_id = t.id WHERE t.map_id = $1::bigint GROUP BY t.id ORDER BY t.id",
               {PgParam::Int(map_id)}, &r);
  if (!s.ok()) return s;
  std::vector<TraversalCount> out;
  for (int i = 0; i < r.rows(); ++i)
    out.push_back({r.Text(i, 0), r.Int(i, 1), r.IsNull(i, 2) ? -1 : r.Int(i, 2), r.IsNull(i, 3) ? -1 : r.Int(i, 3)});
  return out;
}

Status PostgresDatabase::SaveIndexBlob(int64_t map_id, const std::string& blob, int64_t change_id) {
  std::lock_guard<std::mutex> lock(mu_);
  Status s = RunAlone("cannot start transaction", "BEGIN", {});
  PgResult got;
  if (s.ok())
    s = Run("cannot take the save lock", "SELECT pg_try_advisory_xact_lock($1::int, $2::int)::int::bigint",
            {PgParam::Int(kSaveLockClass), PgParam::Int(map_id & 0x7fffffff)}, &got);
  if (s.ok() && got.Int(0, 0) == 0)
    s = Status::Error(StatusCode::kAlreadyExists, "another replica is saving this map's index");
  if (s.ok())
    s = Run("cannot save index",
            "INSERT INTO index_blobs(map_id, data, saved_at, change_id) VALUES ($1::bigint, $2::bytea, $3::float8, "
            "$4::bigint) ON CONFLICT (map_id) DO UPDATE SET data = EXCLUDED.data, saved_at = EXCLUDED.saved_at, "
            "change_id = EXCLUDED.change_id",
            {PgParam::Int(map_id), PgParam::Bytes(blob.data(), blob.size()), PgParam::Double(Now()),
             PgParam::Int(change_id)});
  if (s.ok()) s = Run("commit failed", "COMMIT", {});
  if (!s.ok()) Rollback();
  return s;
}

StatusOr<IndexBlob> PostgresDatabase::LoadIndexBlob(int64_t map_id) {
  std::lock_guard<std::mutex> lock(mu_);
  PgResult r;
  Status s = RunAlone("cannot read index", "SELECT data FROM index_blobs WHERE map_id = $1::bigint",
                      {PgParam::Int(map_id)}, &r);
  if (!s.ok()) return s;
  if (r.rows() == 0) return Status::Error(StatusCode::kNotFound, "no saved index");
  return IndexBlob{r.Text(0, 0)};
}

StatusOr<int64_t> PostgresDatabase::IndexBlobChange(int64_t map_id) {
  std::lock_guard<std::mutex> lock(mu_);
  PgResult r;
  Status s = RunAlone("cannot read index", "SELECT change_id FROM index_blobs WHERE map_id = $1::bigint",
                      {PgParam::Int(map_id)}, &r);
  if (!s.ok()) return s;
  return r.rows() > 0 ? r.Int(0, 0) : int64_t{0};
}

StatusOr<int64_t> PostgresDatabase::LatestChange() {
  std::lock_guard<std::mutex> lock(mu_);
  PgResult r;
  // The highest committed id. Writers commit in id order (the write lock), so every change up to
  // it is visible; a change still in progress gets a higher id and is read later. (The id
  // sequence's last value would count it already, and skip it.) Pruning keeps the newest row.
  Status s = RunAlone("cannot read the change log", "SELECT COALESCE(MAX(id), 0)::bigint FROM changes", {}, &r);
  if (!s.ok()) return s;
  return r.Int(0, 0);
}

StatusOr<std::vector<Change>> PostgresDatabase::ChangesSince(int64_t after, size_t limit) {
  std::lock_guard<std::mutex> lock(mu_);
  PgResult r, pruned;
  Status s = RunAlone("cannot read the change log",
                      "SELECT id, kind, map_id, map_name, place_id FROM changes WHERE id > $1::bigint ORDER BY id "
                      "LIMIT $2::bigint",
                      {PgParam::Int(after), PgParam::Int(static_cast<int64_t>(limit))}, &r);
  // Checked after the read: a prune that committed before it (and took changes this reader
  // has not seen) is seen here.
  if (s.ok())
    s = Run("cannot read the change log", "SELECT value FROM meta WHERE key = 'changes_pruned_through'", {}, &pruned);
  if (!s.ok()) return s;
  if (pruned.rows() > 0 && after < std::stoll(pruned.Text(0, 0)))
    return Status::Error(StatusCode::kNotFound, "the change log was pruned past change " + std::to_string(after));
  std::vector<Change> out;
  for (int i = 0; i < r.rows(); ++i) {
    Change c;
    c.id = r.Int(i, 0);
    if (!ParseChangeKind(r.Text(i, 1), &c.kind)) continue;  // a kind a newer build wrote
    c.map_id = r.Int(i, 2);
    c.map_name = r.Text(i, 3);
    c.place_id = r.Int(i, 4);
    out.push_back(std::move(c));
  }
  return out;
}

Status PostgresDatabase::PruneChanges(double max_age_s, int64_t* pruned_through) {
  std::lock_guard<std::mutex> lock(mu_);
  Status s = BeginWrite();
  PgResult before, hi;
  if (s.ok())
    s = Run("cannot read the change log", "SELECT value FROM meta WHERE key = 'changes_pruned_through'", {}, &before);
  if (s.ok())
    s = Run("cannot read the change log",
            "SELECT MAX(id)::bigint FROM changes WHERE at < $1::float8 AND id < (SELECT MAX(id) FROM changes)",
            {PgParam::Double(Now() - max_age_s)}, &hi);
  int64_t through = 0;
  if (s.ok()) {
    if (before.rows() > 0) through = std::stoll(before.Text(0, 0));
    if (hi.rows() > 0 && !hi.IsNull(0, 0)) through = std::max(through, hi.Int(0, 0));
    s = Run("cannot prune the change log", "DELETE FROM changes WHERE id <= $1::bigint", {PgParam::Int(through)});
  }
  if (s.ok())
    s = Run("cannot record the pruned changes",
            "INSERT INTO meta(key, value) VALUES ('changes_pruned_through', $1) ON CONFLICT (key) DO UPDATE SET value "
            "= EXCLUDED.value",
            {PgParam::Text(std::to_string(through))});
  if (s.ok()) s = Commit();
  if (!s.ok()) {
    Rollback();
    return s;
  }
  *pruned_through = through;
  return Status::Ok();
}

bool PostgresDatabase::WaitForChanges(int timeout_ms) {
  std::lock_guard<std::mutex> lock(listen_mu_);
  if (!listen_ || PQstatus(listen_) != CONNECTION_OK) listening_ = false;
  if (!listening_) {
    if (Connect(&listen_).ok()) {
      PgResult r(PQexec(listen_, "LISTEN revisit_changes"));
      listening_ = PQresultStatus(r.get()) == PGRES_COMMAND_OK;
    }
    if (!listening_) {  // the caller polls the change log meanwhile
      std::this_thread::sleep_for(std::chrono::milliseconds(timeout_ms));
      return false;
    }
  }
  auto drain = [&] {
    bool any = false;
    while (PGnotify* n = PQnotifies(listen_)) {
      any = true;
      PQfreemem(n);
    }
    return any;
  };
  if (drain()) return true;
  pollfd fd{PQsocket(listen_), POLLIN, 0};
  const int ready = ::poll(&fd, 1, timeout_ms);
  if (ready > 0 && !PQconsumeInput(listen_)) {
    listening_ = false;  // lost: reconnect next time
    return false;
  }
  return drain();
}

}  // namespace revisit::storage
