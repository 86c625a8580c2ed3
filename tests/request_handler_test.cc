// RequestHandler and MapRegistry without sockets: frames handed to RequestHandler::Handle and
// answered through its reply callback, and the registry called directly, on a real SQLite file
// and (for the handler) the shipped model.
#include <atomic>
#include <chrono>
#include <filesystem>
#include <future>
#include <map>
#include <memory>
#include <optional>
#include <set>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "common/version.h"
#include "inference/batch_pool.h"
#include "inference/describer.h"
#include "proto/messages.h"
#include "proto/requests.h"
#include "server/errors.h"
#include "server/map_registry.h"
#include "server/options.h"
#include "server/request_handler.h"
#include "storage/database.h"
#include "tests/failing_database.h"
#include "tests/synthetic_images.h"
#include "tests/test_util.h"

namespace {

using revisit::Status;
using revisit::StatusCode;
using revisit::proto::Frame;
using revisit::proto::MessageType;
namespace server = revisit::server;
namespace storage = revisit::storage;

// ---- The registry alone: 4-d descriptors, no model ----

// On a SQLite file that fails chosen calls on cue (tests/failing_database.h).
class RegistryTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = revisit::testing::FreshTempDir("revisit_registry");
    db_ = revisit::testing::FailingDatabase::OnSqliteFile(dir_ / "r.db");
    ASSERT_TRUE(db_);
    revisit::index::IndexOptions exact;
    exact.checks = -1;
    registry_ = std::make_unique<server::MapRegistry>(db_.get(), "model-a", 4, exact,
                                                      [](server::LogLevel, const std::string&) {});
    ASSERT_TRUE(registry_->LoadAll().ok());
  }
  void TearDown() override {
    registry_.reset();
    db_.reset();
    std::filesystem::remove_all(dir_);
  }
  Status Add(const std::string& map, const std::string& traversal, int64_t seq, std::vector<float> d,
             const std::string& sha = "h", bool* duplicate = nullptr, storage::PlaceRow* stored = nullptr) {
    storage::PlaceRow p, out;
    p.traversal = traversal, p.seq = seq, p.name = "p", p.image_sha256 = sha + std::to_string(seq);
    bool dup = false;
    Status s = registry_->AddPlace(map, p, d, stored ? stored : &out, duplicate ? duplicate : &dup);
    return s;
  }

  // One upload of a burst: its seq and image hash, and the answer it got.
  struct Upload {
    int64_t seq;
    std::string sha;
    Status status;
  };
  // Uploads `uploads` to map "m": the first with a slow commit (400 ms, a disk taking its time),
  // the others while it commits, so that they queue behind it and are written as one group.
  void Burst(std::vector<Upload>* uploads) {
    const int before = db_->calls("AddPlace");
    db_->delay_next("AddPlace", 400);
    Upload& first = uploads->front();
    std::thread lead([&] { first.status = Add("m", "t", first.seq, {float(first.seq), 1, 0, 0}, first.sha); });
    // The first is in its commit (its AddPlace was called, and waits) before the others come.
    while (db_->calls("AddPlace") == before) std::this_thread::sleep_for(std::chrono::milliseconds(1));
    std::vector<std::thread> rest;
    for (size_t i = 1; i < uploads->size(); ++i)
      rest.emplace_back([&, i] {
        Upload& u = (*uploads)[i];
        u.status = Add("m", "t", u.seq, {float(u.seq), float(i), 0, 0}, u.sha);
      });
    lead.join();
    for (auto& t : rest) t.join();
  }
  // Burst of seqs 0..n: returns seq 0's answer; *group gets the n others'.
  Status UploadsBehindASlowOne(int n, std::vector<Status>* group) {
    std::vector<Upload> uploads;
    for (int64_t seq = 0; seq <= n; ++seq) uploads.push_back({seq, "h", Status::Ok()});
    Burst(&uploads);
    group->clear();
    for (size_t i = 1; i < uploads.size(); ++i) group->push_back(uploads[i].status);
    return uploads.front().status;
  }

  // The names of the maps listed, in name order.
  std::vector<std::string> Listed() {
    std::vector<std::string> names;
    for (const auto& m : registry_->Summaries()) names.push_back(m.name);
    return names;
  }
  // The places a query for everything finds on `map` (its status when it fails).
  Status Found(const std::string& map, size_t* n) {
    std::vector<server::Candidate> found;
    server::QuerySpec spec;
    spec.k = 100;
    Status s = registry_->Query(map, {0, 0, 0, 0}, spec, &found);
    *n = found.size();
    return s;
  }

  std::filesystem::path dir_;
  std::unique_ptr<revisit::testing::FailingDatabase> db_;
  std::unique_ptr<server::MapRegistry> registry_;
};

