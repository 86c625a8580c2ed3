// revisit-hello HOST PORT: connects to revisitd, prints its handshake and its maps.
#include <cstdio>
#include <cstdlib>

#include "client/revisit_client.h"

int main(int argc, char** argv) {
  if (argc != 3) {
    std::fprintf(stderr, "usage: %s HOST PORT\n", argv[0]);
    return 2;
  }
  try {
    revisit::client::Client c(argv[1], static_cast<uint16_t>(std::atoi(argv[2])));
    std::printf("%s\n", c.Hello("revisit-hello").dump().c_str());
    const auto maps = c.ListMaps();
    std::printf("%zu maps\n", maps.size());
    for (const auto& m : maps) std::printf("%s: %lld places\n", m.name.c_str(), static_cast<long long>(m.places));
  } catch (const revisit::client::ClientError& e) {
    std::fprintf(stderr, "revisit-hello: %s: %s\n", e.code().c_str(), e.what());
    return 1;
  }
  return 0;
}
