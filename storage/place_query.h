// The query both backends read places with (storage-internal): columns p.id, t.name, p.seq,
// p.name, p.timestamp, p.meta, d.data, p.image_sha256 (and r.data with `rerank`), of the places
// matching `where` (in the backend's own placeholder syntax), in place-id order.
#pragma once

#include <string>

namespace revisit::storage {

inline std::string PlaceQuery(bool rerank, const std::string& where) {
  return std::string("SELECT p.id, t.name, p.seq, p.name, p.timestamp, p.meta, d.data, p.image_sha256") +
         (rerank ? ", r.data" : "") +
         " FROM places p JOIN traversals t ON t.id = p.traversal_id JOIN descriptors d ON d.place_id = p.id" +
         (rerank ? " LEFT JOIN rerank_data r ON r.place_id = p.id" : "") + " WHERE " + where + " ORDER BY p.id";
}

}  // namespace revisit::storage
