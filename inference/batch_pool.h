// BatchPool: inference workers that batch preprocessed inputs from all connections.
//
// Submit() puts one input on a bounded queue and returns at once. Each worker waits for a
// first input, then (when max_batch > 1) up to max_wait_ms for more or until max_batch are
// queued, runs one forward pass and calls every completion callback on the worker thread. A full queue is
// reported to the caller (Submit returns false) so that it can answer "overloaded" instead of
// growing memory without bound.
#pragma once

#include <atomic>
#include <condition_variable>
#include <deque>
#include <functional>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "inference/describer.h"

namespace revisit::inference {

// The engines' batch sizes when BatchPoolOptions::max_batch is 0. XNNPACK runs a batch's images
// one after another (XnnNetwork::Forward), so a batch gains it nothing and only holds every
// image's answer until the last one is done: its workers take one image at a time, with no wait
// (docs/benchmarks.md, "One image at a time": server queries 8-22% and uploads 14-39% faster
// than with batches of 16). OpenCV dnn computes a batch in one pass over its own threads.
constexpr int kXnnpackBatch = 1;
constexpr int kOpenCvBatch = 16;

struct BatchPoolOptions {
  int workers = 0;                // inference threads, each with its own network copy; 0 = one
                                  // per core on XNNPACK (at most 8), one on OpenCV dnn (whose
                                  // own threads use the cores)
  int max_batch = 0;              // images per forward pass; 0 (or less) = the engine's
                                  // (kXnnpackBatch or kOpenCvBatch); at most queue_capacity
  int max_wait_ms = 2;            // how long a worker waits to fill a batch after the first input
  size_t queue_capacity = 256;    // queued inputs before Submit refuses
  int dnn_threads = 0;            // threads per forward pass: cv::setNumThreads for OpenCV, the
                                  // pool size for XNNPACK; 0 = leave OpenCV's, 1 for XNNPACK
  Engine engine = Engine::kAuto;  // which engine runs the network (see Describer)
};

struct BatchPoolStats {
  uint64_t images = 0;                // inputs described
  uint64_t batches = 0;               // forward passes
  uint64_t rejected = 0;              // Submit calls refused because the queue was full
  uint64_t failures = 0;              // inputs whose forward pass threw
  size_t queued = 0;                  // inputs waiting now
  std::vector<uint64_t> batch_sizes;  // [n] = forward passes of n images (n = 1 .. max_batch)
};

// What one forward pass gives for an image.
struct Description {
  std::vector<float> descriptor;  // spec().descriptor_dim floats
  std::vector<float> rerank;      // spec().rerank->dim floats (L2-normalised); empty without a rerank block
};

class BatchPool {
 public:
  // ok=false: `error` says why and the description is empty.
  using Callback = std::function<void(bool ok, Description description, const std::string& error)>;

  // Loads `workers` copies of the model; throws on a bad model (see Describer).
  BatchPool(const ModelFiles& files, const BatchPoolOptions& options);
  ~BatchPool();
  BatchPool(const BatchPool&) = delete;
  BatchPool& operator=(const BatchPool&) = delete;

  const ModelSpec& spec() const { return spec_; }
  // The first worker's network: which engine it runs on, why not XNNPACK, its cost.
  const Describer& describer() const { return *describers_.front(); }
  int workers() const;    // inference threads (options.workers, or what 0 chose)
  int max_batch() const;  // images per forward pass at most (options.max_batch, or what 0 chose)

  // input must hold spec().InputFloats() floats. Returns false (and does not call `done`) when
  // the queue is full or the pool is stopped.
  bool Submit(std::vector<float> input, Callback done);

  // Finishes queued inputs, then joins the workers. Idempotent.
  void Stop();

  BatchPoolStats stats() const;
  size_t queued() const;  // inputs waiting now (cheaper than stats())

 private:
  struct Item {
    std::vector<float> input;
    Callback done;
  };
  void WorkerLoop(Describer* describer);

  BatchPoolOptions options_;
  ModelSpec spec_;
  std::vector<std::unique_ptr<Describer>> describers_;
  std::vector<std::thread> threads_;
  mutable std::mutex mu_;
  std::condition_variable cv_;
  std::deque<Item> queue_;
  bool stopping_ = false;
  std::atomic<uint64_t> images_{0}, batches_{0}, rejected_{0}, failures_{0};
  std::vector<std::atomic<uint64_t>> batch_sizes_;  // max_batch + 1 entries
};

}  // namespace revisit::inference
