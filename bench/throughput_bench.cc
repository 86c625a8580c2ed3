// Throughput of the shipped model, raw and through the server, measured side by side in one
// process so that their ratio means something on a small, noisy machine:
//   BM_RawForward     preprocessed 160x120 inputs through one network in batches of 16
//                     (images/s), on 2 and on 1 threads, OpenCV dnn (xnnpack = 0) beside XNNPACK
//                     (1; counters: max_diff from OpenCV's descriptors, gflops of Conv + Gemm) and
//                     XNNPACK's int8 network calibrated on the same 16 inputs (2)
//   BM_PaperForward   the same for the paper's network (caffenet4: CaffeNet conv1-conv4 + fc to
//                     128, exported by the trainer; random weights, which do not change its
//                     cost): the yardstick the shipped model's cost is held to (built only
//                     with the trainer, REVISIT_BUILD_TRAINER)
//   BM_PeakFma        one core's measured fp32 FMA peak (GFLOP/s), for the fraction of peak
//   BM_PoolForward    preprocessed inputs through the inference pool with revisitd's defaults
//                     (xnnpack = 1: one XNNPACK worker per core, one image at a time; 0: one
//                     OpenCV worker, batches of 16): the server's ceiling (counters: workers,
//                     batch, the pool's batch size, refused, which must be 0)
//   BM_DecodeForward  the same, plus JPEG decoding and preprocessing (what the server must do)
//   BM_ServerQuery    JPEG queries to revisitd over loopback, pipelined 16 deep (queries/s), with
//                     the default reduced JPEG decoding (1) and with --full-decode (0)
//   BM_ServerUpload   JPEG uploads, pipelined 16 deep (places/s, each committed to SQLite)
//   BM_IndexSearch    k = 10 search of one map's FLANN forest at 10k and 100k places (route-like
//                     synthetic 128-d descriptors), server settings (4 trees, 256 checks) vs exact;
//                     counter top1_exact: how often the approximate top hit is the exact one
//   BM_IndexSave/Load persisting a map's forest (Serialize, bytes) and loading it at start
//   BM_IndexRemove    deleting one place (the forest is rebuilt over the rest)
//   BM_MapQuery       one query at a time to revisitd over loopback on a map of 10k / 100k
//                     route-like places (the SearchData descriptors, 500-place traversals),
//                     server settings: a single JPEG query (frames = 1) beside a sequence query
//                     (frames = 5, 10) of earlier frames' descriptors plus the new JPEG, as
//                     SequenceWindow sends it (one forward pass each); ms per query is the server
//                     time plus a loopback round trip. by_descriptor = 1: every frame a descriptor,
//                     no inference, so the alignment's own cost shows. Every place has the
//                     shipped model's second stage: rerank = 1 is the default re-ranked single
//                     query, 0 the same query single-stage; their difference is re-ranking's cost.
//                     For sequences rerank = 1 sends the earlier frames back with second stages
//                     (every frame scored over both stages, as SequenceWindow does), 0 as plain
//                     descriptors (the 128-d alone)
//   BM_RegistryQuery  the same map's search alone (MapRegistry::Query, no inference or socket),
//                     single-stage (rerank = 0) and re-ranking its shortlist of 100 (1)
// Run: ./build/bench/revisit-bench --benchmark_repetitions=5 --benchmark_report_aggregates_only=true
// and compare the medians' rates (see docs/benchmarks.md). The JPEGs are synthetic 640x480 ones;
// REVISIT_BENCH_JPEGS=DIR takes the first 64 JPEG files of DIR instead (real camera frames).
// REVISIT_BENCH_MAX_BATCH=N runs the pool and the server with batches of up to N images
// (BatchPoolOptions::max_batch; default 0, the engine's), to compare batch sizes in one sitting.
#include <unistd.h>

#include <algorithm>
#include <condition_variable>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <map>
#include <memory>
#include <mutex>
#include <random>
#include <thread>

#include <benchmark/benchmark.h>
#include <opencv2/core/utility.hpp>
#include <opencv2/imgcodecs.hpp>

#include "bench/route_descriptors.h"
#include "client/revisit_client.h"
#include "common/image_files.h"
#include "index/place_index.h"
#include "index/rerank.h"
#include "inference/batch_pool.h"
#include "inference/describer.h"
#include "inference/model_spec.h"
#include "server/map_registry.h"
#include "server/server.h"
#include "storage/database.h"
#include "tests/synthetic_images.h"
#ifdef REVISIT_BENCH_PAPER_NETWORK
#include "train/net.h"
#include "train/onnx_export.h"
#endif

