// The storage interface on both implementations: every test here runs on a SQLite file and on a
// PostgreSQL database of its own (tests/pg_test_util.h), and must behave the same. Tests of one
// backend's own traits (SQLite's file format and migrations: storage_test.cc; PostgreSQL's
// replicas, locks and reconnection) follow the shared ones.
#include <libpq-fe.h>
#include <sqlite3.h>

#include <chrono>
#include <filesystem>
#include <future>
#include <map>
#include <memory>
#include <set>
#include <thread>

#include <gtest/gtest.h>

#include "storage/copy.h"
#include "storage/database.h"
#include "tests/failing_database.h"
#include "tests/pg_test_util.h"
#include "tests/storage_reads.h"
#include "tests/test_util.h"

namespace fs = std::filesystem;
using namespace revisit::storage;
using revisit::testing::MapsOf;
using revisit::testing::MaxSeqOf;
using revisit::testing::TraversalsOf;
using revisit::testing::ValueOf;

namespace {

class BackendTest : public ::testing::TestWithParam<std::string> {
 protected:
  void SetUp() override {
    if (GetParam() == "postgresql") {
      REVISIT_NEED_POSTGRES();
      pg_ = std::make_unique<revisit::testing::PgScratchDatabase>();
      where_ = pg_->uri();
      ASSERT_FALSE(where_.empty());
    } else {
      dir_ = revisit::testing::FreshTempDir("revisit_backend");
      where_ = (dir_ / "maps.db").string();
    }
  }
  void TearDown() override {
    pg_.reset();
    if (!dir_.empty()) fs::remove_all(dir_);
  }
  std::unique_ptr<Database> Open() {
    Status s;
    auto db = Database::Open(where_, &s);
    EXPECT_TRUE(s.ok()) << s.message();
    return db;
  }
  // Runs `sql` on the database through a connection of its own, as another program would.
  void ExecOutside(const std::string& sql) {
    if (GetParam() == "postgresql") {
      EXPECT_EQ(revisit::testing::PgExec(where_, sql), "") << sql;
      return;
    }
    sqlite3* c = nullptr;
    ASSERT_EQ(sqlite3_open(where_.c_str(), &c), SQLITE_OK);
    char* err = nullptr;
    EXPECT_EQ(sqlite3_exec(c, sql.c_str(), nullptr, nullptr, &err), SQLITE_OK) << sql << ": " << (err ? err : "");
    sqlite3_free(err);
    sqlite3_close(c);
  }
  static PlaceRow Place(const MapRow& m, const std::string& traversal, int64_t seq, const std::string& name) {
    PlaceRow p;
    p.map_id = m.id;
    p.traversal = traversal;
    p.seq = seq;
    p.name = name;
    return p;
  }

