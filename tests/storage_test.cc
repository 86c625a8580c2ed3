// Storage: real SQLite files in a temporary folder.
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <set>

#include <gtest/gtest.h>
#include <sqlite3.h>

#include "storage/database.h"
#include "tests/storage_reads.h"
#include "tests/test_util.h"

namespace fs = std::filesystem;
using namespace revisit::storage;
using revisit::testing::MapsOf;
using revisit::testing::MaxSeqOf;
using revisit::testing::TraversalsOf;
using revisit::testing::ValueOf;

class StorageTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = revisit::testing::FreshTempDir("revisit_storage");
    path_ = (dir_ / "maps.db").string();
  }
  void TearDown() override { fs::remove_all(dir_); }
  std::unique_ptr<Database> Open() {
    Status s;
    auto db = Database::Open(path_, &s);
    EXPECT_TRUE(s.ok()) << s.message();
    return db;
  }
  // A map "m" of 2-float descriptors holding one place named `place_name`.
  MapRow MapWithOnePlace(Database& db, const std::string& place_name) {
    MapRow m;
    EXPECT_TRUE(db.CreateMap("m", "id", 2, &m).ok());
    const float d[2] = {1, 2};
    PlaceRow p;
    p.map_id = m.id, p.traversal = "t", p.name = place_name;
    EXPECT_TRUE(db.AddPlace(&p, d, 2).ok());
    return m;
  }
  // Runs `sql` on the file through a second connection, as another process would.
  void ExecSql(const std::string& sql) {
    sqlite3* db = nullptr;
    ASSERT_EQ(sqlite3_open(path_.c_str(), &db), SQLITE_OK);
    char* err = nullptr;
    EXPECT_EQ(sqlite3_exec(db, sql.c_str(), nullptr, nullptr, &err), SQLITE_OK) << (err ? err : "");
    sqlite3_free(err);
    sqlite3_close(db);
  }
  fs::path dir_;
  std::string path_;
};

TEST_F(StorageTest, creates_schema_in_wal_mode) {
  auto db = Open();
  ASSERT_TRUE(db);
  sqlite3* raw;
  ASSERT_EQ(sqlite3_open(path_.c_str(), &raw), SQLITE_OK);
  sqlite3_stmt* st;
  sqlite3_prepare_v2(raw, "PRAGMA journal_mode", -1, &st, nullptr);
  ASSERT_EQ(sqlite3_step(st), SQLITE_ROW);
  EXPECT_STREQ(reinterpret_cast<const char*>(sqlite3_column_text(st, 0)), "wal");
  sqlite3_finalize(st);
  sqlite3_prepare_v2(raw, "SELECT value FROM meta WHERE key='schema_version'", -1, &st, nullptr);
  ASSERT_EQ(sqlite3_step(st), SQLITE_ROW);
  EXPECT_EQ(std::stoi(reinterpret_cast<const char*>(sqlite3_column_text(st, 0))), Database::kSchemaVersion);
  sqlite3_finalize(st);
  sqlite3_close(raw);
}

TEST_F(StorageTest, places_and_descriptors_round_trip_across_reopen) {
  std::vector<float> d1(128), d2(128);
  for (int i = 0; i < 128; ++i) d1[i] = i * 0.5f, d2[i] = -i * 0.25f;
  int64_t map_id;
  {
    auto db = Open();
    MapRow m;
    ASSERT_TRUE(db->CreateMap("campus", "model-abc", 128, &m).ok());
    map_id = m.id;
    EXPECT_EQ(db->CreateMap("campus", "model-abc", 128, nullptr).code(), revisit::StatusCode::kAlreadyExists);
    PlaceRow p;
    p.map_id = m.id, p.traversal = "day1", p.seq = 0, p.name = "a.jpg", p.timestamp = 12.5, p.meta_json = R"({"x":1})";
    p.image_sha256 = "ab12";
    ASSERT_TRUE(db->AddPlace(&p, d1.data(), 128).ok());
    PlaceRow q;
    q.map_id = m.id, q.traversal = "night", q.seq = 3, q.name = "b.jpg";
    ASSERT_TRUE(db->AddPlace(&q, d2.data(), 128).ok());
    EXPECT_GT(q.id, p.id);
  }
  auto db = Open();
  const auto got = db->GetMap("campus");
  ASSERT_TRUE(got.ok()) << got.status().message();
  const MapRow m = *got;
  EXPECT_EQ(m.id, map_id);
  EXPECT_EQ(m.model_identity, "model-abc");
  const PlaceRows loaded = ValueOf(db->LoadPlaces(m.id, 128));
  const std::vector<PlaceRow>& places = loaded.places;
  const std::vector<float>& rows = loaded.descriptors;
  ASSERT_EQ(places.size(), 2u);
  EXPECT_EQ(places[0].name, "a.jpg");
  EXPECT_EQ(places[0].traversal, "day1");
  ASSERT_TRUE(places[0].timestamp.has_value());
  EXPECT_DOUBLE_EQ(*places[0].timestamp, 12.5);
  EXPECT_EQ(places[0].meta_json, R"({"x":1})");
  EXPECT_EQ(places[0].image_sha256, "ab12");
  EXPECT_FALSE(places[1].timestamp.has_value());
  EXPECT_EQ(places[1].seq, 3);
  EXPECT_EQ(places[1].image_sha256, "");
  EXPECT_EQ(std::vector<float>(rows.begin(), rows.begin() + 128), d1);
  EXPECT_EQ(std::vector<float>(rows.begin() + 128, rows.end()), d2);
  auto travs = TraversalsOf(*db, m.id);
  ASSERT_EQ(travs.size(), 2u);
  EXPECT_EQ(MaxSeqOf(*db, m.id, "night"), 3);
  EXPECT_EQ(MaxSeqOf(*db, m.id, "nope"), -1);
}

