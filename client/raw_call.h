// Low level, not part of the installed client API: sends any request as given and waits for its
// answer. For tests that must send what the typed calls never would (wrong field types, unknown
// messages) to check the server's answer.
#pragma once

#include <cstdint>
#include <string>
#include <utility>

#include <nlohmann/json.hpp>

#include "client/revisit_client.h"

namespace revisit::client {

// Returns {header JSON, body}; throws ClientError on an error frame.
std::pair<nlohmann::json, std::string> RawCall(Client& client, uint8_t type, const nlohmann::json& header,
                                               const std::string& body = {});

}  // namespace revisit::client
