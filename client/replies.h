// Not part of the installed client API: the typed calls' reply parsers, for tests. Each throws
// ClientError("protocol_error") naming the field when the reply lacks a field it needs or has one
// of another type; fields it does not know are ignored.
#pragma once

#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

#include "client/revisit_client.h"

namespace revisit::client {

// Deepest nesting of arrays and objects a reply's JSON header may have (a place's meta sits 3
// levels down in a query reply; the server takes meta of at most --max-json-depth, default 32).
inline constexpr int kMaxReplyJsonDepth = 64;

// A reply's JSON header text (empty means {}), for the reply to `reply` ("map_info"): not JSON,
// nesting deeper than kMaxReplyJsonDepth (checked before parsing, so that nothing deep is
// built, copied or printed) or not an object is a protocol_error.
nlohmann::json ParseReplyHeader(const std::string& text, const char* reply);

// An error frame's header: {code, message}, both strings.
std::pair<std::string, std::string> ParseErrorReply(const nlohmann::json& reply);

ServerHello ParseHello(const nlohmann::json& reply);
MapDetails ParseMapInfo(const nlohmann::json& reply);
ServerStats ParseStats(const nlohmann::json& reply);
UploadedPlace ParseUploaded(const nlohmann::json& reply);
std::vector<MapListing> ParseMapList(const nlohmann::json& reply);
int64_t ParseRedescribeStarted(const nlohmann::json& reply);  // "total"
int64_t ParseDeletedPlaces(const nlohmann::json& reply);      // "deleted"
// A query reply's candidates ("candidates", with "reranked"); its "confidence" and "accept" (both
// or neither, confidence 0..1) go onto the first candidate.
std::vector<Candidate> ParseQueryReply(const nlohmann::json& reply);
// A describe reply: {"dim"} and a body of dim floats.
std::vector<float> ParseDescribeReply(const nlohmann::json& reply, const std::string& body);
// A query_sequence reply to `frames` frames: its candidates, "fused_frames", the confidence, and a
// body of every frame as "returned" lists it (a descriptor, or a descriptor and its second stage:
// "described"); without "returned" (an older server), one descriptor per frame.
SequenceResult ParseSequenceReply(const nlohmann::json& reply, const std::string& body, size_t frames);

}  // namespace revisit::client