TEST_F(StorageTest, bulk_import_stores_all_places_or_none) {
  auto db = Open();
  MapRow m;
  ASSERT_TRUE(db->CreateMap("bulk", "id", 2, &m).ok());
  std::vector<PlaceRow> batch(3);
  std::vector<float> rows = {0, 1, 2, 3, 4, 5};
  for (size_t i = 0; i < batch.size(); ++i)
    batch[i].map_id = m.id, batch[i].traversal = "t", batch[i].seq = static_cast<int64_t>(i), batch[i].name = "p";
  ASSERT_TRUE(db->AddPlaces(&batch, rows.data(), 2).ok());
  EXPECT_LT(batch[0].id, batch[1].id);
  EXPECT_LT(batch[1].id, batch[2].id);
  // A second batch whose last place takes a seq already stored: nothing of it is kept.
  std::vector<PlaceRow> bad(2);
  bad[0].map_id = m.id, bad[0].traversal = "t", bad[0].seq = 10, bad[0].name = "new";
  bad[1].map_id = m.id, bad[1].traversal = "t", bad[1].seq = 1, bad[1].name = "clash";
  const Status s = db->AddPlaces(&bad, rows.data(), 2);
  EXPECT_FALSE(s.ok());
  EXPECT_EQ(s.code(), revisit::StatusCode::kAlreadyExists);
  const PlaceRows loaded = ValueOf(db->LoadPlaces(m.id, 2));
  const std::vector<PlaceRow>& places = loaded.places;
  const std::vector<float>& stored = loaded.descriptors;
  ASSERT_EQ(places.size(), 3u);
  EXPECT_EQ(stored, rows);
  EXPECT_EQ(MaxSeqOf(*db, m.id, "t"), 2);
}

TEST_F(StorageTest, delete_places_by_seq_or_traversal) {
  auto db = Open();
  MapRow m;
  ASSERT_TRUE(db->CreateMap("m", "id", 2, &m).ok());
  const float d[2] = {1, 2};
  for (const char* t : {"a", "b"})
    for (int64_t seq = 0; seq < 3; ++seq) {
      PlaceRow p;
      p.map_id = m.id, p.traversal = t, p.seq = seq, p.name = std::string(t) + std::to_string(seq);
      ASSERT_TRUE(db->AddPlace(&p, d, 2).ok());
    }
  std::vector<int64_t> gone;
  ASSERT_TRUE(db->DeletePlaces(m.id, "a", 1, &gone).ok());
  ASSERT_EQ(gone.size(), 1u);
  EXPECT_EQ(db->DeletePlaces(m.id, "a", 1, &gone).code(), revisit::StatusCode::kNotFound);
  EXPECT_EQ(db->DeletePlaces(m.id, "nope", std::nullopt, &gone).code(), revisit::StatusCode::kNotFound);
  ASSERT_TRUE(db->DeletePlaces(m.id, "b", std::nullopt, &gone).ok());
  EXPECT_EQ(gone.size(), 3u);
  const PlaceRows loaded = ValueOf(db->LoadPlaces(m.id, 2));
  const std::vector<PlaceRow>& places = loaded.places;
  const std::vector<float>& rows = loaded.descriptors;
  ASSERT_EQ(places.size(), 2u);
  EXPECT_EQ(places[0].name, "a0");
  EXPECT_EQ(places[1].name, "a2");
  EXPECT_EQ(rows.size(), 4u);
  auto travs = TraversalsOf(*db, m.id);
  ASSERT_EQ(travs.size(), 1u);  // "b" went with its last place
  EXPECT_EQ(travs[0].name, "a");
  EXPECT_EQ(travs[0].places, 2);
  EXPECT_EQ(travs[0].first_seq, 0);
  EXPECT_EQ(travs[0].last_seq, 2);
  sqlite3* raw = nullptr;
  ASSERT_EQ(sqlite3_open(path_.c_str(), &raw), SQLITE_OK);
  sqlite3_stmt* st = nullptr;
  ASSERT_EQ(sqlite3_prepare_v2(raw, "SELECT COUNT(*) FROM descriptors", -1, &st, nullptr), SQLITE_OK);
  ASSERT_EQ(sqlite3_step(st), SQLITE_ROW);
  EXPECT_EQ(sqlite3_column_int(st, 0), 2);  // the deleted places' descriptors are gone too
  sqlite3_finalize(st);
  sqlite3_close(raw);
}