TEST_F(RegistryTest, stores_searches_and_deletes_places_with_status_codes_for_each_failure) {
  EXPECT_EQ(registry_->Create("bad name").code(), StatusCode::kInvalidArgument);
  ASSERT_TRUE(registry_->Create("m").ok());
  EXPECT_EQ(registry_->Create("m").code(), StatusCode::kAlreadyExists);
  for (int i = 0; i < 5; ++i) ASSERT_TRUE(Add("m", "t", i, {float(i), 0, 0, 0}).ok());
  std::vector<server::Candidate> found;
  server::QuerySpec spec;
  spec.k = 2;
  ASSERT_TRUE(registry_->Query("m", {3.1f, 0, 0, 0}, spec, &found).ok());
  ASSERT_EQ(found.size(), 2u);
  EXPECT_EQ(found[0].place.seq, 3);
  EXPECT_NEAR(found[0].distance, 0.1f, 1e-5);
  EXPECT_EQ(found[1].place.seq, 4);
  EXPECT_EQ(registry_->Query("m", {1, 2, 3}, spec, &found).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(registry_->Query("nope", {1, 2, 3, 4}, spec, &found).code(), StatusCode::kNotFound);
  // No such traversal or seq: Ok, nothing deleted, and which one in *unmatched (the handler's
  // unknown_place); only the map's absence is kNotFound (unknown_map).
  int64_t deleted = -1;
  std::optional<std::string> unmatched;
  ASSERT_TRUE(registry_->DeletePlaces("m", "t", 9, &deleted, &unmatched).ok());
  EXPECT_EQ(deleted, 0);
  EXPECT_EQ(unmatched, "map 'm': traversal 't' has no place at seq 9");
  ASSERT_TRUE(registry_->DeletePlaces("m", "other", std::nullopt, &deleted, &unmatched).ok());
  EXPECT_EQ(unmatched, "map 'm': no traversal named 'other'");
  EXPECT_EQ(registry_->DeletePlaces("nope", "t", std::nullopt, &deleted, &unmatched).code(), StatusCode::kNotFound);
  EXPECT_FALSE(unmatched);
  ASSERT_TRUE(registry_->DeletePlaces("m", "t", 3, &deleted, &unmatched).ok());
  EXPECT_EQ(deleted, 1);
  EXPECT_FALSE(unmatched);
  ASSERT_TRUE(registry_->Query("m", {3.1f, 0, 0, 0}, spec, &found).ok());
  EXPECT_NE(found[0].place.seq, 3);
  ASSERT_EQ(registry_->Summaries().size(), 1u);
  EXPECT_EQ(registry_->Summaries()[0].places, 4u);
  ASSERT_TRUE(registry_->Delete("m").ok());
  EXPECT_EQ(registry_->Delete("m").code(), StatusCode::kNotFound);
  EXPECT_EQ(registry_->map_count(), 0u);
}

TEST_F(RegistryTest, a_resent_upload_is_a_duplicate_and_another_image_at_its_seq_is_refused) {
  ASSERT_TRUE(registry_->Create("m").ok());
  storage::PlaceRow first, again;
  bool duplicate = true;
  ASSERT_TRUE(Add("m", "t", 7, {1, 2, 3, 4}, "same", &duplicate, &first).ok());
  EXPECT_FALSE(duplicate);
  ASSERT_TRUE(Add("m", "t", 7, {1, 2, 3, 4}, "same", &duplicate, &again).ok());
  EXPECT_TRUE(duplicate);
  EXPECT_EQ(again.id, first.id);
  // Before inference, as the handler asks.
  storage::PlaceRow probe, stored;
  probe.traversal = "t", probe.seq = 7, probe.image_sha256 = "same7";
  ASSERT_TRUE(registry_->CheckRetry("m", probe, &stored, &duplicate).ok());
  EXPECT_TRUE(duplicate);
  probe.image_sha256 = "different";
  const Status taken = registry_->CheckRetry("m", probe, &stored, &duplicate);
  EXPECT_EQ(taken.code(), StatusCode::kAlreadyExists);
  EXPECT_EQ(server::ProtoErrorCode(taken.code(), static_cast<uint8_t>(MessageType::kUpload)),
            revisit::proto::errc::kPlaceExists);
  EXPECT_EQ(Add("m", "t", 7, {4, 3, 2, 1}, "other").code(), StatusCode::kAlreadyExists);
  EXPECT_EQ(registry_->Summaries()[0].places, 1u);
}

TEST_F(RegistryTest, uploads_queued_behind_a_slow_commit_are_written_together_each_with_its_own_answer) {
  ASSERT_TRUE(registry_->Create("m").ok());
  // The first upload's commit is slow (a disk taking its time); the uploads that arrive meanwhile
  // queue behind it, and the next commit writes all of them in one transaction (AddPlaces).
  std::vector<Upload> one;
  for (int64_t seq = 0; seq < 7; ++seq) one.push_back({seq, "h", Status::Ok()});
  Burst(&one);
  for (const Upload& u : one) EXPECT_TRUE(u.status.ok()) << u.seq << ": " << u.status.message();
  EXPECT_EQ(db_->calls("AddPlaces"), 1);  // the six behind the first, together
  EXPECT_EQ(db_->calls("AddPlace"), 1);
  size_t n = 0;
  ASSERT_TRUE(Found("m", &n).ok());
  EXPECT_EQ(n, 7u);  // every one searchable when it was answered
  // A group with a place the database refuses (seq 12 twice, other images) is rolled back and
  // written place by place: every upload gets its own answer, and only the refused one fails.
  std::vector<Upload> two{{10, "h", Status::Ok()},
                          {11, "h", Status::Ok()},
                          {12, "h", Status::Ok()},
                          {12, "other", Status::Ok()},
                          {13, "h", Status::Ok()}};
  Burst(&two);
  EXPECT_EQ(db_->calls("AddPlaces"), 2);
  int refused = 0;
  for (const Upload& u : two) {
    if (u.seq == 12 && u.status.code() == StatusCode::kAlreadyExists) {
      ++refused;
      continue;
    }
    EXPECT_TRUE(u.status.ok()) << u.seq << " " << u.sha << ": " << u.status.message();
  }
  EXPECT_EQ(refused, 1);
  ASSERT_TRUE(Found("m", &n).ok());
  EXPECT_EQ(n, 11u);
  const auto row = db_->inner()->GetMap("m");
  ASSERT_TRUE(row.ok());
  const auto stored = db_->inner()->LoadPlaces(row->id, 4);
  ASSERT_TRUE(stored.ok());
  EXPECT_EQ(stored->places.size(), 11u);
}

TEST_F(RegistryTest, a_group_commit_that_throws_answers_every_upload_and_the_queue_moves_on) {
  ASSERT_TRUE(registry_->Create("m").ok());
  // The first upload is slow; the four behind it form a group whose write throws (a bad_alloc
  // in the storage layer). Each of the four gets an error, the first its own success, and the
  // uploads after them are written as usual: nobody waits for ever on the failed group.
  db_->throw_next("AddPlaces");
  std::vector<Status> group;
  const Status first = UploadsBehindASlowOne(4, &group);
  EXPECT_TRUE(first.ok()) << first.message();
  ASSERT_EQ(db_->calls("AddPlaces"), 1);  // the four were one group, and its write threw
  for (const Status& s : group) {
    EXPECT_EQ(s.code(), StatusCode::kFailed) << s.message();
    EXPECT_NE(s.message().find("threw"), std::string::npos) << s.message();
  }
  EXPECT_TRUE(Add("m", "t", 9, {9, 1, 0, 0}, "h").ok());
  size_t n = 0;
  ASSERT_TRUE(Found("m", &n).ok());
  EXPECT_EQ(n, 2u);  // the first and the last; none of the group was written
}

TEST_F(RegistryTest, a_group_the_database_fails_is_not_written_again_place_by_place) {
  ASSERT_TRUE(registry_->Create("m").ok());
  // A lost connection during the group's COMMIT: it may have committed, so the places are not
  // written again one by one (those without a seq would be stored twice); each upload hears it.
  db_->fail_next("AddPlaces", Status::Error(StatusCode::kUnavailable, "connection lost during COMMIT"));
  std::vector<Status> group;
  const Status first = UploadsBehindASlowOne(3, &group);
  EXPECT_TRUE(first.ok()) << first.message();
  ASSERT_EQ(db_->calls("AddPlaces"), 1);
  EXPECT_EQ(db_->calls("AddPlace"), 1);  // the first alone; the group was not retried
  for (const Status& s : group) EXPECT_EQ(s.code(), StatusCode::kUnavailable) << s.message();
}

TEST_F(RegistryTest, a_map_made_by_another_model_is_kept_but_refused_as_wrong_model) {
  storage::MapRow row;
  ASSERT_TRUE(db_->CreateMap("old", "model-b", 4, &row).ok());
  ASSERT_TRUE(registry_->CatchUp().ok());
  ASSERT_EQ(registry_->map_count(), 1u);
  EXPECT_FALSE(registry_->Summaries()[0].compatible);
  const Status s = registry_->CheckUsable("old");
  EXPECT_EQ(s.code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ(server::ProtoErrorCode(s.code(), static_cast<uint8_t>(MessageType::kQuery)),
            revisit::proto::errc::kModelMismatch);
  EXPECT_EQ(Add("old", "t", 0, {1, 2, 3, 4}).code(), StatusCode::kFailedPrecondition);
  revisit::proto::MapInfoReply info;
  ASSERT_TRUE(registry_->Info("old", &info).ok());
  EXPECT_EQ(info.model.identity, "model-b");
  EXPECT_FALSE(info.model.compatible);
  int64_t total = 0;
  // It keeps no images: nothing to re-describe.
  EXPECT_EQ(registry_->Redescribe("old", {}, &total).code(), StatusCode::kInvalidArgument);
}

// A map made by "another model" (model-b) that keeps its images, `images` places of traversal
// "t", stored as another replica would and listed here: one Redescribe can move.
void AddMapToRedescribe(revisit::testing::FailingDatabase* db, server::MapRegistry* registry, const std::string& name,
                        int images) {
  storage::MapRow row;
  ASSERT_TRUE(db->CreateMap(name, "model-b", 4, &row, /*keep_images=*/true).ok());
  for (int i = 0; i < images; ++i) {
    storage::PlaceRow p;
    p.map_id = row.id, p.traversal = "t", p.seq = i, p.name = "p", p.image_sha256 = "h" + std::to_string(i);
    const std::vector<float> d = {0, 0, 0, float(i)};
    const std::string image = "image " + std::to_string(i);
    ASSERT_TRUE(db->AddPlace(&p, d.data(), 4, &image).ok());
  }
  ASSERT_TRUE(registry->CatchUp().ok());
}

bool DescribeAsModelA(const std::string& image, std::vector<float>* out, std::vector<float>*, std::string*) {
  *out = {float(image.size()), 0, 0, 0};
  return true;
}

TEST_F(RegistryTest, re_describes_started_in_turn_keep_no_thread_of_a_finished_job) {
  for (int i = 0; i < 4; ++i) {
    const std::string name = "old" + std::to_string(i);
    AddMapToRedescribe(db_.get(), registry_.get(), name, 2);
    int64_t total = 0;
    ASSERT_TRUE(registry_->Redescribe(name, DescribeAsModelA, &total).ok());
    EXPECT_EQ(total, 2);
    // The jobs before it have finished (waited for below): their threads were joined before
    // this one started, so only its own is held.
    EXPECT_EQ(registry_->job_threads(), 1u) << name;
    size_t running = 1;
    ASSERT_TRUE(revisit::testing::WaitUntil(
        [&] {
          registry_->job_threads(&running);
          return running == 0;
        },
        std::chrono::seconds(10)));
    EXPECT_TRUE(registry_->CheckUsable(name).ok()) << name;  // switched to the running model
  }
  registry_->StopJobs();
  EXPECT_EQ(registry_->job_threads(), 0u);
}

TEST_F(RegistryTest, stopping_the_jobs_stops_a_running_re_describe_and_joins_its_thread) {
  AddMapToRedescribe(db_.get(), registry_.get(), "old", 3);
  std::promise<void> entered, release;
  std::future<void> in_first = entered.get_future();
  std::shared_future<void> released = release.get_future().share();
  std::atomic<int> described{0};
  auto describe = [&](const std::string& image, std::vector<float>* out, std::vector<float>* second, std::string* why) {
    if (described++ == 0) {  // the first image waits until the test lets it go
      entered.set_value();
      released.wait();
    }
    return DescribeAsModelA(image, out, second, why);
  };
  int64_t total = 0;
  ASSERT_TRUE(registry_->Redescribe("old", describe, &total).ok());
  in_first.wait();
  std::thread stopper([&] { registry_->StopJobs(); });
  // StopJobs has said stop once the map's second re-describe is refused as cancelled rather than
  // as running already; the job, still on its first image, sees it before its second.
  ASSERT_TRUE(revisit::testing::WaitUntil(
      [&] { return registry_->Redescribe("old", describe, &total).code() == StatusCode::kCancelled; },
      std::chrono::seconds(10)));
  release.set_value();
  stopper.join();
  EXPECT_EQ(registry_->job_threads(), 0u);
  EXPECT_EQ(described, 1);
  EXPECT_EQ(registry_->CheckUsable("old").code(), StatusCode::kFailedPrecondition);  // nothing was switched
}

TEST_F(RegistryTest, a_failed_map_list_during_a_reload_keeps_every_map_listed_and_the_next_reload_catches_up) {
  ASSERT_TRUE(registry_->Create("a").ok());
  ASSERT_TRUE(registry_->Create("b").ok());
  for (int i = 0; i < 3; ++i) ASSERT_TRUE(Add("a", "t", i, {float(i), 0, 0, 0}).ok());
  for (int i = 0; i < 2; ++i) ASSERT_TRUE(Add("b", "t", i, {float(i), 1, 0, 0}).ok());
  // While the registry is not looking (another replica): c made, a place added to b, and the
  // change log pruned past the registry's position, so its next catch-up reloads every map.
  const auto got_b = db_->GetMap("b");
  ASSERT_TRUE(got_b.ok());
  const storage::MapRow b = *got_b;
  ASSERT_TRUE(db_->CreateMap("c", "model-a", 4, nullptr).ok());
  storage::PlaceRow p;
  p.map_id = b.id, p.traversal = "t", p.seq = 2, p.name = "p", p.image_sha256 = "other";
  const float d[4] = {2, 1, 0, 0};
  ASSERT_TRUE(db_->AddPlace(&p, d, 4).ok());
  int64_t through = 0;
  ASSERT_TRUE(db_->PruneChanges(-10, &through).ok());
  ASSERT_GT(through, 0);
  // The reload's list of maps fails (PostgreSQL restarting): nothing is unlisted, the error is returned.
  db_->fail_next("ListMaps", Status::Error(StatusCode::kUnavailable, "the database is restarting"));
  const Status failed = registry_->CatchUp();
  EXPECT_EQ(failed.code(), StatusCode::kUnavailable) << failed.message();
  EXPECT_EQ(db_->calls("ListMaps"), 2);  // LoadAll's, and the reload's
  EXPECT_EQ(Listed(), std::vector<std::string>({"a", "b"}));
  size_t n = 0;
  ASSERT_TRUE(Found("a", &n).ok());
  EXPECT_EQ(n, 3u);
  ASSERT_TRUE(Found("b", &n).ok());
  EXPECT_EQ(n, 2u);
  // The database is back: the next catch-up reloads (it was not forgotten) and sees c and b's new place.
  const Status again = registry_->CatchUp();
  ASSERT_TRUE(again.ok()) << again.message();
  EXPECT_EQ(db_->calls("ListMaps"), 3);
  EXPECT_EQ(Listed(), std::vector<std::string>({"a", "b", "c"}));
  ASSERT_TRUE(Found("b", &n).ok());
  EXPECT_EQ(n, 3u);
  ASSERT_TRUE(Found("a", &n).ok());
  EXPECT_EQ(n, 3u);
  // And it follows on from there.
  ASSERT_TRUE(Add("c", "t", 0, {5, 5, 5, 5}).ok());
  ASSERT_TRUE(Found("c", &n).ok());
  EXPECT_EQ(n, 1u);
}

TEST_F(RegistryTest, a_reload_that_failed_is_tried_again_at_the_next_catch_up_whatever_the_log_says) {
  ASSERT_TRUE(registry_->Create("a").ok());
  // The log reads as pruned once (as after a prune), and the reload's list of maps fails.
  db_->fail_next("ChangesSince", Status::Error(StatusCode::kNotFound, "the change log was pruned (test)"));
  db_->fail_next("ListMaps", Status::Error(StatusCode::kUnavailable, "the database is restarting"));
  EXPECT_EQ(registry_->CatchUp().code(), StatusCode::kUnavailable);
  EXPECT_EQ(Listed(), std::vector<std::string>({"a"}));
  const int lists = db_->calls("ListMaps");
  ASSERT_TRUE(registry_->CatchUp().ok());  // reloads, though the log reads well now
  EXPECT_EQ(db_->calls("ListMaps"), lists + 1);
  ASSERT_TRUE(registry_->CatchUp().ok());  // and then follows the log again
  EXPECT_EQ(db_->calls("ListMaps"), lists + 1);
  EXPECT_EQ(Listed(), std::vector<std::string>({"a"}));
}

TEST_F(RegistryTest, a_failed_map_read_during_a_reload_keeps_every_map_listed) {
  ASSERT_TRUE(registry_->Create("a").ok());
  ASSERT_TRUE(registry_->Create("b").ok());
  ASSERT_TRUE(Add("a", "t", 0, {1, 0, 0, 0}).ok());
  ASSERT_TRUE(Add("b", "t", 0, {0, 1, 0, 0}).ok());
  ASSERT_TRUE(db_->CreateMap("c", "model-a", 4, nullptr).ok());
  ASSERT_TRUE(db_->CreateMap("d", "model-a", 4, nullptr).ok());
  int64_t through = 0;
  ASSERT_TRUE(db_->PruneChanges(-10, &through).ok());
  // The list is read, then one map's places fail to load.
  db_->fail_next("LoadPlaces", Status::Error(StatusCode::kStorageError, "disk I/O error"));
  EXPECT_EQ(registry_->CatchUp().code(), StatusCode::kStorageError);
  EXPECT_EQ(Listed(), std::vector<std::string>({"a", "b"}));
  size_t n = 0;
  ASSERT_TRUE(Found("a", &n).ok());
  EXPECT_EQ(n, 1u);
  ASSERT_TRUE(Found("b", &n).ok());
  EXPECT_EQ(n, 1u);
  ASSERT_TRUE(registry_->CatchUp().ok());
  EXPECT_EQ(Listed(), std::vector<std::string>({"a", "b", "c", "d"}));
}

TEST_F(RegistryTest, a_failed_read_of_a_created_map_is_retried_not_taken_for_a_deleted_map) {
  ASSERT_TRUE(db_->CreateMap("c", "model-a", 4, nullptr).ok());  // by another replica
  db_->fail_next("GetMap", Status::Error(StatusCode::kStorageError, "disk I/O error"));
  EXPECT_EQ(registry_->CatchUp().code(), StatusCode::kStorageError);
  EXPECT_TRUE(Listed().empty());
  ASSERT_TRUE(registry_->CatchUp().ok());
  EXPECT_EQ(Listed(), std::vector<std::string>({"c"}));
}

TEST_F(RegistryTest, map_info_reports_a_failed_read_instead_of_zeros) {
  ASSERT_TRUE(registry_->Create("m", /*keep_images=*/true).ok());
  storage::PlaceRow p, stored;
  p.traversal = "t", p.seq = 0, p.name = "p", p.image_sha256 = "h0";
  bool duplicate = false;
  const std::string image = "jpeg bytes";
  ASSERT_TRUE(registry_->AddPlace("m", p, {1, 2, 3, 4}, &stored, &duplicate, &image).ok());
  revisit::proto::MapInfoReply info;
  ASSERT_TRUE(registry_->Info("m", &info).ok());
  EXPECT_EQ(info.images.count, 1);
  EXPECT_EQ(info.images.bytes, static_cast<int64_t>(image.size()));
  ASSERT_EQ(info.traversals.size(), 1u);
  for (const char* method : {"ImageStats", "Traversals"}) {
    db_->fail_next(method, Status::Error(StatusCode::kUnavailable, "the database is unreachable"));
    const Status s = registry_->Info("m", &info);
    EXPECT_EQ(s.code(), StatusCode::kUnavailable) << method << ": " << s.message();
    EXPECT_EQ(server::ProtoErrorCode(s.code(), static_cast<uint8_t>(MessageType::kMapInfo)),
              revisit::proto::errc::kUnavailable)
        << method;
  }
  ASSERT_TRUE(registry_->Info("m", &info).ok());
  EXPECT_EQ(info.traversals[0].places, 1);
}

TEST_F(RegistryTest, a_retry_of_a_place_deleted_meanwhile_is_stored_again_not_unknown_map) {
  ASSERT_TRUE(registry_->Create("m").ok());
  // A place stored before image hashes (schema 1): a retry is recognised by its descriptor.
  storage::PlaceRow p, stored;
  p.traversal = "t", p.seq = 3, p.name = "p";
  bool duplicate = true;
  ASSERT_TRUE(registry_->AddPlace("m", p, {1, 2, 3, 4}, &stored, &duplicate).ok());
  EXPECT_FALSE(duplicate);
  // Deleted by another replica; this registry has not caught up yet, so it still holds the place.
  std::vector<int64_t> deleted;
  ASSERT_TRUE(db_->DeletePlaces(stored.map_id, "t", 3, &deleted).ok());
  const Status gone = db_->GetDescriptor(stored.id, 4).status();
  EXPECT_EQ(gone.code(), StatusCode::kNotFound);
  EXPECT_NE(gone.message().find("place " + std::to_string(stored.id)), std::string::npos) << gone.message();
  EXPECT_EQ(gone.message().find("map"), std::string::npos) << gone.message();
  // The retry finds the seq free again: stored anew, not a duplicate of the deleted place, and
  // not answered as an unknown map.
  p.image_sha256 = "h3";
  storage::PlaceRow again;
  const Status s = registry_->AddPlace("m", p, {1, 2, 3, 4}, &again, &duplicate);
  ASSERT_TRUE(s.ok()) << revisit::StatusCodeName(s.code()) << ": " << s.message();
  EXPECT_FALSE(duplicate);
  EXPECT_EQ(again.seq, 3);
  size_t n = 0;
  ASSERT_TRUE(Found("m", &n).ok());
  EXPECT_EQ(n, 1u);
}

TEST(ErrorTable, every_status_code_has_a_protocol_code_for_every_request_that_can_fail_with_one) {
  namespace errc = revisit::proto::errc;
  using M = MessageType;
  // What every request that calls the registry answers for each code: the same for all of them
  // but where the request gives a generic code its own meaning (server/errors.h).
  const std::pair<StatusCode, const char*> common[] = {
      {StatusCode::kOk, errc::kInternal},  // no error: a caller's bug
      {StatusCode::kInvalidArgument, errc::kBadRequest},
      {StatusCode::kNotFound, errc::kUnknownMap},
      {StatusCode::kAlreadyExists, errc::kMapExists},
      {StatusCode::kFailedPrecondition, errc::kModelMismatch},
      {StatusCode::kStorageError, errc::kStorage},
      {StatusCode::kUnavailable, errc::kUnavailable},
      {StatusCode::kCorrupt, errc::kInternal},
      {StatusCode::kCancelled, errc::kShuttingDown},
      {StatusCode::kResourceExhausted, errc::kQuotaExceeded},
      {StatusCode::kFailed, errc::kInternal},
  };
  const std::map<std::pair<M, StatusCode>, const char*> own = {
      {{M::kUpload, StatusCode::kAlreadyExists}, errc::kPlaceExists},     // the traversal holds that seq
      {{M::kQuery, StatusCode::kInvalidArgument}, errc::kBadDescriptor},  // not the map's length
      {{M::kQuerySequence, StatusCode::kInvalidArgument}, errc::kBadDescriptor},
  };
  for (M type : {M::kCreateMap, M::kDeleteMap, M::kMapInfo, M::kRedescribeMap, M::kDeletePlaces, M::kUpload, M::kQuery,
                 M::kQuerySequence}) {
    for (const auto& [code, usual] : common) {
      auto it = own.find({type, code});
      const char* expected = it == own.end() ? usual : it->second;
      EXPECT_STREQ(server::ProtoErrorCode(code, static_cast<uint8_t>(type)), expected)
          << revisit::proto::MessageName(static_cast<uint8_t>(type)) << " " << revisit::StatusCodeName(code);
      EXPECT_STRNE(revisit::StatusCodeName(code), "unknown");
    }
  }
}

// ---- The handler: frames in, frames out, the shipped model ----

class HandlerTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    options_ = new server::ServerOptions;
    options_->model_path = std::string(REVISIT_SOURCE_DIR) + "/models/default.onnx";
    options_->index.checks = -1;
    options_->inference.workers = 1;
    const revisit::inference::ModelFiles files{options_->model_path, ""};
    pool_ = new revisit::inference::BatchPool(files, options_->inference);
    identity_ = new std::string(revisit::inference::ModelIdentity(files, pool_->spec()));
  }
  static void TearDownTestSuite() {
    delete pool_;
    delete identity_;
    delete options_;
  }
  void SetUp() override {
    dir_ = revisit::testing::FreshTempDir("revisit_handler");
    db_ = revisit::testing::FailingDatabase::OnSqliteFile(dir_ / "h.db");  // fails only when told
    ASSERT_TRUE(db_);
    registry_ = std::make_unique<server::MapRegistry>(db_.get(), *identity_, pool_->spec().descriptor_dim,
                                                      options_->index, [](server::LogLevel, const std::string&) {});
    ASSERT_TRUE(registry_->LoadAll().ok());
    handler_ = std::make_unique<server::RequestHandler>(*options_, registry_.get(), pool_, *identity_);
  }
  void TearDown() override {
    handler_.reset();
    registry_.reset();
    db_.reset();
    std::filesystem::remove_all(dir_);
  }
  // Hands one frame to the handler; its reply arrives through the future. *replies_out (if
  // given) counts the replies it got.
  std::future<Frame> SendAsync(MessageType type, const std::string& header, std::string body = {},
                               std::shared_ptr<std::atomic<int>>* replies_out = nullptr) {
    Frame request;
    request.type = static_cast<uint8_t>(type);
    request.request_id = ++next_id_;
    request.header = header;
    request.body = std::move(body);
    auto answered = std::make_shared<std::promise<Frame>>();
    auto replies = std::make_shared<std::atomic<int>>(0);
    if (replies_out) *replies_out = replies;
    handler_->Handle(std::move(request), &session_, [answered, replies](Frame f) {
      if (replies->fetch_add(1) == 0) answered->set_value(std::move(f));
    });
    return answered->get_future();
  }
  // Hands one frame to the handler and waits for its one reply.
  Frame Send(MessageType type, const std::string& header, std::string body = {}) {
    std::shared_ptr<std::atomic<int>> replies;
    auto future = SendAsync(type, header, std::move(body), &replies);
    EXPECT_EQ(future.wait_for(std::chrono::seconds(60)), std::future_status::ready);
    Frame reply = future.get();
    EXPECT_EQ(reply.request_id, next_id_);
    EXPECT_EQ(replies->load(), 1);
    return reply;
  }
  // Map "m" with one place (traversal "t", seq 0); returns that image's descriptor body.
  std::string MapWithOnePlace() {
    EXPECT_TRUE(IsResponse(Send(MessageType::kCreateMap, R"({"map":"m"})"), MessageType::kCreateMap));
    const std::string jpeg = revisit::testing::Jpeg(revisit::testing::PlaceImage(0));
    EXPECT_TRUE(
        IsResponse(Send(MessageType::kUpload, R"({"map":"m","traversal":"t","seq":0})", jpeg), MessageType::kUpload));
    const Frame described = Send(MessageType::kDescribe, "", jpeg);
    EXPECT_TRUE(IsResponse(described, MessageType::kDescribe));
    return described.body;
  }
  // A query by `descriptor` on "m" is answered, finding seq 0, while `pending` still waits.
  void ExpectQueryAnsweredWhileWaiting(const std::string& descriptor, std::future<Frame>& pending, const char* what) {
    auto query = SendAsync(MessageType::kQuery, R"({"map":"m","k":1,"descriptor":true})", descriptor);
    ASSERT_EQ(query.wait_for(std::chrono::seconds(60)), std::future_status::ready);
    EXPECT_EQ(pending.wait_for(std::chrono::seconds(0)), std::future_status::timeout)
        << "the query was answered only once " << what << " had ended";
    const Frame q = query.get();
    ASSERT_TRUE(IsResponse(q, MessageType::kQuery)) << q.header;
    EXPECT_EQ(Header(q)["candidates"][0]["seq"], 0);
  }
  static nlohmann::json Header(const Frame& f) { return nlohmann::json::parse(f.header); }
  static std::string ErrorCode(const Frame& f) {
    return f.type == static_cast<uint8_t>(MessageType::kError) ? Header(f).value("code", "?") : "(no error)";
  }
  static bool IsResponse(const Frame& f, MessageType type) {
    return f.type == (static_cast<uint8_t>(type) | revisit::proto::kResponseBit);
  }

  static server::ServerOptions* options_;
  static revisit::inference::BatchPool* pool_;
  static std::string* identity_;
  std::filesystem::path dir_;
  std::unique_ptr<revisit::testing::FailingDatabase> db_;
  std::unique_ptr<server::MapRegistry> registry_;
  std::unique_ptr<server::RequestHandler> handler_;
  server::Session session_;
  uint32_t next_id_ = 0;
};

