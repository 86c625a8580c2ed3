#include "proto/messages.h"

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
    case MessageType::kError: return "error";
  }
  return "unknown";
}

Frame MakeResponse(const Frame& request, const nlohmann::json& header, std::string body) {
  Frame f;
  f.type = request.type | kResponseBit;
  f.request_id = request.request_id;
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

std::optional<nlohmann::json> ParseHeader(const Frame& frame, Error* error) {
  if (frame.header.empty()) return nlohmann::json::object();
  nlohmann::json j = nlohmann::json::parse(frame.header, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded()) {
    *error = {errc::kBadRequest, "header is not valid JSON"};
    return std::nullopt;
  }
  if (!j.is_object()) {
    *error = {errc::kBadRequest, "header must be a JSON object"};
    return std::nullopt;
  }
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

bool IsValidName(const std::string& name) {
  if (name.empty() || name.size() > 64 || name[0] == '.' || name[0] == '-') return false;
  for (char c : name)
    if (!(std::isalnum(static_cast<unsigned char>(c)) || c == '_' || c == '.' || c == '-')) return false;
  return true;
}

}  // namespace revisit::proto
