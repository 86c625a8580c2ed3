// SHA-256 digests (OpenSSL's EVP interface), for content identities: the model file, a saved
// index's contents, an uploaded image.
#pragma once

#include <cstddef>
#include <string>

namespace revisit {

class Sha256 {
 public:
  Sha256();
  ~Sha256();
  Sha256(const Sha256&) = delete;
  Sha256& operator=(const Sha256&) = delete;

  void Update(const void* data, size_t size);
  void Update(const std::string& bytes) { Update(bytes.data(), bytes.size()); }
  // The 32-byte digest; the object must not be updated afterwards.
  std::string Final();

 private:
  struct Context;
  Context* ctx_;
};

// Lower-case hexadecimal of `bytes`.
std::string Hex(const std::string& bytes);

// Hex SHA-256 of `bytes`.
inline std::string Sha256Hex(const std::string& bytes) {
  Sha256 h;
  h.Update(bytes);
  return Hex(h.Final());
}

}  // namespace revisit
