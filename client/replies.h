// Not part of the installed client API: the typed calls' reply parsers, for tests. Each throws
// ClientError("protocol_error") naming the field when the reply lacks a field it needs or has one
// of another type; fields it does not know are ignored.
#pragma once

#include <vector>

#include <nlohmann/json.hpp>

#include "client/revisit_client.h"

namespace revisit::client {

ServerHello ParseHello(const nlohmann::json& reply);
MapDetails ParseMapInfo(const nlohmann::json& reply);
ServerStats ParseStats(const nlohmann::json& reply);
UploadedPlace ParseUploaded(const nlohmann::json& reply);
std::vector<MapListing> ParseMapList(const nlohmann::json& reply);

}  // namespace revisit::client
