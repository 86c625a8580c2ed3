// revisit: command-line client of revisitd.
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iostream>
#include <optional>
#include <sstream>
#include <thread>

#include <openssl/rand.h>
#include <CLI/CLI.hpp>

#include "client/revisit_client.h"
#include "common/csv.h"
#include "common/image_files.h"
#include "common/sha256.h"
#include "common/version.h"
#include "proto/messages.h"

namespace fs = std::filesystem;
using revisit::client::Client;
using revisit::client::ClientError;

namespace {

std::string ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw ClientError("file_error", "cannot read " + path);
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

// Metadata CSV: a header with "name" and any other columns; "timestamp" becomes the place's
// timestamp, every other column goes into meta (numbers as numbers).
std::map<std::string, nlohmann::json> ReadMeta(const std::string& path) {
  std::map<std::string, nlohmann::json> out;
  std::ifstream in(path);
  if (!in) throw ClientError("file_error", "cannot read metadata file " + path);
  std::string line;
  if (!std::getline(in, line)) throw ClientError("file_error", path + " is empty");
  auto cols = revisit::SplitCsvLine(line);
  auto name_col = std::find(cols.begin(), cols.end(), "name");
  if (name_col == cols.end()) throw ClientError("file_error", path + ": header has no 'name' column");
  const size_t ni = name_col - cols.begin();
  int lineno = 1;
  while (std::getline(in, line)) {
    ++lineno;
    if (line.find_first_not_of(" \t\r") == std::string::npos) continue;
    auto v = revisit::SplitCsvLine(line);
    if (v.size() != cols.size())
      throw ClientError("file_error", path + ":" + std::to_string(lineno) + ": has " + std::to_string(v.size()) +
                                          " fields, the header has " + std::to_string(cols.size()));
    nlohmann::json row = nlohmann::json::object();
    for (size_t i = 0; i < cols.size(); ++i) {
      if (i == ni) continue;
      char* end = nullptr;
      double d = std::strtod(v[i].c_str(), &end);
      if (!v[i].empty() && end && *end == '\0')
        row[cols[i]] = d;
      else
        row[cols[i]] = v[i];
    }
    out[v[ni]] = row;
  }
  return out;
}

// Text from the server (or a file name) made safe for a terminal: control characters (C0, DEL
// and C1, which start escape sequences) are written as \xNN. --json output is exact instead.
std::string Printable(const std::string& s) {
  std::string out;
  for (size_t i = 0; i < s.size(); ++i) {
    const auto c = static_cast<unsigned char>(s[i]);
    const bool c1 = c == 0xC2 && i + 1 < s.size() && static_cast<unsigned char>(s[i + 1]) <= 0x9F;
    if (c >= 0x20 && c != 0x7F && !c1) {
      out += s[i];
      continue;
    }
    char b[8];
    std::snprintf(b, sizeof b, "\\x%02x", c1 ? static_cast<unsigned char>(s[++i]) : c);
    out += c1 ? std::string("\\xc2") + b : std::string(b);
  }
  return out;
}

void PrintTable(const std::string& query, const std::vector<revisit::client::Candidate>& cands) {
  std::printf("%s\n", Printable(query).c_str());
  // Sequence results carry their score and velocity: two more columns.
  const bool seq = !cands.empty() && cands[0].sequence_score.has_value();
  if (cands.empty())
    std::printf("  (no candidates)\n");
  else if (seq)
    std::printf("  %4s  %-10s  %-9s  %-8s  %-16s  %6s  %-24s  %s\n", "rank", "seq_score", "velocity", "distance",
                "traversal", "seq", "name", "place_id");
  else
    std::printf("  %4s  %-10s  %-16s  %6s  %-24s  %s\n", "rank", "distance", "traversal", "seq", "name", "place_id");
  for (size_t i = 0; i < cands.size(); ++i) {
    const auto& c = cands[i];
    if (seq)
      std::printf("  %4zu  %-10.4f  %-9.2f  %-8.4f  %-16s  %6lld  %-24s  %lld\n", i + 1, c.sequence_score.value_or(0),
                  c.velocity.value_or(0), c.distance, Printable(c.traversal).c_str(), static_cast<long long>(c.seq),
                  Printable(c.name).c_str(), static_cast<long long>(c.place_id));
    else
      std::printf("  %4zu  %-10.4f  %-16s  %6lld  %-24s  %lld\n", i + 1, c.distance, Printable(c.traversal).c_str(),
                  static_cast<long long>(c.seq), Printable(c.name).c_str(), static_cast<long long>(c.place_id));
  }
}

nlohmann::ordered_json CandidatesJson(const std::vector<revisit::client::Candidate>& cands) {
  nlohmann::ordered_json arr = nlohmann::ordered_json::array();
  for (const auto& c : cands) {
    nlohmann::ordered_json j = {{"name", c.name}, {"traversal", c.traversal}, {"place_id", c.place_id},
                                {"seq", c.seq},   {"distance", c.distance},   {"meta", c.meta}};
    if (c.timestamp) j["timestamp"] = *c.timestamp;
    if (c.sequence_score) {
      j["sequence_score"] = *c.sequence_score;
      j["velocity"] = c.velocity.value_or(0);
      j["frames_matched"] = c.frames_matched;
    }
    arr.push_back(j);
  }
  return arr;
}

// A fresh token: 32 bytes from OpenSSL's CSPRNG, as 64 hex digits.
std::string NewToken() {
  unsigned char raw[32];
  if (RAND_bytes(raw, sizeof raw) != 1) throw ClientError("internal", "OpenSSL could not produce random bytes");
  return revisit::Hex(std::string(reinterpret_cast<char*>(raw), sizeof raw));
}

// One query's answer, or the server's error for it (a lost connection ends the command).
revisit::client::QueryResult OneQuery(const std::function<std::vector<revisit::client::Candidate>()>& query) {
  revisit::client::QueryResult r;
  try {
    r.candidates = query();
    r.ok = true;
  } catch (const ClientError& e) {
    if (e.code() == "connection_lost") throw;
    r.error_code = e.code();
    r.error_message = e.what();
  }
  return r;
}

class Progress {
 public:
  Progress(size_t total, bool enabled) : total_(total), enabled_(enabled && isatty(STDERR_FILENO)) {}
  void Update(size_t done) {
    if (!enabled_) return;
    const double el = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0_).count();
    const double rate = el > 0 ? done / el : 0;
    const int width = 30, filled = total_ ? static_cast<int>(width * done / total_) : width;
    std::fprintf(stderr, "\r[%s%s] %zu/%zu  %.1f img/s  ETA %.0fs   ", std::string(filled, '#').c_str(),
                 std::string(width - filled, ' ').c_str(), done, total_, rate, rate > 0 ? (total_ - done) / rate : 0.0);
    if (done == total_) std::fprintf(stderr, "\n");
  }

