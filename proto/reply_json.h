// The typed replies of proto/replies.h as JSON headers: ToJson is what the server sends,
// FromJson what a client takes. FromJson is strict about what it reads: a field the reply needs
// that is missing or null, of another JSON type, out of its type's range (an integer past int64,
// a distance a float cannot hold, a probability outside 0..1) or not fitting the rest of the
// reply (a "returned" entry whose bytes are not 4 x dim + its second stage) is an error
// (errc::kProtocolError) whose message names the field by its path ("'index.state' is missing",
// "'candidates[2].seq' is not an integer"). Fields it does not know are ignored, so that a newer
// server may send more; fields older servers did not send take the defaults replies.h gives.
// FromJson(ToJson(r)) == r for every reply r (tests/proto_test.cc).
#pragma once

#include <nlohmann/json.hpp>

#include "proto/messages.h"
#include "proto/replies.h"

namespace revisit::proto {

nlohmann::json ToJson(const HelloReply& reply);
nlohmann::json ToJson(const CreateMapReply& reply);
nlohmann::json ToJson(const DeleteMapReply& reply);
nlohmann::json ToJson(const RedescribeMapReply& reply);
nlohmann::json ToJson(const ListMapsReply& reply);
nlohmann::json ToJson(const MapInfoReply& reply);
nlohmann::json ToJson(const StatsReply& reply);
nlohmann::json ToJson(const UploadReply& reply);
nlohmann::json ToJson(const DeletePlacesReply& reply);
nlohmann::json ToJson(const QueryReply& reply);
nlohmann::json ToJson(const DescribeReply& reply);
nlohmann::json ToJson(const QuerySequenceReply& reply);
nlohmann::json ToJson(const ErrorReply& error);  // an error frame's header: {code, message}

// Reads a reply's JSON header as `Reply`, one of the types above (ErrorReply for an error frame).
template <typename Reply>
Parsed<Reply> FromJson(const nlohmann::json& header);

}  // namespace revisit::proto