server::ServerOptions* HandlerTest::options_ = nullptr;
revisit::inference::BatchPool* HandlerTest::pool_ = nullptr;
std::string* HandlerTest::identity_ = nullptr;

TEST_F(HandlerTest, an_uploaded_image_is_the_first_candidate_of_a_query_with_the_same_image) {
  ASSERT_TRUE(IsResponse(Send(MessageType::kCreateMap, R"({"map":"m"})"), MessageType::kCreateMap));
  EXPECT_EQ(Header(Send(MessageType::kMapInfo, R"({"map":"m"})"))["index"]["state"], "empty");
  std::vector<std::string> jpegs;
  for (int i = 0; i < 4; ++i) {
    jpegs.push_back(revisit::testing::Jpeg(revisit::testing::PlaceImage(i)));
    const Frame up =
        Send(MessageType::kUpload, R"({"map":"m","traversal":"day","seq":)" + std::to_string(i) + "}", jpegs.back());
    ASSERT_TRUE(IsResponse(up, MessageType::kUpload)) << up.header;
    EXPECT_EQ(Header(up)["seq"], i);
    EXPECT_FALSE(Header(up)["duplicate"].get<bool>());
  }
  // The same bytes again at the same seq: a duplicate, answered from the stored place.
  const Frame again = Send(MessageType::kUpload, R"({"map":"m","traversal":"day","seq":2})", jpegs[2]);
  EXPECT_TRUE(Header(again)["duplicate"].get<bool>());
  const Frame q = Send(MessageType::kQuery, R"({"map":"m","k":3})", jpegs[2]);
  ASSERT_TRUE(IsResponse(q, MessageType::kQuery)) << q.header;
  const auto cands = Header(q)["candidates"];
  ASSERT_EQ(cands.size(), 3u);
  EXPECT_EQ(cands[0]["seq"], 2);
  EXPECT_LT(cands[0]["distance"].get<double>(), 1e-3);
  // Describe returns the descriptor the map holds for that image; a query by it finds the same.
  const Frame d = Send(MessageType::kDescribe, "", jpegs[1]);
  ASSERT_TRUE(IsResponse(d, MessageType::kDescribe));
  EXPECT_EQ(Header(d)["dim"], pool_->spec().descriptor_dim);
  const Frame by_descriptor = Send(MessageType::kQuery, R"({"map":"m","k":1,"descriptor":true})", d.body);
  ASSERT_TRUE(IsResponse(by_descriptor, MessageType::kQuery)) << by_descriptor.header;
  EXPECT_EQ(Header(by_descriptor)["candidates"][0]["seq"], 1);
  const Frame info = Send(MessageType::kMapInfo, R"({"map":"m"})");
  EXPECT_EQ(Header(info)["places"], 4);
  EXPECT_EQ(Header(info)["index"]["state"], "built from uploads");  // the map was created empty
}