 private:
  size_t total_;
  bool enabled_;
  std::chrono::steady_clock::time_point t0_ = std::chrono::steady_clock::now();
};

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{
      "revisit: client for the Revisit place-map server (revisitd). Create maps, upload reference "
      "traversals, query with images for ranked revisit candidates."};
  app.require_subcommand(1);
  const char* env = std::getenv("REVISIT_SERVER");
  const std::string default_server = "127.0.0.1:" + std::to_string(revisit::proto::kDefaultPort);
  std::string server = env && *env ? env : default_server;
  app.set_version_flag("--version", REVISIT_VERSION);
  app.add_option("--server", server,
                 "revisitd address HOST:PORT (default: $REVISIT_SERVER, else " + default_server + ")")
      ->capture_default_str();
  int overload_retries = 8;
  app.add_option("--overload-retries", overload_retries,
                 "resend an upload or query the server refused as overloaded up to N times, with backoff (0 = never)")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);

  revisit::client::TlsOptions tls;
  app.add_flag("--tls", tls.enabled, "connect with TLS (a revisitd started with --tls-cert/--tls-key)");
  app.add_option("--tls-ca", tls.ca_file,
                 "PEM file of the CA(s) to verify the server's certificate with "
                 "(implies --tls; default: the system's trusted CAs)")
      ->check(CLI::ExistingFile);
  app.add_option("--tls-name", tls.server_name,
                 "name the server's certificate must carry (default: the --server host)");

  auto* map_cmd = app.add_subcommand("map", "create, list, inspect and delete maps");
  map_cmd->require_subcommand(1);
  std::string map_name;
  auto* map_create = map_cmd->add_subcommand("create", "create an empty map");
  map_create->add_option("NAME", map_name, "map name (A-Z a-z 0-9 _ . -)")->required();
  bool keep_images = false;
  map_create->add_flag("--keep-images", keep_images,
                       "store every uploaded image too, so that 'map redescribe' can move the map to a new model");
  auto* map_redescribe = map_cmd->add_subcommand(
      "redescribe",
      "describe a map's kept images again with the server's current model (after a model upgrade); "
      "queries use the old descriptors until the switch");
  map_redescribe->add_option("NAME", map_name, "map name")->required();
  bool wait = false;
  map_redescribe->add_flag("--wait", wait, "wait until it is done, showing progress");
  auto* map_list = map_cmd->add_subcommand("list", "list maps with their place counts");
  bool json_out = false;
  map_list->add_flag("--json", json_out, "print JSON");
  auto* map_info = map_cmd->add_subcommand("info", "show a map's places, traversals, model and index state (JSON)");
  map_info->add_option("NAME", map_name, "map name")->required();
  auto* map_delete = map_cmd->add_subcommand("delete", "delete a map and everything in it");
  map_delete->add_option("NAME", map_name, "map name")->required();

  auto* upload = app.add_subcommand(
      "upload",
      "upload a folder of images as one traversal, in file-name order: the i-th file gets seq FIRST_SEQ + i. "
      "Rerunning an interrupted upload is safe: images the traversal already holds under the same seq are "
      "recognised by their bytes and not stored again; a different image under a taken seq fails with place_exists");
  std::string traversal, meta_path, folder;
  bool quiet = false;
  int window = 16;
  int64_t first_seq = 0;
  upload->add_option("--map", map_name, "map to upload into")->required();
  upload->add_option("--traversal", traversal, "traversal name (e.g. day1)")->required();
  upload
      ->add_option("--meta", meta_path, "CSV with a 'name' column and optional timestamp, x, y, z, yaw, lat, lon, ...")
      ->check(CLI::ExistingFile);
  upload->add_flag("--quiet", quiet, "no progress bar");
  upload->add_option("--window", window, "uploads in flight at once")->capture_default_str();
  upload
      ->add_option("--first-seq", first_seq,
                   "seq of the first file (to add a second folder after a traversal's last place)")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  upload->add_option("FOLDER", folder, "folder of images")->required()->check(CLI::ExistingDirectory);

  auto* del = app.add_subcommand("delete", "delete a traversal's places from a map: all of them, or the one at --seq");
  std::optional<int64_t> delete_seq;
  del->add_option("--map", map_name, "map to delete from")->required();
  del->add_option("--traversal", traversal, "traversal whose places go")->required();
  del->add_option("--seq", delete_seq, "only the place at this seq")->check(CLI::NonNegativeNumber);

  auto* query = app.add_subcommand("query", "query a map with images; prints ranked candidates per image");
  std::vector<std::string> inputs, exclude;
  int k = 10;
  double max_distance = -1;
  bool by_descriptor = false;
  int sequence = 0;
  std::vector<std::string> only;
  std::vector<double> velocity{0.5, 2.0};
  query->add_option("--map", map_name, "map to query")->required();
  query->add_option("-k", k, "candidates per query")->capture_default_str();
  query->add_flag("--json", json_out, "one JSON object per line, in argument order");
  query->add_option("--exclude", exclude, "skip places of this traversal (repeatable)");
  query->add_option("--traversal", only, "only places of this traversal (repeatable)");
  std::vector<double> near, near_latlon;
  std::optional<double> after, before;
  query->add_option("--near", near, "only places whose meta x, y lie within RADIUS metres of X Y")
      ->expected(3)
      ->type_name("X Y RADIUS");
  query->add_option("--near-latlon", near_latlon, "only places whose meta lat, lon lie within RADIUS metres of LAT LON")
      ->expected(3)
      ->type_name("LAT LON RADIUS");
  query->add_option("--after", after, "only places with a timestamp at or after this (Unix seconds)");
  query->add_option("--before", before, "only places with a timestamp at or before this (Unix seconds)");
  query->add_option("--max-distance", max_distance,
                    "drop candidates farther than this descriptor distance (not with --sequence)");
  query
      ->add_option("--sequence", sequence,
                   "treat the inputs as one ordered stream: each result is for the window of the last N inputs ending "
                   "at that one (fewer for the first N-1), matched along the map's traversals (N at most the server's "
                   "--max-sequence, default 32)")
      ->check(CLI::Range(1, 1000));
  query->add_option("--velocity", velocity, "with --sequence: MIN MAX places of the map per input frame")
      ->expected(2)
      ->capture_default_str();
  query->add_flag("--descriptor", by_descriptor, "arguments are text files of descriptor floats, not images");
  query->add_option("INPUTS", inputs, "query images (or descriptor files with --descriptor)")->required();

  auto* describe = app.add_subcommand("describe", "print an image's descriptor");
  std::string image;
  describe->add_option("IMAGE", image, "image file")->required()->check(CLI::ExistingFile);
  describe->add_flag("--json", json_out, "print a JSON array");

  auto* stats = app.add_subcommand("stats", "print the server's counters (JSON)");

  auto* token_cmd = app.add_subcommand("token", "make tokens for a revisitd started with --auth-file");
  token_cmd->require_subcommand(1);
  auto* token_new = token_cmd->add_subcommand(
      "new",
      "print a fresh random token (256 bits) and the [[token]] entry to add to the server's auth file "
      "(which keeps only its SHA-256); connects to nothing");
  std::string token_name, token_role = "read";
  std::vector<std::string> token_maps;
  token_new->add_option("--name", token_name, "who holds it (shown in the server's logs)")->required();
  token_new->add_option("--role", token_role, "read (query), write (also upload, delete places) or admin (everything)")
      ->capture_default_str()
      ->check(CLI::IsMember({"read", "write", "admin"}));
  token_new->add_option("--map", token_maps, "a map it may use (repeatable), or '*' for every map")->required();

  std::string token, token_file;
  if (const char* t = std::getenv("REVISIT_TOKEN")) token = t;
  app.add_option("--token", token, "token for a server with --auth-file (default: $REVISIT_TOKEN)");
  app.add_option("--token-file", token_file, "read the token from this file (first line)")->check(CLI::ExistingFile);

  CLI11_PARSE(app, argc, argv);

  try {
    if (token_new->parsed()) {
      const std::string t = NewToken();
      nlohmann::json maps = token_maps;
      std::printf(
          "token: %s\n\n# add to the server's auth file, then reload it (kill -HUP):\n[[token]]\nname = %s\n"
          "sha256 = \"%s\"\nrole = \"%s\"\nmaps = %s\n",
          t.c_str(), nlohmann::json(token_name).dump().c_str(), revisit::Sha256Hex(t).c_str(), token_role.c_str(),
          maps.dump().c_str());
      return 0;
    }
    if (!token_file.empty()) {
      std::istringstream lines(ReadFile(token_file));
      std::getline(lines, token);
      while (!token.empty() && (token.back() == '\r' || token.back() == ' ')) token.pop_back();
    }
    auto [host, port] = revisit::client::ParseServerAddress(server);
    if (!tls.ca_file.empty() || !tls.server_name.empty()) tls.enabled = true;
    Client c(host, port, tls, token);
    c.SetOverloadRetries(overload_retries);
    if (map_create->parsed()) {
      c.CreateMap(map_name, keep_images);
      std::printf("created map %s%s\n", map_name.c_str(), keep_images ? " (keeps images)" : "");
    } else if (map_redescribe->parsed()) {
      const int64_t total = c.RedescribeMap(map_name);
      std::printf("re-describing %lld images of %s\n", static_cast<long long>(total), map_name.c_str());
      if (wait) {
        Progress progress(static_cast<size_t>(total), true);
        for (;;) {
          const auto r = c.MapInfo(map_name)["redescribe"];
          progress.Update(static_cast<size_t>(r["done"].get<int64_t>()));
          const std::string state = r["state"];
          if (state != "running") {
            std::printf("%s: %s\n", map_name.c_str(), Printable(state).c_str());
            if (state != "done") return 1;
            break;
          }
          std::this_thread::sleep_for(std::chrono::milliseconds(250));
        }
      }
    } else if (map_list->parsed()) {
      auto maps = c.ListMaps();
      if (json_out) {
        std::printf("%s\n", maps.dump().c_str());
      } else {
        std::printf("%-24s %10s %11s  %s\n", "map", "places", "traversals", "model");
        for (const auto& m : maps)
          std::printf("%-24s %10lld %11lld  %s\n", Printable(m["name"].get<std::string>()).c_str(),
                      m["places"].get<long long>(), m["traversals"].get<long long>(),
                      m["model_compatible"].get<bool>() ? "ok" : "MISMATCH");
      }
    } else if (map_info->parsed()) {
      std::printf("%s\n", c.MapInfo(map_name).dump(2).c_str());
    } else if (map_delete->parsed()) {
      c.DeleteMap(map_name);
      std::printf("deleted map %s\n", map_name.c_str());
    } else if (upload->parsed()) {
      std::vector<fs::path> files;
      for (const auto& f : revisit::ListImages(folder)) files.push_back(f);
      if (files.empty()) throw ClientError("file_error", "no images in " + folder);
      std::map<std::string, nlohmann::json> meta;
      if (!meta_path.empty()) meta = ReadMeta(meta_path);
      Progress progress(files.size(), !quiet);
      size_t done = 0, failed = 0, already = 0;
      c.UploadMany(
          map_name, files.size(),
          [&](size_t i) {
            revisit::client::PlaceUpload p;
            p.traversal = traversal;
            p.name = files[i].filename().string();
            p.seq = first_seq + static_cast<int64_t>(i);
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
          [&](size_t i, const revisit::client::UploadResult& r) {
            ++done;
            if (r.ok && r.duplicate) ++already;
            if (!r.ok) {
              ++failed;
              std::fprintf(stderr, "\n%s: %s: %s\n", Printable(files[i].filename().string()).c_str(),
                           Printable(r.error_code).c_str(), Printable(r.error_message).c_str());
            }
            progress.Update(done);
          },
          window);
      std::fprintf(stderr, "uploaded %zu of %zu images to %s/%s (%zu new, %zu already stored from an earlier run)\n",
                   done - failed, files.size(), map_name.c_str(), traversal.c_str(), done - failed - already, already);
      if (failed) return 3;
    } else if (del->parsed()) {
      const int64_t n = c.DeletePlaces(map_name, traversal, delete_seq);
      std::printf("deleted %lld place%s of %s/%s\n", static_cast<long long>(n), n == 1 ? "" : "s", map_name.c_str(),
                  traversal.c_str());
    } else if (query->parsed()) {
      revisit::client::QueryOptions o;
      o.k = k;
      o.exclude_traversals = exclude;
      o.traversals = only;
      o.max_distance = static_cast<float>(max_distance);
      if (!near.empty() && !near_latlon.empty())
        throw ClientError("bad_request", "give --near or --near-latlon, not both");
      if (!near.empty()) o.near = revisit::client::NearFilter{near[0], near[1], near[2], false};
      if (!near_latlon.empty())
        o.near = revisit::client::NearFilter{near_latlon[0], near_latlon[1], near_latlon[2], true};
      o.time_from = after;
      o.time_to = before;
      std::vector<revisit::client::QueryResult> results;
      auto read_descriptor = [](const std::string& f) {
        std::istringstream ss(ReadFile(f));
        std::vector<float> d;
        float v;
        while (ss >> v) d.push_back(v);
        return d;
      };
      for (const auto& f : inputs)
        if (!fs::is_regular_file(f)) throw ClientError("file_error", "no such file " + f);
      if (sequence > 0) {
        if (max_distance >= 0) throw ClientError("bad_request", "--max-distance does not apply to --sequence");
        revisit::client::SequenceOptions so;
        so.k = k;
        so.exclude_traversals = exclude;
        so.traversals = only;
        so.min_velocity = velocity[0];
        so.max_velocity = velocity[1];
        so.near = o.near;
        so.time_from = o.time_from;
        so.time_to = o.time_to;
        revisit::client::SequenceWindow w(c, map_name, sequence, so);
        for (const auto& f : inputs)
          results.push_back(
              OneQuery([&] { return by_descriptor ? w.PushDescriptor(read_descriptor(f)) : w.Push(ReadFile(f)); }));
      } else if (by_descriptor) {
        for (const auto& f : inputs)
          results.push_back(OneQuery([&] { return c.QueryDescriptor(map_name, read_descriptor(f), o); }));
      } else {
        results = c.QueryMany(
            map_name, inputs.size(), [&](size_t i) { return ReadFile(inputs[i]); }, o);
      }
      int status = 0;
      for (size_t i = 0; i < inputs.size(); ++i) {
        const std::string base = fs::path(inputs[i]).filename().string();
        const auto& r = results[i];
        if (!r.ok) {
          std::fprintf(stderr, "error: %s: %s: %s\n", Printable(base).c_str(), Printable(r.error_code).c_str(),
                       Printable(r.error_message).c_str());
          if (json_out)
            std::printf("%s\n", nlohmann::json{{"query", base},
                                               {"error", {{"code", r.error_code}, {"message", r.error_message}}}}
                                    .dump()
                                    .c_str());
          status = 1;
          continue;
        }
        if (json_out)
          std::printf(
              "%s\n",
              nlohmann::ordered_json{{"query", base}, {"candidates", CandidatesJson(r.candidates)}}.dump().c_str());
        else
          PrintTable(base, r.candidates);
      }
      std::fflush(stdout);
      return status;
    } else if (describe->parsed()) {
      auto d = c.Describe(ReadFile(image));
      if (json_out) {
        std::printf("%s\n", nlohmann::json(d).dump().c_str());
      } else {
        for (size_t i = 0; i < d.size(); ++i) std::printf("%.7g%c", d[i], i + 1 == d.size() ? '\n' : ' ');
      }
    } else if (stats->parsed()) {
      std::printf("%s\n", c.Stats().dump(2).c_str());
    }
  } catch (const ClientError& e) {
    std::fprintf(stderr, "error: %s: %s\n", Printable(e.code()).c_str(), Printable(e.what()).c_str());
    return 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "error: %s\n", e.what());
    return 1;
  }
  return 0;
}
