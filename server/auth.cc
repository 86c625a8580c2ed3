#include "server/auth.h"

#include <algorithm>
#include <stdexcept>

#include <openssl/crypto.h>
#include <toml++/toml.h>

#include "common/sha256.h"

namespace revisit::server {

bool Principal::CanSee(const std::string& map) const {
  return std::any_of(maps.begin(), maps.end(), [&](const std::string& m) { return m == "*" || m == map; });
}

bool Allows(const Principal& p, Role needed, const std::string& map) {
  if (static_cast<int>(p.role) < static_cast<int>(needed)) return false;
  return map.empty() || p.CanSee(map);
}

const char* RoleName(Role r) {
  switch (r) {
    case Role::kRead: return "read";
    case Role::kWrite: return "write";
    case Role::kAdmin: return "admin";
  }
  return "?";
}

std::shared_ptr<const AuthTable> AuthTable::Load(const std::string& path) {
  toml::table doc;
  try {
    doc = toml::parse_file(path);
  } catch (const toml::parse_error& e) {
    throw std::runtime_error("auth file " + path + ": " + std::string(e.description()) + " (line " +
                             std::to_string(e.source().begin.line) + ")");
  }
  auto table = std::make_shared<AuthTable>();
  const toml::array* tokens = doc["token"].as_array();
  if (!tokens || tokens->empty()) throw std::runtime_error("auth file " + path + ": no [[token]] entries");
  for (size_t i = 0; i < tokens->size(); ++i) {
    const toml::table* t = (*tokens)[i].as_table();
    const std::string where = "auth file " + path + ": token " + std::to_string(i + 1);
    if (!t) throw std::runtime_error(where + " is not a table");
    auto p = std::make_shared<Principal>();
    p->name = (*t)["name"].value_or(std::string());
    const std::string hex = (*t)["sha256"].value_or(std::string());
    const std::string role = (*t)["role"].value_or(std::string());
    if (p->name.empty()) throw std::runtime_error(where + ": 'name' is missing");
    if (hex.size() != 64 || hex.find_first_not_of("0123456789abcdefABCDEF") != std::string::npos)
      throw std::runtime_error(where + " ('" + p->name + "'): 'sha256' must be 64 hex digits");
    if (role == "read")
      p->role = Role::kRead;
    else if (role == "write")
      p->role = Role::kWrite;
    else if (role == "admin")
      p->role = Role::kAdmin;
    else
      throw std::runtime_error(where + " ('" + p->name + "'): 'role' must be read, write or admin");
    const toml::array* maps = (*t)["maps"].as_array();
    if (!maps || maps->empty())
      throw std::runtime_error(where + " ('" + p->name + "'): 'maps' must list maps, or \"*\"");
    for (const auto& m : *maps) {
      auto s = m.value<std::string>();
      if (!s) throw std::runtime_error(where + " ('" + p->name + "'): 'maps' must hold strings");
      p->maps.push_back(*s);
    }
    std::string digest(32, '\0');
    for (size_t b = 0; b < 32; ++b) digest[b] = static_cast<char>(std::stoi(hex.substr(2 * b, 2), nullptr, 16));
    table->entries_.push_back({digest, p});
  }
  return table;
}

std::shared_ptr<const Principal> AuthTable::Find(const std::string& token) const {
  Sha256 h;
  h.Update(token);
  const std::string digest = h.Final();
  std::shared_ptr<const Principal> found;
  for (const auto& e : entries_)  // every entry is compared: no early exit
    if (CRYPTO_memcmp(e.digest.data(), digest.data(), 32) == 0) found = e.principal;
  return found;
}

}  // namespace revisit::server