// Waits up to 60 s for `done`; false if it never held.
template <typename F>
bool WaitFor(F done) {
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(60);
  while (!done()) {
    if (std::chrono::steady_clock::now() > deadline) return false;
    std::this_thread::sleep_for(std::chrono::milliseconds(1));
  }
  return true;
}

TEST_F(HandlerTest, queries_are_answered_while_uploads_wait_for_a_slow_commit) {
  // Uploads wait for the commit ahead of them on threads of their own: with --work-threads 2,
  // one upload in a slow commit and one queued behind it used to hold both work threads (and
  // the next the work queue), so that a query waited for the commit to end.
  ASSERT_EQ(options_->work_threads, 2);
  const std::string descriptor = MapWithOnePlace();

  db_->delay_next("AddPlace", 6000);
  const int writes = db_->calls("AddPlace");
  const uint64_t images = pool_->stats().images;
  auto slow = SendAsync(MessageType::kUpload, R"({"map":"m","traversal":"t","seq":1})",
                        revisit::testing::Jpeg(revisit::testing::PlaceImage(1)));
  ASSERT_TRUE(WaitFor([&] { return db_->calls("AddPlace") > writes; }));
  std::vector<std::future<Frame>> behind;
  for (int i = 2; i < 4; ++i)
    behind.push_back(SendAsync(MessageType::kUpload, R"({"map":"m","traversal":"t","seq":)" + std::to_string(i) + "}",
                               revisit::testing::Jpeg(revisit::testing::PlaceImage(i))));
  ASSERT_TRUE(WaitFor([&] { return pool_->stats().images >= images + 3; }));
  ASSERT_EQ(slow.wait_for(std::chrono::seconds(0)), std::future_status::timeout)
      << "this machine is too slow for the test: the commit ended before the query was sent";

  ExpectQueryAnsweredWhileWaiting(descriptor, slow, "the slow commit");
  // The uploads are all stored, each with its own answer. (Whether the two behind the slow one
  // are one group depends on timing: a group holds the uploads already waiting in Commit, at most
  // one per store-pool thread.)
  for (auto* f : {&slow, &behind[0], &behind[1]}) {
    ASSERT_EQ(f->wait_for(std::chrono::seconds(60)), std::future_status::ready);
    const Frame up = f->get();
    EXPECT_TRUE(IsResponse(up, MessageType::kUpload)) << up.header;
  }
  EXPECT_EQ(Header(Send(MessageType::kMapInfo, R"({"map":"m"})"))["places"], 4);
}