  fs::path dir_;
  std::unique_ptr<revisit::testing::PgScratchDatabase> pg_;
  std::string where_;
};

TEST_P(BackendTest, maps_are_created_listed_and_deleted) {
  auto db = Open();
  ASSERT_TRUE(db);
  EXPECT_EQ(db->shared(), GetParam() == "postgresql");
  MapRow a, b, got;
  ASSERT_TRUE(db->CreateMap("b", "model-1", 4, &b, true).ok());
  ASSERT_TRUE(db->CreateMap("a", "model-1", 4, &a).ok());
  EXPECT_NE(a.id, b.id);
  Status dup = db->CreateMap("a", "model-1", 4, nullptr);
  EXPECT_EQ(dup.code(), revisit::StatusCode::kAlreadyExists) << dup.message();
  const auto maps = MapsOf(*db);
  ASSERT_EQ(maps.size(), 2u);
  EXPECT_EQ(maps[0].name, "a");  // name order
  EXPECT_TRUE(maps[1].keep_images);
  got = ValueOf(db->GetMap("b"));
  EXPECT_EQ(got.id, b.id);
  EXPECT_EQ(got.model_identity, "model-1");
  EXPECT_EQ(got.dim, 4);
  EXPECT_DOUBLE_EQ(got.created_at, b.created_at);
  EXPECT_EQ(db->GetMap("c").status().code(), revisit::StatusCode::kNotFound);
  ASSERT_TRUE(db->DeleteMap("a").ok());
  EXPECT_EQ(db->DeleteMap("a").code(), revisit::StatusCode::kNotFound);
  EXPECT_EQ(MapsOf(*db).size(), 1u);
}

TEST_P(BackendTest, a_read_that_fails_is_an_error_and_only_a_missing_row_is_not_found) {
  auto db = Open();
  ASSERT_TRUE(db);
  MapRow m;
  ASSERT_TRUE(db->CreateMap("m", "id", 2, &m).ok());
  const float d[2] = {1, 2};
  PlaceRow p = Place(m, "t", 0, "p");
  ASSERT_TRUE(db->AddPlace(&p, d, 2).ok());
  const Status missing = db->GetMap("nope").status();
  EXPECT_EQ(missing.code(), revisit::StatusCode::kNotFound) << missing.message();
  EXPECT_NE(missing.message().find("nope"), std::string::npos) << missing.message();
  // A table moved away by another program: each read fails as a storage error, and none of them
  // reads as "no such map" or "no such traversal".
  ExecOutside("ALTER TABLE maps RENAME TO maps_moved");
  Status s = db->GetMap("m").status();
  EXPECT_FALSE(s.ok());
  EXPECT_NE(s.code(), revisit::StatusCode::kNotFound) << s.message();
  const auto maps = db->ListMaps();
  EXPECT_FALSE(maps.ok());  // not an empty list
  EXPECT_NE(maps.status().code(), revisit::StatusCode::kNotFound) << maps.status().message();
  ExecOutside("ALTER TABLE maps_moved RENAME TO maps");
  ExecOutside("ALTER TABLE traversals RENAME TO traversals_moved");
  EXPECT_FALSE(db->Traversals(m.id).ok());  // not an empty list
  std::vector<int64_t> deleted;
  s = db->DeletePlaces(m.id, "t", 0, &deleted);
  EXPECT_FALSE(s.ok());
  EXPECT_NE(s.code(), revisit::StatusCode::kNotFound) << s.message();
  ExecOutside("ALTER TABLE traversals_moved RENAME TO traversals");
  // The change log's pruning mark unreadable: an error, not "never pruned".
  ExecOutside("ALTER TABLE meta RENAME TO meta_moved");
  const auto unread = db->ChangesSince(0, 100);
  EXPECT_FALSE(unread.ok()) << (unread.ok() ? unread->size() : 0) << " changes";
  ExecOutside("ALTER TABLE meta_moved RENAME TO meta");
  // Back in place: every read works again, and the place is still there.
  EXPECT_EQ(ValueOf(db->GetMap("m")).id, m.id);
  EXPECT_EQ(MapsOf(*db).size(), 1u);
  ASSERT_EQ(TraversalsOf(*db, m.id).size(), 1u);
  EXPECT_EQ(MaxSeqOf(*db, m.id, "t"), 0);
  EXPECT_EQ(ValueOf(db->ChangesSince(0, 100)).size(), 2u);
  ASSERT_TRUE(db->GetDescriptor(p.id, 2).ok());
  // A deleted place's descriptor: not found, and the message is about the place, not a map.
  ASSERT_TRUE(db->DeletePlaces(m.id, "t", 0, &deleted).ok());
  s = db->GetDescriptor(p.id, 2).status();
  EXPECT_EQ(s.code(), revisit::StatusCode::kNotFound);
  EXPECT_NE(s.message().find("place " + std::to_string(p.id)), std::string::npos) << s.message();
  EXPECT_EQ(s.message().find("map"), std::string::npos) << s.message();
  EXPECT_EQ(MaxSeqOf(*db, m.id, "t"), -1);  // gone with its last place
  const Status still_missing = db->GetMap("nope").status();
  EXPECT_EQ(still_missing.code(), revisit::StatusCode::kNotFound) << still_missing.message();
}

TEST_P(BackendTest, places_round_trip_with_their_descriptors_rerank_data_and_images_across_reopen) {
  MapRow m;
  std::vector<int64_t> ids;
  {
    auto db = Open();
    ASSERT_TRUE(db->CreateMap("m", "id", 3, &m, true).ok());
    for (int i = 0; i < 5; ++i) {
      PlaceRow p = Place(m, i < 3 ? "day" : "night", i < 3 ? i : i - 3, "p" + std::to_string(i));
      if (i == 1) p.timestamp = 1700000000.25;
      p.meta_json = R"({"x": )" + std::to_string(i) + "}";
      p.image_sha256 = std::string(64, 'a' + i);
      const float d[3] = {float(i), 0.5f, -1.0f / (i + 1)};
      const std::string image = "jpeg-bytes-" + std::to_string(i), second = std::string(8, char(i));
      ASSERT_TRUE(db->AddPlace(&p, d, 3, &image, i % 2 ? &second : nullptr).ok());
      ids.push_back(p.id);
    }
  }
  auto db = Open();
  PlaceRows loaded = ValueOf(db->LoadPlaces(m.id, 3, /*with_rerank=*/true));
  std::vector<PlaceRow>& places = loaded.places;
  std::vector<float>& rows = loaded.descriptors;
  std::vector<std::string>& rerank = loaded.rerank;
  ASSERT_EQ(places.size(), 5u);
  for (int i = 0; i < 5; ++i) {
    EXPECT_EQ(places[i].id, ids[i]);
    EXPECT_EQ(places[i].name, "p" + std::to_string(i));
    EXPECT_EQ(places[i].image_sha256, std::string(64, 'a' + i));
    EXPECT_EQ(rows[i * 3], float(i));
    EXPECT_EQ(rows[i * 3 + 2], -1.0f / (i + 1));
    EXPECT_EQ(rerank[i], i % 2 ? std::string(8, char(i)) : std::string());
  }
  EXPECT_EQ(places[3].traversal, "night");
  EXPECT_EQ(places[3].seq, 0);
  ASSERT_TRUE(places[1].timestamp.has_value());
  EXPECT_DOUBLE_EQ(*places[1].timestamp, 1700000000.25);
  EXPECT_FALSE(places[0].timestamp.has_value());
  EXPECT_EQ(places[4].meta_json, R"({"x": 4})");

  // A subset by id (one of them not there).
  loaded = ValueOf(db->GetPlaces(m.id, {ids[4], ids[1], 999999}, 3, /*with_rerank=*/true));
  ASSERT_EQ(places.size(), 2u);
  EXPECT_EQ(places[0].id, ids[1]);  // id order
  EXPECT_EQ(rows[3], 4.0f);
  EXPECT_EQ(rerank[0], std::string(8, char(1)));
  const auto d = db->GetDescriptor(ids[2], 3);
  ASSERT_TRUE(d.ok());
  ASSERT_EQ(d->size(), 3u);
  EXPECT_EQ((*d)[0], 2.0f);
  EXPECT_EQ(db->GetDescriptor(999999, 3).status().code(), revisit::StatusCode::kNotFound);

  const auto images = db->ImageStats(m.id);
  ASSERT_TRUE(images.ok());
  EXPECT_EQ(images->count, 5);
  EXPECT_EQ(images->bytes, 5 * 12);
  std::vector<int64_t> seen;
  ASSERT_TRUE(db->ForEachImage(m.id, [&](int64_t id, const std::string& image) {
                  EXPECT_EQ(image, "jpeg-bytes-" + std::to_string(seen.size()));
                  seen.push_back(id);
                  return revisit::Status::Ok();
                }).ok());
  EXPECT_EQ(seen, ids);
  const auto travs = TraversalsOf(*db, m.id);
  ASSERT_EQ(travs.size(), 2u);
  EXPECT_EQ(travs[0].name, "day");
  EXPECT_EQ(travs[0].places, 3);
  EXPECT_EQ(travs[0].last_seq, 2);
  EXPECT_EQ(MaxSeqOf(*db, m.id, "night"), 1);
  EXPECT_EQ(MaxSeqOf(*db, m.id, "dusk"), -1);
}

TEST_P(BackendTest, a_taken_seq_is_refused_and_a_negative_seq_takes_the_next) {
  auto db = Open();
  MapRow m;
  ASSERT_TRUE(db->CreateMap("m", "id", 2, &m).ok());
  const float d[2] = {1, 2};
  PlaceRow a = Place(m, "t", 4, "a"), b = Place(m, "t", 4, "b"), c = Place(m, "t", -1, "c"), e = Place(m, "u", -1, "e");
  ASSERT_TRUE(db->AddPlace(&a, d, 2).ok());
  Status taken = db->AddPlace(&b, d, 2);
  EXPECT_EQ(taken.code(), revisit::StatusCode::kAlreadyExists) << taken.message();
  ASSERT_TRUE(db->AddPlace(&c, d, 2).ok());
  EXPECT_EQ(c.seq, 5);
  ASSERT_TRUE(db->AddPlace(&e, d, 2).ok());
  EXPECT_EQ(e.seq, 0);
  EXPECT_EQ(ValueOf(db->LoadPlaces(m.id, 2)).places.size(), 3u);  // the refused one left nothing
}

TEST_P(BackendTest, a_place_for_a_deleted_map_is_not_found) {
  auto db = Open();
  MapRow m;
  ASSERT_TRUE(db->CreateMap("m", "id", 2, &m).ok());
  ASSERT_TRUE(db->DeleteMap("m").ok());
  const float d[2] = {1, 2};
  PlaceRow p = Place(m, "t", 0, "p");
  EXPECT_EQ(db->AddPlace(&p, d, 2).code(), revisit::StatusCode::kNotFound);
}

TEST_P(BackendTest, bulk_import_stores_all_places_or_none) {
  auto db = Open();
  MapRow m;
  ASSERT_TRUE(db->CreateMap("m", "id", 2, &m).ok());
  std::vector<float> rows = {1, 2, 3, 4, 5, 6};
  std::vector<PlaceRow> batch = {Place(m, "t", 0, "a"), Place(m, "t", 1, "b"), Place(m, "t", 0, "dup")};
  EXPECT_EQ(db->AddPlaces(&batch, rows.data(), 2).code(), revisit::StatusCode::kAlreadyExists);
  EXPECT_TRUE(ValueOf(db->LoadPlaces(m.id, 2)).places.empty());
  batch.pop_back();
  const std::vector<std::string> second = {"x", ""};
  ASSERT_TRUE(db->AddPlaces(&batch, rows.data(), 2, &second).ok());
  EXPECT_LT(batch[0].id, batch[1].id);
  const PlaceRows loaded = ValueOf(db->LoadPlaces(m.id, 2, /*with_rerank=*/true));
  ASSERT_EQ(loaded.places.size(), 2u);
  EXPECT_EQ(loaded.descriptors, std::vector<float>({1, 2, 3, 4}));
  EXPECT_EQ(loaded.rerank, second);
}

TEST_P(BackendTest, delete_places_by_seq_or_traversal_and_drop_an_emptied_traversal) {
  auto db = Open();
  MapRow m;
  ASSERT_TRUE(db->CreateMap("m", "id", 2, &m).ok());
  const float d[2] = {1, 2};
  std::vector<int64_t> ids;
  for (int i = 0; i < 3; ++i) {
    PlaceRow p = Place(m, "t", i, "p");
    ASSERT_TRUE(db->AddPlace(&p, d, 2).ok());
    ids.push_back(p.id);
  }
  PlaceRow u = Place(m, "u", 0, "u");
  ASSERT_TRUE(db->AddPlace(&u, d, 2).ok());
  std::vector<int64_t> deleted;
  ASSERT_TRUE(db->DeletePlaces(m.id, "t", 1, &deleted).ok());
  EXPECT_EQ(deleted, std::vector<int64_t>({ids[1]}));
  EXPECT_EQ(db->DeletePlaces(m.id, "t", 1, &deleted).code(), revisit::StatusCode::kNotFound);
  EXPECT_EQ(db->DeletePlaces(m.id, "nope", std::nullopt, &deleted).code(), revisit::StatusCode::kNotFound);
  ASSERT_TRUE(db->DeletePlaces(m.id, "t", std::nullopt, &deleted).ok());
  EXPECT_EQ(deleted, std::vector<int64_t>({ids[0], ids[2]}));
  const auto travs = TraversalsOf(*db, m.id);
  ASSERT_EQ(travs.size(), 1u);
  EXPECT_EQ(travs[0].name, "u");
  EXPECT_EQ(db->GetDescriptor(ids[0], 2).status().code(), revisit::StatusCode::kNotFound);  // gone with its place
}

TEST_P(BackendTest, replacing_descriptors_switches_the_model_and_drops_the_saved_index) {
  auto db = Open();
  MapRow m;
  ASSERT_TRUE(db->CreateMap("m", "old", 2, &m, true).ok());
  const float d[2] = {1, 2};
  PlaceRow p = Place(m, "t", 0, "p");
  const std::string second = "old-second";
  ASSERT_TRUE(db->AddPlace(&p, d, 2, nullptr, &second).ok());
  ASSERT_TRUE(db->SaveIndexBlob(m.id, "blob").ok());
  const std::vector<std::string> fresh = {"new-second"};
  ASSERT_TRUE(db->ReplaceDescriptors(m.id, "new", 3, {p.id}, {7, 8, 9}, &fresh).ok());
  const MapRow got = ValueOf(db->GetMap("m"));
  EXPECT_EQ(got.model_identity, "new");
  EXPECT_EQ(got.dim, 3);
  const PlaceRows loaded = ValueOf(db->LoadPlaces(m.id, 3, /*with_rerank=*/true));
  EXPECT_EQ(loaded.descriptors, std::vector<float>({7, 8, 9}));
  EXPECT_EQ(loaded.rerank, fresh);
  EXPECT_EQ(db->LoadIndexBlob(m.id).status().code(), revisit::StatusCode::kNotFound);
}

TEST_P(BackendTest, replacing_rerank_data_changes_only_that_of_the_map_places_that_have_some) {
  auto db = Open();
  MapRow m, other;
  ASSERT_TRUE(db->CreateMap("m", "id", 2, &m, true).ok());
  ASSERT_TRUE(db->CreateMap("other", "id", 2, &other, true).ok());
  const float d[2] = {1, 2};
  PlaceRow a = Place(m, "t", 0, "a"), b = Place(m, "t", 1, "b"), c = Place(other, "t", 0, "c");
  const std::string sa = "a-layer", sc = "c-layer";
  ASSERT_TRUE(db->AddPlace(&a, d, 2, nullptr, &sa).ok());
  ASSERT_TRUE(db->AddPlace(&b, d, 2).ok());  // no rerank data
  ASSERT_TRUE(db->AddPlace(&c, d, 2, nullptr, &sc).ok());
  ASSERT_TRUE(db->SaveIndexBlob(m.id, "blob").ok());
  // Only rows still of the form read (7 bytes starting "a-"): a row another writer changed stays.
  PlaceRow e = Place(m, "t", 2, "e");
  const std::string se = "e-other";
  ASSERT_TRUE(db->AddPlace(&e, d, 2, nullptr, &se).ok());
  const int64_t changes = ValueOf(db->LatestChange());
  // b has none and c is another map's: both stay as they are.
  ASSERT_TRUE(
      db->ReplaceRerank(m.id, {a.id, b.id, c.id, e.id}, {"a-codes", "b-codes", "c-codes", "e-codes"}, "a-", 7).ok());
  EXPECT_EQ(ValueOf(db->LoadPlaces(m.id, 2, true)).rerank, std::vector<std::string>({"a-codes", "", "e-other"}));
  ASSERT_TRUE(db->ReplaceRerank(m.id, {a.id}, {"again"}, "a-", 7).ok());  // now "a-codes": 7 bytes, "a-"
  ASSERT_TRUE(db->ReplaceRerank(m.id, {a.id}, {"never"}, "a-", 8).ok());  // the size differs
  EXPECT_EQ(ValueOf(db->LoadPlaces(m.id, 2, true)).rerank[0], "again");
  EXPECT_EQ(ValueOf(db->LoadPlaces(other.id, 2, true)).rerank, std::vector<std::string>({"c-layer"}));
  EXPECT_EQ(ValueOf(db->LoadIndexBlob(m.id)).data, "blob");  // the saved index is kept
  EXPECT_EQ(ValueOf(db->LatestChange()), changes);                // and no change is logged
  EXPECT_EQ(ValueOf(db->LoadPlaces(m.id, 2, false)).descriptors, std::vector<float>({1, 2, 1, 2, 1, 2}));
}

TEST_P(BackendTest, index_blob_round_trips_with_the_change_it_describes) {
  auto db = Open();
  MapRow m;
  ASSERT_TRUE(db->CreateMap("m", "id", 2, &m).ok());
  EXPECT_EQ(db->LoadIndexBlob(m.id).status().code(), revisit::StatusCode::kNotFound);
  EXPECT_EQ(ValueOf(db->IndexBlobChange(m.id)), 0);
  std::string bytes(1 << 20, '\0');
  for (size_t i = 0; i < bytes.size(); ++i) bytes[i] = char(i * 7 + 3);
  ASSERT_TRUE(db->SaveIndexBlob(m.id, bytes, 42).ok());
  ASSERT_TRUE(db->SaveIndexBlob(m.id, bytes + "x", 43).ok());  // replaces
  const auto blob = db->LoadIndexBlob(m.id);
  ASSERT_TRUE(blob.ok());
  EXPECT_EQ(blob->data, bytes + "x");
  EXPECT_EQ(ValueOf(db->IndexBlobChange(m.id)), 43);
}

TEST_P(BackendTest, every_write_is_in_the_change_log_in_order) {
  auto db = Open();
  const auto start = db->LatestChange();
  ASSERT_TRUE(start.ok());
  EXPECT_EQ(*start, 0);
  MapRow m;
  ASSERT_TRUE(db->CreateMap("m", "id", 2, &m).ok());
  const float d[2] = {1, 2};
  PlaceRow a = Place(m, "t", 0, "a"), b = Place(m, "t", 1, "b"), dup = Place(m, "t", 1, "dup");
  ASSERT_TRUE(db->AddPlace(&a, d, 2).ok());
  ASSERT_TRUE(db->AddPlace(&b, d, 2).ok());
  ASSERT_FALSE(db->AddPlace(&dup, d, 2).ok());  // refused: logs nothing
  std::vector<int64_t> deleted;
  ASSERT_TRUE(db->DeletePlaces(m.id, "t", 0, &deleted).ok());
  ASSERT_TRUE(db->ReplaceDescriptors(m.id, "id2", 2, {b.id}, {3, 4}).ok());
  ASSERT_TRUE(db->DeleteMap("m").ok());
  std::vector<Change> changes = ValueOf(db->ChangesSince(0, 100));
  ASSERT_EQ(changes.size(), 6u);
  const std::vector<ChangeKind> kinds = {ChangeKind::kMapCreated,     ChangeKind::kPlaceAdded,
                                         ChangeKind::kPlaceAdded,     ChangeKind::kPlaceDeleted,
                                         ChangeKind::kMapRedescribed, ChangeKind::kMapDeleted};
  for (size_t i = 0; i < changes.size(); ++i) {
    EXPECT_EQ(changes[i].kind, kinds[i]) << i;
    EXPECT_EQ(changes[i].map_id, m.id);
    EXPECT_EQ(changes[i].map_name, "m");
    if (i > 0) {
      EXPECT_GT(changes[i].id, changes[i - 1].id);
    }
  }
  EXPECT_EQ(changes[1].place_id, a.id);
  EXPECT_EQ(changes[2].place_id, b.id);
  EXPECT_EQ(changes[3].place_id, a.id);
  EXPECT_GE(ValueOf(db->LatestChange()), changes.back().id);
  const auto page = db->ChangesSince(changes[3].id, 1);  // a page of one
  ASSERT_TRUE(page.ok());
  changes = *page;
  ASSERT_EQ(changes.size(), 1u);
  EXPECT_EQ(changes[0].kind, ChangeKind::kMapRedescribed);
}

TEST_P(BackendTest, pruning_keeps_the_newest_change_and_refuses_a_reader_left_behind) {
  auto db = Open();
  for (const char* name : {"a", "b", "c"}) ASSERT_TRUE(db->CreateMap(name, "id", 2, nullptr).ok());
  const std::vector<Change> all = ValueOf(db->ChangesSince(0, 100));
  ASSERT_EQ(all.size(), 3u);
  int64_t through = 0;
  ASSERT_TRUE(db->PruneChanges(-10, &through).ok());  // everything older than 10 s from now
  EXPECT_EQ(through, all[1].id);
  EXPECT_EQ(db->ChangesSince(0, 100).status().code(), revisit::StatusCode::kNotFound);
  const auto left = db->ChangesSince(through, 100);
  ASSERT_TRUE(left.ok());
  ASSERT_EQ(left->size(), 1u);
  EXPECT_EQ((*left)[0].map_name, "c");
  EXPECT_EQ(ValueOf(db->LatestChange()), all[2].id);
  ASSERT_TRUE(db->PruneChanges(3600, &through).ok());  // nothing that old: the watermark stays
  EXPECT_EQ(through, all[1].id);
}

TEST_P(BackendTest, maps_are_copied_to_another_database_as_they_are) {
  auto db = Open();
  ASSERT_TRUE(db);
  MapRow kept, plain;
  ASSERT_TRUE(db->CreateMap("kept", "model-1", 3, &kept, true).ok());
  ASSERT_TRUE(db->CreateMap("plain", "model-2", 3, &plain).ok());
  // 20 places over two traversals; every third has no kept image, every fourth no second stage.
  for (int i = 0; i < 20; ++i) {
    PlaceRow p = Place(kept, i % 2 ? "night" : "day", 100 + i, "k" + std::to_string(i) + ".jpg");
    if (i % 5) p.timestamp = 1000.5 + i;
    p.meta_json = R"({"x":)" + std::to_string(i) + "}";
    p.image_sha256 = "sha" + std::to_string(i);
    const float d[3] = {float(i), 0.5f, -float(i)};
    const std::string image = "image bytes " + std::to_string(i) + std::string(1, '\0') + "end";
    const std::string second = "second " + std::to_string(i);
    ASSERT_TRUE(db->AddPlace(&p, d, 3, i % 3 ? &image : nullptr, i % 4 ? &second : nullptr).ok()) << i;
  }
  for (int i = 0; i < 3; ++i) {
    PlaceRow p = Place(plain, "t", i, "p" + std::to_string(i));
    const float d[3] = {1, 2, float(i)};
    ASSERT_TRUE(db->AddPlace(&p, d, 3).ok());
  }
  // A place deleted before the copy is not copied.
  std::vector<int64_t> gone;
  ASSERT_TRUE(db->DeletePlaces(kept.id, "day", 104, &gone).ok());

  const fs::path other_dir = revisit::testing::FreshTempDir("revisit_copy");
  Status st;
  auto to = Database::Open((other_dir / "copy.db").string(), &st);
  ASSERT_TRUE(to) << st.message();
  CopyOptions options;
  options.batch = 4;                        // several batches, some with and some without images
  std::map<std::string, int64_t> progress;  // the last count reported, by map
  options.progress = [&](const std::string& map, int64_t done, int64_t total) {
    EXPECT_GT(done, progress[map]);
    EXPECT_LE(done, total);
    progress[map] = done;
  };
  std::vector<std::string> copied;
  st = CopyMaps(db.get(), to.get(), options, &copied);
  ASSERT_TRUE(st.ok()) << st.message();
  EXPECT_EQ(copied, (std::vector<std::string>{"kept", "plain"}));
  EXPECT_EQ(progress["kept"], 19);
  EXPECT_EQ(progress["plain"], 3);

  for (const std::string name : {"kept", "plain"}) {
    const auto got_a = db->GetMap(name), got_b = to->GetMap(name);
    ASSERT_TRUE(got_a.ok() && got_b.ok());
    const MapRow &a = *got_a, &b = *got_b;
    EXPECT_EQ(b.model_identity, a.model_identity);
    EXPECT_EQ(b.dim, a.dim);
    EXPECT_EQ(b.keep_images, a.keep_images);
    const auto read_a = db->LoadPlaces(a.id, 3, /*with_rerank=*/true);
    const auto read_b = to->LoadPlaces(b.id, 3, /*with_rerank=*/true);
    ASSERT_TRUE(read_a.ok() && read_b.ok());
    const std::vector<PlaceRow>& pa = read_a->places;
    const std::vector<PlaceRow>& pb = read_b->places;
    ASSERT_EQ(pa.size(), pb.size()) << name;
    EXPECT_EQ(read_a->descriptors, read_b->descriptors);
    EXPECT_EQ(read_a->rerank, read_b->rerank);
    std::map<int64_t, std::string> images_a, images_b;  // by position in the map
    std::map<int64_t, size_t> index_a, index_b;
    for (size_t i = 0; i < pa.size(); ++i) {
      EXPECT_EQ(pb[i].traversal, pa[i].traversal);
      EXPECT_EQ(pb[i].seq, pa[i].seq);
      EXPECT_EQ(pb[i].name, pa[i].name);
      EXPECT_EQ(pb[i].meta_json, pa[i].meta_json);
      EXPECT_EQ(pb[i].timestamp, pa[i].timestamp);
      EXPECT_EQ(pb[i].image_sha256, pa[i].image_sha256);
      index_a[pa[i].id] = i;
      index_b[pb[i].id] = i;
    }
    ASSERT_TRUE(db->ForEachImage(a.id, [&](int64_t id, const std::string& image) {
                    images_a[static_cast<int64_t>(index_a.at(id))] = image;
                    return Status::Ok();
                  }).ok());
    ASSERT_TRUE(to->ForEachImage(b.id, [&](int64_t id, const std::string& image) {
                    images_b[static_cast<int64_t>(index_b.at(id))] = image;
                    return Status::Ok();
                  }).ok());
    EXPECT_EQ(images_a, images_b) << name;
    if (name == "kept") {
      EXPECT_EQ(pa.size(), 19u);
      EXPECT_EQ(images_a.size(), 12u);  // 19 places, those with i % 3 != 0 (less the deleted one)
    }
  }
  // Again: every map exists there now, so nothing is copied and nothing changes.
  st = CopyMaps(db.get(), to.get(), {}, &copied);
  EXPECT_EQ(st.code(), revisit::StatusCode::kAlreadyExists) << st.message();
  EXPECT_TRUE(copied.empty());
  EXPECT_EQ(MapsOf(*to).size(), 2u);
  // A map that is not there, and a database copied onto itself, are refused.
  CopyOptions missing;
  missing.maps = {"nope"};
  EXPECT_EQ(CopyMaps(db.get(), to.get(), missing, &copied).code(), revisit::StatusCode::kNotFound);
  EXPECT_EQ(CopyMaps(db.get(), db.get(), {}, &copied).code(), revisit::StatusCode::kInvalidArgument);
  // A map named twice is copied once; a source without maps is refused rather than "copied".
  auto third = Database::Open((other_dir / "third.db").string(), &st);
  ASSERT_TRUE(third) << st.message();
  CopyOptions twice;
  twice.maps = {"plain", "plain"};
  st = CopyMaps(db.get(), third.get(), twice, &copied);
  EXPECT_TRUE(st.ok()) << st.message();
  EXPECT_EQ(copied, std::vector<std::string>{"plain"});
  auto empty = Database::Open((other_dir / "empty.db").string(), &st);
  ASSERT_TRUE(empty) << st.message();
  EXPECT_EQ(CopyMaps(empty.get(), third.get(), {}, &copied).code(), revisit::StatusCode::kNotFound);
  empty.reset();
  third.reset();
  to.reset();
  fs::remove_all(other_dir);
}

INSTANTIATE_TEST_SUITE_P(Backends, BackendTest, ::testing::Values("sqlite", "postgresql"),
                         [](const ::testing::TestParamInfo<std::string>& info) { return info.param; });

// ---- A source that fails on cue (tests/failing_database.h, on a SQLite file) ----

TEST(CopyMaps, a_source_whose_list_of_maps_cannot_be_read_is_that_failure_not_an_empty_source) {
  const fs::path dir = revisit::testing::FreshTempDir("revisit_copy_failing");
  auto from = revisit::testing::FailingDatabase::OnSqliteFile(dir / "from.db");
  ASSERT_TRUE(from);
  ASSERT_TRUE(from->CreateMap("m", "id", 2, nullptr).ok());
  Status st;
  auto to = Database::Open((dir / "to.db").string(), &st);
  ASSERT_TRUE(to) << st.message();
  from->fail_next("ListMaps", Status::Error(revisit::StatusCode::kStorageError, "disk I/O error"));
  std::vector<std::string> copied;
  st = CopyMaps(from.get(), to.get(), {}, &copied);
  EXPECT_EQ(st.code(), revisit::StatusCode::kStorageError) << st.message();
  EXPECT_NE(st.message().find("disk I/O error"), std::string::npos) << st.message();
  EXPECT_TRUE(copied.empty());
  EXPECT_TRUE(MapsOf(*to).empty());
  st = CopyMaps(from.get(), to.get(), {}, &copied);  // and once it reads again
  ASSERT_TRUE(st.ok()) << st.message();
  EXPECT_EQ(copied, std::vector<std::string>{"m"});
  to.reset();
  from.reset();
  fs::remove_all(dir);
}

// ---- PostgreSQL's own: several connections (replicas), notification, locks, reconnection ----

class PostgresTest : public ::testing::Test {
 protected:
  void SetUp() override {
    REVISIT_NEED_POSTGRES();
    pg_ = std::make_unique<revisit::testing::PgScratchDatabase>();
    ASSERT_FALSE(pg_->uri().empty());
  }
  std::unique_ptr<Database> Open() {
    Status s;
    auto db = Database::Open(pg_->uri(), &s);
    EXPECT_TRUE(s.ok()) << s.message();
    return db;
  }
  std::unique_ptr<revisit::testing::PgScratchDatabase> pg_;
};

TEST_F(PostgresTest, two_replicas_see_each_others_writes_and_are_woken_by_them) {
  auto a = Open(), b = Open();
  ASSERT_TRUE(a && b);
  EXPECT_FALSE(b->WaitForChanges(50));  // listening now; nothing written yet
  MapRow m;
  ASSERT_TRUE(a->CreateMap("m", "id", 2, &m).ok());
  const auto t0 = std::chrono::steady_clock::now();
  EXPECT_TRUE(b->WaitForChanges(5000));
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(4));
  const std::vector<Change> changes = ValueOf(b->ChangesSince(0, 10));
  ASSERT_EQ(changes.size(), 1u);
  EXPECT_EQ(changes[0].kind, ChangeKind::kMapCreated);
  // The same place sent to both: one is stored, the other finds its seq taken.
  const float d[2] = {1, 2};
  PlaceRow p1, p2;
  p1.map_id = p2.map_id = m.id;
  p1.traversal = p2.traversal = "t";
  p1.seq = p2.seq = 3;
  p1.name = p2.name = "same";
  auto f1 = std::async(std::launch::async, [&] { return a->AddPlace(&p1, d, 2); });
  auto f2 = std::async(std::launch::async, [&] { return b->AddPlace(&p2, d, 2); });
  const Status s1 = f1.get(), s2 = f2.get();
  EXPECT_NE(s1.ok(), s2.ok()) << s1.message() << " / " << s2.message();
  EXPECT_EQ((s1.ok() ? s2 : s1).code(), revisit::StatusCode::kAlreadyExists);
  EXPECT_EQ(ValueOf(a->LoadPlaces(m.id, 2)).places.size(), 1u);
}

