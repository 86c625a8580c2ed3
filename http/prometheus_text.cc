#include "http/prometheus_text.h"

#include <sys/resource.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <sstream>

#include <fmt/format.h>

namespace revisit::http {

namespace {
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

void Histogram::Observe(double value) {
  for (size_t i = 0; i < bounds_.size(); ++i)
    if (value <= bounds_[i]) {
      ++buckets_[i];
      break;
    }
  sum_ += value;
  ++count_;
}

std::string PrometheusText::Label(std::string_view key, std::string_view value) {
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
}

void PrometheusText::Family(std::string_view name, std::string_view type, std::string_view help) {
  out_ += fmt::format("# HELP {} {}\n# TYPE {} {}\n", name, help, name, type);
}

void PrometheusText::Sample(std::string_view name, std::string_view labels, double value) {
  if (labels.empty())
    out_ += fmt::format("{} {}\n", name, value);
  else
    out_ += fmt::format("{}{{{}}} {}\n", name, labels, value);
}

void PrometheusText::Samples(std::string_view name, std::string_view labels, const Histogram& h) {
  const std::string bucket = std::string(name) + "_bucket";
  const std::string prefix = labels.empty() ? "" : std::string(labels) + ",";
  uint64_t cumulative = 0;
  for (size_t i = 0; i < h.bounds().size(); ++i) {
    cumulative += h.buckets()[i];
    Sample(bucket, prefix + Label("le", fmt::format("{}", h.bounds()[i])), double(cumulative));
  }
  Sample(bucket, prefix + "le=\"+Inf\"", double(h.count()));
  Sample(std::string(name) + "_sum", labels, h.sum());
  Sample(std::string(name) + "_count", labels, double(h.count()));
}

void PrometheusText::ProcessSamples() {
  const ProcessFigures proc = ReadProcessFigures();
  auto process = [&](const char* name, const char* type, const char* help, double v) {
    if (v < 0) return;
    Family(name, type, help);
    Sample(name, "", v);
  };
  process("process_cpu_seconds_total", "counter", "Total user and system CPU time spent in seconds.",
          proc.cpu_seconds);
  process("process_resident_memory_bytes", "gauge", "Resident memory size in bytes.", proc.resident_bytes);
  process("process_virtual_memory_bytes", "gauge", "Virtual memory size in bytes.", proc.virtual_bytes);
  process("process_start_time_seconds", "gauge", "Start time of the process since unix epoch in seconds.",
          proc.start_time_s);
  process("process_open_fds", "gauge", "Number of open file descriptors.", proc.open_fds);
  process("process_max_fds", "gauge", "Maximum number of open file descriptors.", proc.max_fds);
}

}  // namespace revisit::http
