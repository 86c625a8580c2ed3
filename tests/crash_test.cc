// revisit-crash-test: kill -9 revisitd while a client streams pipelined uploads, restart it, and
// check that nothing acknowledged was lost. Per trial:
//   1. start revisitd (the real binary) on the same database and a free port;
//   2. upload synthetic images under seqs continuing the traversal, 16 in flight, recording
//      every acknowledged seq; SIGKILL the server after a random 50-1500 ms;
//   3. restart it and check: every acknowledged seq is stored with the same image (a resend is
//      answered duplicate=true), the index holds exactly the stored places and finds a stored
//      image as its own nearest place;
//   4. stop it cleanly and run PRAGMA integrity_check on the file.
// Usage: revisit-crash-test REVISITD MODEL TRIALS [DIR]. Prints one line per trial and a summary;
// exits 1 on any loss or check failure. With REVISIT_CRASH_POSTGRES set to a PostgreSQL URI the
// server runs on that database instead of a SQLite file (a replica killed mid-upload; step 4's
// integrity check is then PostgreSQL's own business, and is skipped).
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <mutex>
#include <random>
#include <set>
#include <thread>

#include <sqlite3.h>

#include "client/revisit_client.h"
#include "tests/child_process.h"
#include "tests/synthetic_images.h"

namespace fs = std::filesystem;
using revisit::client::Client;

