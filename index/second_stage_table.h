// The second-stage vectors of a map's places, by place id, in an arena: blocks of fixed-width
// slots (the codec's payload_bytes each) that never move, a scale and a sum of squares per slot,
// and a slot per id. A place costs its payload plus about 52 bytes (the id's hash node and slot,
// scale and squares; estimated): at a million places of 960 codes revisitd measured 1,036 bytes of
// RSS per place, against 1,084 with a hash map of QuantizedVector (docs/benchmarks.md).
//
// Not thread-safe: the map's lock guards it (readers share, writers exclude). A view Find gives
// stays valid until that place is erased or replaced.
#pragma once

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <unordered_map>
#include <vector>

#include "index/rerank.h"

namespace revisit::index {

class SecondStageTable {
 public:
  explicit SecondStageTable(size_t width = 0) : width_(width) {}

  size_t width() const { return width_; }
  size_t size() const { return slot_.size(); }
  bool empty() const { return slot_.empty(); }

  // Keeps (a copy of) q for `id`, replacing what it had. False, keeping nothing, for a vector of
  // another width.
  bool Put(int64_t id, const QuantizedVector& q);
  void Erase(int64_t id);
  // The vector of `id`; an empty view (false) when it has none.
  QuantizedView Find(int64_t id) const;

 private:
  // Blocks of about 1 MiB (at least one slot), so that a small map of a wide second stage does
  // not reserve a large block.
  static constexpr size_t kBlockBytes = size_t(1) << 20;
  size_t slots_per_block() const { return std::max<size_t>(1, kBlockBytes / std::max<size_t>(width_, 1)); }
  int8_t* Slot(uint32_t slot) const {
    return blocks_[slot / slots_per_block()].get() + (slot % slots_per_block()) * width_;
  }

  size_t width_;
  std::unordered_map<int64_t, uint32_t> slot_;
  std::vector<std::unique_ptr<int8_t[]>> blocks_;
  std::vector<float> scale_;      // per slot
  std::vector<int64_t> squares_;  // per slot
  std::vector<uint32_t> free_;    // slots of erased places, reused first
};

}  // namespace revisit::index