TEST_F(HandlerTest, queries_are_answered_while_requests_that_call_the_database_wait_for_it) {
  // map_info and create_map call the database, whose one lock a commit holds while it writes:
  // two of them stuck behind a slow database used to hold both work threads, and a query
  // waited with them. They run on the store pool now.
  ASSERT_EQ(options_->work_threads, 2);
  const std::string descriptor = MapWithOnePlace();

  db_->delay_next("Traversals", 6000);
  db_->delay_next("CreateMap", 6000);
  const int reads = db_->calls("Traversals"), creates = db_->calls("CreateMap");
  auto info = SendAsync(MessageType::kMapInfo, R"({"map":"m"})");
  auto create = SendAsync(MessageType::kCreateMap, R"({"map":"n"})");
  ASSERT_TRUE(WaitFor([&] { return db_->calls("Traversals") > reads && db_->calls("CreateMap") > creates; }));

  ExpectQueryAnsweredWhileWaiting(descriptor, info, "the database calls");
  ASSERT_EQ(info.wait_for(std::chrono::seconds(60)), std::future_status::ready);
  const Frame i = info.get();
  ASSERT_TRUE(IsResponse(i, MessageType::kMapInfo)) << i.header;
  EXPECT_EQ(Header(i)["places"], 1);
  ASSERT_EQ(create.wait_for(std::chrono::seconds(60)), std::future_status::ready);
  EXPECT_TRUE(IsResponse(create.get(), MessageType::kCreateMap));
}

