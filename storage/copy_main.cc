// revisit-copy-db: copies maps from one database to another (SQLite file or PostgreSQL URI,
// either way), e.g. to move a single revisitd's maps to PostgreSQL for replicas (storage/copy.h).
#include <cstdio>
#include <filesystem>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

#include "common/version.h"
#include "storage/copy.h"

int main(int argc, char** argv) {
  CLI::App app{
      "revisit-copy-db: copy maps between databases (a SQLite file, or a postgresql:// URI), e.g. a single "
      "revisitd's maps to PostgreSQL for replicas. Places keep their traversals, seqs, names, meta, timestamps, "
      "image hashes, descriptors, second-stage data and kept images; indexes are rebuilt by the server. Stop the "
      "revisitd that writes the source first. Nothing is copied when a map exists in the destination already."};
  std::string from, to;
  revisit::storage::CopyOptions options;
  app.add_option("FROM", from, "source database: SQLite file or postgresql://user@host:port/dbname")->required();
  app.add_option("TO", to, "destination database (created where it is a new SQLite file)")->required();
  app.add_option("--map", options.maps, "copy only this map (repeatable; default: every map)");
  app.add_option("--batch", options.batch, "places per transaction in the destination")->capture_default_str();
  app.set_version_flag("--version", REVISIT_VERSION);
  CLI11_PARSE(app, argc, argv);

  revisit::Status s;
  // A mistyped source path must not become a new, empty database.
  if (!revisit::storage::IsPostgresUri(from) && !std::filesystem::exists(from)) {
    std::fprintf(stderr, "error: no database file %s\n", from.c_str());
    return 1;
  }
  auto source = revisit::storage::Database::Open(from, &s);
  if (!source) {
    std::fprintf(stderr, "error: cannot open %s: %s\n", revisit::storage::RedactUri(from).c_str(), s.message().c_str());
    return 1;
  }
  auto destination = revisit::storage::Database::Open(to, &s);
  if (!destination) {
    std::fprintf(stderr, "error: cannot open %s: %s\n", revisit::storage::RedactUri(to).c_str(), s.message().c_str());
    return 1;
  }
  bool mid_line = false;  // a progress line not yet ended
  options.progress = [&](const std::string& map, int64_t done, int64_t total) {
    std::fprintf(stderr, "\r%s: %lld of %lld places", map.c_str(), static_cast<long long>(done),
                 static_cast<long long>(total));
    mid_line = done < total;
    if (!mid_line) std::fprintf(stderr, "\n");
  };
  std::vector<std::string> copied;
  s = revisit::storage::CopyMaps(source.get(), destination.get(), options, &copied);
  for (const auto& name : copied) std::printf("copied map %s\n", name.c_str());
  if (!s.ok()) {
    std::fprintf(stderr, "%serror: %s: %s\n", mid_line ? "\n" : "", revisit::StatusCodeName(s.code()), s.message().c_str());
    return 1;
  }
  std::printf("%zu map(s) copied from %s to %s\n", copied.size(), source->description().c_str(),
              destination->description().c_str());
  return 0;
}