TEST_F(PostgresTest, concurrent_writers_commit_changes_in_id_order) {
  auto a = Open(), b = Open();
  MapRow m;
  ASSERT_TRUE(a->CreateMap("m", "id", 2, &m).ok());
  auto writer = [&](Database* db, const std::string& traversal) {
    const float d[2] = {1, 2};
    for (int i = 0; i < 40; ++i) {
      PlaceRow p;
      p.map_id = m.id, p.traversal = traversal, p.seq = -1, p.name = "p";
      EXPECT_TRUE(db->AddPlace(&p, d, 2).ok());
    }
  };
  std::thread ta(writer, a.get(), "a"), tb(writer, b.get(), "b");
  ta.join();
  tb.join();
  const std::vector<Change> changes = ValueOf(a->ChangesSince(0, 1000));
  ASSERT_EQ(changes.size(), 81u);
  // Within the map, place ids rise with change ids: a replica applying the log in order adds
  // each map's places in id order, as its index needs.
  for (size_t i = 2; i < changes.size(); ++i) EXPECT_GT(changes[i].place_id, changes[i - 1].place_id) << i;
}

TEST_F(PostgresTest, one_replica_at_a_time_saves_a_map_index) {
  auto db = Open();
  MapRow m;
  ASSERT_TRUE(db->CreateMap("m", "id", 2, &m).ok());
  // Another replica in the middle of a save holds the map's save lock.
  PGconn* other = PQconnectdb(pg_->uri().c_str());
  ASSERT_EQ(PQstatus(other), CONNECTION_OK);
  PQclear(PQexec(other, "BEGIN"));
  PGresult* r = PQexec(
      other, ("SELECT pg_advisory_xact_lock(" + std::to_string(0x5256) + ", " + std::to_string(m.id) + ")").c_str());
  ASSERT_EQ(PQresultStatus(r), PGRES_TUPLES_OK);
  PQclear(r);
  EXPECT_EQ(db->SaveIndexBlob(m.id, "blob", 1).code(), revisit::StatusCode::kAlreadyExists);
  EXPECT_EQ(db->LoadIndexBlob(m.id).status().code(), revisit::StatusCode::kNotFound);
  PQclear(PQexec(other, "COMMIT"));
  PQfinish(other);
  ASSERT_TRUE(db->SaveIndexBlob(m.id, "blob", 1).ok());
  EXPECT_EQ(ValueOf(db->LoadIndexBlob(m.id)).data, "blob");
}

