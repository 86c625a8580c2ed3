// revisit-replica-bench: revisitd replicas on one PostgreSQL database, side by side in one run.
//   1. change propagation: uploads through replica A, one at a time; for each, the time from A's
//      acknowledgement until replica B's map holds the place (B polled with map_info every
//      0.5 ms): p50, p99 and the maximum;
//   2. query throughput: the same pipelined image queries through one replica, then split over
//      two (each replica its own inference pool), aggregate queries/s, median over repeats;
//   3. upload throughput through one and two replicas (PostgreSQL commits them one at a time).
// Usage (the database must exist and be empty; deploy/pg.sh run gives a cluster):
//   revisit-replica-bench --db postgresql://... [--model models/default.onnx] [--places 200]
//                         [--queries 400] [--repeats 3]
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <future>
#include <thread>

#include <CLI/CLI.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "client/revisit_client.h"
#include "server/server.h"

namespace fs = std::filesystem;
using revisit::client::Client;
using Clock = std::chrono::steady_clock;

namespace {

// A synthetic place: shapes on a gradient, deterministic per seed (as the tests' images).
std::string PlaceJpeg(int seed) {
  cv::RNG rng(static_cast<uint64_t>(seed) * 7919 + 17);
  cv::Mat img(240, 320, CV_8UC3);
  for (int y = 0; y < img.rows; ++y)
    img.row(y).setTo(cv::Scalar(rng.uniform(0, 255) * y / img.rows, rng.uniform(0, 255), 255 - y * 255 / img.rows));
  for (int i = 0; i < 12; ++i)
    cv::circle(img, {rng.uniform(0, 320), rng.uniform(0, 240)}, rng.uniform(8, 60),
               cv::Scalar(rng.uniform(0, 255), rng.uniform(0, 255), rng.uniform(0, 255)), -1);
  std::vector<uint8_t> out;
  cv::imencode(".jpg", img, out);
  return std::string(out.begin(), out.end());
}

struct Replica {
  std::unique_ptr<revisit::server::Server> server;
  std::thread waiter;
  void Start(const revisit::server::ServerOptions& o) {
    server = std::make_unique<revisit::server::Server>(o);
    server->Start();
    waiter = std::thread([this] { server->Wait(false); });
  }
  ~Replica() {
    if (!server) return;
    server->Stop();
    waiter.join();
  }
};

double Percentile(std::vector<double> v, double p) {
  std::sort(v.begin(), v.end());
  return v[std::min(v.size() - 1, static_cast<size_t>(p * (v.size() - 1) + 0.5))];
}

double Median(std::vector<double> v) { return Percentile(std::move(v), 0.5); }

// Queries/s of `count` pipelined queries spread over the clients (one thread each).
double QueryRate(std::vector<Client*> clients, const std::vector<std::string>& images, size_t count) {
  const auto t0 = Clock::now();
  std::vector<std::future<void>> runs;
  for (size_t c = 0; c < clients.size(); ++c)
    runs.push_back(std::async(std::launch::async, [&, c] {
      const size_t share = count / clients.size();
      auto results = clients[c]->QueryMany(
          "bench", share, [&](size_t i) { return images[(i * clients.size() + c) % images.size()]; }, {5}, 16);
      for (const auto& r : results)
        if (!r.ok) throw std::runtime_error("query failed: " + r.error_message);
    }));
  for (auto& r : runs) r.get();
  return static_cast<double>(count) / std::chrono::duration<double>(Clock::now() - t0).count();
}

double UploadRate(std::vector<Client*> clients, int first, size_t count) {
  const auto t0 = Clock::now();
  std::vector<std::future<void>> runs;
  for (size_t c = 0; c < clients.size(); ++c)
    runs.push_back(std::async(std::launch::async, [&, c] {
      const size_t share = count / clients.size();
      clients[c]->UploadMany(
          "bench", share,
          [&](size_t i) {
            revisit::client::PlaceUpload p;
            p.traversal = "load" + std::to_string(first) + "_" + std::to_string(c);
            p.seq = static_cast<int64_t>(i);
            p.name = "u" + std::to_string(i);
            p.image = PlaceJpeg(100000 + first + static_cast<int>(c * share + i));
            return p;
          },
          [&](size_t, const revisit::client::UploadResult& r) {
            if (!r.ok) throw std::runtime_error("upload failed: " + r.error_message);
          },
          16);
    }));
  for (auto& r : runs) r.get();
  return static_cast<double>(count) / std::chrono::duration<double>(Clock::now() - t0).count();
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"revisit-replica-bench: two revisitd replicas on one PostgreSQL database"};
  std::string db, model = "models/default.onnx";
  int places = 200, queries = 400, repeats = 3, uploads = 200;
  app.add_option("--db", db, "PostgreSQL URI of an empty database")->required();
  app.add_option("--model", model, "model file")->capture_default_str();
  app.add_option("--places", places, "uploads timed for propagation")->capture_default_str();
  app.add_option("--queries", queries, "queries per throughput run")->capture_default_str();
  app.add_option("--uploads", uploads, "uploads per throughput run")->capture_default_str();
  app.add_option("--repeats", repeats, "throughput runs (median reported)")->capture_default_str();
  CLI11_PARSE(app, argc, argv);

