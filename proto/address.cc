#include "proto/address.h"

#include <stdexcept>

namespace revisit::proto {

bool ParseAddress(const std::string& text, std::optional<uint16_t> default_port, bool allow_port_zero,
                  std::string* host, uint16_t* port) {
  std::string h = text, port_text;
  const auto bracket = text.find(']');
  const auto colon = text.rfind(':');
  if (colon != std::string::npos && (bracket == std::string::npos || colon > bracket)) {
    h = text.substr(0, colon);
    port_text = text.substr(colon + 1);
    if (port_text.empty()) return false;
  }
  if (h.size() > 2 && h.front() == '[' && h.back() == ']') {
    h = h.substr(1, h.size() - 2);
  } else if (h.find_first_of(":[]") != std::string::npos) {
    return false;  // an IPv6 host needs its brackets: "[::1]:7878"
  }
  if (h.empty()) return false;
  if (port_text.empty()) {
    if (!default_port) return false;
    *port = *default_port;
  } else {
    if (port_text.find_first_not_of("0123456789") != std::string::npos || port_text.size() > 5) return false;
    const int p = std::stoi(port_text);
    if (p > 65535 || (p == 0 && !allow_port_zero)) return false;
    *port = static_cast<uint16_t>(p);
  }
  *host = h;
  return true;
}

}  // namespace revisit::proto
