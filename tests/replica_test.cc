// Replicas: several revisitd (in-process, real sockets, the shipped model) on one PostgreSQL
// database, each following the others through the change log. Needs the test cluster
// (tests/pg_test_util.h); the outage test starts a cluster of its own with deploy/pg.sh.
#include <chrono>
#include <cstdlib>
#include <fstream>
#include <functional>
#include <future>
#include <memory>
#include <thread>

#include <gtest/gtest.h>

#include "client/revisit_client.h"
#include "server/server.h"
#include "tests/pg_test_util.h"
#include "tests/synthetic_images.h"
#include "tests/test_server.h"
#include "tests/test_util.h"

namespace fs = std::filesystem;
using revisit::client::Client;
using revisit::client::ClientError;
using revisit::client::PlaceUpload;
using revisit::testing::Jpeg;
using revisit::testing::PlaceImage;

namespace {

// Polls `done` every 10 ms for up to `limit`; the time it took, or nullopt when it never held.
std::optional<std::chrono::milliseconds> WaitFor(const std::function<bool()>& done,
                                                 std::chrono::milliseconds limit = std::chrono::seconds(10)) {
  const auto t0 = std::chrono::steady_clock::now();
  for (;;) {
    if (done()) return std::chrono::duration_cast<std::chrono::milliseconds>(std::chrono::steady_clock::now() - t0);
    if (std::chrono::steady_clock::now() - t0 > limit) return std::nullopt;
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
}

// A replica: a revisitd in-process, and a client of it.
struct Replica : revisit::testing::RunningServer {
  Client Connect() const { return Client("127.0.0.1", port()); }
};

PlaceUpload Upload(int i, std::optional<int64_t> seq) {
  PlaceUpload p;
  p.traversal = "day";
  p.seq = seq;
  p.name = "p" + std::to_string(i);
  p.image = Jpeg(PlaceImage(i));
  return p;
}

// An upload's result, with a refusal (which Upload throws) as a failed result.
revisit::client::UploadResult TryUpload(Client& c, const std::string& map, const PlaceUpload& p) {
  revisit::client::UploadResult r;
  try {
    static_cast<revisit::client::UploadedPlace&>(r) = c.Upload(map, p);
    r.ok = true;
    return r;
  } catch (const ClientError& e) {
    r.error_code = e.code();
    r.error_message = e.what();
    return r;
  }
}

std::string FirstLine(const fs::path& file) {
  std::ifstream in(file);
  std::string line;
  std::getline(in, line);
  return line;
}

int64_t Places(Client& c, const std::string& map) {
  try {
    return c.MapInfo(map).places;
  } catch (const ClientError&) {
    return -1;  // not (yet, or any more) a map there
  }
}

class ReplicaTest : public ::testing::Test {
 protected:
  void SetUp() override {
    REVISIT_NEED_POSTGRES();
    pg_ = std::make_unique<revisit::testing::PgScratchDatabase>();
    ASSERT_FALSE(pg_->uri().empty());
    dir_ = revisit::testing::FreshTempDir("revisit_replica");
  }
  void TearDown() override {
    a_.Stop();
    b_.Stop();
    pg_.reset();
    if (!dir_.empty()) fs::remove_all(dir_);
  }
  revisit::server::ServerOptions Options(const std::string& db) {
    auto o = revisit::testing::LoopbackServerOptions(dir_);
    o.db_path = db;
    o.follow_poll_ms = 200;
    return o;
  }

  std::unique_ptr<revisit::testing::PgScratchDatabase> pg_;
  fs::path dir_;
  Replica a_, b_;
};

TEST_F(ReplicaTest, an_upload_through_one_replica_is_answered_by_the_other) {
  a_.Start(Options(pg_->uri()));
  b_.Start(Options(pg_->uri()));
  Client ca = a_.Connect(), cb = b_.Connect();
  ca.CreateMap("campus");
  ASSERT_TRUE(WaitFor([&] { return Places(cb, "campus") == 0; })) << "B never listed the map";
  constexpr int kPlaces = 12;
  for (int i = 0; i < kPlaces; ++i) ASSERT_NO_THROW(ca.Upload("campus", Upload(i, i)));
  const auto delay = WaitFor([&] { return Places(cb, "campus") == kPlaces; });
  ASSERT_TRUE(delay) << "B holds " << Places(cb, "campus") << " places";
  EXPECT_LT(delay->count(), 5000);
  // B answers a revisit of place 5 with place 5, re-ranked as A would.
  const std::string query = Jpeg(revisit::testing::Revisit(PlaceImage(5), 5));
  const auto from_b = cb.Query("campus", query, {3});
  const auto from_a = ca.Query("campus", query, {3});
  ASSERT_FALSE(from_b.empty());
  EXPECT_EQ(from_b[0].name, "p5");
  ASSERT_EQ(from_a.size(), from_b.size());
  for (size_t i = 0; i < from_a.size(); ++i) {
    EXPECT_EQ(from_a[i].place_id, from_b[i].place_id);
    EXPECT_FLOAT_EQ(from_a[i].distance, from_b[i].distance);
    EXPECT_FLOAT_EQ(from_a[i].score, from_b[i].score);
  }
  EXPECT_EQ(from_a[0].reranked, from_b[0].reranked);
}

TEST_F(ReplicaTest, deletes_of_places_and_maps_reach_the_other_replica) {
  a_.Start(Options(pg_->uri()));
  b_.Start(Options(pg_->uri()));
  Client ca = a_.Connect(), cb = b_.Connect();
  ca.CreateMap("m");
  for (int i = 0; i < 6; ++i) ASSERT_NO_THROW(ca.Upload("m", Upload(i, i)));
  ASSERT_TRUE(WaitFor([&] { return Places(cb, "m") == 6; }));
  EXPECT_EQ(cb.DeletePlaces("m", "day", 2), 1);
  ASSERT_TRUE(WaitFor([&] { return Places(ca, "m") == 5; }));
  for (const auto& c : ca.Query("m", Jpeg(PlaceImage(2)), {5})) EXPECT_NE(c.name, "p2");
  // The traversal's next seq follows on both: an upload without a seq through A gets 6.
  const auto next = ca.Upload("m", Upload(9, std::nullopt));
  EXPECT_EQ(next.seq, 6);
  ca.DeleteMap("m");
  ASSERT_TRUE(WaitFor([&] { return Places(cb, "m") == -1; }));
  try {
    cb.Query("m", Jpeg(PlaceImage(1)));
    FAIL() << "B still answers for a deleted map";
  } catch (const ClientError& e) {
    EXPECT_EQ(e.code(), "unknown_map");
  }
  // A map of the same name made again through B starts empty on A.
  cb.CreateMap("m");
  ASSERT_TRUE(WaitFor([&] { return Places(ca, "m") == 0; }));
}

TEST_F(ReplicaTest, the_same_resend_arriving_at_two_replicas_stores_one_place) {
  a_.Start(Options(pg_->uri()));
  b_.Start(Options(pg_->uri()));
  Client ca = a_.Connect(), cb = b_.Connect();
  ca.CreateMap("m");
  ASSERT_TRUE(WaitFor([&] { return Places(cb, "m") == 0; }));
  for (int round = 0; round < 5; ++round) {
    const PlaceUpload p = Upload(round, round);
    auto fa = std::async(std::launch::async, [&] { return TryUpload(ca, "m", p); });
    auto fb = std::async(std::launch::async, [&] { return TryUpload(cb, "m", p); });
    const auto ra = fa.get(), rb = fb.get();
    ASSERT_TRUE(ra.ok && rb.ok) << ra.error_message << " / " << rb.error_message;
    EXPECT_EQ(ra.place_id, rb.place_id) << "round " << round;
    EXPECT_EQ(int(ra.duplicate) + int(rb.duplicate), 1) << "round " << round;
  }
  ASSERT_TRUE(WaitFor([&] { return Places(ca, "m") == 5 && Places(cb, "m") == 5; }));
  // Another image under a taken seq is refused on either.
  const auto refused = TryUpload(cb, "m", Upload(50, 2));
  EXPECT_EQ(refused.error_code, "place_exists");
}

TEST_F(ReplicaTest, a_replica_started_later_loads_the_map_and_then_follows_it) {
  a_.Start(Options(pg_->uri()));
  Client ca = a_.Connect();
  ca.CreateMap("m");
  for (int i = 0; i < 8; ++i) ASSERT_NO_THROW(ca.Upload("m", Upload(i, i)));
  b_.Start(Options(pg_->uri()));
  Client cb = b_.Connect();
  EXPECT_EQ(Places(cb, "m"), 8);
  ASSERT_NO_THROW(ca.Upload("m", Upload(8, 8)));
  ASSERT_TRUE(WaitFor([&] { return Places(cb, "m") == 9; }));
  EXPECT_EQ(cb.Query("m", Jpeg(revisit::testing::Revisit(PlaceImage(8), 8)), {1})[0].name, "p8");
}

TEST_F(ReplicaTest, gives_the_same_answers_as_sqlite_for_the_same_uploads) {
  a_.Start(Options(pg_->uri()));
  b_.Start(Options((dir_ / "maps.db").string()));
  Client cp = a_.Connect(), cs = b_.Connect();
  for (Client* c : {&cp, &cs}) {
    c->CreateMap("m");
    for (int i = 0; i < 10; ++i) ASSERT_NO_THROW(c->Upload("m", Upload(i, i)));
  }
  for (int q = 0; q < 10; q += 3) {
    const std::string query = Jpeg(revisit::testing::Revisit(PlaceImage(q), q + 100));
    const auto p = cp.Query("m", query, {5}), s = cs.Query("m", query, {5});
    ASSERT_EQ(p.size(), s.size());
    for (size_t i = 0; i < p.size(); ++i) {
      EXPECT_EQ(p[i].name, s[i].name) << q << " " << i;
      EXPECT_FLOAT_EQ(p[i].distance, s[i].distance);
      EXPECT_FLOAT_EQ(p[i].score, s[i].score);
    }
  }
}

// Moving to replicas: a single revisitd's SQLite file copied to PostgreSQL with revisit-copy-db,
// as an operator runs it, then served from there.
TEST_F(ReplicaTest, a_single_servers_maps_copied_to_postgresql_give_the_same_answers_there) {
  const std::string file = (dir_ / "single.db").string();
  b_.Start(Options(file));
  std::vector<std::vector<revisit::client::Candidate>> before;
  std::vector<std::string> queries;
  {
    Client cs = b_.Connect();
    cs.CreateMap("m", true);  // keeps its images
    for (int i = 0; i < 10; ++i) ASSERT_NO_THROW(cs.Upload("m", Upload(i, i)));
    cs.CreateMap("empty");
    for (int q = 0; q < 10; q += 3) {
      queries.push_back(Jpeg(revisit::testing::Revisit(PlaceImage(q), q + 100)));
      before.push_back(cs.Query("m", queries.back(), {5}));
    }
  }
  b_.Stop();
  const std::string copy =
      std::string(REVISIT_COPY_DB) + " " + file + " '" + pg_->uri() + "' > " + (dir_ / "copy.log").string() + " 2>&1";
  ASSERT_EQ(std::system(copy.c_str()), 0) << FirstLine(dir_ / "copy.log");
  a_.Start(Options(pg_->uri()));
  Client cp = a_.Connect();
  EXPECT_EQ(cp.ListMaps().size(), 2u);
  for (size_t q = 0; q < queries.size(); ++q) {
    const auto after = cp.Query("m", queries[q], {5});
    ASSERT_EQ(after.size(), before[q].size());
    for (size_t i = 0; i < after.size(); ++i) {
      EXPECT_EQ(after[i].name, before[q][i].name) << q << " " << i;
      EXPECT_EQ(after[i].seq, before[q][i].seq);
      EXPECT_FLOAT_EQ(after[i].distance, before[q][i].distance);
      EXPECT_FLOAT_EQ(after[i].score, before[q][i].score);
    }
  }
  const auto info = cp.MapInfo("m");
  EXPECT_EQ(info.images.count, 10);                     // the kept images came along: the map can be re-described
  EXPECT_EQ(info.rerank.places, 10);                    // and the second stage
  EXPECT_TRUE(cp.Upload("m", Upload(3, 3)).duplicate);  // seqs and image hashes too: a resend is a duplicate
  // Copying again is refused, and changes nothing.
  EXPECT_NE(std::system(copy.c_str()), 0);
  EXPECT_NE(FirstLine(dir_ / "copy.log").find("exists"), std::string::npos) << FirstLine(dir_ / "copy.log");
  EXPECT_EQ(cp.MapInfo("m").places, 10);
  // A mistyped source is an error, and no empty database appears under its name.
  const fs::path typo = dir_ / "singel.db";
  EXPECT_NE(std::system((std::string(REVISIT_COPY_DB) + " " + typo.string() + " '" + pg_->uri() + "' > " +
                         (dir_ / "typo.log").string() + " 2>&1")
                            .c_str()),
            0);
  EXPECT_NE(FirstLine(dir_ / "typo.log").find("no database file"), std::string::npos) << FirstLine(dir_ / "typo.log");
  EXPECT_FALSE(fs::exists(typo));
}

// PostgreSQL stopped and started again mid-run, on a cluster of the test's own.
TEST_F(ReplicaTest, postgres_down_refuses_writes_keeps_answering_queries_and_recovers_by_itself) {
  const fs::path cluster = dir_ / "pg";
  const std::string pg_sh = std::string(REVISIT_SOURCE_DIR) + "/deploy/pg.sh";
  auto run = [&](const std::string& what) {
    return std::system((pg_sh + " " + what + " " + cluster.string() + " >/dev/null").c_str());
  };
  ASSERT_EQ(run("start"), 0);
  struct StopAtEnd {
    std::function<void()> f;
    ~StopAtEnd() { f(); }
  } stop_at_end{[&] { run("finish"); }};
  const std::string uri = revisit::testing::WithDatabase(
      "postgresql://revisit@127.0.0.1:" + std::to_string(std::stoi(FirstLine(cluster / "port"))), "postgres");
  a_.Start(Options(uri));
  b_.Start(Options(uri));
  Client ca = a_.Connect(), cb = b_.Connect();
  ca.CreateMap("m");
  for (int i = 0; i < 5; ++i) ASSERT_NO_THROW(ca.Upload("m", Upload(i, i)));
  ASSERT_TRUE(WaitFor([&] { return Places(cb, "m") == 5; }));

  ASSERT_EQ(run("stop"), 0);
  const auto refused = TryUpload(ca, "m", Upload(5, 5));
  EXPECT_FALSE(refused.ok);
  EXPECT_TRUE(refused.error_code == "unavailable" || refused.error_code == "storage_error") << refused.error_code;
  // Queries are answered from memory meanwhile, on both.
  for (Client* c : {&ca, &cb}) {
    const auto cands = c->Query("m", Jpeg(revisit::testing::Revisit(PlaceImage(3), 3)), {1});
    ASSERT_EQ(cands.size(), 1u);
    EXPECT_EQ(cands[0].name, "p3");
  }

  ASSERT_EQ(run("start"), 0);
  // Each replica reconnects by itself: the resend goes through, and the other one catches up.
  std::optional<revisit::client::UploadResult> stored;
  ASSERT_TRUE(WaitFor([&] {
    auto r = TryUpload(ca, "m", Upload(5, 5));
    if (r.ok) stored = r;
    return r.ok;
  }));
  EXPECT_FALSE(stored->duplicate);
  ASSERT_TRUE(WaitFor([&] { return Places(cb, "m") == 6; })) << "B holds " << Places(cb, "m");
  ASSERT_NO_THROW(cb.Upload("m", Upload(6, 6)));
  ASSERT_TRUE(WaitFor([&] { return Places(ca, "m") == 7; }));
}

}  // namespace

namespace {

// The registry alone (no sockets, no model) on a database another writer changes.
class RegistryFollowTest : public ::testing::Test {
 protected:
  void SetUp() override {
    REVISIT_NEED_POSTGRES();
    pg_ = std::make_unique<revisit::testing::PgScratchDatabase>();
    ASSERT_FALSE(pg_->uri().empty());
    revisit::Status s;
    db_ = revisit::storage::Database::Open(pg_->uri(), &s);
    writer_ = revisit::storage::Database::Open(pg_->uri(), &s);
    ASSERT_TRUE(db_ && writer_) << s.message();
    registry_ = std::make_unique<revisit::server::MapRegistry>(db_.get(), "model", 4, revisit::index::IndexOptions{},
                                                               [](revisit::server::LogLevel, const std::string&) {});
    const revisit::Status loaded = registry_->LoadAll();
    ASSERT_TRUE(loaded.ok()) << loaded.message();
  }
  std::vector<std::string> Listed() {
    std::vector<std::string> names;
    for (const auto& m : registry_->Summaries()) names.push_back(m.name);
    return names;
  }
  void AddPlace(const revisit::storage::MapRow& m, int64_t seq) {
    const float d[4] = {float(seq), 1, 2, 3};
    revisit::storage::PlaceRow p;
    p.map_id = m.id, p.traversal = "t", p.seq = seq, p.name = "p" + std::to_string(seq);
    ASSERT_TRUE(writer_->AddPlace(&p, d, 4).ok());
  }

