// Copying maps between two databases of either kind (a SQLite file, a PostgreSQL database): how a
// single revisitd's maps move to PostgreSQL for replicas, or back to a file. revisit-copy-db
// (storage/copy_main.cc) runs it.
#pragma once

#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "storage/database.h"

namespace revisit::storage {

struct CopyOptions {
  std::vector<std::string> maps;  // the maps to copy; empty: every map of the source
  size_t batch = 1000;            // places per transaction in the destination
  // After each batch: the map, places copied so far, and its places in all.
  std::function<void(const std::string& map, int64_t done, int64_t total)> progress;
};

// Copies each map as it is: its model identity, dimension and keep_images setting, and every
// place with its traversal, seq, name, meta, timestamp and image hash, its descriptor, its
// second-stage data and its kept image. Place ids are the destination's own, and saved indexes
// are not copied: the server builds a map's index on start and saves it.
//
// Nothing is copied unless every map named exists in `from` (kNotFound) and none exists in `to`
// (kAlreadyExists). A map whose copy fails part-way is deleted from `to` again, and the failure is
// returned; maps copied before it stay. A source without maps is kNotFound. The source is only
// read (an older SQLite file is migrated first, as revisitd would), so the two must not be the same
// database; stop the revisitd that writes the source first, or its later uploads are not copied.
// *copied: the names of the maps copied.
Status CopyMaps(Database* from, Database* to, const CopyOptions& options, std::vector<std::string>* copied);

}  // namespace revisit::storage
