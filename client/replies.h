// Not part of the installed client API: reading the server's replies. The fields themselves are
// read by proto/reply_json.h's FromJson (the same wire model the server writes with); this turns
// its errors into ClientError("protocol_error") naming the reply and the field, and its replies
// into the client's types.
#pragma once

#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

#include "client/revisit_client.h"
#include "proto/frame.h"
#include "proto/reply_json.h"

namespace revisit::client {

// Deepest nesting of arrays and objects a reply's JSON header may have (a place's meta sits 3
// levels down in a query reply; the server takes meta of at most --max-json-depth, default 32).
inline constexpr int kMaxReplyJsonDepth = 64;

// A reply's JSON header text (empty means {}), for the reply to `reply` ("map_info"): not JSON,
// nesting deeper than kMaxReplyJsonDepth (checked before parsing, so that nothing deep is
// built, copied or printed) or not an object is a protocol_error.
nlohmann::json ParseReplyHeader(const std::string& text, const char* reply);

// The header of the reply `f` to a request of type `type`: a frame of another type than its
// answer (or an error frame) is a protocol_error, as is a header ParseReplyHeader refuses.
nlohmann::json ReplyHeader(const proto::Frame& f, uint8_t type);

// An error frame's code and message; a malformed one is reported as protocol_error (never thrown,
// so that one bad error frame in a pipeline is that request's failure).
std::pair<std::string, std::string> ErrorOf(const proto::Frame& f);

// The reply to a request of type `type` read as `Reply` (proto::FromJson): throws
// ClientError("protocol_error", "malformed <type> reply from the server: '<field>' ...").
template <typename Reply>
Reply ReadReply(const nlohmann::json& header, uint8_t type) {
  proto::Parsed<Reply> r = proto::FromJson<Reply>(header);
  if (!r.ok())
    throw ClientError(r.error().code,
                      std::string("malformed ") + proto::MessageName(type) + " reply from the server: " + r.error().message);
  return std::move(r).value();
}

// A query reply's candidates; its confidence goes onto the first.
std::vector<Candidate> CandidatesOf(const proto::QueryReply& reply);
UploadedPlace UploadedOf(const proto::UploadReply& reply);
// A describe reply's body: one descriptor of `dim` floats.
std::vector<float> DescriptorOf(const proto::DescribeReply& reply, const std::string& body);
// A query_sequence reply to `frames` frames, with its body of every frame as "returned" lists
// it (a descriptor, or a descriptor and its second stage: "described"); without "returned" (an
// older server), one descriptor per frame.
SequenceResult SequenceResultOf(const proto::QuerySequenceReply& reply, const std::string& body, size_t frames);

}  // namespace revisit::client
