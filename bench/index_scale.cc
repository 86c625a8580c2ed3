// revisit-index-bench: one map's index at a million places. For each forest size it builds a
// PlaceIndex over route-like synthetic descriptors (bench/route_descriptors.h), then for each
// `checks` setting measures queries per second on one core and recall@10 against the exact
// neighbours (the index's own linear scan); it also times saving and loading the forest, and
// (--startup) a revisitd starting on a SQLite map of that size, first without a saved forest
// and then with one. Prints a table, and writes JSON with --json. With --rerank-data every place
// of that map also carries a second stage in the stored form of --model's sidecar (int8 values, or
// a product-quantised projection's codes); --write-only writes the map and starts nothing, for
// timing a fresh revisitd on it (bench/revisitd_start.sh).
#include <sys/resource.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <set>
#include <thread>

#include <fmt/format.h>
#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include "bench/route_descriptors.h"
#include "index/place_index.h"
#include "inference/describer.h"
#include "server/server.h"

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

namespace {

double Seconds(Clock::time_point since) { return std::chrono::duration<double>(Clock::now() - since).count(); }

int64_t RssBytes() {
  std::ifstream statm("/proc/self/statm");
  long total = 0, resident = 0;
  statm >> total >> resident;
  return int64_t(resident) * sysconf(_SC_PAGESIZE);
}

// Mean fraction of each query's exact 10 nearest that `got` found.
double RecallAt10(const std::vector<std::vector<int64_t>>& exact, const std::vector<std::vector<int64_t>>& got) {
  double sum = 0;
  for (size_t q = 0; q < exact.size(); ++q) {
    const std::set<int64_t> want(exact[q].begin(), exact[q].end());
    size_t hit = 0;
    for (int64_t id : got[q]) hit += want.count(id);
    sum += static_cast<double>(hit) / static_cast<double>(exact[q].size());
  }
  return sum / static_cast<double>(exact.size());
}

std::vector<std::vector<int64_t>> SearchAll(const revisit::index::PlaceIndex& index,
                                            const revisit::bench::RouteDescriptors& d, int checks, double* seconds) {
  const size_t nq = d.sources.size();
  std::vector<std::vector<int64_t>> out(nq);
  const auto t0 = Clock::now();
  for (size_t q = 0; q < nq; ++q)
    for (const auto& n : index.Search(&d.queries[q * revisit::bench::RouteDescriptors::kDim], 10, {}, -1, checks))
      out[q].push_back(n.id);
  *seconds = Seconds(t0);
  return out;
}

// Seconds from constructing a revisitd on `db_path` to Start() returning (maps loaded).
double TimeServerStart(const std::string& db_path, const std::string& model_path, int trees, int checks, int64_t* rss) {
  revisit::server::ServerOptions o;
  o.host = "127.0.0.1";
  o.port = 0;
  o.db_path = db_path;
  o.model_path = model_path;
  o.index_save_interval_s = 0;
  o.index.trees = trees;
  o.index.checks = checks;
  o.inference.workers = 1;
  const auto t0 = Clock::now();
  revisit::server::Server server(o);
  server.Start();
  const double s = Seconds(t0);
  *rss = RssBytes();
  server.Stop();
  server.Wait(false);
  return s;
}

}  // namespace

