// The revisit CLI's parts: main.cc holds the options every subcommand shares (server, TLS,
// token) and runs the parsed subcommand; each subcommand lives in its own file and registers
// its options on the app. The helpers here are shared by them.
#pragma once

#include <chrono>
#include <cstddef>
#include <functional>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include "client/revisit_client.h"

namespace revisit::cli {

using client::Client;
using client::ClientError;

// A subcommand. The Make* functions add it (and its options) to the app; main runs the one
// that was parsed, with a connected client unless it needs none.
class Command {
 public:
  virtual ~Command() = default;
  virtual bool Parsed() const = 0;
  virtual bool NeedsServer() const { return true; }
  // Returns the process exit status. `client` is null when !NeedsServer().
  virtual int Run(Client* client) = 0;
};

std::vector<std::unique_ptr<Command>> MakeMapCommands(CLI::App& app);  // map create / redescribe / list / info / delete
std::vector<std::unique_ptr<Command>> MakePlaceCommands(CLI::App& app);  // upload, export, delete
std::vector<std::unique_ptr<Command>> MakeQueryCommands(CLI::App& app);  // query, describe
std::vector<std::unique_ptr<Command>> MakeAdminCommands(CLI::App& app);  // stats, token new

// A file's bytes; ClientError("file_error") when it cannot be read.
std::string ReadFile(const std::string& path);

// Metadata CSV: a header row with "name" and any other columns; "timestamp" becomes the place's
// timestamp, every other column goes into meta (numbers as numbers). The columns the server
// reads as numbers (kNumericMetaColumns) must hold finite numbers or nothing (then the place
// has no such key): anything else is ClientError("file_error") naming the line and column.
std::map<std::string, nlohmann::json> ReadMeta(const std::string& path);
inline constexpr const char* kNumericMetaColumns[] = {"timestamp", "x",     "y",    "z",   "yaw", "pitch",
                                                      "roll",      "lat",   "lon",  "alt", "heading"};

// "" when `head` (a file's first bytes, at least 26 of them where the file has them) starts
// as one of the formats revisitd accepts (JPEG, PNG, BMP, binary PPM/PGM, WebP: the magic
// numbers of inference/image_header.h); otherwise why not, for people.
std::string ImageFormatProblem(const std::string& head);

// "; did you mean 'NEAREST'?" for the candidate nearest to `word` by edit distance, when it is
// close enough to be a typo (at most a third of its letters, at least 1, away); else "".
std::string DidYouMean(const std::string& word, const std::vector<std::string>& candidates);

// What to do about an error the server sent, for people (the flags to give, the command to
// run); "" when its message says it already. `has_token`: a token was given.
std::string ErrorHint(const std::string& code, bool has_token);

// Text from the server (or a file name) made safe for a terminal: control characters (C0, DEL
// and C1, which start escape sequences) are written as \xNN. --json output is exact instead.
std::string Printable(const std::string& s);

// One query's candidates as a table (headed by the query's name and, where the first candidate
// has one, "confidence P ACCEPT|REJECT"), and as JSON.
void PrintTable(const std::string& query, const std::vector<client::Candidate>& cands);
nlohmann::ordered_json CandidatesJson(const std::vector<client::Candidate>& cands);
// One query's answer for --json: {"query", "confidence" and "accept" (where the first candidate has
// them), "candidates"}.
nlohmann::ordered_json AnswerJson(const std::string& query, const std::vector<client::Candidate>& cands);

// map_info and stats for --json: as the server sends them (proto::ToJson of the reply).

// A byte count for people: "512 B", "1.5 KiB", "12.3 MiB", "1.1 GiB".
std::string HumanBytes(int64_t bytes);

// A fresh token: 32 bytes from OpenSSL's CSPRNG, as 64 hex digits.
std::string NewToken();

// One query's answer, or the server's error for it (a lost connection or a passed deadline ends
// the command).
client::QueryResult OneQuery(const std::function<std::vector<client::Candidate>()>& query);

// A progress bar on stderr, when it is a terminal.
class Progress {
 public:
  Progress(size_t total, bool enabled);
  void Update(size_t done);

 private:
  size_t total_;
  bool enabled_;
  std::chrono::steady_clock::time_point t0_ = std::chrono::steady_clock::now();
};

}  // namespace revisit::cli
