// RequestHandler's counters as the stats reply and as Prometheus text (the /metrics page).
#include <unistd.h>

#include <fstream>
#include <string>
#include <vector>

#include <fmt/format.h>

#include "common/version.h"
#include "http/prometheus_text.h"
#include "server/request_handler.h"

namespace revisit::server {

void RequestHandler::Observe(const std::string& type, double seconds) {
  std::lock_guard<std::mutex> lock(stats_mu_);
  latency_[type].Observe(seconds);
}

std::string RequestHandler::PrometheusText() {
  http::PrometheusText page;
  const auto label = &http::PrometheusText::Label;
  {
    std::lock_guard<std::mutex> lock(stats_mu_);
    page.Family("revisit_requests_total", "counter", "Requests received, by message type.");
    for (const auto& [type, n] : requests_) page.Sample("revisit_requests_total", label("type", type), double(n));
    page.Family("revisit_errors_total", "counter", "Error replies (and framing errors), by error code.");
    for (const auto& [code, n] : errors_) page.Sample("revisit_errors_total", label("code", code), double(n));
    page.Family("revisit_request_duration_seconds", "histogram",
           "Time from a request's arrival to its reply, by message type.");
    for (const auto& [type, l] : latency_) page.Samples("revisit_request_duration_seconds", label("type", type), l);
  }
  const auto ps = pool_->stats();
  page.Family("revisit_inference_images_total", "counter", "Images described by the network.");
  page.Sample("revisit_inference_images_total", "", double(ps.images));
  page.Family("revisit_inference_batch_size", "histogram", "Images per forward pass.");
  uint64_t cumulative = 0;
  double images_in_batches = 0;
  for (size_t n = 1; n < ps.batch_sizes.size(); ++n) {
    cumulative += ps.batch_sizes[n];
    images_in_batches += double(n) * ps.batch_sizes[n];
    page.Sample("revisit_inference_batch_size_bucket", "le=\"" + std::to_string(n) + "\"", double(cumulative));
  }
  page.Sample("revisit_inference_batch_size_bucket", "le=\"+Inf\"", double(ps.batches));
  page.Sample("revisit_inference_batch_size_sum", "", images_in_batches);
  page.Sample("revisit_inference_batch_size_count", "", double(ps.batches));
  page.Family("revisit_inference_queue_depth", "gauge", "Images waiting for inference.");
  page.Sample("revisit_inference_queue_depth", "", double(ps.queued));
  page.Family("revisit_inference_rejected_total", "counter",
         "Images refused because the inference queue was full (overloaded).");
  page.Sample("revisit_inference_rejected_total", "", double(ps.rejected));
  page.Family("revisit_inference_failures_total", "counter", "Images whose forward pass failed.");
  page.Sample("revisit_inference_failures_total", "", double(ps.failures));
  page.Family("revisit_connections_open", "gauge", "Open client connections.");
  page.Sample("revisit_connections_open", "", double(connections_.load()));
  page.Family("revisit_connections_total", "counter", "Client connections accepted.");
  page.Sample("revisit_connections_total", "", double(connections_total_.load()));
  page.Family("revisit_inflight_requests", "gauge", "Requests being handled.");
  page.Sample("revisit_inflight_requests", "", double(inflight_.load()));
  page.Family("revisit_buffered_request_bytes", "gauge",
         "Request bytes held by connections (partial frames and requests in flight).");
  page.Sample("revisit_buffered_request_bytes", "", double(buffered_bytes_.load()));
  page.Family("revisit_queued_reply_bytes", "gauge", "Reply bytes queued and not yet written.");
  page.Sample("revisit_queued_reply_bytes", "", double(queued_reply_bytes_.load()));
  page.Family("revisit_build_info", "gauge", "Always 1; its labels say which revisitd this is.");
  page.Sample("revisit_build_info", label("version", REVISIT_VERSION), 1);
  page.ProcessSamples();
  page.Family("revisit_uptime_seconds", "gauge", "Seconds since the server started.");
  page.Sample("revisit_uptime_seconds", "",
         std::chrono::duration<double>(std::chrono::steady_clock::now() - started_).count());
  const auto maps = registry_->Summaries();
  page.Family("revisit_maps", "gauge", "Maps held.");
  page.Sample("revisit_maps", "", double(maps.size()));
  page.Family("revisit_map_places", "gauge", "Places stored, by map.");
  for (const auto& m : maps) page.Sample("revisit_map_places", label("map", m.name), double(m.places));
  page.Family("revisit_map_index_points", "gauge",
         "Places in the map's search index (equal to its places when the index is current).");
  for (const auto& m : maps) page.Sample("revisit_map_index_points", label("map", m.name), double(m.index_points));
  page.Family("revisit_map_index_unsaved", "gauge", "1 when the map's index has changes not yet saved.");
  for (const auto& m : maps) page.Sample("revisit_map_index_unsaved", label("map", m.name), m.unsaved_changes ? 1 : 0);
  page.Family("revisit_map_model_compatible", "gauge", "1 when the map was made by the running model.");
  for (const auto& m : maps) page.Sample("revisit_map_model_compatible", label("map", m.name), m.compatible ? 1 : 0);
  return page.Take();
}

proto::StatsReply RequestHandler::Stats(const Principal* principal) {
  auto ps = pool_->stats();
  proto::StatsReply r;
  {
    std::lock_guard<std::mutex> lock(stats_mu_);
    r.requests = requests_;
    r.errors = errors_;
  }
  r.uptime_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - started_).count();
  r.connections = {connections_.load(), connections_total_.load()};
  r.buffered_request_bytes = buffered_bytes_.load();
  r.queued_reply_bytes = queued_reply_bytes_.load();
  {
    // Resident memory of the process (Linux /proc), for load tests and operators.
    std::ifstream statm("/proc/self/statm");
    long pages_total = 0, pages_resident = 0;
    if (statm >> pages_total >> pages_resident) r.rss_bytes = int64_t(pages_resident) * sysconf(_SC_PAGESIZE);
  }
  r.inflight = inflight_.load() - 1;  // not counting this stats request
  r.inference = {static_cast<int64_t>(ps.images),
                 static_cast<int64_t>(ps.batches),
                 ps.batches ? double(ps.images) / ps.batches : 0.0,
                 static_cast<int64_t>(ps.queued),
                 static_cast<int64_t>(ps.rejected),
                 static_cast<int64_t>(ps.failures),
                 pool_->workers(),
                 inference::EngineName(pool_->describer().engine()),
                 pool_->max_batch()};
  // A token counts the maps it may see, as list_maps shows them; no auth file: every map.
  if (!principal) {
    r.maps = static_cast<int64_t>(registry_->map_count());
  } else {
    int64_t visible = 0;
    for (const auto& m : registry_->Summaries()) visible += principal->CanSee(m.name) ? 1 : 0;
    r.maps = visible;
  }
  r.model_identity = model_identity_;
  return r;
}

}  // namespace revisit::server
