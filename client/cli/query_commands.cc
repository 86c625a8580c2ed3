// revisit query | describe
#include <cstdio>
#include <filesystem>
#include <optional>
#include <sstream>

#include "client/cli/cli.h"
#include "proto/requests.h"

namespace revisit::cli {

namespace fs = std::filesystem;

namespace {

// A descriptor file as `revisit describe` writes it: floats separated by whitespace, or (with
// --json) a JSON array of numbers. Anything else is a file_error naming the file.
std::vector<float> ReadDescriptor(const std::string& path) {
  const std::string text = ReadFile(path);
  std::vector<float> d;
  const size_t first = text.find_first_not_of(" \t\r\n");
  if (first != std::string::npos && text[first] == '[') {
    const auto j = nlohmann::json::parse(text, nullptr, /*allow_exceptions=*/false);
    if (!j.is_array())
      throw ClientError("file_error", path + " starts with '[' but is not a JSON array (what `describe --json` "
                                             "writes)");
    for (const auto& v : j) {
      if (!v.is_number()) throw ClientError("file_error", path + ": the JSON array holds " + v.dump() + ", not a number");
      d.push_back(v.get<float>());
    }
  } else {
    std::istringstream ss(text);
    float v;
    while (ss >> v) d.push_back(v);
    if (!ss.eof()) {
      ss.clear();
      std::string word;
      ss >> word;
      throw ClientError("file_error", path + ": '" + Printable(word.substr(0, 32)) + "' after " +
                                          std::to_string(d.size()) +
                                          " floats is not a number (a descriptor file holds the floats of "
                                          "`revisit describe IMAGE`, or its --json array)");
    }
  }
  if (d.empty())
    throw ClientError("file_error", path + " holds no descriptor floats (save one with `revisit describe IMAGE > " +
                                        path + "`)");
  return d;
}

// The most frames a sequence query may carry on a server started with the default
// --max-sequence (hello does not announce it).
constexpr int kDefaultMaxSequence = revisit::proto::RequestLimits{}.max_sequence;  // revisitd's --max-sequence default

class Query : public Command {
 public:
  explicit Query(CLI::App& app)
      : sub_(app.add_subcommand("query",
                                "query a map with images; prints ranked candidates per image and, where the "
                                "server's model is calibrated, its confidence in the best one (ACCEPT or REJECT)")) {
    sub_->add_option("--map", map_, "map to query")->required();
    sub_->add_option("-k", k_, "candidates per query")->capture_default_str();
    sub_->add_flag("--json", json_,
                   "one JSON object per line, in argument order: {query, confidence, accept, candidates} (confidence "
                   "and accept only where the server gives them)");
    sub_->add_option("--exclude", exclude_, "skip places of this traversal (repeatable)");
    sub_->add_option("--traversal", only_, "only places of this traversal (repeatable)");
    sub_->add_option("--near", near_, "only places whose meta x, y lie within RADIUS metres of X Y")
        ->expected(3)
        ->type_name("X Y RADIUS");
    sub_->add_option("--near-latlon", near_latlon_,
                     "only places whose meta lat, lon lie within RADIUS metres of LAT LON")
        ->expected(3)
        ->type_name("LAT LON RADIUS");
    sub_->add_option("--after", after_, "only places with a timestamp at or after this (Unix seconds)");
    sub_->add_option("--before", before_, "only places with a timestamp at or before this (Unix seconds)");
    sub_->add_option("--max-distance", max_distance_,
                     "drop candidates farther than this descriptor distance (not with --sequence)");
    sub_->add_flag("--no-rerank", no_rerank_,
                   "order by the descriptor distance alone (default: the server re-ranks its shortlist with the "
                   "model's second stage where the map has it); such answers have no confidence");
    sub_->add_option("--shortlist", shortlist_,
                     "nearest places the server re-ranks (default: its --shortlist); another than the one the model's "
                     "confidence was calibrated with gives no confidence")
        ->check(CLI::Range(1, 1000));
    sub_->add_option("--sequence", sequence_,
                     "treat the inputs as one ordered stream: each result is for the window of the last N inputs "
                     "ending at that one (fewer for the first N-1), matched along the map's traversals (N at most the "
                     "server's --max-sequence, default " +
                         std::to_string(kDefaultMaxSequence) +
                         "); images keep their second stage through the window, so answers have a confidence where "
                         "the model is calibrated (with --descriptor they have none)")
        ->check(CLI::Range(1, 1000));
    sub_->add_option("--velocity", velocity_, "with --sequence: MIN MAX places of the map per input frame")
        ->expected(2)
        ->capture_default_str();
    sub_->add_flag("--descriptor", by_descriptor_,
                   "arguments are text files of descriptor floats, not images (single-stage: no re-ranking, no "
                   "confidence)");
    sub_->add_option("INPUTS", inputs_, "query images (or descriptor files with --descriptor)")->required();
  }
  bool Parsed() const override { return sub_->parsed(); }
  int Run(Client* c) override {
    client::QueryOptions o;
    o.k = k_;
    client::PlaceFilter& filter = o.filter;
    filter.exclude_traversals = exclude_;
    filter.traversals = only_;
    if (max_distance_ >= 0) o.max_distance = static_cast<float>(max_distance_);
    o.rerank = !no_rerank_;
    if (shortlist_ > 0) o.shortlist = shortlist_;
    if (!near_.empty() && !near_latlon_.empty())
      throw ClientError("bad_request", "give --near or --near-latlon, not both");
    if (!near_.empty()) filter.near = client::NearFilter{near_[0], near_[1], near_[2], false};
    if (!near_latlon_.empty())
      filter.near = client::NearFilter{near_latlon_[0], near_latlon_[1], near_latlon_[2], true};
    filter.time_from = after_;
    filter.time_to = before_;
    for (const auto& f : inputs_)
      if (!fs::is_regular_file(f)) throw ClientError("file_error", "no such file " + f);
    // A missing map (or token) is one error, not one per input.
    if (inputs_.size() > 1) c->MapInfo(map_);
    std::vector<client::QueryResult> results;
    if (sequence_ > 0) {
      if (max_distance_ >= 0) throw ClientError("bad_request", "--max-distance does not apply to --sequence");
      client::SequenceOptions so;
      so.k = k_;
      so.filter = o.filter;
      so.min_velocity = velocity_[0];
      so.max_velocity = velocity_[1];
      if (sequence_ > kDefaultMaxSequence) CheckSequenceLength(c, so);
      client::SequenceWindow w(*c, map_, sequence_, so);
      for (const auto& f : inputs_)
        results.push_back(
            OneQuery([&] { return by_descriptor_ ? w.PushDescriptor(ReadDescriptor(f)) : w.Push(ReadFile(f)); }));
    } else if (by_descriptor_) {
      for (const auto& f : inputs_)
        results.push_back(OneQuery([&] { return c->QueryDescriptor(map_, ReadDescriptor(f), o); }));
    } else {
      results = c->QueryMany(
          map_, inputs_.size(), [&](size_t i) { return ReadFile(inputs_[i]); }, o);
    }
    int status = 0;
    for (size_t i = 0; i < inputs_.size(); ++i) {
      const std::string base = fs::path(inputs_[i]).filename().string();
      const auto& r = results[i];
      if (!r.ok) {
        std::fprintf(stderr, "error: %s: %s: %s\n", Printable(base).c_str(), Printable(r.error_code).c_str(),
                     Printable(r.error_message).c_str());
        if (json_)
          std::printf("%s\n",
                      nlohmann::json{{"query", base}, {"error", {{"code", r.error_code}, {"message", r.error_message}}}}
                          .dump()
                          .c_str());
        status = 1;
        continue;
      }
      if (json_)
        std::printf("%s\n", AnswerJson(base, r.candidates).dump().c_str());
      else
        PrintTable(base, r.candidates);
    }
    std::fflush(stdout);
    return status;
  }

