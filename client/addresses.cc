// Server addresses and token files, as the programs take them.
#include <fstream>
#include <sstream>

#include "client/revisit_client.h"
#include "proto/address.h"
#include "proto/messages.h"

namespace revisit::client {

ServerAddress ParseServerAddress(const std::string& address) {
  ServerAddress out;
  if (!proto::ParseAddress(address, proto::kDefaultPort, /*allow_port_zero=*/false, &out.host, &out.port))
    throw ClientError("bad_request", "bad server address '" + address + "' (want HOST:PORT)");
  return out;
}

std::string ReadTokenFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::ostringstream text;
  text << in.rdbuf();
  if (!in) throw ClientError("file_error", "cannot read the token file " + path);
  std::istringstream lines(text.str());
  std::string t;
  std::getline(lines, t);
  if (t.rfind("token:", 0) == 0) t = t.substr(6);  // an earlier `revisit token new`'s whole output
  const char* ws = " \t\r\n";
  const size_t b = t.find_first_not_of(ws);
  if (b == std::string::npos) throw ClientError("file_error", "the token file " + path + " holds no token");
  return t.substr(b, t.find_last_not_of(ws) - b + 1);
}

std::vector<ServerAddress> ParseServerList(const std::string& list) {
  std::vector<ServerAddress> out;
  size_t from = 0;
  for (;;) {
    const size_t comma = std::min(list.find(',', from), list.size());
    std::string entry = list.substr(from, comma - from);
    entry.erase(0, entry.find_first_not_of(" \t"));
    entry.erase(entry.find_last_not_of(" \t") + 1);
    if (entry.empty())
      throw ClientError("bad_request", "bad server list '" + list + "': an empty entry (want HOST:PORT,HOST:PORT,...)");
    out.push_back(ParseServerAddress(entry));
    if (comma == list.size()) return out;
    from = comma + 1;
  }
}

}  // namespace revisit::client
