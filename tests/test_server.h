// Server options and a fixture for tests that run a real revisitd in-process: loopback, port 0, a database in
// `dir`, the shipped model, exact index search and no periodic index saves.
#pragma once

#include <filesystem>
#include <fstream>
#include <functional>
#include <memory>
#include <string>
#include <thread>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "client/revisit_client.h"
#include "server/options.h"
#include "server/server.h"
#include "tests/test_util.h"

namespace revisit::testing {

// Runs `fn`, which must throw client::ClientError with `code`. Returns the error's message.
inline std::string ExpectCode(const std::string& code, const std::function<void()>& fn) {
  try {
    fn();
    ADD_FAILURE() << "expected " << code;
  } catch (const client::ClientError& e) {
    EXPECT_EQ(e.code(), code) << e.what();
    return e.what();
  }
  return "";
}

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

// The acceptance threshold of CalibratedModel's confidence blocks (a float, as the server reads it).
inline constexpr float kTestAcceptAt = 0.9f;

// A copy of the shipped model in `dir` whose sidecar has a "confidence" block (inference/model_spec.h)
// for the server's default shortlists (100 single, 50 sequence) and the sidecar's weight 1: the
// same model identity (the block is not part of it). p = sigmoid(-6 - best + margin), with best the
// fused z-score of the best candidate (lower is better: about -5 for the synthetic revisits) and
// margin its gap to the next other place; accepted from kTestAcceptAt. Returns the .onnx path, for ServerOptions::model_path.
inline std::string CalibratedModel(const std::filesystem::path& dir) {
  std::filesystem::create_directories(dir);
  const std::string shipped = std::string(REVISIT_SOURCE_DIR) + "/models/default";
  std::filesystem::copy_file(shipped + ".onnx", dir / "m.onnx", std::filesystem::copy_options::overwrite_existing);
  nlohmann::json side = nlohmann::json::parse(std::ifstream(shipped + ".json"));
  auto block = [](int shortlist) {
    return nlohmann::json{{"bias", -6.0},
                          {"weights", {{"best", -1.0}, {"margin", 1.0}}},
                          {"accept", kTestAcceptAt},
                          {"shortlist", shortlist},
                          {"weight", 1.0},
                          {"note", "a test's calibration, not a fitted one"}};
  };
  side["confidence"] = {{"single", block(100)}, {"sequence", block(50)}};
  std::ofstream(dir / "m.json") << side.dump(2);
  return (dir / "m.onnx").string();
}

// A revisitd running in-process, its Wait on a thread of its own, until Stop (or destruction).
class RunningServer {
 public:
  void Start(const server::ServerOptions& options) {
    server_ = std::make_unique<server::Server>(options);
    server_->Start();
    port_ = server_->port();
    waiter_ = std::thread([this] { server_->Wait(false); });
  }
  // Returns once the server has shut down: its connections are closed, its database flushed.
  void Stop() {
    if (!server_) return;
    server_->Stop();
    waiter_.join();
    server_.reset();
  }
  ~RunningServer() { Stop(); }
  uint16_t port() const { return port_; }  // the last one started
  server::Server* operator->() { return server_.get(); }

 private:
  std::unique_ptr<server::Server> server_;
  std::thread waiter_;
  uint16_t port_ = 0;
};

// A fixture with a server of its own: options_ as LoopbackServerOptions gives them (a test may
// change them before StartServer), a fresh folder, and the server stopped at the end.
class LoopbackServerTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = FreshTempDir("revisit_server");
    options_ = LoopbackServerOptions(dir_);
  }
  void TearDown() override {
    StopServer();
    std::filesystem::remove_all(dir_);
  }
  void StartServer() {
    server_.Start(options_);
    port_ = server_.port();
  }
  void StopServer() { server_.Stop(); }
  client::Client Connect(const std::string& token = {}) { return client::Client("127.0.0.1", port_, {}, token); }

  std::filesystem::path dir_;
  server::ServerOptions options_;
  RunningServer server_;
  uint16_t port_ = 0;
};

}  // namespace revisit::testing
