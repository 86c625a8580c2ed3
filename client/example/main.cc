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
    const auto hello = c.Hello("revisit-hello");
    std::printf("server %s %s, protocol %d, auth %s\n", hello.server.c_str(), hello.server_version.c_str(),
                hello.protocol, hello.auth.c_str());
    std::printf("model %s (%s), dim %d, input %dx%d\n", hello.model.identity.c_str(), hello.model.architecture.c_str(),
                hello.model.dim, hello.model.input_width, hello.model.input_height);
    const auto maps = c.ListMaps();
    std::printf("%zu maps\n", maps.size());
    for (const auto& m : maps) std::printf("%s: %lld places\n", m.name.c_str(), static_cast<long long>(m.places));
  } catch (const revisit::client::ClientError& e) {
    std::fprintf(stderr, "revisit-hello: %s: %s\n", e.code().c_str(), e.what());
    return 1;
  }
  return 0;
}
