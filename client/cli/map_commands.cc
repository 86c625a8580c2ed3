// revisit map create | redescribe | list | info | delete
#include <chrono>
#include <cstdio>
#include <ctime>
#include <string>
#include <thread>

#include "client/cli/cli.h"
#include "proto/reply_json.h"

namespace revisit::cli {

namespace {

class MapCreate : public Command {
 public:
  explicit MapCreate(CLI::App* map) : sub_(map->add_subcommand("create", "create an empty map")) {
    sub_->add_option("NAME", name_, "map name (A-Z a-z 0-9 _ . -)")->required();
    sub_->add_flag("--keep-images", keep_images_,
                   "store every uploaded image too, so that 'map redescribe' can move the map to a new model");
  }
  bool Parsed() const override { return sub_->parsed(); }
  int Run(Client* c) override {
    c->CreateMap(name_, keep_images_);
    std::printf("created map %s%s\n", name_.c_str(), keep_images_ ? " (keeps images)" : "");
    return 0;
  }

 private:
  CLI::App* sub_;
  std::string name_;
  bool keep_images_ = false;
};

class MapRedescribe : public Command {
 public:
  explicit MapRedescribe(CLI::App* map)
      : sub_(map->add_subcommand("redescribe",
                                 "describe a map's kept images again with the server's current model (after a model "
                                 "upgrade); queries use the old descriptors until the switch")) {
    sub_->add_option("NAME", name_, "map name")->required();
    sub_->add_flag("--wait", wait_, "wait until it is done, showing progress");
  }
  bool Parsed() const override { return sub_->parsed(); }
  int Run(Client* c) override {
    const int64_t total = c->RedescribeMap(name_);
    std::printf("re-describing %lld images of %s\n", static_cast<long long>(total), name_.c_str());
    if (!wait_) return 0;
    Progress progress(static_cast<size_t>(total), true);
    for (;;) {
      const auto r = c->MapInfo(name_).redescribe;
      if (!r) throw ClientError("protocol_error", "the server's map_info shows no re-describe progress");
      progress.Update(static_cast<size_t>(r->done));
      const std::string& state = r->state;
      if (state != "running") {
        std::printf("%s: %s\n", name_.c_str(), Printable(state).c_str());
        return state == "done" ? 0 : 1;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(250));
    }
  }

 private:
  CLI::App* sub_;
  std::string name_;
  bool wait_ = false;
};

class MapList : public Command {
 public:
  explicit MapList(CLI::App* map) : sub_(map->add_subcommand("list", "list maps with their place counts")) {
    sub_->add_flag("--json", json_, "print JSON");
  }
  bool Parsed() const override { return sub_->parsed(); }
  int Run(Client* c) override {
    const auto maps = c->ListMaps();
    if (json_) {
      nlohmann::ordered_json j = nlohmann::ordered_json::array();
      for (const auto& m : maps)
        j.push_back({{"name", m.name},
                     {"places", m.places},
                     {"traversals", m.traversals},
                     {"model_compatible", m.model_compatible}});
      std::printf("%s\n", j.dump().c_str());
      return 0;
    }
    std::printf("%-24s %10s %11s  %s\n", "map", "places", "traversals", "model");
    for (const auto& m : maps)
      std::printf("%-24s %10lld %11lld  %s\n", Printable(m.name).c_str(), static_cast<long long>(m.places),
                  static_cast<long long>(m.traversals), m.model_compatible ? "ok" : "MISMATCH");
    return 0;
  }

