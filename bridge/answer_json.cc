#include "bridge/answer_json.h"

namespace revisit::bridge {

nlohmann::json AnswerJson(const FrameStamp& stamp, const std::string& map, int frames,
                          const client::SequenceResult& result) {
  nlohmann::json candidates = nlohmann::json::array();
  for (const client::Candidate& c : result.candidates) {
    nlohmann::json j = {{"traversal", c.traversal}, {"seq", c.seq},           {"name", c.name},
                        {"distance", c.distance},   {"place_id", c.place_id},
                        {"meta", nlohmann::json::parse(c.meta, nullptr, /*allow_exceptions=*/false)}};
    if (!j["meta"].is_object()) j["meta"] = nlohmann::json::object();
    if (c.timestamp) j["timestamp"] = *c.timestamp;
    if (c.sequence_score) j["sequence_score"] = *c.sequence_score;
    if (c.velocity) j["velocity"] = *c.velocity;
    j["frames_matched"] = c.frames_matched;
    candidates.push_back(std::move(j));
  }
  return {{"stamp", {{"sec", stamp.sec}, {"nanosec", stamp.nanosec}}},
          {"frame_id", stamp.frame_id},
          {"map", map},
          {"frames", frames},
          {"fused_frames", result.fused_frames},
          {"confidence", result.confidence ? nlohmann::json(*result.confidence) : nlohmann::json()},
          {"accept", result.accept},
          {"candidates", std::move(candidates)}};
}

}  // namespace revisit::bridge