  const fs::path dir = fs::temp_directory_path() / ("revisit_replica_bench_" + std::to_string(getpid()));
  fs::create_directories(dir);
  auto options = [&] {
    revisit::server::ServerOptions o;
    o.host = "127.0.0.1";
    o.port = 0;
    o.db_path = db;
    o.model_path = model;
    o.index_save_interval_s = 0;
    return o;
  };
  Replica a, b;
  a.Start(options());
  b.Start(options());
  Client ca("127.0.0.1", a.server->port()), cb("127.0.0.1", b.server->port());
  ca.CreateMap("bench");
  while (true) {
    try {
      cb.MapInfo("bench");
      break;
    } catch (const revisit::client::ClientError&) {
      std::this_thread::sleep_for(std::chrono::milliseconds(1));
    }
  }

  // 1. Propagation delay.
  std::vector<double> delay_ms;
  for (int i = 0; i < places; ++i) {
    revisit::client::PlaceUpload p;
    p.traversal = "route";
    p.seq = i;
    p.name = "p" + std::to_string(i);
    p.image = PlaceJpeg(i);
    ca.Upload("bench", p);
    const auto acked = Clock::now();
    while (cb.MapInfo("bench").places < i + 1) std::this_thread::sleep_for(std::chrono::microseconds(500));
    delay_ms.push_back(std::chrono::duration<double, std::milli>(Clock::now() - acked).count());
  }
  std::printf("propagation A -> B over %d uploads: p50 %.1f ms, p99 %.1f ms, max %.1f ms\n", places,
              Percentile(delay_ms, 0.5), Percentile(delay_ms, 0.99), Percentile(delay_ms, 1.0));

  // 2. Query throughput, one replica beside two, alternating.
  std::vector<std::string> images;
  for (int i = 0; i < 64; ++i) images.push_back(PlaceJpeg(i % places));
  Client ca2("127.0.0.1", a.server->port());
  std::vector<double> one, two;
  QueryRate({&ca, &ca2}, images, 64);  // warm-up
  for (int r = 0; r < repeats; ++r) {
    one.push_back(QueryRate({&ca, &ca2}, images, static_cast<size_t>(queries)));
    two.push_back(QueryRate({&ca, &cb}, images, static_cast<size_t>(queries)));
  }
  std::printf("queries/s (median of %d, %d queries each): one replica %.0f, two replicas %.0f (ratio %.2f)\n", repeats,
              queries, Median(one), Median(two), Median(two) / Median(one));

  // 3. Upload throughput.
  Client cb2("127.0.0.1", b.server->port());
  std::vector<double> up_one, up_two;
  for (int r = 0; r < repeats; ++r) {
    up_one.push_back(UploadRate({&ca, &ca2}, 10 * r, static_cast<size_t>(uploads)));
    up_two.push_back(UploadRate({&ca, &cb}, 10 * r + 5, static_cast<size_t>(uploads)));
  }
  std::printf("uploads/s (median of %d, %d uploads each): one replica %.0f, two replicas %.0f (ratio %.2f)\n", repeats,
              uploads, Median(up_one), Median(up_two), Median(up_two) / Median(up_one));
  std::printf("cores here: %u\n", std::thread::hardware_concurrency());
  fs::remove_all(dir);
  return 0;
}