TEST_F(StorageTest, index_blob_save_and_load) {
  auto db = Open();
  MapRow m;
  ASSERT_TRUE(db->CreateMap("m", "id", 4, &m).ok());
  EXPECT_EQ(db->LoadIndexBlob(m.id).status().code(), revisit::StatusCode::kNotFound);
  std::string data("RVKD\0\x01binary", 12);
  ASSERT_TRUE(db->SaveIndexBlob(m.id, data).ok());
  const auto blob = db->LoadIndexBlob(m.id);
  ASSERT_TRUE(blob.ok());
  EXPECT_EQ(blob->data, data);
}

TEST_F(StorageTest, delete_map_removes_everything) {
  auto db = Open();
  MapRow m = MapWithOnePlace(*db, "x");
  ASSERT_TRUE(db->SaveIndexBlob(m.id, "blob").ok());
  ASSERT_TRUE(db->DeleteMap("m").ok());
  EXPECT_EQ(db->DeleteMap("m").code(), revisit::StatusCode::kNotFound);
  EXPECT_TRUE(MapsOf(*db).empty());
  const PlaceRows loaded = ValueOf(db->LoadPlaces(m.id, 2));
  const std::vector<PlaceRow>& places = loaded.places;
  EXPECT_TRUE(places.empty());
}

TEST_F(StorageTest, interrupted_transaction_leaves_database_consistent) {
  auto db = Open();
  MapRow m = MapWithOnePlace(*db, "kept");
  const float d[2] = {1, 2};
  // Make the descriptor insert fail after the place row was written: the whole upload must
  // roll back, leaving no place without a descriptor.
  ExecSql(
      "CREATE TRIGGER fail_desc BEFORE INSERT ON descriptors "
      "BEGIN SELECT RAISE(ABORT, 'disk full (simulated)'); END;");
  PlaceRow bad;
  bad.map_id = m.id, bad.traversal = "t2", bad.name = "lost";
  Status s = db->AddPlace(&bad, d, 2);
  EXPECT_FALSE(s.ok());
  EXPECT_EQ(s.code(), revisit::StatusCode::kStorageError);
  EXPECT_NE(s.message().find("disk full"), std::string::npos);
  ExecSql("DROP TRIGGER fail_desc");
  db.reset();
  auto again = Open();
  const PlaceRows loaded = ValueOf(again->LoadPlaces(m.id, 2));
  const std::vector<PlaceRow>& places = loaded.places;
  ASSERT_EQ(places.size(), 1u);
  EXPECT_EQ(places[0].name, "kept");
  EXPECT_EQ(TraversalsOf(*again, m.id).size(), 1u);  // the half-made traversal rolled back too
}

TEST_F(StorageTest, a_statement_that_does_not_prepare_is_reported) {
  auto db = Open();
  MapRow m = MapWithOnePlace(*db, "kept");
  ExecSql("ALTER TABLE descriptors RENAME TO descriptors_elsewhere");  // another program's doing
  const Status s = db->LoadPlaces(m.id, 2).status();
  EXPECT_FALSE(s.ok());
  EXPECT_EQ(s.code(), revisit::StatusCode::kStorageError);
  EXPECT_NE(s.message().find("no such table"), std::string::npos) << s.message();
}