TEST_F(PostgresTest, a_connection_the_server_ended_is_replaced_on_next_use) {
  auto db = Open();
  MapRow m;
  ASSERT_TRUE(db->CreateMap("m", "id", 2, &m).ok());
  // The server ends every session of this database (as a restart would).
  ASSERT_EQ(revisit::testing::PgExec(pg_->uri(),
                                     "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = "
                                     "current_database() AND pid <> pg_backend_pid()"),
            "");
  // The next operation reconnects and works.
  const auto got = db->GetMap("m");
  ASSERT_TRUE(got.ok()) << got.status().message();
  EXPECT_EQ(got->id, m.id);
}

TEST(PostgresOpen, an_unreachable_server_gives_unavailable_quickly_and_hides_the_password) {
  // A loopback port nothing listens on.
  Status s;
  const auto t0 = std::chrono::steady_clock::now();
  auto db = Database::Open("postgresql://revisit:s3cret@127.0.0.1:1/revisit?connect_timeout=2", &s);
  EXPECT_FALSE(db);
  EXPECT_EQ(s.code(), revisit::StatusCode::kUnavailable) << s.message();
  EXPECT_EQ(s.message().find("s3cret"), std::string::npos) << s.message();
  EXPECT_NE(s.message().find("127.0.0.1"), std::string::npos) << s.message();
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(5));
}

