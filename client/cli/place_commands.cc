// revisit upload | delete: a traversal's places in and out of a map.
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <optional>

#include "client/cli/cli.h"
#include "common/image_files.h"
#include "proto/frame.h"

namespace revisit::cli {

namespace fs = std::filesystem;

namespace {

constexpr int64_t kFrameOverhead = static_cast<int64_t>(revisit::proto::kFrameHeaderSize);  // a frame's fixed header

// At least the bytes of an upload's JSON header: its fields, the name and meta as JSON may
// escape them (six bytes a character at most), and room for the rest.
int64_t HeaderEstimate(const std::string& name, const std::map<std::string, nlohmann::json>& meta) {
  auto it = meta.find(name);
  const size_t meta_bytes = it == meta.end() ? 2 : it->second.dump().size();
  return static_cast<int64_t>(512 + 6 * name.size() + meta_bytes);
}

class Upload : public Command {
 public:
  explicit Upload(CLI::App& app)
      : sub_(app.add_subcommand(
            "upload",
            "upload a folder of images as one traversal, in file-name order: the i-th file gets seq FIRST_SEQ + i. "
            "Rerunning an interrupted upload is safe: images the traversal already holds under the same seq are "
            "recognised by their bytes and not stored again; a different image under a taken seq fails with "
            "place_exists")) {
    sub_->add_option("--map", map_, "map to upload into")->required();
    sub_->add_option("--traversal", traversal_, "traversal name (e.g. day1)")->required();
    sub_->add_option("--meta", meta_path_,
                     "CSV with a 'name' column and optional timestamp, x, y, z, yaw, lat, lon, ...")
        ->check(CLI::ExistingFile);
    sub_->add_flag("--quiet", quiet_, "no progress bar");
    sub_->add_option("--window", window_, "uploads in flight at once")->capture_default_str();
    sub_->add_option("--first-seq", first_seq_,
                     "seq of the first file (to add a second folder after a traversal's last place)")
        ->capture_default_str()
        ->check(CLI::NonNegativeNumber);
    sub_->add_option("FOLDER", folder_, "folder of images")->required()->check(CLI::ExistingDirectory);
  }
  bool Parsed() const override { return sub_->parsed(); }
  int Run(Client* c) override {
    std::vector<fs::path> files;
    for (const auto& f : ListImages(folder_)) files.push_back(f);
    if (files.empty()) throw ClientError("file_error", "no images in " + folder_);
    // Everything that would fail for every file is checked once, before any is sent: the
    // metadata file, the map (and the token: map_info needs one on a server with an auth file).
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
    const client::MapDetails details = c->MapInfo(map_);
    if (!details.model.compatible)
      throw ClientError("model_mismatch", "map " + map_ +
                                              " was described by another model than the server runs, so it refuses "
                                              "uploads: `revisit map redescribe " +
                                              map_ + "` (a map that keeps images) or a new map");
    const int64_t max_frame = c->Hello("revisit").max_frame_bytes;

    // Each file the server would refuse (too large for one frame, not an accepted image format)
    // is refused here by name, and the others sent: a frame over the limit would close the
    // connection.
    std::vector<std::string> failures;
    std::vector<size_t> send;  // indices into files, in order
    for (size_t i = 0; i < files.size(); ++i) {
      const std::string name = files[i].filename().string();
      std::error_code ec;
      const auto size = static_cast<int64_t>(fs::file_size(files[i], ec));
      std::string why;
      if (ec) {
        why = "file_error: cannot read it: " + ec.message();
      } else if (max_frame > 0 && size + kFrameOverhead + HeaderEstimate(name, meta) > max_frame) {
        why = "too_large: " + HumanBytes(size) + " (" + std::to_string(size) +
              " bytes) is more than the server takes in one request: revisitd's --max-frame-bytes is " +
              HumanBytes(max_frame) + " (" + std::to_string(max_frame) +
              " bytes, the request's header included); not sent";
      } else {
        std::ifstream in(files[i], std::ios::binary);
        std::string head(32, '\0');
        in.read(head.data(), head.size());
        head.resize(in.gcount());
        if (!in && !in.eof()) why = "file_error: cannot read it";
        else if (const std::string p = ImageFormatProblem(head); !p.empty())
          why = "bad_image: " + p + "; not sent";
      }
      if (why.empty()) {
        send.push_back(i);
        continue;
      }
      failures.push_back(Printable(name) + ": " + why);
      std::fprintf(stderr, "%s\n", failures.back().c_str());
    }

    Progress progress(send.size(), !quiet_);
    size_t done = 0, failed = 0, already = 0;
    if (!send.empty())
      c->UploadMany(
          map_, send.size(),
          [&](size_t k) {
            const size_t i = send[k];
            client::PlaceUpload p;
            p.traversal = traversal_;
            p.name = files[i].filename().string();
            p.seq = first_seq_ + static_cast<int64_t>(i);  // the file's place in the folder, sent or not
            p.image = ReadFile(files[i].string());
            auto it = meta.find(p.name);
            if (it != meta.end()) {
              p.meta = it->second;
              if (p.meta.contains("timestamp") && p.meta["timestamp"].is_number()) {
                p.timestamp = p.meta["timestamp"].get<double>();
                p.meta.erase("timestamp");
              }
            }
            return p;
          },
          [&](size_t k, const client::UploadResult& r) {
            ++done;
            if (r.ok && r.duplicate) ++already;
            if (!r.ok) {
              ++failed;
              failures.push_back(Printable(files[send[k]].filename().string()) + ": " + Printable(r.error_code) +
                                 ": " + Printable(r.error_message));
              std::fprintf(stderr, "\n%s\n", failures.back().c_str());
            }
            progress.Update(done);
          },
          window_);
    const size_t stored = done - failed;
    std::fprintf(stderr, "uploaded %zu of %zu images to %s/%s (%zu new, %zu already stored from an earlier run)\n",
                 stored, files.size(), map_.c_str(), traversal_.c_str(), stored - already, already);
    if (!failures.empty()) {
      std::fprintf(stderr, "%zu file%s not stored:\n", failures.size(), failures.size() == 1 ? "" : "s");
      for (const auto& f : failures) std::fprintf(stderr, "  %s\n", f.c_str());
    }
    if (stored == 0) return 1;
    return failures.empty() ? 0 : 3;
  }

 private:
  CLI::App* sub_;
  std::string map_, traversal_, meta_path_, folder_;
  bool quiet_ = false;
  int window_ = 16;
  int64_t first_seq_ = 0;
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
  out.push_back(std::make_unique<DeletePlaces>(app));
  return out;
}

}  // namespace revisit::cli
