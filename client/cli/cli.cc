#include "client/cli/cli.h"

#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iterator>
#include <sstream>

#include <openssl/rand.h>

#include "common/csv.h"
#include "common/edit_distance.h"
#include "common/sha256.h"

namespace revisit::cli {

std::string ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw ClientError("file_error", "cannot read " + path);
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

std::map<std::string, nlohmann::json> ReadMeta(const std::string& path) {
  std::map<std::string, nlohmann::json> out;
  std::ifstream in(path);
  if (!in) throw ClientError("file_error", "cannot read metadata file " + path);
  std::string line;
  if (!std::getline(in, line)) throw ClientError("file_error", path + " is empty");
  auto cols = SplitCsvLine(line);
  auto name_col = std::find(cols.begin(), cols.end(), "name");
  if (name_col == cols.end())
    throw ClientError("file_error", path +
                                        ": its first line must be a header row naming the columns, one of them "
                                        "'name' (the image's file name), e.g. name,timestamp,x,y");
  const size_t ni = name_col - cols.begin();
  auto numeric = [](const std::string& col) {
    return std::find_if(std::begin(kNumericMetaColumns), std::end(kNumericMetaColumns),
                        [&](const char* n) { return col == n; }) != std::end(kNumericMetaColumns);
  };
  int lineno = 1;
  while (std::getline(in, line)) {
    ++lineno;
    if (line.find_first_not_of(" \t\r") == std::string::npos) continue;
    auto v = SplitCsvLine(line);
    if (v.size() != cols.size())
      throw ClientError("file_error", path + ":" + std::to_string(lineno) + ": has " + std::to_string(v.size()) +
                                          " fields, the header has " + std::to_string(cols.size()));
    nlohmann::json row = nlohmann::json::object();
    for (size_t i = 0; i < cols.size(); ++i) {
      if (i == ni) continue;
      std::string f = v[i];
      while (!f.empty() && (f.back() == '\r' || f.back() == ' ' || f.back() == '\t')) f.pop_back();
      const size_t lead = f.find_first_not_of(" \t");
      f = lead == std::string::npos ? "" : f.substr(lead);
      char* end = nullptr;
      const double d = f.empty() ? 0 : std::strtod(f.c_str(), &end);
      const bool is_number = !f.empty() && end && *end == '\0' && std::isfinite(d);
      if (is_number)
        row[cols[i]] = d;
      else if (numeric(cols[i]) && !f.empty())
        throw ClientError("file_error", path + ":" + std::to_string(lineno) + ": column '" + cols[i] + "' holds '" +
                                            Printable(v[i]) + "', not a number (" + cols[i] +
                                            " must be a finite number, or empty for none)");
      else if (!numeric(cols[i]))
        row[cols[i]] = v[i];
    }
    out[v[ni]] = row;
  }
  return out;
}

std::string ImageFormatProblem(const std::string& head) {
  const auto* d = reinterpret_cast<const unsigned char*>(head.data());
  const size_t n = head.size();
  if (n == 0) return "the file is empty";
  if (n >= 3 && d[0] == 0xFF && d[1] == 0xD8 && d[2] == 0xFF) return "";
  if (n >= 24 && head.compare(0, 8, "\x89PNG\r\n\x1a\n") == 0 && head.compare(12, 4, "IHDR") == 0) return "";
  if (n >= 26 && d[0] == 'B' && d[1] == 'M') return "";
  if (n >= 3 && d[0] == 'P' && (d[1] == '5' || d[1] == '6')) return "";
  if (n >= 12 && head.compare(0, 4, "RIFF") == 0 && head.compare(8, 4, "WEBP") == 0) return "";
  return "its first bytes are not those of an image revisitd accepts (JPEG, PNG, BMP, binary PPM/PGM or WebP)";
}

std::string DidYouMean(const std::string& word, const std::vector<std::string>& candidates) {
  const std::string* best = nullptr;
  size_t best_d = 0;
  for (const auto& c : candidates) {
    const size_t d = revisit::EditDistance(word, c);
    if (!best || d < best_d) best = &c, best_d = d;
  }
  const size_t letters = word.size() - std::min(word.size(), word.find_first_not_of('-'));
  if (!best || best_d > std::max<size_t>(1, letters / 3)) return "";
  return "; did you mean '" + *best + "'?";
}

std::string ErrorHint(const std::string& code, bool has_token) {
  if (code == "unauthorized")
    return has_token ? "hint: the server refused this token: check it against its auth file (`revisit token new` "
                       "makes one), and give it with --token TOKEN, --token-file FILE or $REVISIT_TOKEN"
                     : "hint: this server needs a token: give it with --token TOKEN, --token-file FILE (a file "
                       "holding the token, as `revisit token new ... > FILE` saves it) or $REVISIT_TOKEN";
  if (code == "unknown_map") return "hint: `revisit map list` shows the maps; `revisit map create NAME` makes one";
  if (code == "connection_failed")
    return "hint: is revisitd running there? give its address with --server HOST:PORT or $REVISIT_SERVER";
  return "";
}

std::string Printable(const std::string& s) {
  std::string out;
  for (size_t i = 0; i < s.size(); ++i) {
    const auto c = static_cast<unsigned char>(s[i]);
    const bool c1 = c == 0xC2 && i + 1 < s.size() && static_cast<unsigned char>(s[i + 1]) <= 0x9F;
    if (c >= 0x20 && c != 0x7F && !c1) {
      out += s[i];
      continue;
    }
    char b[8];
    std::snprintf(b, sizeof b, "\\x%02x", c1 ? static_cast<unsigned char>(s[++i]) : c);
    out += c1 ? std::string("\\xc2") + b : std::string(b);
  }
  return out;
}

void PrintTable(const std::string& query, const std::vector<client::Candidate>& cands) {
  // The answer's calibrated confidence in its best candidate, where the server gives one.
  if (!cands.empty() && cands[0].confidence)
    std::printf("%s  confidence %.3f %s\n", Printable(query).c_str(), *cands[0].confidence,
                cands[0].accept ? "ACCEPT" : "REJECT");
  else
    std::printf("%s\n", Printable(query).c_str());
  // Sequence results carry their score and velocity: two more columns.
  const bool seq = !cands.empty() && cands[0].sequence_score.has_value();
  if (cands.empty())
    std::printf("  (no candidates)\n");
  else if (seq)
    std::printf("  %4s  %-10s  %-9s  %-8s  %-16s  %6s  %-24s  %s\n", "rank", "seq_score", "velocity", "distance",
                "traversal", "seq", "name", "place_id");
  else if (!cands.empty() && cands[0].reranked)
    std::printf("  %4s  %-8s  %-10s  %-16s  %6s  %-24s  %s\n", "rank", "score", "distance", "traversal", "seq", "name",
                "place_id");
  else
    std::printf("  %4s  %-10s  %-16s  %6s  %-24s  %s\n", "rank", "distance", "traversal", "seq", "name", "place_id");
  for (size_t i = 0; i < cands.size(); ++i) {
    const auto& c = cands[i];
    if (!seq && c.reranked)
      std::printf("  %4zu  %-8.3f  %-10.4f  %-16s  %6lld  %-24s  %lld\n", i + 1, c.score, c.distance,
                  Printable(c.traversal).c_str(), static_cast<long long>(c.seq), Printable(c.name).c_str(),
                  static_cast<long long>(c.place_id));
    else if (seq)
      std::printf("  %4zu  %-10.4f  %-9.2f  %-8.4f  %-16s  %6lld  %-24s  %lld\n", i + 1, c.sequence_score.value_or(0),
                  c.velocity.value_or(0), c.distance, Printable(c.traversal).c_str(), static_cast<long long>(c.seq),
                  Printable(c.name).c_str(), static_cast<long long>(c.place_id));
    else
      std::printf("  %4zu  %-10.4f  %-16s  %6lld  %-24s  %lld\n", i + 1, c.distance, Printable(c.traversal).c_str(),
                  static_cast<long long>(c.seq), Printable(c.name).c_str(), static_cast<long long>(c.place_id));
  }
}

nlohmann::ordered_json CandidatesJson(const std::vector<client::Candidate>& cands) {
  nlohmann::ordered_json arr = nlohmann::ordered_json::array();
  for (const auto& c : cands) {
    nlohmann::ordered_json j = {{"name", c.name}, {"traversal", c.traversal}, {"place_id", c.place_id},
                                {"seq", c.seq},   {"distance", c.distance},
                                {"meta", nlohmann::ordered_json::parse(c.meta, nullptr, /*allow_exceptions=*/false)}};
    if (!j["meta"].is_object()) j["meta"] = nlohmann::ordered_json::object();
    if (c.timestamp) j["timestamp"] = *c.timestamp;
    if (!c.sequence_score) {
      j["score"] = c.score;
      j["reranked"] = c.reranked;
    }
    if (c.sequence_score) {
      j["sequence_score"] = *c.sequence_score;
      j["velocity"] = c.velocity.value_or(0);
      j["frames_matched"] = c.frames_matched;
    }
    arr.push_back(j);
  }
  return arr;
}

nlohmann::ordered_json AnswerJson(const std::string& query, const std::vector<client::Candidate>& cands) {
  nlohmann::ordered_json j = {{"query", query}};
  if (!cands.empty() && cands[0].confidence) {
    j["confidence"] = *cands[0].confidence;
    j["accept"] = cands[0].accept;
  }
  j["candidates"] = CandidatesJson(cands);
  return j;
}

std::string HumanBytes(int64_t bytes) {
  const char* units[] = {"B", "KiB", "MiB", "GiB", "TiB"};
  double v = static_cast<double>(bytes);
  size_t u = 0;
  while (std::abs(v) >= 1024 && u + 1 < std::size(units)) {
    v /= 1024;
    ++u;
  }
  char buf[32];
  if (u == 0)
    std::snprintf(buf, sizeof buf, "%lld B", static_cast<long long>(bytes));
  else
    std::snprintf(buf, sizeof buf, "%.1f %s", v, units[u]);
  return buf;
}

std::string NewToken() {
  unsigned char raw[32];
  if (RAND_bytes(raw, sizeof raw) != 1) throw ClientError("internal", "OpenSSL could not produce random bytes");
  return Hex(std::string(reinterpret_cast<char*>(raw), sizeof raw));
}

client::QueryResult OneQuery(const std::function<std::vector<client::Candidate>()>& query) {
  client::QueryResult r;
  try {
    r.candidates = query();
    r.ok = true;
  } catch (const ClientError& e) {
    // No server left to answer (connection_failed: failover ran out of replicas), or a passed
    // deadline (the connection is closed): the command ends, as QueryMany's would.
    if (e.code() == "connection_lost" || e.code() == "connection_failed" || e.code() == "timeout") throw;
    r.error_code = e.code();
    r.error_message = e.what();
  }
  return r;
}

Progress::Progress(size_t total, bool enabled) : total_(total), enabled_(enabled && isatty(STDERR_FILENO)) {}

void Progress::Update(size_t done) {
  if (!enabled_) return;
  const double el = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0_).count();
  const double rate = el > 0 ? done / el : 0;
  const int width = 30, filled = total_ ? static_cast<int>(width * done / total_) : width;
  std::fprintf(stderr, "\r[%s%s] %zu/%zu  %.1f img/s  ETA %.0fs   ", std::string(filled, '#').c_str(),
               std::string(width - filled, ' ').c_str(), done, total_, rate, rate > 0 ? (total_ - done) / rate : 0.0);
  if (done == total_) std::fprintf(stderr, "\n");
}

}  // namespace revisit::cli