TEST_F(HandlerTest, each_failure_is_answered_with_its_code_and_counted_where_it_is_made) {
  ASSERT_TRUE(IsResponse(Send(MessageType::kCreateMap, R"({"map":"m"})"), MessageType::kCreateMap));
  EXPECT_EQ(ErrorCode(Send(MessageType::kQuery, "{not json", "x")), "bad_request");
  EXPECT_EQ(ErrorCode(Send(MessageType::kQuery, R"({"map":"m","k":0})", "x")), "bad_request");
  EXPECT_EQ(ErrorCode(Send(MessageType::kQuery, R"({"map":"nope"})", "x")), "unknown_map");
  EXPECT_EQ(ErrorCode(Send(MessageType::kQuery, R"({"map":"m"})", "not an image")), "bad_image");
  EXPECT_EQ(ErrorCode(Send(MessageType::kQuery, R"({"map":"m","descriptor":true})", std::string(12, '\0'))),
            "bad_descriptor");  // 3 floats where the map holds 128
  EXPECT_EQ(ErrorCode(Send(MessageType::kQuery, R"({"map":"m","descriptor":true})", "abc")), "bad_descriptor");
  // The map is checked before the body: an unknown map is reported as such.
  EXPECT_EQ(ErrorCode(Send(MessageType::kQuery, R"({"map":"nope","descriptor":true})", "abc")), "unknown_map");
  EXPECT_EQ(ErrorCode(Send(MessageType::kUpload, R"({"map":"m","traversal":"bad name"})", "x")), "bad_request");
  EXPECT_EQ(ErrorCode(Send(MessageType::kDeletePlaces, R"({"map":"m","traversal":"t"})")), "unknown_place");
  EXPECT_EQ(ErrorCode(Send(MessageType::kCreateMap, R"({"map":"m"})")), "map_exists");
  EXPECT_EQ(ErrorCode(Send(MessageType::kHello, R"({"protocol":99})")), "unsupported_protocol");
  EXPECT_EQ(ErrorCode(Send(static_cast<MessageType>(0x42), "{}")), "unknown_message");
  const Frame stats = Send(MessageType::kStats, "");
  ASSERT_TRUE(IsResponse(stats, MessageType::kStats));
  const auto errors = Header(stats)["errors"];
  EXPECT_EQ(errors["bad_request"], 3);
  EXPECT_EQ(errors["unknown_map"], 2);
  EXPECT_EQ(errors["bad_image"], 1);
  EXPECT_EQ(errors["bad_descriptor"], 2);
  EXPECT_EQ(errors["unknown_place"], 1);
  EXPECT_EQ(errors["map_exists"], 1);
  EXPECT_EQ(errors["unsupported_protocol"], 1);
  EXPECT_EQ(errors["unknown_message"], 1);
  EXPECT_EQ(Header(stats)["requests"]["query"], 7);
  // Nothing was stored by any of them.
  EXPECT_EQ(Header(Send(MessageType::kMapInfo, R"({"map":"m"})"))["places"], 0);
}

