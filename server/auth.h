// Tokens and per-map rights (revisitd --auth-file FILE). The file is TOML, one [[token]] table
// per token:
//
//   [[token]]
//   name = "robot7"                 # shown in logs, never the token itself
//   sha256 = "<hex SHA-256 of the token>"
//   role = "write"                  # read | write | admin
//   maps = ["campus"]               # or ["*"]
//
// read: list_maps, map_info, query, query_sequence, describe and stats, on its maps; write: also
// upload and delete_places there; admin: everything, create_map and delete_map included. Only
// hashes are stored; a presented token is hashed and compared with every entry in constant time.
#pragma once

#include <memory>
#include <mutex>
#include <string>
#include <vector>

namespace revisit::server {

enum class Role { kRead = 0, kWrite = 1, kAdmin = 2 };

struct Principal {
  std::string name;
  Role role = Role::kRead;
  std::vector<std::string> maps;  // "*" = every map

  bool CanSee(const std::string& map) const;  // any right on this map
};

// Whether `p` has at least `needed` on `map` (empty map: a server-wide request such as stats).
bool Allows(const Principal& p, Role needed, const std::string& map);

class AuthTable {
 public:
  // Parses an auth file. Throws std::runtime_error naming the file, the entry and the problem.
  static std::shared_ptr<const AuthTable> Load(const std::string& path);

  // The entry whose hash matches SHA-256(token), or null. Compares every entry's hash in
  // constant time, so timing does not tell how much of a guess was right.
  std::shared_ptr<const Principal> Find(const std::string& token) const;
  size_t size() const { return entries_.size(); }

 private:
  struct Entry {
    std::string digest;  // 32 raw bytes
    std::shared_ptr<const Principal> principal;
  };
  std::vector<Entry> entries_;
};

const char* RoleName(Role r);

}  // namespace revisit::server
