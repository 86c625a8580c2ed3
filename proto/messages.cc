#include "proto/messages.h"

#include <algorithm>
#include <cstring>

namespace revisit::proto {

const char* MessageName(uint8_t type) {
  switch (static_cast<MessageType>(type & ~kResponseBit)) {
    case MessageType::kHello: return "hello";
    case MessageType::kCreateMap: return "create_map";
    case MessageType::kListMaps: return "list_maps";
    case MessageType::kMapInfo: return "map_info";
    case MessageType::kDeleteMap: return "delete_map";
    case MessageType::kUpload: return "upload";
    case MessageType::kQuery: return "query";
    case MessageType::kDescribe: return "describe";
    case MessageType::kStats: return "stats";
    case MessageType::kDeletePlaces: return "delete_places";
    case MessageType::kQuerySequence: return "query_sequence";
    case MessageType::kRedescribeMap: return "redescribe_map";
    case MessageType::kError: return "error";
  }
  return "unknown";
}

Frame MakeResponse(uint8_t request_type, uint32_t request_id, const nlohmann::json& header, std::string body) {
  Frame f;
  f.type = request_type | kResponseBit;
  f.request_id = request_id;
  f.header = header.dump();
  f.body = std::move(body);
  return f;
}

Frame MakeError(uint32_t request_id, const std::string& code, const std::string& message) {
  Frame f;
  f.type = static_cast<uint8_t>(MessageType::kError);
  f.request_id = request_id;
  f.header = nlohmann::json{{"code", code}, {"message", message}}.dump();
  return f;
}

int JsonDepth(const std::string& text, int stop_above) {
  int depth = 0, deepest = 0;
  bool in_string = false, escaped = false;
  for (char c : text) {
    if (in_string) {
      if (escaped)
        escaped = false;
      else if (c == '\\')
        escaped = true;
      else if (c == '"')
        in_string = false;
      continue;
    }
    if (c == '"')
      in_string = true;
    else if (c == '{' || c == '[') {
      deepest = std::max(deepest, ++depth);
      if (deepest > stop_above) return deepest;
    } else if (c == '}' || c == ']') {
      --depth;
    }
  }
  return deepest;
}

Parsed<nlohmann::json> ParseHeader(const Frame& frame, const HeaderLimits& limits) {
  if (frame.header.empty()) return nlohmann::json::object();
  auto bad = [](std::string message) { return Error{errc::kBadRequest, std::move(message)}; };
  if (frame.header.size() > limits.max_bytes)
    return bad("header is " + std::to_string(frame.header.size()) + " bytes; the limit is " +
               std::to_string(limits.max_bytes));
  if (JsonDepth(frame.header, limits.max_depth) > limits.max_depth)
    return bad("header nests deeper than " + std::to_string(limits.max_depth) + " levels");
  nlohmann::json j = nlohmann::json::parse(frame.header, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded()) return bad("header is not valid JSON");
  if (!j.is_object()) return bad("header must be a JSON object");
  return j;
}

std::string EncodeDescriptor(const std::vector<float>& d) {
  std::string out(d.size() * 4, '\0');
  for (size_t i = 0; i < d.size(); ++i) {
    uint32_t u;
    std::memcpy(&u, &d[i], 4);
    for (int b = 0; b < 4; ++b) out[4 * i + b] = char(u >> (8 * b));
  }
  return out;
}

bool DecodeDescriptor(const std::string& body, std::vector<float>* out) {
  if (body.size() % 4 != 0) return false;
  out->resize(body.size() / 4);
  auto u = reinterpret_cast<const unsigned char*>(body.data());
  for (size_t i = 0; i < out->size(); ++i) {
    uint32_t v = uint32_t(u[4 * i]) | (uint32_t(u[4 * i + 1]) << 8) | (uint32_t(u[4 * i + 2]) << 16) |
                 (uint32_t(u[4 * i + 3]) << 24);
    std::memcpy(&(*out)[i], &v, 4);
  }
  return true;
}

bool IsValidPlaceName(const std::string& name) {
  if (name.size() > kMaxPlaceNameBytes) return false;
  for (size_t i = 0; i < name.size(); ++i) {
    const auto c = static_cast<unsigned char>(name[i]);
    if (c < 0x20 || c == 0x7F) return false;
    // C1 controls U+0080..U+009F are C2 80..C2 9F in UTF-8 (the parser has checked the rest).
    if (c == 0xC2 && i + 1 < name.size() && static_cast<unsigned char>(name[i + 1]) <= 0x9F) return false;
  }
  return true;
}

bool IsValidName(const std::string& name) {
  if (name.empty() || name.size() > 64 || name[0] == '.' || name[0] == '-') return false;
  for (char c : name)
    if (!(std::isalnum(static_cast<unsigned char>(c)) || c == '_' || c == '.' || c == '-')) return false;
  return true;
}

}  // namespace revisit::proto