TEST_F(HandlerTest, work_that_reaches_a_stopped_pool_is_answered_shutting_down) {
  ASSERT_TRUE(IsResponse(Send(MessageType::kCreateMap, R"({"map":"m"})"), MessageType::kCreateMap));
  handler_->StopWorkers();
  // Each of these goes on to a pool (storage work; an upload's hash, then decoding): after the
  // pools stopped it is answered, not dropped (Send fails when no answer comes).
  EXPECT_EQ(ErrorCode(Send(MessageType::kMapInfo, R"({"map":"m"})")), "shutting_down");
  EXPECT_EQ(ErrorCode(Send(MessageType::kUpload, R"({"map":"m","traversal":"t","seq":0})",
                           revisit::testing::Jpeg(revisit::testing::PlaceImage(1)))),
            "shutting_down");
  EXPECT_EQ(ErrorCode(Send(MessageType::kDescribe, "{}", revisit::testing::Jpeg(revisit::testing::PlaceImage(2)))),
            "shutting_down");
}

TEST_F(HandlerTest, database_errors_reach_the_client_without_the_databases_own_words) {
  // Issue 29: `unavailable` carried the database's host, port, user and name to clients.
  db_->fail_next("CreateMap", Status::Error(StatusCode::kUnavailable,
                                            "cannot connect to postgresql://revisit@db.internal:5432/maps: timeout"));
  Frame r = Send(MessageType::kCreateMap, R"({"map":"m"})");
  EXPECT_EQ(ErrorCode(r), "unavailable");
  std::string message = Header(r).value("message", "");
  EXPECT_EQ(message.find("db.internal"), std::string::npos) << message;
  EXPECT_NE(message.find("retry later"), std::string::npos) << message;
  db_->fail_next("CreateMap", Status::Error(StatusCode::kStorageError, "disk I/O error in /srv/secret/maps.db"));
  r = Send(MessageType::kCreateMap, R"({"map":"m"})");
  EXPECT_EQ(ErrorCode(r), "storage_error");
  message = Header(r).value("message", "");
  EXPECT_EQ(message.find("/srv/secret"), std::string::npos) << message;
  // Nothing was created; the next try, with the database back, is.
  EXPECT_TRUE(IsResponse(Send(MessageType::kCreateMap, R"({"map":"m"})"), MessageType::kCreateMap));
}

TEST_F(HandlerTest, a_sequence_of_images_and_descriptors_is_matched_and_its_descriptors_returned) {
  ASSERT_TRUE(IsResponse(Send(MessageType::kCreateMap, R"({"map":"m"})"), MessageType::kCreateMap));
  std::vector<std::string> jpegs;
  for (int i = 0; i < 6; ++i) {
    jpegs.push_back(revisit::testing::Jpeg(revisit::testing::PlaceImage(10 + i)));
    ASSERT_TRUE(
        IsResponse(Send(MessageType::kUpload, R"({"map":"m","traversal":"a"})", jpegs.back()), MessageType::kUpload));
  }
  // Frames 2, 3 and 4: the first as a descriptor, the others as images.
  const Frame d = Send(MessageType::kDescribe, "", jpegs[2]);
  ASSERT_TRUE(IsResponse(d, MessageType::kDescribe));
  const nlohmann::json header = {{"map", "m"},
                                 {"k", 1},
                                 {"frames",
                                  {{{"type", "descriptor"}, {"bytes", d.body.size()}},
                                   {{"type", "image"}, {"bytes", jpegs[3].size()}},
                                   {{"type", "image"}, {"bytes", jpegs[4].size()}}}}};
  const Frame r = Send(MessageType::kQuerySequence, header.dump(), d.body + jpegs[3] + jpegs[4]);
  ASSERT_TRUE(IsResponse(r, MessageType::kQuerySequence)) << r.header;
  EXPECT_EQ(Header(r)["candidates"][0]["seq"], 4);
  EXPECT_EQ(Header(r)["frames"], 3);
  EXPECT_EQ(r.body.size(), 3 * d.body.size());
  EXPECT_EQ(r.body.substr(0, d.body.size()), d.body);
  // The frames must cover the body exactly.
  EXPECT_EQ(ErrorCode(Send(MessageType::kQuerySequence, header.dump(), d.body + jpegs[3])), "bad_request");
}

// ---- The typed request parsers ----