 private:
  // A window longer than a default server takes: asked once, with a sequence of that many zero
  // descriptors, before any input is sent (a server started with a larger --max-sequence
  // answers it; one with the default refuses it).
  void CheckSequenceLength(Client* c, const client::SequenceOptions& so) {
    const client::ServerHello hello = c->Hello("revisit");
    const int dim = hello.model.dim;
    // The window is built from what the server announced: bounded by its frame limit first.
    if (dim <= 0 || 4 * static_cast<int64_t>(dim) * sequence_ > hello.max_frame_bytes)
      throw ClientError("protocol_error", "the server's hello announces descriptors of " + std::to_string(dim) +
                                              " floats, which a window of " + std::to_string(sequence_) +
                                              " frames cannot carry within its max_frame_bytes (" +
                                              std::to_string(hello.max_frame_bytes) + ")");
    std::vector<client::SequenceFrame> frames(sequence_);
    for (auto& f : frames) f.descriptor.assign(dim, 0.0f);
    try {
      c->QuerySequence(map_, frames, so);
    } catch (const ClientError& e) {
      if (e.code() != "bad_request") throw;
      throw ClientError("bad_request", "--sequence " + std::to_string(sequence_) +
                                           " is longer than this server takes (its --max-sequence, " +
                                           std::to_string(kDefaultMaxSequence) +
                                           " by default): give --sequence " + std::to_string(kDefaultMaxSequence) +
                                           " or fewer (the server said: " + e.what() + ")");
    }
  }

  CLI::App* sub_;
  std::string map_;
  std::vector<std::string> inputs_, exclude_, only_;
  int k_ = 10;
  double max_distance_ = -1;
  bool no_rerank_ = false;
  int shortlist_ = 0;
  bool by_descriptor_ = false, json_ = false;
  int sequence_ = 0;
  std::vector<double> velocity_{0.5, 2.0};
  std::vector<double> near_, near_latlon_;
  std::optional<double> after_, before_;
};

class Describe : public Command {
 public:
  explicit Describe(CLI::App& app) : sub_(app.add_subcommand("describe", "print an image's descriptor")) {
    sub_->add_option("IMAGE", image_, "image file")->required()->check(CLI::ExistingFile);
    sub_->add_flag("--json", json_, "print a JSON array");
  }
  bool Parsed() const override { return sub_->parsed(); }
  int Run(Client* c) override {
    auto d = c->Describe(ReadFile(image_));
    if (json_) {
      std::printf("%s\n", nlohmann::json(d).dump().c_str());
    } else {
      for (size_t i = 0; i < d.size(); ++i) std::printf("%.7g%c", d[i], i + 1 == d.size() ? '\n' : ' ');
    }
    return 0;
  }

 private:
  CLI::App* sub_;
  std::string image_;
  bool json_ = false;
};

}  // namespace

std::vector<std::unique_ptr<Command>> MakeQueryCommands(CLI::App& app) {
  std::vector<std::unique_ptr<Command>> out;
  out.push_back(std::make_unique<Query>(app));
  out.push_back(std::make_unique<Describe>(app));
  return out;
}

}  // namespace revisit::cli
