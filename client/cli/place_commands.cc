// revisit upload | export | delete: a traversal's places in and out of a map, and a recording out to a folder.
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <optional>

#include "client/cli/cli.h"
#include "common/image_files.h"
#include "proto/frame.h"
#include "recording/recording.h"
#include "recording/export.h"
#include "recording/raw_image.h"

namespace revisit::cli {

namespace fs = std::filesystem;

namespace {

constexpr int64_t kFrameOverhead = static_cast<int64_t>(revisit::proto::kFrameHeaderSize);  // a frame's fixed header

// At least the bytes of an upload's JSON header: its fields, the name and meta as JSON may
// escape them (six bytes a character at most), and room for the rest.
int64_t HeaderEstimate(const std::string& name, const nlohmann::json& meta) {
  return static_cast<int64_t>(512 + 6 * name.size() + meta.dump().size());
}
int64_t HeaderEstimate(const std::string& name, const std::map<std::string, nlohmann::json>& meta) {
  auto it = meta.find(name);
  return HeaderEstimate(name, it == meta.end() ? nlohmann::json::object() : it->second);
}

// The options that pick a recording's images, shared by upload and export. `either` is the
// option (FOLDER for upload, none for export) that stands instead of --bag / --video.
struct RecordingFlags {
  std::string bag, video;
  recording::Options options;
  CLI::Option* bag_option = nullptr;
  void Add(CLI::App* sub, CLI::Option* either) {
    bag_option = sub->add_option("--bag", bag,
                                 "a ROS 1 .bag, or a ROS 2 bag: its folder (metadata.yaml) or its sqlite3 .db3 file "
                                 "(MCAP storage is refused, with the command that converts it)")
                     ->check(CLI::ExistingPath);
    auto* video_option =
        sub->add_option("--video", video, "a video file (any format this machine's OpenCV/FFmpeg reads)")
            ->check(CLI::ExistingFile);
    if (either) either->excludes(bag_option)->excludes(video_option);
    bag_option->excludes(video_option);
    auto* topic = sub->add_option("--topic", options.topic,
                                  "with --bag: the camera topic (sensor_msgs CompressedImage or Image: " +
                                      std::string(recording::SupportedRawEncodings()) + ")");
    bag_option->needs(topic);
    topic->needs(bag_option);
    sub->add_option("--pose-topic", options.pose_topic,
                    "with --bag: nav_msgs/Odometry or geometry_msgs/PoseStamped; each image's meta gets x, y, z, yaw "
                    "interpolated to its stamp (for --near)")
        ->needs(bag_option);
    sub->add_option("--gps-topic", options.gps_topic,
                    "with --bag: sensor_msgs/NavSatFix; each image's meta gets lat, lon (and alt) interpolated to its "
                    "stamp (for --near-latlon)")
        ->needs(bag_option);
    sub->add_option("--every-frames", options.every_frames, "with --bag or --video: keep every N-th image")
        ->check(CLI::PositiveNumber)
        ->capture_default_str();
    sub->add_option("--every", options.every_s,
                    "with --bag or --video: keep an image only SECONDS or more (by its stamp) after the last kept")
        ->check(CLI::NonNegativeNumber);
  }
  bool given() const { return !bag.empty() || !video.empty(); }
  // Opens the recording and says on stderr what it holds; ClientError("file_error") when it cannot.
  std::unique_ptr<recording::Recording> Open() const {
    const bool is_video = !video.empty();
    const std::string path = is_video ? video : bag;
    StatusOr<std::unique_ptr<recording::Recording>> opened = recording::Recording::Open(path, is_video, options);
    if (!opened.ok()) throw ClientError("file_error", opened.status().message());
    std::unique_ptr<recording::Recording> rec = std::move(opened).value();
    std::fprintf(stderr, "%s %s: %s%s%s, %lld images, %zu kept\n", rec->Kind().c_str(), Printable(path).c_str(),
                 is_video ? "" : Printable(options.topic).c_str(), is_video ? "" : " ", rec->MessageType().c_str(),
                 static_cast<long long>(rec->TotalImages()), rec->size());
    return rec;
  }
};

// What one upload sends: a file of a folder, or a frame of a recording, as the client's upload.
struct Item {
  std::string label;  // for messages: the file name, or the frame's name
  client::PlaceUpload place;
};

class Upload : public Command {
 public:
  explicit Upload(CLI::App& app)
      : sub_(app.add_subcommand(
            "upload",
            "upload one traversal: a folder of images in file-name order, the images of a bag's camera topic "
            "(--bag) or the frames of a video (--video), in order; the i-th image kept gets seq FIRST_SEQ + i. "
            "Rerunning an interrupted upload with the same options is safe: images the traversal already holds "
            "under the same seq are recognised by their bytes and not stored again; a different image under a "
            "taken seq fails with place_exists")) {
    sub_->add_option("--map", map_, "map to upload into")->required();
    sub_->add_option("--traversal", traversal_, "traversal name (e.g. day1)")->required();
    auto* folder = sub_->add_option("FOLDER", folder_, "folder of images")->check(CLI::ExistingDirectory);
    recording_.Add(sub_, folder);
    sub_->add_option("--meta", meta_path_,
                     "with FOLDER: CSV with a 'name' column and optional timestamp, x, y, z, yaw, lat, lon, ...")
        ->check(CLI::ExistingFile)
        ->needs(folder);
    sub_->add_flag("--quiet", quiet_, "no progress bar");
    sub_->add_option("--window", window_, "uploads in flight at once")->capture_default_str();
    sub_->add_option("--first-seq", first_seq_,
                     "seq of the first image (to add a second folder or recording after a traversal's last place)")
        ->capture_default_str()
        ->check(CLI::NonNegativeNumber);
    // A usage error (exit 2) while parsing, before any connection.
    sub_->final_callback([this] {
      if (folder_.empty() && !recording_.given())
        throw CLI::RequiredError("FOLDER, --bag FILE --topic TOPIC or --video FILE");
    });
  }
  bool Parsed() const override { return sub_->parsed(); }
  int Run(Client* c) override {
    if (!folder_.empty()) return RunFolder(c);
    return RunRecording(c);
  }