TEST_F(StorageTest, refuses_a_file_that_is_not_sqlite) {
  {
    std::ofstream f(path_);
    f << "this is not a database, just text that is long enough to have a header......";
  }
  Status s;
  auto db = Database::Open(path_, &s);
  EXPECT_FALSE(db);
  EXPECT_EQ(s.code(), revisit::StatusCode::kStorageError);
}

TEST_F(StorageTest, refuses_a_newer_schema) {
  Open().reset();
  ExecSql("UPDATE meta SET value='99' WHERE key='schema_version'");
  Status s;
  EXPECT_FALSE(Database::Open(path_, &s));
  EXPECT_NE(s.message().find("newer"), std::string::npos);
}

TEST_F(StorageTest, migrates_a_version_1_file_and_keeps_its_places) {
  // A file as a version-1 build wrote it: places without image hashes.
  {
    sqlite3* raw = nullptr;
    ASSERT_EQ(sqlite3_open(path_.c_str(), &raw), SQLITE_OK);
    const char* v1 = R"sql(
      CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
      INSERT INTO meta VALUES ('schema_version', '1');
      CREATE TABLE maps (id INTEGER PRIMARY KEY, name TEXT NOT NULL UNIQUE, model_identity TEXT NOT NULL,
                         dim INTEGER NOT NULL, created_at REAL NOT NULL);
      CREATE TABLE traversals (id INTEGER PRIMARY KEY, map_id INTEGER NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
                               name TEXT NOT NULL, UNIQUE (map_id, name));
      CREATE TABLE places (id INTEGER PRIMARY KEY, map_id INTEGER NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
                           traversal_id INTEGER NOT NULL REFERENCES traversals(id) ON DELETE CASCADE,
                           seq INTEGER NOT NULL, name TEXT NOT NULL, timestamp REAL, meta TEXT NOT NULL DEFAULT '{}');
      CREATE TABLE descriptors (place_id INTEGER PRIMARY KEY REFERENCES places(id) ON DELETE CASCADE, data BLOB NOT NULL);
      CREATE TABLE index_blobs (map_id INTEGER PRIMARY KEY REFERENCES maps(id) ON DELETE CASCADE, data BLOB NOT NULL,
                                saved_at REAL NOT NULL);
      INSERT INTO maps VALUES (1, 'old', 'id', 2, 0);
      INSERT INTO traversals VALUES (1, 1, 't');
      INSERT INTO places VALUES (1, 1, 1, 0, 'old.jpg', NULL, '{}');
      INSERT INTO descriptors VALUES (1, x'0000803f00000040');
    )sql";
    ASSERT_EQ(sqlite3_exec(raw, v1, nullptr, nullptr, nullptr), SQLITE_OK) << sqlite3_errmsg(raw);
    sqlite3_close(raw);
  }
  {
    auto db = Open();
    ASSERT_TRUE(db);
    const auto got = db->GetMap("old");
    ASSERT_TRUE(got.ok()) << got.status().message();
    const MapRow m = *got;
    PlaceRow p;
    p.map_id = m.id, p.traversal = "t", p.seq = 1, p.name = "new.jpg", p.image_sha256 = "cd34";
    const float d[2] = {3, 4};
    ASSERT_TRUE(db->AddPlace(&p, d, 2).ok());
  }
  auto db = Open();
  const PlaceRows loaded = ValueOf(db->LoadPlaces(1, 2));
  const std::vector<PlaceRow>& places = loaded.places;
  const std::vector<float>& rows = loaded.descriptors;
  ASSERT_EQ(places.size(), 2u);
  EXPECT_EQ(places[0].name, "old.jpg");
  EXPECT_EQ(places[0].image_sha256, "");
  EXPECT_EQ(places[1].image_sha256, "cd34");
  EXPECT_EQ(rows, (std::vector<float>{1, 2, 3, 4}));
  sqlite3* raw = nullptr;
  ASSERT_EQ(sqlite3_open(path_.c_str(), &raw), SQLITE_OK);
  sqlite3_stmt* st = nullptr;
  ASSERT_EQ(sqlite3_prepare_v2(raw, "SELECT value FROM meta WHERE key = 'schema_version'", -1, &st, nullptr),
            SQLITE_OK);
  ASSERT_EQ(sqlite3_step(st), SQLITE_ROW);
  EXPECT_EQ(std::string(reinterpret_cast<const char*>(sqlite3_column_text(st, 0))),
            std::to_string(Database::kSchemaVersion));
  sqlite3_finalize(st);
  sqlite3_close(raw);
}