TEST(PostgresOpen, an_unparsable_uri_is_refused_without_quoting_its_password) {
  Status s;
  EXPECT_FALSE(Database::Open("postgresql://u:se%cret@h/db?nosuchoption=1", &s));
  EXPECT_FALSE(s.ok());
  EXPECT_EQ(s.message().find("se%cret"), std::string::npos) << s.message();
}

TEST(PostgresUri, passwords_are_redacted_and_uris_recognised) {
  EXPECT_EQ(RedactUri("postgresql://u:pw@h:5432/db"), "postgresql://u:***@h:5432/db");
  EXPECT_EQ(RedactUri("postgresql://u@h/db?password=pw&sslmode=require"),
            "postgresql://u@h/db?password=***&sslmode=require");
  EXPECT_EQ(RedactUri("postgresql://h/db"), "postgresql://h/db");
  EXPECT_EQ(RedactUri("postgresql://h/db?sslpassword=a&password=b&x=1"),
            "postgresql://h/db?sslpassword=***&password=***&x=1");
  EXPECT_EQ(RedactUri("postgres://u:p%40ss@h/db"), "postgres://u:***@h/db");
  // libpq decodes %XX in a key before reading it: ?pass%77ord= is a password too (issue 29).
  EXPECT_EQ(RedactUri("postgresql://h/db?pass%77ord=pw&x=1"), "postgresql://h/db?pass%77ord=***&x=1");
  EXPECT_EQ(RedactUri("postgresql://h/db?%70%61%73%73%77%6f%72%64=pw"), "postgresql://h/db?%70%61%73%73%77%6f%72%64=***");
  EXPECT_EQ(RedactUri("postgresql://h/db?sslPass%57ord=pw"), "postgresql://h/db?sslPass%57ord=***");
  EXPECT_EQ(RedactUri("postgresql://h/db?passwords=x"), "postgresql://h/db?passwords=x");
  // A '?' in a password (libpq reads the user part up to '@' or '/').
  EXPECT_EQ(RedactUri("postgresql://u:se?cret@h/db"), "postgresql://u:***@h/db");
  EXPECT_EQ(RedactUri("postgresql://u:p@ss@h:5432/db"), "postgresql://u:***@h:5432/db");
  EXPECT_TRUE(IsPostgresUri("postgres://h/db"));
  EXPECT_TRUE(IsPostgresUri("postgresql://h/db"));
  EXPECT_FALSE(IsPostgresUri("/var/lib/revisit/maps.db"));
  EXPECT_FALSE(IsPostgresUri("postgresql.db"));
}

}  // namespace