  std::unique_ptr<revisit::testing::PgScratchDatabase> pg_;
  std::unique_ptr<revisit::storage::Database> db_, writer_;
  std::unique_ptr<revisit::server::MapRegistry> registry_;
};

TEST_F(RegistryFollowTest, a_pruned_change_log_makes_the_registry_reload_every_map) {
  revisit::storage::MapRow a, b;
  ASSERT_TRUE(writer_->CreateMap("a", "model", 4, &a).ok());
  AddPlace(a, 0);
  revisit::Status s = registry_->CatchUp();
  ASSERT_TRUE(s.ok()) << s.message();
  EXPECT_EQ(Listed(), std::vector<std::string>({"a"}));
  // While the registry is not looking: b made and filled, a deleted, and the log pruned past it.
  ASSERT_TRUE(writer_->CreateMap("b", "model", 4, &b).ok());
  AddPlace(b, 0);
  AddPlace(b, 1);
  ASSERT_TRUE(writer_->DeleteMap("a").ok());
  int64_t through = 0;
  ASSERT_TRUE(writer_->PruneChanges(-10, &through).ok());
  ASSERT_GT(through, 0);
  s = registry_->CatchUp();
  ASSERT_TRUE(s.ok()) << s.message();
  EXPECT_EQ(Listed(), std::vector<std::string>({"b"}));
  EXPECT_EQ(registry_->Summaries()[0].places, 2u);
  // And it follows on from there.
  AddPlace(b, 2);
  s = registry_->CatchUp();
  ASSERT_TRUE(s.ok()) << s.message();
  EXPECT_EQ(registry_->Summaries()[0].places, 3u);
}

}  // namespace