 private:
  // Everything that would fail for every image, checked once before any is sent: the map (and
  // the token: map_info needs one on a server with an auth file). Returns the server's frame limit.
  int64_t Preflight(Client* c) {
    const client::MapDetails details = c->MapInfo(map_);
    if (!details.model.compatible)
      throw ClientError("model_mismatch", "map " + map_ +
                                              " was described by another model than the server runs, so it refuses "
                                              "uploads: `revisit map redescribe " +
                                              map_ + "` (a map that keeps images) or a new map");
    return c->Hello("revisit").max_frame_bytes;
  }

  // Why the server would refuse this image without reading it (too large for one frame, not an
  // accepted format), or "" (a frame over the limit would close the connection).
  static std::string Refusal(const std::string& head, int64_t size, int64_t header_bytes, int64_t max_frame) {
    if (max_frame > 0 && size + kFrameOverhead + header_bytes > max_frame)
      return "too_large: " + HumanBytes(size) + " (" + std::to_string(size) +
             " bytes) is more than the server takes in one request: revisitd's --max-frame-bytes is " +
             HumanBytes(max_frame) + " (" + std::to_string(max_frame) +
             " bytes, the request's header included); not sent";
    if (const std::string p = ImageFormatProblem(head); !p.empty()) return "bad_image: " + p + "; not sent";
    return "";
  }

  void Fail(const std::string& label, const std::string& why, bool after_bar = false) {
    failures_.push_back(Printable(label) + ": " + why);
    std::fprintf(stderr, after_bar ? "\n%s\n" : "%s\n", failures_.back().c_str());
  }

  // Sends `count` items (`item(k)` makes the k-th, in order) and counts what was stored.
  void Send(Client* c, size_t count, const std::function<Item(size_t)>& item, Progress& progress) {
    if (count == 0) return;
    std::vector<std::string> labels(count);
    c->UploadMany(
        map_, count,
        [&](size_t k) {
          Item it = item(k);
          labels[k] = std::move(it.label);
          return std::move(it.place);
        },
        [&](size_t k, const client::UploadResult& r) {
          ++done_;
          if (r.ok && r.duplicate) ++already_;
          if (!r.ok) {
            ++failed_;
            Fail(labels[k], Printable(r.error_code) + ": " + Printable(r.error_message), true);
          }
          progress.Update(done_ + skipped_);
        },
        window_);
  }

  // `what`: "file" (a folder's) or "image" (a recording's).
  int Summary(size_t total, const std::string& what) {
    const size_t stored = done_ - failed_;
    std::fprintf(stderr, "uploaded %zu of %zu images to %s/%s (%zu new, %zu already stored from an earlier run)\n",
                 stored, total, map_.c_str(), traversal_.c_str(), stored - already_, already_);
    if (!failures_.empty()) {
      std::fprintf(stderr, "%zu %s%s not stored:\n", failures_.size(), what.c_str(), failures_.size() == 1 ? "" : "s");
      for (const auto& f : failures_) std::fprintf(stderr, "  %s\n", f.c_str());
    }
    if (stored == 0) return 1;
    return failures_.empty() ? 0 : 3;
  }

