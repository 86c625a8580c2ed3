// The answer revisit-ros2 publishes for one camera frame: a std_msgs/String holding one JSON
// object (README, "revisit-ros2"):
//   {"stamp": {"sec": 1700000000, "nanosec": 5000}, "frame_id": "camera", "map": "campus",
//    "frames": 5, "fused_frames": 5, "confidence": 0.98, "accept": true,
//    "candidates": [{"traversal": "day1", "seq": 12, "name": "img12.jpg", "distance": 0.31,
//                    "place_id": 42, "meta": {...}, "timestamp": 1699990000.5,
//                    "sequence_score": -1.7, "velocity": 1.0, "frames_matched": 5}, ...]}
// `confidence` is null (and `accept` false) where the server gives none; `timestamp` is left out
// for places uploaded without one. Candidates are best first.
#pragma once

#include <cstdint>
#include <string>

#include <nlohmann/json.hpp>

#include "client/revisit_client.h"

namespace revisit::bridge {

struct FrameStamp {
  int32_t sec = 0;
  uint32_t nanosec = 0;
  std::string frame_id;
  double seconds() const { return sec + nanosec * 1e-9; }
};

// `frames`: the frames of the window the answer is for (the new one included).
nlohmann::json AnswerJson(const FrameStamp& stamp, const std::string& map, int frames,
                          const client::SequenceResult& result);

}  // namespace revisit::bridge