TEST(RequestParsers, name_the_field_that_is_wrong) {
  using namespace revisit::proto;
  // The error of a parse that must fail.
  auto refused = [](const auto& parsed) {
    EXPECT_FALSE(parsed.ok());
    return parsed.ok() ? Error{} : parsed.error();
  };
  Error e = refused(ParseQuery(nlohmann::json::object(), {}));
  EXPECT_EQ(e.code, errc::kBadRequest);
  EXPECT_EQ(e.message, "missing field 'map'");
  EXPECT_EQ(refused(ParseQuery({{"map", "m"}, {"k", 2.5}}, {})).message, "field 'k' must be an integer");
  EXPECT_EQ(refused(ParseQuery({{"map", "m"}, {"k", 11}}, RequestLimits{10, 32, 4096})).message,
            "k must be between 1 and 10");
  const Parsed<QueryRequest> parsed = ParseQuery({{"map", "m"},
                                                  {"k", 5},
                                                  {"max_distance", 1e31},
                                                  {"shortlist", 20},
                                                  {"traversals", {"a"}},
                                                  {"near", {{"lat", 50}, {"lon", 4}, {"radius", 10}}},
                                                  {"time", {{"to", 7}}}},
                                                 {});
  ASSERT_TRUE(parsed.ok()) << parsed.error().message;
  const QueryRequest& q = *parsed;
  EXPECT_EQ(q.k, 5);
  EXPECT_FALSE(q.max_distance);  // beyond any distance: no cut-off
  EXPECT_EQ(q.shortlist, 20);
  EXPECT_EQ(q.filters.traversals, std::vector<std::string>{"a"});
  ASSERT_TRUE(q.filters.near);
  EXPECT_TRUE(q.filters.near->lat_lon);
  EXPECT_EQ(q.filters.near->x, 50);
  EXPECT_EQ(q.filters.near->y, 4);
  EXPECT_FALSE(q.filters.time_from);
  EXPECT_EQ(q.filters.time_to, 7);
  refused(ParseQuery({{"map", "m"}, {"near", {{"lat", 91}, {"lon", 0}, {"radius", 1}}}}, {}));
  EXPECT_EQ(refused(ParseQuery({{"map", "m"}, {"time", {{"from", nullptr}}}}, {})).message,  // a bound given is a number
            "field 'from' must be a finite number");
  EXPECT_EQ(refused(ParseDescriptorBody("abcde")).code, errc::kBadDescriptor);
  EXPECT_EQ(refused(ParseHello({{"protocol", 2}, {"token", 5}})).code,  // the protocol is checked first
            errc::kUnsupportedProtocol);

  EXPECT_EQ(refused(ParseUpload({{"map", "m"}, {"traversal", "t"}, {"seq", -1}}, {})).message,
            "field 'seq' must be between 0 and 2^53");
  EXPECT_EQ(refused(ParseUpload({{"map", "m"}, {"traversal", "t"}, {"meta", std::string(5000, 'x')}}, {})).message,
            "field 'meta' must be a JSON object");
  EXPECT_EQ(
      refused(ParseUpload({{"map", "m"}, {"traversal", "t"}, {"meta", {{"x", std::string(5000, 'x')}}}}, {})).message,
      "field 'meta' is 5008 bytes as JSON; the limit is 4096");
  const Parsed<UploadRequest> u =
      ParseUpload({{"map", "m"}, {"traversal", "t"}, {"timestamp", 3.5}, {"meta", {{"x", 1}}}}, {});
  ASSERT_TRUE(u.ok()) << u.error().message;
  EXPECT_FALSE(u->seq);
  EXPECT_EQ(u->timestamp, 3.5);
  EXPECT_EQ(u->meta_json, R"({"x":1})");

  refused(ParseDeletePlaces({{"map", "m"}, {"traversal", "t"}, {"seq", -2}}));
  const Parsed<DeletePlacesRequest> dp = ParseDeletePlaces({{"map", "m"}, {"traversal", "t"}, {"seq", nullptr}});
  ASSERT_TRUE(dp.ok()) << dp.error().message;
  EXPECT_FALSE(dp->seq);

  const std::string descriptor(8, '\0');  // two zero floats
  const Parsed<QuerySequenceRequest> s = ParseQuerySequence(
      {{"map", "m"}, {"frames", {{{"type", "descriptor"}, {"bytes", 8}}, {{"type", "image"}, {"bytes", 3}}}}},
      descriptor + "jpg", {});
  ASSERT_TRUE(s.ok()) << s.error().message;
  ASSERT_EQ(s->frames.size(), 2u);
  EXPECT_FALSE(s->frames[0].image);
  EXPECT_EQ(s->frames[0].descriptor.size(), 2u);
  EXPECT_TRUE(s->frames[1].image);
  EXPECT_EQ(s->frames[1].offset, 8u);
  EXPECT_EQ(refused(ParseQuerySequence({{"map", "m"}, {"frames", {{{"type", "image"}, {"bytes", 4}}}}}, "abc", {})).message,
            "frame 0: 'bytes' runs past the body (3 bytes)");
  EXPECT_EQ(refused(ParseQuerySequence(
                        {{"map", "m"}, {"velocity", {2, 1}}, {"frames", {{{"type", "image"}, {"bytes", 1}}}}}, "a", {}))
                .code,
            errc::kBadRequest);
}

}  // namespace

TEST_F(HandlerTest, the_metrics_page_has_build_info_and_the_usual_process_figures) {
  const std::string page = handler_->PrometheusText();
  std::map<std::string, double> value;  // sample (with its labels) -> value
  std::set<std::string> typed;          // families with a # TYPE line
  std::istringstream lines(page);
  for (std::string line; std::getline(lines, line);) {
    if (line.rfind("# TYPE ", 0) == 0) typed.insert(line.substr(7, line.find(' ', 7) - 7));
    if (line.empty() || line[0] == '#') continue;
    const size_t space = line.rfind(' ');
    value[line.substr(0, space)] = std::stod(line.substr(space + 1));
  }
  EXPECT_EQ(value["revisit_build_info{version=\"" REVISIT_VERSION "\"}"], 1) << page;
  for (const char* name : {"process_resident_memory_bytes", "process_virtual_memory_bytes", "process_cpu_seconds_total",
                           "process_open_fds", "process_max_fds", "process_start_time_seconds", "revisit_uptime_seconds"}) {
    ASSERT_TRUE(value.count(name)) << name << " missing from\n" << page;
    EXPECT_TRUE(typed.count(name)) << name << " has no # TYPE line";
  }
  // Figures of this process: it holds the model (megabytes), has run, and started in the last day.
  EXPECT_GT(value["process_resident_memory_bytes"], 10e6);
  EXPECT_GE(value["process_virtual_memory_bytes"], value["process_resident_memory_bytes"]);
  EXPECT_GT(value["process_cpu_seconds_total"], 0);
  EXPECT_GE(value["process_open_fds"], 3);  // stdin, stdout, stderr at least, and the database
  EXPECT_GE(value["process_max_fds"], value["process_open_fds"]);
  const double now = std::chrono::duration<double>(std::chrono::system_clock::now().time_since_epoch()).count();
  EXPECT_LE(value["process_start_time_seconds"], now + 1);
  EXPECT_GT(value["process_start_time_seconds"], now - 86400);
}
