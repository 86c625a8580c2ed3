// The storage reads that give a list or a number, as values for the tests' checks: each read is
// expected to succeed (a failure is a test failure) and gives an empty list (T{}), or -1 for
// MaxSeqOf, when it does not.
#pragma once

#include <string>
#include <utility>
#include <vector>

#include <gtest/gtest.h>

#include "storage/database.h"

namespace revisit::testing {

// A read's value; a test failure, and T{}, when the read failed.
template <typename T>
T ValueOf(StatusOr<T> read) {
  EXPECT_TRUE(read.ok()) << read.status().ToString();
  return read.ok() ? std::move(*read) : T{};
}

inline std::vector<storage::MapRow> MapsOf(storage::Database& db) { return ValueOf(db.ListMaps()); }

inline std::vector<storage::TraversalCount> TraversalsOf(storage::Database& db, int64_t map_id) {
  return ValueOf(db.Traversals(map_id));
}

// The highest seq of a traversal (from Traversals), -1 when it has no places or is not there.
inline int64_t MaxSeqOf(storage::Database& db, int64_t map_id, const std::string& traversal) {
  for (const auto& t : TraversalsOf(db, map_id))
    if (t.name == traversal) return t.last_seq;
  return -1;
}

}  // namespace revisit::testing