namespace fs = std::filesystem;
using revisit::testing::Jpeg;
using revisit::testing::PlaceImage;

namespace {

constexpr int kBatch = 16;

std::vector<std::string> Images(int n) {
  std::vector<std::string> out;
  for (int i = 0; i < n; ++i) {
    cv::Mat img;
    cv::resize(PlaceImage(i), img, cv::Size(640, 480));
    out.push_back(Jpeg(img));
  }
  return out;
}

// The benchmark's JPEGs: 64 synthetic 640x480 ones, or with REVISIT_BENCH_JPEGS=DIR the first 64
// JPEG files of DIR, as they are (e.g. Gardens Point's 960x540 camera frames).
const std::vector<std::string>& Jpegs() {
  static const std::vector<std::string> images = [] {
    const char* dir = std::getenv("REVISIT_BENCH_JPEGS");
    if (!dir || !*dir) return Images(64);
    std::vector<std::string> out;
    for (const std::string& path : revisit::ListImages(dir)) {
      const std::string ext = fs::path(path).extension().string();
      if (ext != ".jpg" && ext != ".jpeg" && ext != ".JPG" && ext != ".JPEG") continue;
      std::ifstream in(path, std::ios::binary);
      out.emplace_back(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
      if (out.size() == 64) break;
    }
    if (out.size() < static_cast<size_t>(kBatch)) {
      std::fprintf(stderr, "REVISIT_BENCH_JPEGS=%s: fewer than %d JPEG files\n", dir, kBatch);
      std::exit(2);
    }
    return out;
  }();
  return images;
}

// BatchPoolOptions::max_batch for the pool and the server: REVISIT_BENCH_MAX_BATCH, or 0.
int BenchMaxBatch() {
  const char* n = std::getenv("REVISIT_BENCH_MAX_BATCH");
  return n && *n ? std::atoi(n) : 0;
}

// One server for the whole run: port 0, a fresh database, the shipped model.
struct BenchServer {
  fs::path dir;
  std::unique_ptr<revisit::server::Server> server;
  std::thread waiter;
  explicit BenchServer(bool reduced_decode)
      : dir(fs::temp_directory_path() /
            ("revisit_bench_" + std::to_string(::getpid()) + (reduced_decode ? "" : "_full"))) {
    fs::remove_all(dir);
    fs::create_directories(dir);
    revisit::server::ServerOptions o;
    o.host = "127.0.0.1";
    o.port = 0;
    o.db_path = (dir / "bench.db").string();
    o.model_path = revisit::inference::DefaultModelPath();
    o.index_save_interval_s = 0;
    o.reduced_decode = reduced_decode;
    o.inference.max_batch = BenchMaxBatch();
    server = std::make_unique<revisit::server::Server>(o);
    server->Start();
    waiter = std::thread([this] { server->Wait(false); });
    revisit::client::Client c("127.0.0.1", server->port());
    c.CreateMap("bench");
    c.UploadMany(
        "bench", 200,
        [&](size_t i) {
          return revisit::client::PlaceUpload{"ref", "p" + std::to_string(i) + ".jpg", std::nullopt,
                                              {},    "{}",         Jpegs()[i % Jpegs().size()]};
        },
        [](size_t, const revisit::client::UploadResult&) {});
  }
  ~BenchServer() {
    server->Stop();
    waiter.join();
    server.reset();
    fs::remove_all(dir);
  }
};

// The server as it runs by default (reduced JPEG decoding), and one that decodes in full.
BenchServer& Server(bool reduced_decode = true) {
  if (!reduced_decode) {
    static BenchServer full(false);
    return full;
  }
  static BenchServer s(true);
  return s;
}

#ifdef REVISIT_BENCH_PAPER_NETWORK
// The paper's network as an ONNX file with its sidecar, written once per run and removed at exit.
std::string PaperModelStem() {
  return (fs::temp_directory_path() / ("revisit_bench_caffenet4_" + std::to_string(::getpid()))).string();
}

const std::string& PaperModelPath() {
  static const std::string path = [] {
    torch::manual_seed(1);
    revisit::train::DescriptorNet net(revisit::train::MakeArchitecture("caffenet4"));
    revisit::train::ExportModel(net, PaperModelStem() + ".onnx", nlohmann::json::object());
    std::atexit([] {
      fs::remove(PaperModelStem() + ".onnx");
      fs::remove(PaperModelStem() + ".json");
    });
    return PaperModelStem() + ".onnx";
  }();
  return path;
}
#endif

// state.range(0): threads for this benchmark (OpenCV's restored afterwards); state.range(1):
// the engine, 0 = OpenCV dnn, 1 = XNNPACK. Counters for XNNPACK: max_diff, the largest
// difference of a descriptor component from OpenCV's on the same inputs; gflops, the Conv and
// Gemm work done per second.
void RawForward(benchmark::State& state, const std::string& model_path) {
  const int threads_before = cv::getNumThreads();
  cv::setNumThreads(static_cast<int>(state.range(0)));
  namespace inf = revisit::inference;
  const bool xnnpack = state.range(1) != 0;
  std::vector<cv::Mat> images;
  for (int i = 0; i < kBatch; ++i)
    images.push_back(
        cv::imdecode(cv::Mat(1, static_cast<int>(Jpegs()[i].size()), CV_8U, const_cast<char*>(Jpegs()[i].data())),
                     cv::IMREAD_COLOR));
  inf::DescriberOptions options{xnnpack ? inf::Engine::kXnnpack : inf::Engine::kOpenCv,
                                static_cast<int>(state.range(0))};
  if (state.range(1) == 2) options.int8_calibration = images;  // calibrated on the inputs it is timed on
  inf::Describer d({model_path, ""}, options);
  const size_t per = d.spec().InputFloats();
  std::vector<float> inputs(per * kBatch);
  for (int i = 0; i < kBatch; ++i) revisit::inference::Preprocess(images[i], d.spec(), inputs.data() + i * per);
  std::vector<const float*> ptrs;
  for (int i = 0; i < kBatch; ++i) ptrs.push_back(inputs.data() + i * per);
  for (auto _ : state) benchmark::DoNotOptimize(d.Describe(ptrs));
  state.SetItemsProcessed(state.iterations() * kBatch);
  if (xnnpack) {
    state.counters["max_diff"] = cv::norm(d.Describe(ptrs), d.DescribeWithOpenCv(ptrs), cv::NORM_INF);
    state.counters["gflops"] =
        benchmark::Counter(2.0 * d.macs_per_image() * kBatch * 1e-9 * state.iterations(), benchmark::Counter::kIsRate);
  }
  cv::setNumThreads(threads_before);
}

void BM_RawForward(benchmark::State& state) { RawForward(state, revisit::inference::DefaultModelPath()); }
#ifdef REVISIT_BENCH_PAPER_NETWORK
void BM_PaperForward(benchmark::State& state) { RawForward(state, PaperModelPath()); }
#endif

// The inference pool as revisitd runs it (default options: one XNNPACK worker per core, or
// one OpenCV worker), fed preprocessed inputs flat out: the ceiling the server is held to.
void BM_PoolForward(benchmark::State& state) {
  namespace inf = revisit::inference;
  inf::BatchPoolOptions o;
  o.engine = state.range(0) != 0 ? inf::Engine::kAuto : inf::Engine::kOpenCv;
  o.max_batch = BenchMaxBatch();
  constexpr int kPerIteration = 8 * kBatch;
  o.queue_capacity = std::max<size_t>(o.queue_capacity, kPerIteration);  // an iteration's inputs fit
  inf::BatchPool pool({inf::DefaultModelPath(), ""}, o);
  const size_t per = pool.spec().InputFloats();
  std::vector<std::vector<float>> inputs(kBatch, std::vector<float>(per));
  for (int i = 0; i < kBatch; ++i) {
    cv::Mat img = cv::imdecode(
        cv::Mat(1, static_cast<int>(Jpegs()[i].size()), CV_8U, const_cast<char*>(Jpegs()[i].data())), cv::IMREAD_COLOR);
    inf::Preprocess(img, pool.spec(), inputs[i].data());
  }
  std::mutex mu;
  std::condition_variable cv;
  int refused = 0;
  for (auto _ : state) {
    // The inputs' copies (Submit takes its input) are made outside the timed part: they are
    // the benchmark's work, not the pool's (14% of the CPU when timed, with their page faults).
    state.PauseTiming();
    std::vector<std::vector<float>> copies(kPerIteration);
    for (int i = 0; i < kPerIteration; ++i) copies[static_cast<size_t>(i)] = inputs[static_cast<size_t>(i % kBatch)];
    state.ResumeTiming();
    int left = kPerIteration;
    for (int i = 0; i < kPerIteration; ++i) {
      // The queue holds an iteration's inputs, so Submit refuses none unless the pool is broken.
      if (!pool.Submit(std::move(copies[static_cast<size_t>(i)]), [&](bool, inf::Description, const std::string&) {
            std::lock_guard<std::mutex> lock(mu);
            if (--left == 0) cv.notify_one();
          })) {
        std::lock_guard<std::mutex> lock(mu);
        --left;
        ++refused;
      }
    }
    std::unique_lock<std::mutex> lock(mu);
    cv.wait(lock, [&] { return left == 0; });
  }
  if (refused > 0) state.SkipWithError("the inference pool refused inputs");
  state.SetItemsProcessed(state.iterations() * kPerIteration);
  state.counters["workers"] = pool.workers();
  state.counters["batch"] = pool.max_batch();
  state.counters["refused"] = refused;
}

// Preprocessing a decoded frame into the network's input: Preprocess (INTER_AREA's weights
// straight into the planes, fused = 1) beside cv::resize(INTER_AREA) + PreprocessResized (0),
// for the sizes revisitd decodes to: 480x270 (960x540 JPEGs at 1/2: ratios 3 x 2.25) and
// 320x240 (640x480 at 1/2: a whole 2 x 2).
void BM_Preprocess(benchmark::State& state) {
  namespace inf = revisit::inference;
  const inf::ModelSpec spec = inf::ModelSpec::Load(inf::SidecarPathFor(inf::DefaultModelPath()));
  const int width = static_cast<int>(state.range(0));
  cv::Mat frame;
  cv::resize(PlaceImage(5), frame, cv::Size(width, width == 480 ? 270 : width * 3 / 4));
  std::vector<float> input(spec.InputFloats());
  const bool fused = state.range(1) != 0;
  for (auto _ : state) {
    if (fused) {
      inf::Preprocess(frame, spec, input.data());
    } else {
      cv::Mat resized;
      cv::resize(frame, resized, cv::Size(spec.input_width, spec.input_height), 0, 0, cv::INTER_AREA);
      inf::PreprocessResized(resized, spec, input.data());
    }
    benchmark::DoNotOptimize(input.data());
  }
  state.SetItemsProcessed(state.iterations());
}

// This core's fp32 multiply-add peak, measured: 16 independent FMA chains on registers of
// AVX-512 (or AVX2 where the CPU has no AVX-512), so that the forward pass's GFLOP/s can be put
// as a fraction of what one core can do (counter gflops).
// The whole measurement, inlined into a function compiled for the instruction set of vector V.
template <typename V, int kLanes>
__attribute__((always_inline)) inline double FmaChains(int64_t rounds) {
  V acc[16], a, b;
  for (int i = 0; i < kLanes; ++i) a[i] = 0.999f, b[i] = 0.001f;
  for (auto& v : acc) v = a;
  for (int64_t r = 0; r < rounds; ++r)
    for (int k = 0; k < 16; ++k) acc[k] = acc[k] * a + b;
  float sink = 0;
  for (auto& v : acc) sink += v[0];
  benchmark::DoNotOptimize(sink);
  return 2.0 * 16 * kLanes * static_cast<double>(rounds);
}
typedef float Avx512Floats __attribute__((vector_size(64)));
typedef float Avx2Floats __attribute__((vector_size(32)));
__attribute__((target("avx512f"))) double PeakAvx512(int64_t rounds) { return FmaChains<Avx512Floats, 16>(rounds); }
__attribute__((target("avx2,fma"))) double PeakAvx2(int64_t rounds) { return FmaChains<Avx2Floats, 8>(rounds); }
void BM_PeakFma(benchmark::State& state) {
  const bool avx512 = __builtin_cpu_supports("avx512f");
  double flops = 0;
  for (auto _ : state) flops += avx512 ? PeakAvx512(1 << 22) : PeakAvx2(1 << 22);
  state.counters["gflops"] = benchmark::Counter(flops * 1e-9, benchmark::Counter::kIsRate);
  state.counters["avx512"] = avx512;
}

void BM_DecodeForward(benchmark::State& state) {
  revisit::inference::Describer d({revisit::inference::DefaultModelPath(), ""});
  const size_t per = d.spec().InputFloats();
  std::vector<float> inputs(per * kBatch);
  std::vector<const float*> ptrs;
  for (int i = 0; i < kBatch; ++i) ptrs.push_back(inputs.data() + i * per);
  size_t next = 0;
  for (auto _ : state) {
    for (int i = 0; i < kBatch; ++i, ++next) {
      const std::string& j = Jpegs()[next % Jpegs().size()];
      cv::Mat img =
          cv::imdecode(cv::Mat(1, static_cast<int>(j.size()), CV_8U, const_cast<char*>(j.data())), cv::IMREAD_COLOR);
      revisit::inference::Preprocess(img, d.spec(), inputs.data() + i * per);
    }
    benchmark::DoNotOptimize(d.Describe(ptrs));
  }
  state.SetItemsProcessed(state.iterations() * kBatch);
}

void BM_ServerQuery(benchmark::State& state) {
  revisit::client::Client c("127.0.0.1", Server(state.range(0) != 0).server->port());
  size_t failed = 0;
  revisit::client::QueryOptions options;
  options.k = 10;
  for (auto _ : state) {
    auto r = c.QueryMany(
        "bench", 64, [](size_t i) { return Jpegs()[i]; }, options, kBatch);
    for (const auto& q : r) failed += q.ok ? 0 : 1;
  }
  state.SetItemsProcessed(state.iterations() * 64);
  state.counters["failed"] = static_cast<double>(failed);
}

void BM_ServerUpload(benchmark::State& state) {
  revisit::client::Client c("127.0.0.1", Server().server->port());
  size_t failed = 0;
  for (auto _ : state) {
    c.UploadMany(
        "bench", 64,
        [](size_t i) {
          return revisit::client::PlaceUpload{"up", "u.jpg", std::nullopt, {}, "{}", Jpegs()[i]};
        },
        [&](size_t, const revisit::client::UploadResult& r) { failed += r.ok ? 0 : 1; }, kBatch);
  }
  state.SetItemsProcessed(state.iterations() * 64);
  state.counters["failed"] = static_cast<double>(failed);
}

}  // namespace

// The route-like descriptors of bench/route_descriptors.h, 256 queries, with their exact
// nearest place (the index's exact linear scan).
struct SearchData : revisit::bench::RouteDescriptors {
  std::vector<int64_t> exact_top1;
};

const SearchData& Searchable(size_t n) {
  static std::map<size_t, SearchData> cache;
  auto it = cache.find(n);
  if (it != cache.end()) return it->second;
  SearchData& d = cache[n];
  static_cast<revisit::bench::RouteDescriptors&>(d) = revisit::bench::MakeRouteDescriptors(n, 256);
  revisit::index::PlaceIndex exact(SearchData::kDim, {1, -1});
  exact.Build(d.ids, d.rows.data(), n);
  for (size_t q = 0; q < d.sources.size(); ++q)
    d.exact_top1.push_back(exact.Search(&d.queries[q * SearchData::kDim], 1).at(0).id);
  return d;
}

// A forest (4 trees, as the server builds) over the first state.range(0) places of Searchable.
std::unique_ptr<revisit::index::PlaceIndex> BuiltIndex(const benchmark::State& state, int checks = 256) {
  const size_t n = static_cast<size_t>(state.range(0));
  const SearchData& d = Searchable(n);
  auto index = std::make_unique<revisit::index::PlaceIndex>(SearchData::kDim, revisit::index::IndexOptions{4, checks});
  index->Build(d.ids, d.rows.data(), n);
  return index;
}

void BM_IndexSearch(benchmark::State& state) {
  const SearchData& d = Searchable(static_cast<size_t>(state.range(0)));
  const auto built = BuiltIndex(state, static_cast<int>(state.range(1)));
  const revisit::index::PlaceIndex& index = *built;
  const size_t nq = d.exact_top1.size();
  size_t agree = 0, done = 0;
  for (auto _ : state) {
    for (size_t q = 0; q < nq; ++q) {
      auto hits = index.Search(&d.queries[q * SearchData::kDim], 10);
      agree += !hits.empty() && hits[0].id == d.exact_top1[q];
    }
    done += nq;
  }
  state.SetItemsProcessed(static_cast<int64_t>(done));
  state.counters["top1_exact"] = done ? static_cast<double>(agree) / done : 0;
}

// A re-ranked query's shortlist (k = 100) at small map sizes: the forest at its automatic
// checks (exact = 0) beside the exact linear scan (exact = 1), for the size below which the
// index scans instead. counter recall: how many of the exact 100 the search returns.
void BM_ShortlistSearch(benchmark::State& state) {
  const size_t n = static_cast<size_t>(state.range(0));
  const SearchData& d = Searchable(n);
  const auto built = BuiltIndex(state, revisit::index::kAutoChecks);
  const revisit::index::PlaceIndex& index = *built;
  const bool exact = state.range(1) != 0;
  // The forest's own choice, or forced: the same index either way.
  const int checks = exact ? -1 : revisit::index::AutoChecks(n, 100);
  const size_t nq = d.sources.size();
  size_t found = 0, done = 0;
  for (auto _ : state) {
    for (size_t q = 0; q < nq; ++q) benchmark::DoNotOptimize(index.Search(&d.queries[q * SearchData::kDim], 100, {}, -1, checks));
    done += nq;
  }
  for (size_t q = 0; q < nq; ++q) {
    const auto want = index.Search(&d.queries[q * SearchData::kDim], 100, {}, -1, -1);
    const auto got = index.Search(&d.queries[q * SearchData::kDim], 100, {}, -1, checks);
    for (const auto& g : got)
      for (const auto& w : want) found += g.id == w.id;
  }
  state.SetItemsProcessed(static_cast<int64_t>(done));
  state.counters["checks"] = checks;
  state.counters["recall"] = static_cast<double>(found) / (100.0 * nq);
}

// Persisting one map's index as the server does every --index-save-interval while it changes
// (Serialize), and checking and loading it at start (Load). bytes: the blob's size.
void BM_IndexSave(benchmark::State& state) {
  const auto index = BuiltIndex(state);
  size_t bytes = 0;
  for (auto _ : state) bytes = index->Serialize().size();
  state.counters["bytes"] = static_cast<double>(bytes);
}

void BM_IndexLoad(benchmark::State& state) {
  const size_t n = static_cast<size_t>(state.range(0));
  const SearchData& d = Searchable(n);
  const std::string blob = BuiltIndex(state)->Serialize();
  revisit::index::PlaceIndex index(SearchData::kDim, {4, 256});
  for (auto _ : state) {
    const revisit::Status st = index.Load(blob, d.ids, d.rows.data(), n);
    if (!st.ok()) state.SkipWithError(st.message().c_str());
  }
}

// Deleting one place: the forest is rebuilt over the remaining rows.
void BM_IndexRemove(benchmark::State& state) {
  const auto index = BuiltIndex(state);
  int64_t next = 0;
  for (auto _ : state) {
    const int64_t victim = next++;
    index->Remove([victim](int64_t id) { return id == victim; });
  }
}

// A revisitd whose map "big" holds the first n places of Searchable(n) as traversals of 500
// places (route0, route1, ...), written straight into its database in bulk (in /dev/shm where
// there is one) before the server starts and loads it.
struct BigMapServer {
  fs::path dir;
  std::unique_ptr<revisit::server::Server> server;
  std::thread waiter;
  explicit BigMapServer(size_t n) {
    const fs::path base = fs::exists("/dev/shm") ? fs::path("/dev/shm") : fs::temp_directory_path();
    dir = base / ("revisit_bench_map_" + std::to_string(::getpid()) + "_" + std::to_string(n));
    fs::remove_all(dir);
    fs::create_directories(dir);
    const std::string db_path = (dir / "bench.db").string();
    {
      revisit::client::Client c("127.0.0.1", Server().server->port());
      const std::string identity = c.Hello().model.identity;
      // With the shipped model's second stage for every place, as its uploads store.
      const auto spec = revisit::inference::ModelSpec::Load(
          revisit::inference::SidecarPathFor(revisit::inference::DefaultModelPath()));
      revisit::bench::WriteRouteMap(db_path, identity, Searchable(n), n, spec.rerank ? spec.rerank->dim : 0,
                                    spec.rerank ? spec.rerank->layer : "");
    }
    revisit::server::ServerOptions o;
    o.host = "127.0.0.1";
    o.port = 0;
    o.db_path = db_path;
    o.model_path = revisit::inference::DefaultModelPath();
    o.index_save_interval_s = 0;
    server = std::make_unique<revisit::server::Server>(o);
    server->Start();
    waiter = std::thread([this] { server->Wait(false); });
  }
  ~BigMapServer() {
    server->Stop();
    waiter.join();
    server.reset();
    fs::remove_all(dir);
  }
};

BigMapServer& BigMap(size_t n) {
  static std::map<size_t, std::unique_ptr<BigMapServer>> servers;
  auto& s = servers[n];
  if (!s) s = std::make_unique<BigMapServer>(n);
  return *s;
}

void BM_MapQuery(benchmark::State& state) {
  const size_t n = static_cast<size_t>(state.range(0));
  const int frames = static_cast<int>(state.range(1));
  const bool by_descriptor = state.range(2) != 0;
  const bool rerank = state.range(3) != 0;
  BigMapServer& big = BigMap(n);
  const SearchData& d = Searchable(n);
  revisit::client::Client c("127.0.0.1", big.server->port());
  // Sequences with rerank = 1: the earlier frames carry second stages (random unit vectors, as the
  // map's places do), as SequenceWindow sends them back, so that every frame is scored over both
  // stages; rerank = 0: plain descriptors, scored by the 128-d alone.
  std::vector<std::string> seconds;
  if (frames > 1 && rerank) {
    const auto spec = revisit::inference::ModelSpec::Load(
        revisit::inference::SidecarPathFor(revisit::inference::DefaultModelPath()));
    if (!spec.rerank) {
      state.SkipWithError("the shipped model has no second stage");
      return;
    }
    const uint32_t tag = revisit::index::RerankTag(c.Hello().model.identity, spec.rerank->layer, spec.rerank->dim);
    std::mt19937 rng(11);
    std::normal_distribution<float> g;
    std::vector<float> v(static_cast<size_t>(spec.rerank->dim));
    for (int i = 0; i < 64; ++i) {
      for (auto& x : v) x = g(rng);
      revisit::bench::NormaliseRow(v.data(), spec.rerank->dim);
      seconds.push_back(revisit::index::Encode(revisit::index::Quantize(v.data(), v.size()), tag));
    }
  }
  // Earlier frames: consecutive places of one route, as a robot driving along it sees them.
  auto window = [&](size_t q) {
    std::vector<revisit::client::SequenceFrame> w;
    const size_t start = (q * 997) % (n - frames);
    for (int f = 0; f < frames; ++f) {
      const float* row = &d.rows[(start + f) * SearchData::kDim];
      w.push_back({{}, std::vector<float>(row, row + SearchData::kDim),
                   seconds.empty() ? std::string() : seconds[(start + f) % seconds.size()]});
    }
    if (!by_descriptor) w.back() = {Jpegs()[q % Jpegs().size()], {}, {}};
    return w;
  };
  revisit::client::QueryOptions ten;
  ten.k = 10;
  ten.rerank = rerank;
  revisit::client::SequenceOptions seq_ten;
  seq_ten.k = 10;
  size_t q = 0;
  for (auto _ : state) {
    ++q;
    if (frames == 1 && by_descriptor) {
      benchmark::DoNotOptimize(c.QueryDescriptor("big", window(q)[0].descriptor, ten));
    } else if (frames == 1) {
      const auto found = c.Query("big", Jpegs()[q % Jpegs().size()], ten);
      if (found.empty() || found[0].reranked != rerank) {
        state.SkipWithError("the server did not answer as asked (reranked)");
        break;
      }
      benchmark::DoNotOptimize(found);
    } else {
      const auto r = c.QuerySequence("big", window(q), seq_ten);
      const int expected = rerank ? frames : (by_descriptor ? 0 : 1);
      if (r.fused_frames != expected) {
        state.SkipWithError("the server did not score the frames as asked (fused_frames)");
        break;
      }
      benchmark::DoNotOptimize(r);
    }
  }
  state.SetItemsProcessed(state.iterations());
}

// MapRegistry::Query alone on the same map as BM_MapQuery (its database, loaded again by a
// registry of its own; no inference, no socket): the server time a query's search takes with and
// without re-ranking its shortlist (the sidecar's, 100) by the second stage. The query's second-stage vector is
// a random unit vector of the shipped model's size.
void BM_RegistryQuery(benchmark::State& state) {
  const size_t n = static_cast<size_t>(state.range(0));
  const bool rerank = state.range(1) != 0;
  BigMapServer& big = BigMap(n);
  static std::map<size_t,
                  std::pair<std::unique_ptr<revisit::storage::Database>, std::unique_ptr<revisit::server::MapRegistry>>>
      registries;
  const auto spec =
      revisit::inference::ModelSpec::Load(revisit::inference::SidecarPathFor(revisit::inference::DefaultModelPath()));
  if (!spec.rerank) {
    state.SkipWithError("the shipped model has no second stage");
    return;
  }
  auto& r = registries[n];
  if (!r.second) {
    revisit::storage::Status st;
    r.first = revisit::storage::Database::Open((big.dir / "bench.db").string(), &st);
    revisit::client::Client c("127.0.0.1", big.server->port());
    const std::string identity = c.Hello().model.identity;
    r.second = std::make_unique<revisit::server::MapRegistry>(
        r.first.get(), identity, SearchData::kDim, revisit::index::IndexOptions{},
        [](revisit::server::LogLevel, const std::string&) {},
        [&] {
          revisit::server::RerankSettings rr;
          rr.layer = spec.rerank->layer;
          rr.dim = spec.rerank->dim;
          rr.shortlist = spec.rerank->shortlist;
          rr.weight = spec.rerank->weight;
          return rr;
        }());
    if (const revisit::Status s = r.second->LoadAll(); !s.ok()) {
      state.SkipWithError(s.message().c_str());
      return;
    }
  }
  const SearchData& d = Searchable(n);
  std::mt19937 rng(5);
  std::normal_distribution<float> g;
  std::vector<float> second(static_cast<size_t>(spec.rerank->dim));
  for (auto& x : second) x = g(rng);
  revisit::bench::NormaliseRow(second.data(), spec.rerank->dim);
  revisit::server::QuerySpec qs;
  qs.k = 10;
  qs.rerank = rerank;
  std::vector<revisit::server::Candidate> out;
  size_t q = 0;
  for (auto _ : state) {
    const float* row = &d.queries[(q++ % d.sources.size()) * SearchData::kDim];
    bool reranked = false;
    const revisit::Status s =
        r.second->Query("big", std::vector<float>(row, row + SearchData::kDim), qs, &out, &second, &reranked);
    if (!s.ok()) {
      state.SkipWithError(s.message().c_str());
      break;
    }
    if (reranked != rerank) {
      state.SkipWithError("not answered as asked (reranked)");
      break;
    }
    benchmark::DoNotOptimize(out);
  }
  state.SetItemsProcessed(state.iterations());
}

BENCHMARK(BM_RawForward)
    ->ArgNames({"threads", "xnnpack"})
    ->ArgsProduct({{2, 1}, {0, 1, 2}})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
#ifdef REVISIT_BENCH_PAPER_NETWORK
BENCHMARK(BM_PaperForward)
    ->ArgNames({"threads", "xnnpack"})
    ->Args({2, 0})
    ->Args({1, 0})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
#endif
BENCHMARK(BM_PeakFma)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_PoolForward)->ArgName("xnnpack")->Arg(1)->Arg(0)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_Preprocess)
    ->ArgNames({"width", "fused"})
    ->ArgsProduct({{480, 320}, {0, 1}})
    ->Unit(benchmark::kMicrosecond)
    ->UseRealTime();
