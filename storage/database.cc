#include "storage/database.h"

#include <cctype>
#include <string>

#include "storage/postgres_database.h"
#include "storage/sqlite_database.h"

namespace revisit::storage {

namespace {
constexpr struct {
  ChangeKind kind;
  const char* name;
} kChangeKinds[] = {{ChangeKind::kMapCreated, "map_created"},
                    {ChangeKind::kMapDeleted, "map_deleted"},
                    {ChangeKind::kPlaceAdded, "place_added"},
                    {ChangeKind::kPlaceDeleted, "place_deleted"},
                    {ChangeKind::kMapRedescribed, "map_redescribed"}};
std::string PercentDecodedLower(const std::string& in) {
  std::string out;
  for (size_t i = 0; i < in.size(); ++i) {
    char c = in[i];
    if (c == '%' && i + 2 < in.size() && std::isxdigit(static_cast<unsigned char>(in[i + 1])) &&
        std::isxdigit(static_cast<unsigned char>(in[i + 2]))) {
      c = static_cast<char>(std::stoi(in.substr(i + 1, 2), nullptr, 16));
      i += 2;
    }
    out += static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  }
  return out;
}

}  // namespace

const char* ChangeKindName(ChangeKind kind) {
  for (const auto& k : kChangeKinds)
    if (k.kind == kind) return k.name;
  return "unknown";
}

bool ParseChangeKind(const std::string& name, ChangeKind* kind) {
  for (const auto& k : kChangeKinds)
    if (name == k.name) {
      *kind = k.kind;
      return true;
    }
  return false;
}

bool IsPostgresUri(const std::string& where) {
  return where.rfind("postgresql://", 0) == 0 || where.rfind("postgres://", 0) == 0;
}

std::string RedactUri(const std::string& uri) {
  // scheme://[user[:password]@]host...: the password is between the first ':' after the scheme
  // and the last '@' before the path. libpq ends the user part at an '@' or a '/', not at a '?'
  // (which a password may hold); taking the last '@' redacts at least what libpq reads.
  const size_t scheme = uri.find("://");
  if (scheme == std::string::npos) return uri;
  const size_t begin = scheme + 3;
  const size_t path = uri.find('/', begin);
  const size_t at = uri.rfind('@', path);
  std::string out = uri;
  if (at != std::string::npos && at >= begin) {
    const size_t colon = uri.find(':', begin);
    if (colon != std::string::npos && colon < at) out = uri.substr(0, colon + 1) + "***" + uri.substr(at);
  }
  // Passwords given as query parameters (?password=..., &sslpassword=...), every one.
  for (size_t q = out.find('?'); q != std::string::npos; q = out.find('&', q + 1)) {
    const size_t key = q + 1, eq = out.find('=', key), end = out.find('&', key);
    if (eq == std::string::npos || (end != std::string::npos && eq > end)) continue;
    // libpq decodes %XX in a key before it reads it (?pass%77ord= is a password): so do we.
    const std::string name = PercentDecodedLower(out.substr(key, eq - key));
    if (name.size() >= 8 && name.compare(name.size() - 8, 8, "password") == 0)
      out = out.substr(0, eq + 1) + "***" + (end == std::string::npos ? "" : out.substr(end));
  }
  return out;
}

std::unique_ptr<Database> Database::Open(const std::string& where, Status* status) {
  if (IsPostgresUri(where)) return PostgresDatabase::Open(where, status);
  return SqliteDatabase::Open(where, status);
}

}  // namespace revisit::storage
