// revisit upload | delete: a traversal's places in and out of a map.
#include <cstdio>
#include <filesystem>
#include <optional>

#include "client/cli/cli.h"
#include "common/image_files.h"

namespace revisit::cli {

namespace fs = std::filesystem;

namespace {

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
    std::map<std::string, nlohmann::json> meta;
    if (!meta_path_.empty()) meta = ReadMeta(meta_path_);
    Progress progress(files.size(), !quiet_);
    size_t done = 0, failed = 0, already = 0;
    c->UploadMany(
        map_, files.size(),
        [&](size_t i) {
          client::PlaceUpload p;
          p.traversal = traversal_;
          p.name = files[i].filename().string();
          p.seq = first_seq_ + static_cast<int64_t>(i);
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
        [&](size_t i, const client::UploadResult& r) {
          ++done;
          if (r.ok && r.duplicate) ++already;
          if (!r.ok) {
            ++failed;
            std::fprintf(stderr, "\n%s: %s: %s\n", Printable(files[i].filename().string()).c_str(),
                         Printable(r.error_code).c_str(), Printable(r.error_message).c_str());
          }
          progress.Update(done);
        },
        window_);
    std::fprintf(stderr, "uploaded %zu of %zu images to %s/%s (%zu new, %zu already stored from an earlier run)\n",
                 done - failed, files.size(), map_.c_str(), traversal_.c_str(), done - failed - already, already);
    return failed ? 3 : 0;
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
