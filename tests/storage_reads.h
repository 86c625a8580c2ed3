// The storage reads that fill a list or a number, as values for the tests' checks: each read is
// expected to succeed (a failure is reported at the caller's line) and gives an empty list, or -2,
// when it does not.
#pragma once

#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "storage/database.h"

namespace revisit::testing {

inline std::vector<storage::MapRow> MapsOf(storage::Database& db) {
  std::vector<storage::MapRow> out;
  const Status s = db.ListMaps(&out);
  EXPECT_TRUE(s.ok()) << s.message();
  return out;
}

inline std::vector<storage::TraversalCount> TraversalsOf(storage::Database& db, int64_t map_id) {
  std::vector<storage::TraversalCount> out;
  const Status s = db.Traversals(map_id, &out);
  EXPECT_TRUE(s.ok()) << s.message();
  return out;
}

// The highest seq of a traversal (from Traversals), -1 when it has no places or is not there.
inline int64_t MaxSeqOf(storage::Database& db, int64_t map_id, const std::string& traversal) {
  for (const auto& t : TraversalsOf(db, map_id))
    if (t.name == traversal) return t.last_seq;
  return -1;
}

}  // namespace revisit::testing
