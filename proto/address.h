// Server addresses as the programs take them: "HOST:PORT", an IPv6 host in brackets
// ("[::1]:7878"). revisitd's --listen and --http need the port (0 = any free one); clients may
// leave it out for the default port.
#pragma once

#include <cstdint>
#include <optional>
#include <string>

namespace revisit::proto {

// False when `text` is not such an address: no host, a port that is not a whole number in
// 1..65535 (0 too with allow_port_zero), or no port and no `default_port`.
bool ParseAddress(const std::string& text, std::optional<uint16_t> default_port, bool allow_port_zero,
                  std::string* host, uint16_t* port);

}  // namespace revisit::proto
