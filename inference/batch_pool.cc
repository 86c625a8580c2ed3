#include "inference/batch_pool.h"

#include <algorithm>
#include <chrono>

#include <opencv2/core/utility.hpp>

namespace revisit::inference {

BatchPool::BatchPool(const ModelFiles& files, const BatchPoolOptions& options) : options_(options) {
  if (options_.dnn_threads > 0) cv::setNumThreads(options_.dnn_threads);
  // XNNPACK's threads split one image's layers, which scales poorly on small inputs (one
  // thread gave 806 images/s, two 928, docs/benchmarks.md): by default each worker runs one.
  const DescriberOptions d{options_.engine, options_.dnn_threads > 0 ? options_.dnn_threads : 1};
  describers_.push_back(std::make_unique<Describer>(files, d));
  if (options_.workers < 1) {
    const int cores = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
    options_.workers = describers_.front()->engine() == Engine::kXnnpack ? std::min(cores, 8) : 1;
  }
  while (static_cast<int>(describers_.size()) < options_.workers)
    describers_.push_back(std::make_unique<Describer>(files, d));
  if (options_.max_batch < 1)
    options_.max_batch = describers_.front()->engine() == Engine::kXnnpack ? kXnnpackBatch : kOpenCvBatch;
  // A batch is taken from the queue, so it is never larger than the queue.
  options_.max_batch = static_cast<int>(
      std::min<size_t>(static_cast<size_t>(options_.max_batch), std::max<size_t>(1, options_.queue_capacity)));
  batch_sizes_ = std::vector<std::atomic<uint64_t>>(static_cast<size_t>(options_.max_batch) + 1);
  spec_ = describers_.front()->spec();
  for (auto& d : describers_) threads_.emplace_back([this, p = d.get()] { WorkerLoop(p); });
}

int BatchPool::workers() const { return options_.workers; }
int BatchPool::max_batch() const { return options_.max_batch; }

BatchPool::~BatchPool() { Stop(); }

bool BatchPool::Submit(std::vector<float> input, Callback done) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (stopping_ || queue_.size() >= options_.queue_capacity) {
      ++rejected_;
      return false;
    }
    queue_.push_back(Item{std::move(input), std::move(done)});
  }
  cv_.notify_one();
  return true;
}

void BatchPool::Stop() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (stopping_ && threads_.empty()) return;
    stopping_ = true;
  }
  cv_.notify_all();
  for (auto& t : threads_)
    if (t.joinable()) t.join();
  threads_.clear();
}

size_t BatchPool::queued() const {
  std::lock_guard<std::mutex> lock(mu_);
  return queue_.size();
}

BatchPoolStats BatchPool::stats() const {
  BatchPoolStats s;
  s.images = images_;
  s.batches = batches_;
  s.rejected = rejected_;
  s.failures = failures_;
  for (const auto& n : batch_sizes_) s.batch_sizes.push_back(n.load());
  std::lock_guard<std::mutex> lock(mu_);
  s.queued = queue_.size();
  return s;
}

void BatchPool::WorkerLoop(Describer* describer) {
  const size_t max_batch = static_cast<size_t>(options_.max_batch);
  for (;;) {
    std::vector<Item> batch;
    {
      std::unique_lock<std::mutex> lock(mu_);
      cv_.wait(lock, [&] { return stopping_ || !queue_.empty(); });
      if (queue_.empty()) return;  // stopping and drained
      // Give other connections a moment to add to this batch.
      auto deadline = std::chrono::steady_clock::now() + std::chrono::milliseconds(options_.max_wait_ms);
      while (!stopping_ && queue_.size() < max_batch && cv_.wait_until(lock, deadline) != std::cv_status::timeout) {
      }
      while (!queue_.empty() && batch.size() < max_batch) {
        batch.push_back(std::move(queue_.front()));
        queue_.pop_front();
      }
    }
    // Another worker woken for the same inputs took them while this one waited: nothing ran,
    // so nothing is counted (the batch-size histogram adds up to `batches`).
    if (batch.empty()) continue;
    std::vector<const float*> inputs;
    for (auto& item : batch) inputs.push_back(item.input.data());
    cv::Mat out, rerank;
    std::string error;
    try {
      out = describer->Describe(inputs, &rerank);
    } catch (const std::exception& e) {
      error = std::string("inference failed: ") + e.what();
    }
    ++batches_;
    if (batch.size() < batch_sizes_.size()) ++batch_sizes_[batch.size()];
    const int dim = spec_.descriptor_dim;
    for (size_t i = 0; i < batch.size(); ++i) {
      if (error.empty()) {
        ++images_;
        const float* row = out.ptr<float>(static_cast<int>(i));
        Description d;
        d.descriptor.assign(row, row + dim);
        if (!rerank.empty()) {
          const float* r = rerank.ptr<float>(static_cast<int>(i));
          d.rerank.assign(r, r + rerank.cols);
        }
        batch[i].done(true, std::move(d), "");
      } else {
        ++failures_;
        batch[i].done(false, {}, error);
      }
    }
  }
}

}  // namespace revisit::inference