TEST_F(StorageTest, schema_3_keeps_one_place_per_seq_and_moves_older_duplicates_to_the_end) {
  // A schema-2 file where two servers stored seq 0 and seq 1 of one traversal twice.
  {
    auto db = Open();
    MapRow m = MapWithOnePlace(*db, "a.jpg");  // seq 0
    const float d[2] = {5, 6};
    PlaceRow p;
    p.map_id = m.id, p.traversal = "t", p.seq = 1, p.name = "b.jpg";
    ASSERT_TRUE(db->AddPlace(&p, d, 2).ok());
  }
  ExecSql("DROP INDEX places_one_per_seq");
  ExecSql("UPDATE meta SET value='2' WHERE key='schema_version'");
  ExecSql(
      "INSERT INTO places(map_id, traversal_id, seq, name, meta) SELECT map_id, traversal_id, seq, 'dup-' || name, "
      "meta FROM places");
  ExecSql("INSERT INTO descriptors SELECT p.id, x'0000803f00000040' FROM places p WHERE p.name LIKE 'dup-%'");
  auto db = Open();
  ASSERT_TRUE(db);
  EXPECT_EQ(db->migrated_duplicates(), 2);
  const PlaceRows loaded = ValueOf(db->LoadPlaces(1, 2));
  const std::vector<PlaceRow>& places = loaded.places;
  ASSERT_EQ(places.size(), 4u);  // nothing lost
  std::set<int64_t> seqs;
  for (const auto& p : places) seqs.insert(p.seq);
  EXPECT_EQ(seqs, (std::set<int64_t>{0, 1, 2, 3}));
  EXPECT_EQ(places[0].seq, 0);  // the first place of a seq keeps it
  EXPECT_EQ(places[1].seq, 1);
  // From now on the schema refuses a second place under a taken seq.
  PlaceRow again;
  again.map_id = 1, again.traversal = "t", again.seq = 1, again.name = "c.jpg";
  const float d[2] = {0, 0};
  Status s = db->AddPlace(&again, d, 2);
  EXPECT_FALSE(s.ok());
  EXPECT_EQ(s.code(), revisit::StatusCode::kAlreadyExists);
}

TEST_F(StorageTest, rerank_data_is_stored_with_its_place_and_deleted_with_it) {
  MapRow m;
  {
    auto db = Open();
    ASSERT_TRUE(db->CreateMap("m", "id", 2, &m).ok());
    const float d[2] = {1, 2};
    const std::string second("\x01\x02\x03\x04\x05\x06", 6);
    for (int i = 0; i < 3; ++i) {
      PlaceRow p;
      p.map_id = m.id, p.traversal = i < 2 ? "a" : "b", p.seq = i, p.name = "p" + std::to_string(i);
      // Place 1 has no second stage (as one stored by a model without one).
      ASSERT_TRUE(db->AddPlace(&p, d, 2, nullptr, i == 1 ? nullptr : &second).ok());
    }
  }
  auto db = Open();  // across a reopen
  PlaceRows loaded = ValueOf(db->LoadPlaces(m.id, 2, /*with_rerank=*/true));
  const std::vector<std::string>& rerank = loaded.rerank;
  ASSERT_EQ(rerank.size(), 3u);
  EXPECT_EQ(rerank[0], std::string("\x01\x02\x03\x04\x05\x06", 6));
  EXPECT_TRUE(rerank[1].empty());
  EXPECT_EQ(rerank[2], rerank[0]);
  std::vector<int64_t> deleted;
  ASSERT_TRUE(db->DeletePlaces(m.id, "a", std::nullopt, &deleted).ok());
  loaded = ValueOf(db->LoadPlaces(m.id, 2, /*with_rerank=*/true));
  ASSERT_EQ(rerank.size(), 1u);
  EXPECT_EQ(loaded.places[0].name, "p2");
  db.reset();
  // The deleted places' rows are gone from the table itself, not only from the join.
  sqlite3* raw;
  ASSERT_EQ(sqlite3_open(path_.c_str(), &raw), SQLITE_OK);
  sqlite3_stmt* st;
  ASSERT_EQ(sqlite3_prepare_v2(raw, "SELECT COUNT(*) FROM rerank_data", -1, &st, nullptr), SQLITE_OK);
  ASSERT_EQ(sqlite3_step(st), SQLITE_ROW);
  EXPECT_EQ(sqlite3_column_int(st, 0), 1);
  sqlite3_finalize(st);
  sqlite3_close(raw);
}
