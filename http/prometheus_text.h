// The Prometheus text exposition format (version 0.0.4), as the /metrics pages of revisitd and
// revisit-ros2 write it: families (# HELP, # TYPE) of samples, label values escaped, and
// latency histograms with cumulative buckets.
//
//   http::PrometheusText page;
//   page.Family("revisit_errors_total", "counter", "Error replies, by error code.");
//   page.Sample("revisit_errors_total", http::PrometheusText::Label("code", "timeout"), 3);
//   return page.Take();
#pragma once

#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

namespace revisit::http {

// Seconds, Prometheus-style buckets from 1 ms to 10 s (what revisitd's request latency uses).
inline const std::vector<double>& LatencyBoundsS() {
  static const std::vector<double> bounds = {0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10};
  return bounds;
}

// Observations in buckets (upper bounds, increasing; +Inf implied). Not thread-safe: its owner locks.
class Histogram {
 public:
  explicit Histogram(const std::vector<double>& bounds = LatencyBoundsS()) : bounds_(bounds), buckets_(bounds.size()) {}
  void Observe(double value);
  const std::vector<double>& bounds() const { return bounds_; }
  const std::vector<uint64_t>& buckets() const { return buckets_; }  // per bucket, not cumulative
  double sum() const { return sum_; }
  uint64_t count() const { return count_; }

 private:
  std::vector<double> bounds_;
  std::vector<uint64_t> buckets_;
  double sum_ = 0;
  uint64_t count_ = 0;
};

class PrometheusText {
 public:
  // `key="value"`, the value escaped (backslash, double quote, newline) as the format asks.
  static std::string Label(std::string_view key, std::string_view value);

  // A family's # HELP and # TYPE lines (type: "counter", "gauge", "histogram").
  void Family(std::string_view name, std::string_view type, std::string_view help);
  // One sample; `labels` is empty or Label()s joined by commas.
  void Sample(std::string_view name, std::string_view labels, double value);
  // A histogram's NAME_bucket (cumulative, le="..." added to `labels`), NAME_sum and NAME_count.
  void Samples(std::string_view name, std::string_view labels, const Histogram& histogram);
  // The process families of Prometheus' client libraries (process_cpu_seconds_total,
  // process_resident_memory_bytes, process_open_fds, ...), read from /proc; a figure that cannot
  // be read is left out.
  void ProcessSamples();

  const std::string& text() const { return out_; }
  std::string Take() { return std::move(out_); }

 private:
  std::string out_;
};

}  // namespace revisit::http
