// Map's re-describe job: every kept image described again by the running model, then the
// descriptors replaced and the index rebuilt in one switch (MapRegistry runs it on a thread).
#include <memory>
#include <string>
#include <unordered_map>
#include <vector>

#include "server/map.h"

namespace revisit::server {

Status Map::BeginRedescribe(int64_t* total, const std::atomic<bool>& stop) {
  if (!keep_images_)
    return Status::Error(StatusCode::kInvalidArgument, "map '" + name_ +
                                                           "' was not created with keep_images, so its images are "
                                                           "gone; re-upload its folders into a new map");
  if (compatible_)
    return Status::Error(StatusCode::kInvalidArgument, "map '" + name_ + "' is already described by the running model");
  if (stop) return Status::Error(StatusCode::kCancelled, "server is shutting down");
  if (redescribing_.exchange(true))
    return Status::Error(StatusCode::kInvalidArgument,
                         "map '" + name_ + "' is being re-described already (see map_info)");
  const StatusOr<storage::ImageTotals> images = ctx_->db->ImageStats(id_);
  if (!images.ok()) {
    redescribing_ = false;
    return images.status();
  }
  const int64_t count = images->count;
  *total = count;
  redescribe_total_ = count;
  redescribe_done_ = 0;
  {
    std::unique_lock<std::shared_mutex> ml(mu_);
    redescribe_state_ = "running";
  }
  ctx_->log(LogLevel::kInfo,
            "map '" + name_ + "': re-describing " + std::to_string(count) + " kept images with the running model");
  return Status::Ok();
}

namespace {

// The re-describe state reaches every client that may read the map (map_info): the database's
// own words (its file, host, user) go to the log, not there.
std::string ForClients(const Status& s) {
  if (s.code() != StatusCode::kStorageError && s.code() != StatusCode::kUnavailable) return s.message();
  return s.code() == StatusCode::kUnavailable ? "the database could not be reached (the server's log says why)"
                                            : "the database failed (the server's log says why)";
}

}  // namespace

Status Map::DescribeKeptImages(const DescribeFn& describe, const std::atomic<bool>& stop, std::vector<int64_t>* ids,
                               std::vector<float>* rows, std::vector<std::string>* seconds) {
  const MapContext& ctx = *ctx_;
  const int dim = ctx.dim;
  return ctx.db->ForEachImage(id_, [&](int64_t id, const std::string& image) {
    if (stop || deleted_) return Status::Error(StatusCode::kCancelled, "stopped");
    std::vector<float> d, second;
    std::string why;
    if (!describe(image, &d, &second, &why))
      return Status::Error(StatusCode::kFailed, "place " + std::to_string(id) + ": " + why);
    if (static_cast<int>(d.size()) != dim) return Status::Error(StatusCode::kFailed, "descriptor of the wrong size");
    ids->push_back(id);
    rows->insert(rows->end(), d.begin(), d.end());
    seconds->push_back(ctx.rerank.dim > 0 && second.size() == static_cast<size_t>(ctx.rerank.dim)
                           ? ctx.codec.Encode(ctx.codec.Place(second.data()))
                           : std::string());
    ++redescribe_done_;
    return Status::Ok();
  });
}

bool Map::RunRedescribe(const DescribeFn& describe, const std::atomic<bool>& stop) {
  const MapContext& ctx = *ctx_;
  auto finish = [&](const std::string& state) {
    {
      std::unique_lock<std::shared_mutex> ml(mu_);
      redescribe_state_ = state;
    }
    redescribing_ = false;
    ctx.log(LogLevel::kWarning, "map '" + name_ + "': re-describe " + state);
    return false;
  };
  auto fail = [&](const Status& s) {
    if (ForClients(s) != s.message()) ctx.log(LogLevel::kWarning, "map '" + name_ + "': re-describe: " + s.message());
    return finish("failed: " + ForClients(s) + " (nothing was changed)");
  };
  const int dim = ctx.dim;
  std::vector<int64_t> ids;
  std::vector<float> rows;
  std::vector<std::string> seconds;  // per id, encoded (index/rerank.h); empty: none
  Status s = DescribeKeptImages(describe, stop, &ids, &rows, &seconds);
  if (!s.ok())
    return s.code() == StatusCode::kCancelled ? finish("stopped: the server is shutting down or the map was deleted")
                                            : fail(s);
  // The switch, with no writer in between: places deleted meanwhile are left out.
  std::unique_lock<std::mutex> w(write_mu_);
  if (deleted_) return finish("stopped: the map was deleted");
  std::vector<int64_t> keep_ids;
  std::vector<float> keep_rows;
  std::vector<std::string> keep_seconds;
  bool complete = true;
  {
    std::shared_lock<std::shared_mutex> ml(mu_);
    for (size_t i = 0; i < ids.size(); ++i)
      if (places_.count(ids[i])) {
        keep_ids.push_back(ids[i]);
        keep_rows.insert(keep_rows.end(), rows.begin() + i * dim, rows.begin() + (i + 1) * dim);
        keep_seconds.push_back(std::move(seconds[i]));
      }
    complete = keep_ids.size() == places_.size();
  }
  // finish() takes the map's lock itself: called only after the shared lock above is released.
  if (!complete) return finish("failed: some places have no kept image (nothing was changed)");
  std::vector<std::string>().swap(seconds);
  s = ctx.db->ReplaceDescriptors(id_, ctx.model_identity, dim, keep_ids, keep_rows, &keep_seconds);
  if (!s.ok()) return fail(s);
  index::SecondStageTable second_table(ctx.codec.dim() > 0 ? ctx.codec.payload_bytes() : 0);
  for (size_t i = 0; i < keep_ids.size() && ctx.rerank.serve; ++i) {
    index::QuantizedVector q;
    if (!keep_seconds[i].empty() && ctx.codec.Decode(keep_seconds[i], &q))
      second_table.Put(keep_ids[i], q);
    std::string().swap(keep_seconds[i]);
  }
  auto index = std::make_unique<index::PlaceIndex>(dim, ctx.index_options);
  index->Build(keep_ids, std::move(keep_rows));
  {
    std::unique_lock<std::shared_mutex> ml(mu_);
    index_ = std::move(index);
    rerank_ = std::move(second_table);
    model_identity_ = ctx.model_identity;
    dim_ = dim;
    index_state_ = "rebuilt (re-described by the running model)";
    compatible_ = true;
    redescribe_state_ = "done";
  }
  dirty_ = true;
  redescribing_ = false;
  ctx.log(LogLevel::kInfo, "map '" + name_ + "': re-described " + std::to_string(keep_ids.size()) +
                               " places; it is served by the running model now");
  return true;
}

}  // namespace revisit::server