 private:
  CLI::App* sub_;
  bool json_ = false;
};

class MapInfo : public Command {
 public:
  explicit MapInfo(CLI::App* map)
      : sub_(map->add_subcommand("info",
                                 "show a map's places, traversals, model, kept images, second stage, re-describe "
                                 "progress and index state")) {
    sub_->add_option("NAME", name_, "map name")->required();
    sub_->add_flag("--json", json_, "print JSON (map_info's fields, as PROTOCOL.md lists them)");
  }
  bool Parsed() const override { return sub_->parsed(); }
  int Run(Client* c) override {
    const client::MapDetails d = c->MapInfo(name_);
    if (json_) {
      std::printf("%s\n", proto::ToJson(d).dump(2).c_str());
      return 0;
    }
    char created[64] = "?";
    const auto t = static_cast<std::time_t>(d.created_at);
    std::tm tm{};
    if (gmtime_r(&t, &tm)) std::strftime(created, sizeof created, "%Y-%m-%d %H:%M:%S UTC", &tm);
    std::printf("map %s: %lld places in %zu traversals, created %s\n", Printable(d.name).c_str(),
                static_cast<long long>(d.places), d.traversals.size(), created);
    std::printf("  %-11s %s, %d-d descriptors: %s\n", "model", Printable(d.model.identity).c_str(), d.model.dim,
                d.model.compatible ? "ok (the server's model)"
                                   : "MISMATCH (not the server's model: queries and uploads are refused)");
    std::printf("  %-11s %s, %lld points, %d trees, %s, %s\n", "index", Printable(d.index.state).c_str(),
                static_cast<long long>(d.index.points), d.index.trees,
                d.index.checks < 0 ? "exact search" : (std::to_string(d.index.checks) + " checks").c_str(),
                d.index.unsaved_changes ? "unsaved changes" : "saved");
    if (d.rerank.dim > 0)
      std::printf("  %-11s %lld places in memory, %d values%s (%s each)\n", "rerank",
                  static_cast<long long>(d.rerank.places), d.rerank.dim,
                  d.rerank.bytes_per_place != d.rerank.dim + 8 ? " as codes" : "",
                  HumanBytes(d.rerank.bytes_per_place).c_str());
    else
      std::printf("  %-11s none (the model has no second stage)\n", "rerank");
    if (d.images.kept)
      std::printf("  %-11s kept: %lld (%s)\n", "images", static_cast<long long>(d.images.count),
                  HumanBytes(d.images.bytes).c_str());
    else
      std::printf("  %-11s not kept\n", "images");
    if (d.redescribe)
      std::printf("  %-11s %s, %lld of %lld images\n", "redescribe", Printable(d.redescribe->state).c_str(),
                  static_cast<long long>(d.redescribe->done), static_cast<long long>(d.redescribe->total));
    if (d.traversals.empty()) return 0;
    std::printf("\n%-24s %10s %10s %10s\n", "traversal", "places", "first_seq", "last_seq");
    for (const auto& tr : d.traversals)
      std::printf("%-24s %10lld %10lld %10lld\n", Printable(tr.name).c_str(), static_cast<long long>(tr.places),
                  static_cast<long long>(tr.first_seq), static_cast<long long>(tr.last_seq));
    return 0;
  }

 private:
  CLI::App* sub_;
  std::string name_;
  bool json_ = false;
};

class MapDelete : public Command {
 public:
  explicit MapDelete(CLI::App* map) : sub_(map->add_subcommand("delete", "delete a map and everything in it")) {
    sub_->add_option("NAME", name_, "map name")->required();
  }
  bool Parsed() const override { return sub_->parsed(); }
  int Run(Client* c) override {
    c->DeleteMap(name_);
    std::printf("deleted map %s\n", name_.c_str());
    return 0;
  }

 private:
  CLI::App* sub_;
  std::string name_;
};

}  // namespace

std::vector<std::unique_ptr<Command>> MakeMapCommands(CLI::App& app) {
  auto* map = app.add_subcommand("map", "create, list, inspect and delete maps");
  map->require_subcommand(1);
  std::vector<std::unique_ptr<Command>> out;
  out.push_back(std::make_unique<MapCreate>(map));
  out.push_back(std::make_unique<MapRedescribe>(map));
  out.push_back(std::make_unique<MapList>(map));
  out.push_back(std::make_unique<MapInfo>(map));
  out.push_back(std::make_unique<MapDelete>(map));
  return out;
}

}  // namespace revisit::cli