namespace {

struct Child {
  pid_t pid = -1;
  uint16_t port = 0;
};

// Starts revisitd on `db` with port 0 and reads the port from its log.
Child Start(const std::string& bin, const std::string& model, const std::string& db, const std::string& log) {
  Child c;
  std::vector<std::string> args = {bin, "--listen",    "127.0.0.1:0", "--db",
                                   db,  "--model",     model,         "--index-save-interval",
                                   "1", "--log-level", "info"};
  c.pid = revisit::testing::SpawnWithLog(args, log);
  for (int i = 0; i < 600 && c.port == 0; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
    FILE* f = std::fopen(log.c_str(), "r");
    if (!f) continue;
    char line[4096];
    while (std::fgets(line, sizeof line, f)) {
      const char* at = std::strstr(line, "listening on 127.0.0.1:");
      if (at) c.port = static_cast<uint16_t>(std::atoi(at + std::strlen("listening on 127.0.0.1:")));
    }
    std::fclose(f);
    int status = 0;
    if (waitpid(c.pid, &status, WNOHANG) == c.pid) throw std::runtime_error("revisitd exited at start; see " + log);
  }
  if (c.port == 0) throw std::runtime_error("revisitd did not start; see " + log);
  return c;
}

void Stop(Child& c, int sig) {
  kill(c.pid, sig);
  int status = 0;
  waitpid(c.pid, &status, 0);
}

std::string Image(int64_t seq) {
  return revisit::testing::Jpeg(revisit::testing::PlaceImage(static_cast<int>(seq) + 5000));
}

std::string IntegrityCheck(const std::string& db) {
  sqlite3* raw = nullptr;
  if (sqlite3_open_v2(db.c_str(), &raw, SQLITE_OPEN_READONLY, nullptr) != SQLITE_OK) return "cannot open";
  sqlite3_stmt* st = nullptr;
  std::string result = "no result";
  if (sqlite3_prepare_v2(raw, "PRAGMA integrity_check", -1, &st, nullptr) == SQLITE_OK &&
      sqlite3_step(st) == SQLITE_ROW)
    result = reinterpret_cast<const char*>(sqlite3_column_text(st, 0));
  sqlite3_finalize(st);
  sqlite3_close(raw);
  return result;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 4) {
    std::fprintf(stderr, "usage: %s REVISITD MODEL TRIALS [DIR]\n", argv[0]);
    return 2;
  }
  const std::string bin = argv[1], model = argv[2];
  const int trials = std::atoi(argv[3]);
  const fs::path dir =
      argc > 4 ? fs::path(argv[4]) : fs::temp_directory_path() / ("revisit_crash_" + std::to_string(getpid()));
  fs::remove_all(dir);
  fs::create_directories(dir);
  const char* pg = std::getenv("REVISIT_CRASH_POSTGRES");
  const bool sqlite = !pg || !*pg;
  const std::string db = sqlite ? (dir / "crash.db").string() : std::string(pg), log = (dir / "revisitd.log").string();
  std::mt19937 rng(12345);
  std::set<int64_t> acked_all;
  int64_t next_seq = 0;
  int failures = 0;
  size_t total_acked = 0;
  for (int trial = 1; trial <= trials; ++trial) {
    Child server = Start(bin, model, db, log);
    {
      Client c("127.0.0.1", server.port);
      if (trial == 1) c.CreateMap("m");
    }
    std::mutex mu;
    std::set<int64_t> acked;
    const int delay_ms = std::uniform_int_distribution<int>(50, 1500)(rng);
    std::thread killer([&] {
      std::this_thread::sleep_for(std::chrono::milliseconds(delay_ms));
      kill(server.pid, SIGKILL);
    });
    const int64_t first = next_seq;
    try {
      Client c("127.0.0.1", server.port);
      c.UploadMany(
          "m", 2000,
          [&](size_t i) {
            return revisit::client::PlaceUpload{"t",
                                                "p.jpg",
                                                first + static_cast<int64_t>(i),
                                                {},
                                                "{}",
                                                Image(first + static_cast<int64_t>(i))};
          },
          [&](size_t i, const revisit::client::UploadResult& r) {
            if (r.ok) {
              std::lock_guard<std::mutex> lock(mu);
              acked.insert(first + static_cast<int64_t>(i));
            }
          },
          16);
    } catch (const std::exception&) {  // the connection dies with the server
    }
    killer.join();
    int status = 0;
    waitpid(server.pid, &status, 0);
    // The next trial continues after every seq that may have been stored.
    next_seq = first + 2000;
    acked_all.insert(acked.begin(), acked.end());
    total_acked += acked.size();

    Child again = Start(bin, model, db, log);
    int lost = 0;
    bool index_ok = true;
    int64_t places = 0, points = 0;
    std::string state;
    {
      Client c("127.0.0.1", again.port);
      auto info = c.MapInfo("m");
      places = info.places;
      points = info.index.points;
      state = info.index.state;
      if (places != points) index_ok = false;
      for (int64_t seq : acked_all) {
        try {
          auto r = c.Upload("m", {"t", "p.jpg", seq, {}, "{}", Image(seq)});
          if (!r.duplicate) ++lost;  // it was not there: stored only now
        } catch (const std::exception&) {
          ++lost;
        }
      }
      // The index finds a stored image as its own place.
      if (!acked.empty()) {
        const int64_t probe = *acked.rbegin();
        revisit::client::QueryOptions one;
        one.k = 1;
        auto hits = c.Query("m", Image(probe), one);
        if (hits.empty() || hits[0].seq != probe || hits[0].distance > 1e-3f) index_ok = false;
      }
    }
    Stop(again, SIGTERM);
    const std::string integrity = sqlite ? IntegrityCheck(db) : "ok";
    const bool ok = lost == 0 && index_ok && integrity == "ok";
    failures += ok ? 0 : 1;
    std::printf(
        "trial %2d: killed after %3d ms, %4zu acknowledged (%zu in all), %lld places, index %lld points (%s), "
        "lost %d, integrity %s%s\n",
        trial, delay_ms, acked.size(), acked_all.size(), static_cast<long long>(places), static_cast<long long>(points),
        state.c_str(), lost, integrity.c_str(), ok ? "" : "  FAILED");
    std::fflush(stdout);
  }
  std::printf("%d passed, %d failed\n", trials - failures, failures);
  std::printf("crash test: %d trials, %zu uploads acknowledged, every one found after restart: %s\n", trials,
              total_acked, failures == 0 ? "yes" : "NO");
  if (failures == 0) fs::remove_all(dir);
  return failures == 0 ? 0 : 1;
}