  int RunFolder(Client* c) {
    std::vector<fs::path> files;
    for (const auto& f : ListImages(folder_)) files.push_back(f);
    if (files.empty()) throw ClientError("file_error", "no images in " + folder_);
    std::map<std::string, nlohmann::json> meta;
    if (!meta_path_.empty()) {
      meta = ReadMeta(meta_path_);
      size_t with_row = 0;
      for (const auto& f : files) with_row += meta.count(f.filename().string());
      if (with_row < files.size())
        std::fprintf(stderr,
                     "warning: %zu of %zu files have a row in %s (its 'name' column must hold the file names, "
                     "e.g. %s)\n",
                     with_row, files.size(), Printable(meta_path_).c_str(),
                     Printable(files[0].filename().string()).c_str());
    }
    const int64_t max_frame = Preflight(c);

    // Each file the server would refuse is refused here by name, and the others sent.
    std::vector<size_t> send;  // indices into files, in order
    for (size_t i = 0; i < files.size(); ++i) {
      const std::string name = files[i].filename().string();
      std::error_code ec;
      const auto size = static_cast<int64_t>(fs::file_size(files[i], ec));
      std::string why;
      if (ec) {
        why = "file_error: cannot read it: " + ec.message();
      } else {
        std::ifstream in(files[i], std::ios::binary);
        std::string head(32, '\0');
        in.read(head.data(), head.size());
        head.resize(in.gcount());
        if (!in && !in.eof()) why = "file_error: cannot read it";
        else why = Refusal(head, size, HeaderEstimate(name, meta), max_frame);
      }
      if (why.empty()) send.push_back(i);
      else Fail(name, why);
    }
    Progress progress(send.size(), !quiet_);
    Send(
        c, send.size(),
        [&](size_t k) {
          const size_t i = send[k];
          Item it;
          it.label = files[i].filename().string();
          client::PlaceUpload& p = it.place;
          p.traversal = traversal_;
          p.name = it.label;
          p.seq = first_seq_ + static_cast<int64_t>(i);  // the file's place in the folder, sent or not
          p.image = ReadFile(files[i].string());
          auto m = meta.find(p.name);
          if (m != meta.end()) {
            nlohmann::json row = m->second;
            if (row.contains("timestamp") && row["timestamp"].is_number()) {
              p.timestamp = row["timestamp"].get<double>();
              row.erase("timestamp");
            }
            p.meta = row.dump();
          }
          return it;
        },
        progress);
    return Summary(files.size(), "file");
  }

  // A bag or a video: read once for its stamps and positions, then frame by frame, in batches
  // (a frame's problems are known only once it is read, and a refused one must not be sent).
  int RunRecording(Client* c) {
    const std::unique_ptr<recording::Recording> rec = recording_.Open();
    const recording::Options& options = recording_.options;
    const int64_t max_frame = Preflight(c);
    Progress progress(rec->size(), !quiet_);
    size_t with_pose = 0, with_fix = 0;
    std::vector<Item> batch;
    size_t batch_bytes = 0;
    auto flush = [&] {
      Send(c, batch.size(), [&](size_t k) { return std::move(batch[k]); }, progress);
      batch.clear();
      batch_bytes = 0;
    };
    for (size_t k = 0; k < rec->size(); ++k) {
      recording::Frame f;
      if (Status s = rec->Read(k, &f); !s.ok()) {
        flush();
        std::fprintf(stderr, "\n");
        Summary(rec->size(), "image");
        throw ClientError("file_error", s.message() + " (the images before it were sent; a rerun with the same "
                                                    "options stores only what is missing)");
      }
      Item it;
      it.label = f.name;
      client::PlaceUpload& p = it.place;
      p.traversal = traversal_;
      p.name = f.name;
      p.seq = first_seq_ + static_cast<int64_t>(k);  // the k-th kept image, sent or not
      p.timestamp = f.stamp;
      nlohmann::json meta = nlohmann::json::object();
      if (f.pose) {
        ++with_pose;
        meta["x"] = f.pose->x;
        meta["y"] = f.pose->y;
        meta["z"] = f.pose->z;
        meta["yaw"] = f.pose->yaw;
      }
      if (f.fix) {
        ++with_fix;
        meta["lat"] = f.fix->lat;
        meta["lon"] = f.fix->lon;
        if (f.fix->alt) meta["alt"] = *f.fix->alt;
      }
      p.meta = meta.dump();
      std::string why = f.problem.empty() ? Refusal(f.image.substr(0, 32), static_cast<int64_t>(f.image.size()),
                                                    HeaderEstimate(f.name, meta),
                                                    max_frame)
                                          : "bad_image: " + f.problem + "; not sent";
      if (!why.empty()) {
        Fail(f.name, why, true);
        ++skipped_;
        progress.Update(done_ + skipped_);
        continue;
      }
      p.image = std::move(f.image);
      batch_bytes += p.image.size();
      batch.push_back(std::move(it));
      if (batch.size() >= kBatchImages || batch_bytes >= kBatchBytes) flush();
    }
    flush();
    if (!options.pose_topic.empty())
      std::fprintf(stderr, "%zu of %zu images have a pose from %s\n", with_pose, rec->size(),
                   Printable(options.pose_topic).c_str());
    if (!options.gps_topic.empty())
      std::fprintf(stderr, "%zu of %zu images have a fix from %s\n", with_fix, rec->size(),
                   Printable(options.gps_topic).c_str());
    return Summary(rec->size(), "image");
  }
  static constexpr size_t kBatchImages = 64;        // a recording's frames read ahead of their uploads
  static constexpr size_t kBatchBytes = 32u << 20;  // and their bytes

