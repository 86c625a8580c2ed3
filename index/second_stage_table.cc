#include "index/second_stage_table.h"

#include <cstring>

namespace revisit::index {

bool SecondStageTable::Put(int64_t id, const QuantizedVector& q) {
  if (q.code.size() != width_ || width_ == 0) return false;
  uint32_t slot;
  auto it = slot_.find(id);
  if (it != slot_.end()) {
    slot = it->second;
  } else if (!free_.empty()) {
    slot = free_.back();
    free_.pop_back();
  } else {
    slot = static_cast<uint32_t>(scale_.size());
    if (slot % slots_per_block() == 0) blocks_.emplace_back(new int8_t[slots_per_block() * width_]);
    scale_.push_back(0);
    squares_.push_back(0);
  }
  std::memcpy(Slot(slot), q.code.data(), width_);
  scale_[slot] = q.scale;
  squares_[slot] = q.squares;
  slot_[id] = slot;
  return true;
}

void SecondStageTable::Erase(int64_t id) {
  auto it = slot_.find(id);
  if (it == slot_.end()) return;
  free_.push_back(it->second);
  slot_.erase(it);
}

QuantizedView SecondStageTable::Find(int64_t id) const {
  auto it = slot_.find(id);
  if (it == slot_.end()) return {};
  return {Slot(it->second), width_, scale_[it->second], squares_[it->second]};
}

}  // namespace revisit::index
