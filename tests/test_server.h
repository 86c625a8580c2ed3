// Server options for tests that run a real revisitd in-process: loopback, port 0, a database in
// `dir`, the shipped model, exact index search and no periodic index saves.
#pragma once

#include <filesystem>
#include <string>

#include "server/options.h"

namespace revisit::testing {

inline server::ServerOptions LoopbackServerOptions(const std::filesystem::path& dir) {
  server::ServerOptions o;
  o.host = "127.0.0.1";
  o.port = 0;
  o.db_path = (dir / "revisit.db").string();
  o.model_path = std::string(REVISIT_SOURCE_DIR) + "/models/default.onnx";
  o.index.checks = -1;
  o.index_save_interval_s = 0;
  return o;
}

}  // namespace revisit::testing