BENCHMARK(BM_DecodeForward)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_ServerQuery)->ArgName("reduced_decode")->Arg(1)->Arg(0)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_ServerUpload)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_IndexSearch)
    ->ArgNames({"places", "checks"})
    ->Args({10000, 256})
    ->Args({10000, -1})
    ->Args({100000, 256})
    ->Args({100000, -1})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK(BM_ShortlistSearch)
    ->ArgNames({"places", "exact"})
    ->ArgsProduct({{1000, 3000, 10000, 30000, 100000}, {0, 1}})
    ->Unit(benchmark::kMicrosecond)
    ->UseRealTime();
BENCHMARK(BM_IndexSave)->ArgName("places")->Arg(10000)->Arg(100000)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_IndexLoad)->ArgName("places")->Arg(10000)->Arg(100000)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_IndexRemove)->ArgName("places")->Arg(10000)->Arg(100000)->Unit(benchmark::kMillisecond)->UseRealTime();

BENCHMARK(BM_MapQuery)
    ->ArgNames({"places", "frames", "by_descriptor", "rerank"})
    ->ArgsProduct({{10000, 100000}, {1}, {0}, {1, 0}})
    ->ArgsProduct({{10000, 100000}, {1, 5, 10}, {1}, {0}})
    ->ArgsProduct({{10000, 100000}, {5, 10}, {1}, {1}})
    ->ArgsProduct({{10000, 100000}, {5, 10}, {0}, {1, 0}})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();

BENCHMARK(BM_RegistryQuery)
    ->ArgNames({"places", "rerank"})
    ->ArgsProduct({{10000, 100000}, {0, 1}})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();

BENCHMARK_MAIN();
