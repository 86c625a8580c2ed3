// Reading the server's replies into the client's types.
#include "client/replies.h"

#include "client/client_impl.h"

namespace revisit::client {

nlohmann::json ParseReplyHeader(const std::string& text, const char* reply) {
  const std::string what = std::string("malformed ") + reply + " reply from the server: ";
  if (text.empty()) return nlohmann::json::object();
  if (proto::JsonDepth(text, kMaxReplyJsonDepth) > kMaxReplyJsonDepth)
    throw ClientError(kProtocolError,
                      what + "its header nests deeper than " + std::to_string(kMaxReplyJsonDepth) + " levels");
  nlohmann::json j = nlohmann::json::parse(text, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded()) throw ClientError(kProtocolError, what + "its header is not JSON");
  if (!j.is_object()) throw ClientError(kProtocolError, what + "its header is not a JSON object");
  return j;
}

nlohmann::json ReplyHeader(const proto::Frame& f, uint8_t type) {
  if (f.type != (type | proto::kResponseBit))
    throw ClientError(kProtocolError, std::string("malformed ") + proto::MessageName(type) +
                                          " reply from the server: message type " + std::to_string(f.type) +
                                          " answers a " + proto::MessageName(type) + " request");
  return ParseReplyHeader(f.header, proto::MessageName(type));
}

std::pair<std::string, std::string> ErrorOf(const proto::Frame& f) {
  try {
    const proto::Parsed<proto::ErrorReply> e = proto::FromJson<proto::ErrorReply>(ParseReplyHeader(f.header, "error"));
    if (!e.ok()) return {kProtocolError, "malformed error reply from the server: " + e.error().message};
    return {e->code, e->message};
  } catch (const ClientError& e) {
    return {e.code(), e.what()};
  }
}

namespace {
Candidate CandidateOf(const proto::Place& p, float distance) {
  Candidate c;
  c.place_id = p.place_id;
  c.name = p.name;
  c.traversal = p.traversal;
  c.seq = p.seq;
  c.distance = distance;
  c.score = distance;
  c.timestamp = p.timestamp;
  c.meta = p.meta;
  return c;
}
}  // namespace

std::vector<Candidate> CandidatesOf(const proto::QueryReply& reply) {
  std::vector<Candidate> out;
  for (const proto::QueryCandidate& q : reply.candidates) {
    Candidate c = CandidateOf(q.place, q.distance);
    c.score = q.score;
    c.reranked = reply.reranked;
    out.push_back(std::move(c));
  }
  if (!out.empty() && reply.confidence) {  // the answer's confidence in its best candidate
    out[0].confidence = reply.confidence->probability;
    out[0].accept = reply.confidence->accept;
  }
  return out;
}

UploadedPlace UploadedOf(const proto::UploadReply& reply) {
  return {reply.place.place_id, reply.place.seq, reply.duplicate};
}

std::vector<float> DescriptorOf(const proto::DescribeReply& reply, const std::string& body) {
  std::vector<float> d;
  if (!proto::DecodeDescriptor(body, &d) || d.size() != static_cast<size_t>(reply.dim))
    throw ClientError(kProtocolError, "malformed describe reply from the server: a body of " +
                                          std::to_string(body.size()) + " bytes is not one descriptor of 'dim' " +
                                          std::to_string(reply.dim) + " floats");
  return d;
}

SequenceResult SequenceResultOf(const proto::QuerySequenceReply& reply, const std::string& body, size_t frames) {
  auto bad = [&](const std::string& why) {
    throw ClientError(kProtocolError, "malformed query_sequence reply from the server: " + why);
  };
  if (reply.frames != static_cast<int64_t>(frames))
    bad("'frames' is " + std::to_string(reply.frames) + ", not the " + std::to_string(frames) + " sent");
  SequenceResult r;
  for (const proto::SequenceCandidate& s : reply.candidates) {
    Candidate c = CandidateOf(s.place, s.distance);
    c.sequence_score = s.sequence_score;
    c.velocity = s.velocity;
    c.frames_matched = s.frames_matched;
    r.candidates.push_back(std::move(c));
  }
  const size_t own = 4 * static_cast<size_t>(reply.dim);  // a descriptor's bytes
  const std::string of_body = "a body of " + std::to_string(body.size()) + " bytes ";
  if (!reply.returned.empty()) {
    // Each frame as "returned" lays it out (FromJson checked each entry against dim).
    size_t offset = 0;
    for (const proto::ReturnedFrame& x : reply.returned) {
      const size_t bytes = static_cast<size_t>(x.bytes);
      if (bytes > body.size() - offset) bad(of_body + "ends before the frames 'returned' lists");
      std::vector<float> d;
      proto::DecodeDescriptor(body.substr(offset, own), &d);
      r.descriptors.push_back(std::move(d));
      r.second_stages.push_back(body.substr(offset + own, static_cast<size_t>(x.second_stage_bytes)));
      offset += bytes;
    }
    if (offset != body.size())
      bad(of_body + "is longer than the frames 'returned' lists (" + std::to_string(offset) + " bytes)");
  } else {  // a server older than described frames: one descriptor per frame
    std::vector<float> all;
    if (!proto::DecodeDescriptor(body, &all) || all.size() != frames * static_cast<size_t>(reply.dim))
      bad(of_body + "is not one descriptor of 'dim' " + std::to_string(reply.dim) + " floats per frame (" +
          std::to_string(frames) + " frames)");
    for (size_t i = 0; i < frames; ++i) {
      r.descriptors.emplace_back(all.begin() + i * reply.dim, all.begin() + (i + 1) * reply.dim);
      r.second_stages.emplace_back();
    }
  }
  r.fused_frames = reply.fused_frames;
  if (reply.confidence) {
    r.confidence = reply.confidence->probability;
    r.accept = reply.confidence->accept;
  }
  if (!r.candidates.empty()) {
    r.candidates[0].confidence = r.confidence;
    r.candidates[0].accept = r.accept;
  }
  return r;
}

}  // namespace revisit::client
