// RequestHandler's counters as the stats reply and as Prometheus text (the /metrics page).
#include <sys/resource.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <sstream>
#include <string>
#include <vector>

#include <fmt/format.h>

#include "common/version.h"
#include "server/request_handler.h"

namespace revisit::server {

namespace {
constexpr double kLatencyBounds[] = {0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10};

// The process figures of Prometheus' client libraries (process_*), read from /proc; a figure
// that cannot be read is -1 and left out of the page.
struct ProcessFigures {
  double cpu_seconds = -1;       // user + system CPU time
  double resident_bytes = -1;    // resident set size
  double virtual_bytes = -1;     // virtual memory size
  double start_time_s = -1;      // start time, seconds since the Unix epoch
  double open_fds = -1;          // open file descriptors
  double max_fds = -1;           // the soft RLIMIT_NOFILE
};

ProcessFigures ReadProcessFigures() {
  ProcessFigures f;
  const double ticks = double(sysconf(_SC_CLK_TCK)), page = double(sysconf(_SC_PAGESIZE));
  std::ifstream stat_file("/proc/self/stat");
  std::string stat((std::istreambuf_iterator<char>(stat_file)), std::istreambuf_iterator<char>());
  stat_file.close();  // not counted among the open descriptors below
  // Fields after the command name (which may hold spaces and parentheses), from field 3 (state).
  const size_t close = stat.rfind(')');
  if (close != std::string::npos && ticks > 0) {
    std::istringstream fields(stat.substr(close + 2));
    std::vector<std::string> v((std::istream_iterator<std::string>(fields)), std::istream_iterator<std::string>());
    // proc(5): utime 14, stime 15, starttime 22, vsize 23, rss 24; v[0] is field 3.
    if (v.size() >= 22) {
      f.cpu_seconds = (std::stod(v[11]) + std::stod(v[12])) / ticks;
      f.virtual_bytes = std::stod(v[20]);
      f.resident_bytes = std::stod(v[21]) * page;
      // The boot time does not change: /proc/stat is read at the first scrape only.
      static const double boot_time = [] {
        std::ifstream proc_stat("/proc/stat");
        std::string key;
        double t = -1;
        while (proc_stat >> key) {
          if (key == "btime") {
            proc_stat >> t;
            break;
          }
          proc_stat.ignore(std::numeric_limits<std::streamsize>::max(), '\n');
        }
        return t;
      }();
      if (boot_time >= 0) f.start_time_s = boot_time + std::stod(v[19]) / ticks;
    }
  }
  std::error_code ec;
  double fds = 0;
  for (std::filesystem::directory_iterator it("/proc/self/fd", ec), end; !ec && it != end; it.increment(ec)) ++fds;
  if (!ec) f.open_fds = fds - 1;  // less the descriptor the listing itself holds open
  rlimit limit{};
  if (getrlimit(RLIMIT_NOFILE, &limit) == 0 && limit.rlim_cur != RLIM_INFINITY) f.max_fds = double(limit.rlim_cur);
  return f;
}
}  // namespace

void RequestHandler::Observe(const std::string& type, double seconds) {
  std::lock_guard<std::mutex> lock(stats_mu_);
  Latency& l = latency_[type];
  if (l.buckets.empty()) l.buckets.assign(std::size(kLatencyBounds), 0);
  for (size_t i = 0; i < std::size(kLatencyBounds); ++i)
    if (seconds <= kLatencyBounds[i]) {
      ++l.buckets[i];
      break;
    }
  l.sum += seconds;
  ++l.count;
}

std::string RequestHandler::PrometheusText() {
  std::string out;
  auto family = [&](const char* name, const char* type, const char* help) {
    out += std::string("# HELP ") + name + " " + help + "\n# TYPE " + name + " " + type + "\n";
  };
  auto sample = [&](const std::string& name, const std::string& labels, double v) {
    out += name + (labels.empty() ? "" : "{" + labels + "}") + " " + fmt::format("{}", v) + "\n";
  };
  auto label = [](const char* key, const std::string& value) {
    std::string v;
    for (char c : value) {
      if (c == '\\' || c == '"') v += '\\';
      if (c == '\n') {
        v += "\\n";
        continue;
      }
      v += c;
    }
    return std::string(key) + "=\"" + v + "\"";
  };
  {
    std::lock_guard<std::mutex> lock(stats_mu_);
    family("revisit_requests_total", "counter", "Requests received, by message type.");
    for (const auto& [type, n] : requests_) sample("revisit_requests_total", label("type", type), double(n));
    family("revisit_errors_total", "counter", "Error replies (and framing errors), by error code.");
    for (const auto& [code, n] : errors_) sample("revisit_errors_total", label("code", code), double(n));
    family("revisit_request_duration_seconds", "histogram",
           "Time from a request's arrival to its reply, by message type.");
    for (const auto& [type, l] : latency_) {
      uint64_t cumulative = 0;
      for (size_t i = 0; i < l.buckets.size(); ++i) {
        cumulative += l.buckets[i];
        sample("revisit_request_duration_seconds_bucket",
               label("type", type) + "," + label("le", fmt::format("{}", kLatencyBounds[i])), double(cumulative));
      }
      sample("revisit_request_duration_seconds_bucket", label("type", type) + ",le=\"+Inf\"", double(l.count));
      sample("revisit_request_duration_seconds_sum", label("type", type), l.sum);
      sample("revisit_request_duration_seconds_count", label("type", type), double(l.count));
    }
  }
  const auto ps = pool_->stats();
  family("revisit_inference_images_total", "counter", "Images described by the network.");
  sample("revisit_inference_images_total", "", double(ps.images));
  family("revisit_inference_batch_size", "histogram", "Images per forward pass.");
  uint64_t cumulative = 0;
  double images_in_batches = 0;
  for (size_t n = 1; n < ps.batch_sizes.size(); ++n) {
    cumulative += ps.batch_sizes[n];
    images_in_batches += double(n) * ps.batch_sizes[n];
    sample("revisit_inference_batch_size_bucket", "le=\"" + std::to_string(n) + "\"", double(cumulative));
  }
  sample("revisit_inference_batch_size_bucket", "le=\"+Inf\"", double(ps.batches));
  sample("revisit_inference_batch_size_sum", "", images_in_batches);
  sample("revisit_inference_batch_size_count", "", double(ps.batches));
  family("revisit_inference_queue_depth", "gauge", "Images waiting for inference.");
  sample("revisit_inference_queue_depth", "", double(ps.queued));
  family("revisit_inference_rejected_total", "counter",
         "Images refused because the inference queue was full (overloaded).");
  sample("revisit_inference_rejected_total", "", double(ps.rejected));
  family("revisit_inference_failures_total", "counter", "Images whose forward pass failed.");
  sample("revisit_inference_failures_total", "", double(ps.failures));
  family("revisit_connections_open", "gauge", "Open client connections.");
  sample("revisit_connections_open", "", double(connections_.load()));
  family("revisit_connections_total", "counter", "Client connections accepted.");
  sample("revisit_connections_total", "", double(connections_total_.load()));
  family("revisit_inflight_requests", "gauge", "Requests being handled.");
  sample("revisit_inflight_requests", "", double(inflight_.load()));
  family("revisit_buffered_request_bytes", "gauge",
         "Request bytes held by connections (partial frames and requests in flight).");
  sample("revisit_buffered_request_bytes", "", double(buffered_bytes_.load()));
  family("revisit_queued_reply_bytes", "gauge", "Reply bytes queued and not yet written.");
  sample("revisit_queued_reply_bytes", "", double(queued_reply_bytes_.load()));
  family("revisit_build_info", "gauge", "Always 1; its labels say which revisitd this is.");
  sample("revisit_build_info", label("version", REVISIT_VERSION), 1);
  const ProcessFigures proc = ReadProcessFigures();
  auto process = [&](const char* name, const char* type, const char* help, double v) {
    if (v < 0) return;
    family(name, type, help);
    sample(name, "", v);
  };
  process("process_cpu_seconds_total", "counter", "Total user and system CPU time spent in seconds.",
          proc.cpu_seconds);
  process("process_resident_memory_bytes", "gauge", "Resident memory size in bytes.", proc.resident_bytes);
  process("process_virtual_memory_bytes", "gauge", "Virtual memory size in bytes.", proc.virtual_bytes);
  process("process_start_time_seconds", "gauge", "Start time of the process since unix epoch in seconds.",
          proc.start_time_s);
  process("process_open_fds", "gauge", "Number of open file descriptors.", proc.open_fds);
  process("process_max_fds", "gauge", "Maximum number of open file descriptors.", proc.max_fds);
  family("revisit_uptime_seconds", "gauge", "Seconds since the server started.");
  sample("revisit_uptime_seconds", "",
         std::chrono::duration<double>(std::chrono::steady_clock::now() - started_).count());
  const auto maps = registry_->Summaries();
  family("revisit_maps", "gauge", "Maps held.");
  sample("revisit_maps", "", double(maps.size()));
  family("revisit_map_places", "gauge", "Places stored, by map.");
  for (const auto& m : maps) sample("revisit_map_places", label("map", m.name), double(m.places));
  family("revisit_map_index_points", "gauge",
         "Places in the map's search index (equal to its places when the index is current).");
  for (const auto& m : maps) sample("revisit_map_index_points", label("map", m.name), double(m.index_points));
  family("revisit_map_index_unsaved", "gauge", "1 when the map's index has changes not yet saved.");
  for (const auto& m : maps) sample("revisit_map_index_unsaved", label("map", m.name), m.unsaved_changes ? 1 : 0);
  family("revisit_map_model_compatible", "gauge", "1 when the map was made by the running model.");
  for (const auto& m : maps) sample("revisit_map_model_compatible", label("map", m.name), m.compatible ? 1 : 0);
  return out;
}

nlohmann::json RequestHandler::Stats(const Principal* principal) {
  auto ps = pool_->stats();
  nlohmann::json j;
  {
    std::lock_guard<std::mutex> lock(stats_mu_);
    j["requests"] = requests_;
    j["errors"] = errors_;
  }
  j["uptime_s"] = std::chrono::duration<double>(std::chrono::steady_clock::now() - started_).count();
  j["connections"] = {{"open", connections_.load()}, {"total", connections_total_.load()}};
  j["buffered_request_bytes"] = buffered_bytes_.load();
  j["queued_reply_bytes"] = queued_reply_bytes_.load();
  {
    // Resident memory of the process (Linux /proc), for load tests and operators.
    std::ifstream statm("/proc/self/statm");
    long pages_total = 0, pages_resident = 0;
    if (statm >> pages_total >> pages_resident) j["rss_bytes"] = int64_t(pages_resident) * sysconf(_SC_PAGESIZE);
  }
  j["inflight"] = inflight_.load() - 1;  // not counting this stats request
  j["inference"] = {{"images", ps.images},
                    {"batches", ps.batches},
                    {"mean_batch", ps.batches ? double(ps.images) / ps.batches : 0.0},
                    {"queued", ps.queued},
                    {"rejected_overloaded", ps.rejected},
                    {"failures", ps.failures},
                    {"workers", pool_->workers()},
                    {"engine", inference::EngineName(pool_->describer().engine())},
                    {"max_batch", options_.inference.max_batch}};
  // A token counts the maps it may see, as list_maps shows them; no auth file: every map.
  if (!principal) {
    j["maps"] = registry_->map_count();
  } else {
    int64_t visible = 0;
    for (const auto& m : registry_->Summaries()) visible += principal->CanSee(m.name) ? 1 : 0;
    j["maps"] = visible;
  }
  j["model"] = model_identity_;
  return j;
}

}  // namespace revisit::server