int main(int argc, char** argv) {
  size_t places = 1000000;
  int queries = 300;
  int repeats = 1;
  std::vector<int> trees{4, 8};
  std::vector<int> checks{32, 64, 128, 256, 512};
  bool startup = false;
  int startup_trees = 4;
  std::string json_path;
  CLI::App app{
      "revisit-index-bench: search speed, recall@10 against exact search, save/load time and memory of one "
      "map's FLANN forest at a million places (synthetic route-like 128-d descriptors), one core"};
  app.add_option("--places", places, "places in the map")->capture_default_str()->check(CLI::Range(1000, 100000000));
  app.add_option("--queries", queries, "queries (stored places plus noise)")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--trees", trees, "forest sizes to build (comma-separated)")->delimiter(',')->capture_default_str();
  app.add_option("--checks", checks,
                 "leaves checked per query, each measured (comma-separated; 0 = the default, growing with the map: "
                 "revisit::index::AutoChecks)")
      ->delimiter(',')
      ->capture_default_str();
  app.add_option("--repeats", repeats,
                 "times each checks setting is timed; queries/s is the median (recall is the same each time)")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_flag("--startup", startup, "also time revisitd starting on a SQLite map of --places places");
  bool startup_only = false, keep_db = false, rerank_data = false, write_only = false;
  std::string model_path = revisit::inference::DefaultModelPath(), db_dir;
  app.add_flag("--keep-db", keep_db, "leave the --startup database in place (its path is printed)");
  app.add_flag("--startup-only", startup_only, "only that (no search sweep)");
  app.add_flag("--rerank-data", rerank_data,
               "with --startup: every place also carries a second stage in --model's stored form, as its uploads "
               "store (revisitd then loads them at start): int8 values of a random unit vector, or with a "
               "product-quantised projection random codes (8 + positions x groups bytes)");
  app.add_option("--model", model_path,
                 "with --startup: the model (its sidecar beside it) the map is made for and the server runs")
      ->capture_default_str();
  app.add_option("--db-dir", db_dir, "with --startup: where the database goes (default /dev/shm, else the temp dir)");
  app.add_flag("--write-only", write_only,
               "with --startup: write the database, keep it and start no server (time a fresh revisitd on it with "
               "bench/revisitd_start.sh)");
  app.add_option("--startup-trees", startup_trees, "forest size of the --startup server")->capture_default_str();
  app.add_option("--json", json_path, "also write the results here");
  CLI11_PARSE(app, argc, argv);

  using revisit::bench::RouteDescriptors;
  const int dim = RouteDescriptors::kDim;
  auto t0 = Clock::now();
  const RouteDescriptors d = revisit::bench::MakeRouteDescriptors(places, queries);
  fmt::print("{} places x {}-d generated in {:.1f} s ({} MiB of descriptors); {} queries\n", places, dim, Seconds(t0),
             places * dim * sizeof(float) >> 20, queries);

  nlohmann::json out = {
      {"places", places}, {"queries", queries}, {"dim", dim}, {"cores", std::thread::hardware_concurrency()}};
  if (write_only) startup = startup_only = keep_db = true;
  if (startup_only) startup = true, trees.clear();
  std::vector<std::vector<int64_t>> exact;
  if (!trees.empty()) {
    revisit::index::PlaceIndex scan(dim, {1, -1});
    scan.Build(d.ids, d.rows.data(), places);
    double s = 0;
    exact = SearchAll(scan, d, -1, &s);
    fmt::print("exact linear scan: {:.1f} queries/s\n", queries / s);
    out["exact_queries_per_s"] = queries / s;
  }

  fmt::print("\n{:>5} {:>7} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10}\n", "trees", "checks", "build_s", "index_MiB",
             "save_s", "blob_MiB", "load_s", "");
  for (int t : trees) {
    const int64_t before = RssBytes();
    revisit::index::PlaceIndex index(dim, {t, 256});
    t0 = Clock::now();
    index.Build(d.ids, d.rows.data(), places);
    const double build_s = Seconds(t0);
    const int64_t index_bytes = RssBytes() - before;
    t0 = Clock::now();
    const std::string blob = index.Serialize();
    const double save_s = Seconds(t0);
    revisit::index::PlaceIndex loaded(dim, {t, revisit::index::kAutoChecks});  // --checks 0: the default rule
    t0 = Clock::now();
    if (const revisit::Status st = loaded.Load(blob, d.ids, d.rows.data(), places); !st.ok()) {
      std::cerr << "load failed: " << st.message() << "\n";
      return 1;
    }
    const double load_s = Seconds(t0);
    fmt::print("{:>5} {:>7} {:>10.1f} {:>10} {:>10.2f} {:>10} {:>10.2f}\n", t, "", build_s, index_bytes >> 20, save_s,
               blob.size() >> 20, load_s);
    nlohmann::json row = {{"trees", t},       {"build_s", build_s},        {"index_bytes", index_bytes},
                          {"save_s", save_s}, {"blob_bytes", blob.size()}, {"load_s", load_s}};
    // Each repeat times every setting once, in turn, so that a slow spell of this shared machine
    // falls on all of them rather than on one.
    std::vector<std::vector<double>> qps(checks.size());
    std::vector<double> recalls(checks.size());
    for (int r = 0; r < repeats; ++r)
      for (size_t i = 0; i < checks.size(); ++i) {
        double s = 0;
        const auto got = SearchAll(loaded, d, checks[i], &s);
        if (r == 0) recalls[i] = RecallAt10(exact, got);
        qps[i].push_back(queries / s);
      }
    for (size_t i = 0; i < checks.size(); ++i) {
      std::vector<double>& v = qps[i];
      std::sort(v.begin(), v.end());
      const double median = v.size() % 2 ? v[v.size() / 2] : (v[v.size() / 2 - 1] + v[v.size() / 2]) / 2;
      const int used = checks[i] == 0 ? loaded.checks() : checks[i];
      fmt::print("{:>5} {:>7} {:>10} recall@10 {:.3f}  {:>8.0f} queries/s per core (median of {}; {:.0f}-{:.0f})\n", t,
                 checks[i] == 0 ? fmt::format("a{}", used) : std::to_string(used), "", recalls[i], median, repeats,
                 v.front(), v.back());
      row["checks"].push_back({{"checks", checks[i]},
                               {"checks_used", used},
                               {"recall_at_10", recalls[i]},
                               {"queries_per_s", median},
                               {"queries_per_s_runs", v}});
    }
    out["forests"].push_back(row);
  }

  if (startup) {
    const fs::path base = !db_dir.empty()          ? fs::path(db_dir)
                          : fs::exists("/dev/shm") ? fs::path("/dev/shm")
                                                   : fs::temp_directory_path();
    const fs::path dir = base / ("revisit_index_bench_" + std::to_string(::getpid()));
    fs::remove_all(dir);
    fs::create_directories(dir);
    const std::string db_path = (dir / "big.db").string();
    const revisit::inference::ModelFiles files{model_path, ""};
    const auto spec = revisit::inference::ModelSpec::Load(revisit::inference::SidecarPathFor(files.model_path));
    const std::string identity = revisit::inference::ModelIdentity(files, spec);
    std::string second_stage = "none";
    t0 = Clock::now();
    if (rerank_data && spec.rerank) {
      // As server/map_registry.cc builds its MapContext::codec (with codes, the place tag is derived
      // inside the codec).
      const auto& r = *spec.rerank;
      const revisit::index::SecondStageCodec codec(
          r.dim, revisit::index::RerankTag(identity, r.TagLayer(), r.dim),
          r.projection ? std::make_shared<const revisit::index::ChannelProjection>(*r.projection) : nullptr,
          r.projection ? r.layer_dim : 0, r.projection ? revisit::index::RerankTag(identity, r.layer, r.layer_dim) : 0);
      second_stage = fmt::format("{} bytes per place ({})", codec.stored_bytes(),
                                 codec.has_codes() ? "random product-quantisation codes" : "int8 values");
      revisit::bench::WriteRouteMap(db_path, identity, d, places, codec);
    } else {
      revisit::bench::WriteRouteMap(db_path, identity, d, places);
    }
    const double write_s = Seconds(t0);
    fmt::print("\nmap of {} places for {} written in {:.1f} s: {} MiB SQLite file; second stage: {}\n", places,
               model_path, write_s, fs::file_size(db_path) >> 20, second_stage);
    if (write_only) {
      fmt::print("database kept: {}\n", db_path);
      return 0;
    }
    int64_t rss_first = 0, rss_second = 0;
    const double first =
        TimeServerStart(db_path, model_path, startup_trees, 256, &rss_first);  // builds and saves the forest
    const double second = TimeServerStart(db_path, model_path, startup_trees, 256, &rss_second);  // loads it
    const auto db_bytes = fs::file_size(db_path);
    fmt::print(
        "\nrevisitd on {} places ({} MiB SQLite file, written in {:.1f} s): start {:.1f} s without a saved "
        "forest (builds and saves it), {:.1f} s with it; RSS after start {} MiB (this process, "
        "descriptors of the benchmark included)\n",
        places, db_bytes >> 20, write_s, first, second, rss_second >> 20);
    out["startup"] = {{"db_bytes", db_bytes},       {"write_s", write_s},      {"first_start_s", first},
                      {"start_s", second},          {"rss_bytes", rss_second}, {"trees", startup_trees},
                      {"rerank_data", rerank_data}, {"model", model_path},     {"second_stage", second_stage}};
    if (keep_db)
      fmt::print("database kept: {}\n", db_path);
    else
      fs::remove_all(dir);
  }
  if (!json_path.empty()) std::ofstream(json_path) << out.dump(2) << "\n";
  return 0;
}
