// Helpers shared by the test binaries.
#pragma once

#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <string>
#include <thread>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

namespace revisit::testing {

// A candidate's (or any) meta, JSON text as the client gives it, as JSON; {} for text that is not
// a JSON object.
template <typename WithMeta>
nlohmann::json Meta(const WithMeta& x) {
  nlohmann::json j = nlohmann::json::parse(x.meta, nullptr, /*allow_exceptions=*/false);
  return j.is_object() ? j : nlohmann::json::object();
}

// An empty folder of its own for the running test (process id + test name), created afresh.
inline std::filesystem::path FreshTempDir(const std::string& prefix) {
  const auto* info = ::testing::UnitTest::GetInstance()->current_test_info();
  std::filesystem::path dir = std::filesystem::temp_directory_path() /
                              (prefix + "_" + std::to_string(::getpid()) + "_" + (info ? info->name() : "global"));
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  return dir;
}

// Polls `condition` every `every` until it holds (true) or `timeout` passes (false): for tests
// that wait on what the server does, instead of sleeping for a guess.
template <typename Condition>
bool WaitUntil(Condition condition, std::chrono::milliseconds timeout,
               std::chrono::milliseconds every = std::chrono::milliseconds(10)) {
  const auto end = std::chrono::steady_clock::now() + timeout;
  for (;;) {
    if (condition()) return true;
    if (std::chrono::steady_clock::now() >= end) return false;
    std::this_thread::sleep_for(every);
  }
}

}  // namespace revisit::testing
