// revisit-load: many robots at once against a running revisitd. Each robot is its own
// connection (TLS and token when given) and sends one request at a time, as a robot's node
// does: queries with the images of a folder, and a fraction of uploads (new places, traversal
// load-<robot>), flat out or at a given rate, for a bounded time. Prints throughput, latency
// percentiles per request type, errors by code and the server's resident memory, and writes
// the same as JSON.
//
//   revisit-load --server 127.0.0.1:7878 --map campus --images day_left/ --robots 16 --duration 20
#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <mutex>
#include <random>
#include <thread>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include "client/revisit_client.h"

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

namespace {

struct Results {
  std::mutex mu;
  std::map<std::string, std::vector<double>> ms;  // by request type
  std::map<std::string, uint64_t> errors;         // by code
  void Add(const std::string& type, double ms_taken) {
    std::lock_guard<std::mutex> lock(mu);
    ms[type].push_back(ms_taken);
  }
  void Error(const std::string& code) {
    std::lock_guard<std::mutex> lock(mu);
    ++errors[code];
  }
};

double Percentile(std::vector<double> v, double p) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const size_t i = static_cast<size_t>(std::min<double>(v.size() - 1, std::ceil(p * v.size()) - 1));
  return v[i];
}

std::string Read(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{
      "revisit-load: N simulated robots against a running revisitd, each its own connection, one request at "
      "a time; prints throughput, latency percentiles per request type, errors and the server's RSS"};
  std::string server = "127.0.0.1:7878", map, images, json_out, token;
  revisit::client::TlsOptions tls;
  int robots = 4, sequence = 0;
  double duration = 10, rate = 0, upload_fraction = 0.2;
  app.add_option("--server", server, "revisitd HOST:PORT")->capture_default_str();
  app.add_option("--map", map, "map to query (created if missing)")->required();
  app.add_option("--images", images, "folder of images (JPEG/PNG) the robots send")
      ->required()
      ->check(CLI::ExistingDirectory);
  app.add_option("--robots", robots, "simulated robots (connections)")
      ->capture_default_str()
      ->check(CLI::Range(1, 4096));
  app.add_option("--duration", duration, "seconds to run")->capture_default_str()->check(CLI::Range(0.1, 3600.0));
  app.add_option("--rate", rate, "requests per second per robot (0 = flat out)")->capture_default_str();
  app.add_option("--upload-fraction", upload_fraction, "fraction of requests that are uploads")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1.0));
  app.add_option("--sequence", sequence, "queries are sequence queries of this many frames (0 = single images)");
  app.add_option("--token", token, "token for a server with --auth-file");
  app.add_option("--tls-ca", tls.ca_file, "connect with TLS, verifying with this CA file");
  app.add_option("--json", json_out, "also write the results as JSON here");
  CLI11_PARSE(app, argc, argv);
  if (!tls.ca_file.empty()) tls.enabled = true;

  std::vector<std::string> frames;
  std::vector<fs::path> files;
  for (const auto& e : fs::directory_iterator(images))
    if (e.is_regular_file()) files.push_back(e.path());
  std::sort(files.begin(), files.end());
  for (const auto& f : files) frames.push_back(Read(f));
  if (frames.empty()) {
    std::fprintf(stderr, "revisit-load: no images in %s\n", images.c_str());
    return 1;
  }
  try {
    auto [host, port] = revisit::client::ParseServerAddress(server);
    revisit::client::Client admin(host, port, tls, token);
    bool exists = false;
    for (const auto& m : admin.ListMaps()) exists = exists || m.name == map;
    if (!exists) {
      // A fresh map gets the folder as its reference traversal first.
      admin.CreateMap(map);
      admin.UploadMany(
          map, frames.size(),
          [&](size_t i) {
            return revisit::client::PlaceUpload{"ref", files[i].filename().string(), static_cast<int64_t>(i),
                                                {},    nlohmann::json::object(),     frames[i]};
          },
          [](size_t, const revisit::client::UploadResult&) {});
    }
    const auto stats_before = admin.Stats();
    Results results;
    std::atomic<int> connect_failures{0};
    const auto start = Clock::now();
    const auto end = start + std::chrono::microseconds(static_cast<int64_t>(duration * 1e6));
    const int64_t seq_base =
        std::chrono::duration_cast<std::chrono::seconds>(std::chrono::system_clock::now().time_since_epoch()).count() *
        1000;
    std::vector<std::thread> threads;
    for (int r = 0; r < robots; ++r) {
      threads.emplace_back([&, r] {
        std::mt19937 rng(static_cast<uint32_t>(r) * 7919 + 1);
        std::uniform_real_distribution<double> coin(0, 1);
        std::unique_ptr<revisit::client::Client> c;
        try {
          c = std::make_unique<revisit::client::Client>(host, port, tls, token);
          c->SetOverloadRetries(0);  // an overloaded reply is a result here
        } catch (const revisit::client::ClientError& e) {
          ++connect_failures;
          results.Error(e.code());
          return;
        }
        revisit::client::SequenceOptions so;
        revisit::client::SequenceWindow window(*c, map, std::max(1, sequence), so);
        size_t next = static_cast<size_t>(r) * 7 % frames.size();
        int64_t seq = seq_base + r * 1000000LL;
        auto due = Clock::now();
        while (Clock::now() < end) {
          if (rate > 0) {
            std::this_thread::sleep_until(due);
            due += std::chrono::microseconds(static_cast<int64_t>(1e6 / rate));
            if (Clock::now() >= end) break;
          }
          const std::string& img = frames[next];
          next = (next + 1) % frames.size();
          const bool upload = coin(rng) < upload_fraction;
          const auto t0 = Clock::now();
          try {
            if (upload) {
              c->Upload(map, {"load-" + std::to_string(r), "load.jpg", seq++, {}, nlohmann::json::object(), img});
            } else if (sequence > 0) {
              window.Push(img);
            } else {
              revisit::client::QueryOptions qo;
              c->Query(map, img, qo);
            }
            results.Add(upload         ? "upload"
                        : sequence > 0 ? "query_sequence"
                                       : "query",
                        std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
          } catch (const revisit::client::ClientError& e) {
            results.Error(e.code());
            if (e.code() == "connection_lost") return;
          }
        }
      });
    }
    for (auto& t : threads) t.join();
    const double seconds = std::chrono::duration<double>(Clock::now() - start).count();
    const auto stats_after = admin.Stats();
    nlohmann::json out = {{"robots", robots},
                          {"duration_s", seconds},
                          {"rate_per_robot", rate},
                          {"upload_fraction", upload_fraction},
                          {"sequence", sequence},
                          {"images", frames.size()},
                          {"connect_failures", connect_failures.load()}};
    std::printf("%d robots, %.1f s, %s\n", robots, seconds,
                rate > 0 ? ("rate " + std::to_string(rate) + "/s each").c_str() : "flat out");
    std::printf("  %-15s %8s %9s %8s %8s %8s %8s\n", "type", "count", "per s", "p50 ms", "p95 ms", "p99 ms", "max ms");
    for (const auto& [type, v] : results.ms) {
      const double p50 = Percentile(v, 0.5), p95 = Percentile(v, 0.95), p99 = Percentile(v, 0.99),
                   mx = *std::max_element(v.begin(), v.end());
      std::printf("  %-15s %8zu %9.1f %8.1f %8.1f %8.1f %8.1f\n", type.c_str(), v.size(), v.size() / seconds, p50, p95,
                  p99, mx);
      out["requests"][type] = {{"count", v.size()}, {"per_s", v.size() / seconds},
                               {"p50_ms", p50},     {"p95_ms", p95},
                               {"p99_ms", p99},     {"max_ms", mx}};
    }
    out["errors"] = results.errors;
    for (const auto& [code, n] : results.errors)
      std::printf("  error %-20s %8llu\n", code.c_str(), static_cast<unsigned long long>(n));
    if (stats_after.rss_bytes) {
      out["server_rss_bytes"] = *stats_after.rss_bytes;
      out["server_rss_bytes_before"] = stats_before.rss_bytes.value_or(0);
      std::printf("  server RSS %.1f MB (%.1f MB before)\n", *stats_after.rss_bytes / 1e6,
                  stats_before.rss_bytes.value_or(0) / 1e6);
    }
    if (!json_out.empty()) std::ofstream(json_out) << out.dump(2) << "\n";
  } catch (const std::exception& e) {
    std::fprintf(stderr, "revisit-load: %s\n", e.what());
    return 1;
  }
  return 0;
}