  CLI::App* sub_;
  std::string map_, traversal_, meta_path_, folder_;
  RecordingFlags recording_;
  bool quiet_ = false;
  int window_ = 16;
  int64_t first_seq_ = 0;
  std::vector<std::string> failures_;
  size_t done_ = 0, failed_ = 0, already_ = 0;  // answers to the uploads sent: all, errors, duplicates
  size_t skipped_ = 0;                          // a recording's images refused before sending
};

class Export : public Command {
 public:
  explicit Export(CLI::App& app)
      : sub_(app.add_subcommand(
            "export",
            "write a bag's camera images (--bag) or a video's frames (--video) into a folder, as `upload` would "
            "send them: NAME.jpg or .png per image kept, and meta.csv (name, timestamp, and x, y, z, yaw and lat, "
            "lon, alt from --pose-topic and --gps-topic). The folder is what `upload FOLDER --meta FOLDER/meta.csv`, "
            "revisit-eval (--gt-poses) and the Python client read. Needs no server")) {
    recording_.Add(sub_, nullptr);
    sub_->add_option("OUT", out_, "folder to write (created)")->required();
    sub_->final_callback([this] {
      if (!recording_.given()) throw CLI::RequiredError("--bag FILE --topic TOPIC or --video FILE");
    });
  }
  bool Parsed() const override { return sub_->parsed(); }
  bool NeedsServer() const override { return false; }
  int Run(Client*) override {
    const std::unique_ptr<recording::Recording> rec = recording_.Open();
    recording::ExportSummary summary;
    if (Status s = recording::ExportFrames(*rec, out_, &summary); !s.ok()) throw ClientError("file_error", s.message());
    for (const auto& s : summary.skipped) std::fprintf(stderr, "%s; not written\n", Printable(s).c_str());
    std::fprintf(stderr, "wrote %zu of %zu images to %s, and %s\n", summary.written, rec->size(),
                 Printable(out_).c_str(), Printable(summary.csv).c_str());
    if (summary.written == 0) return 1;
    return summary.skipped.empty() ? 0 : 3;
  }

 private:
  CLI::App* sub_;
  RecordingFlags recording_;
  std::string out_;
};

class DeletePlaces : public Command {
 public:
  explicit DeletePlaces(CLI::App& app)
      : sub_(app.add_subcommand("delete", "delete a traversal's places from a map: all of them, or the one at --seq")) {
    sub_->add_option("--map", map_, "map to delete from")->required();
    sub_->add_option("--traversal", traversal_, "traversal whose places go")->required();
    sub_->add_option("--seq", seq_, "only the place at this seq")->check(CLI::NonNegativeNumber);
  }
  bool Parsed() const override { return sub_->parsed(); }
  int Run(Client* c) override {
    const int64_t n = c->DeletePlaces(map_, traversal_, seq_);
    std::printf("deleted %lld place%s of %s/%s\n", static_cast<long long>(n), n == 1 ? "" : "s", map_.c_str(),
                traversal_.c_str());
    return 0;
  }

 private:
  CLI::App* sub_;
  std::string map_, traversal_;
  std::optional<int64_t> seq_;
};

}  // namespace

std::vector<std::unique_ptr<Command>> MakePlaceCommands(CLI::App& app) {
  std::vector<std::unique_ptr<Command>> out;
  out.push_back(std::make_unique<Upload>(app));
  out.push_back(std::make_unique<Export>(app));
  out.push_back(std::make_unique<DeletePlaces>(app));
  return out;
}

}  // namespace revisit::cli
