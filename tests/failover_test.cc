// Client failover between revisitd replicas (issue 16): real servers in-process, each with a
// database of its own, and two stand-ins that misbehave on purpose (one drops the connection
// after reading a request, one answers everything with shutting_down). Only the two tests of an
// unreachable server wait on a timer, the client's connect timeout (5 s); in the others a server
// is stopped at a point the test chooses, and the client's answers show what it did.
#include <atomic>
#include <condition_variable>
#include <filesystem>
#include <fstream>
#include <functional>
#include <future>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>
#include <boost/asio.hpp>

#include "client/revisit_client.h"
#include "common/sha256.h"
#include "proto/frame.h"
#include "proto/messages.h"
#include "server/server.h"
#include "tests/synthetic_images.h"
#include "tests/test_server.h"
#include "tests/test_util.h"

namespace fs = std::filesystem;
namespace asio = boost::asio;
using asio::ip::tcp;
using revisit::client::Client;
using revisit::client::ClientError;
using revisit::client::PlaceUpload;
using revisit::client::ServerAddress;
using revisit::client::UploadedPlace;
using revisit::client::UploadResult;
using revisit::testing::ExpectCode;
using revisit::testing::Jpeg;
using revisit::testing::PlaceImage;

namespace {

// One revisitd replica: its own folder and database, started and stopped when the test says.
class Replica {
 public:
  explicit Replica(const std::string& name)
      : dir_(revisit::testing::FreshTempDir("revisit_failover_" + name)),
        options_(revisit::testing::LoopbackServerOptions(dir_)) {}
  ~Replica() {
    Stop();
    fs::remove_all(dir_);
  }
  void Start() { server_.Start(options_); }
  // Returns once the server has shut down: its connections are closed, its database flushed.
  void Stop() { server_.Stop(); }
  ServerAddress address() const { return {"127.0.0.1", server_.port()}; }
  revisit::server::ServerOptions& options() { return options_; }
  const fs::path& dir() const { return dir_; }

 private:
  fs::path dir_;
  revisit::server::ServerOptions options_;
  revisit::testing::RunningServer server_;
};

// A loopback port that refuses connections: a socket bound to it but not listening (held, so
// that nothing else can take the port while the test runs).
class RefusingPort {
 public:
  RefusingPort() : socket_(io_) {
    socket_.open(tcp::v4());
    socket_.bind({asio::ip::make_address("127.0.0.1"), 0});
  }
  ServerAddress address() const { return {"127.0.0.1", socket_.local_endpoint().port()}; }

 private:
  asio::io_context io_;
  tcp::socket socket_;
};

// A stand-in server, one connection at a time: kDrop reads one whole request and closes the
// connection without answering; kShuttingDown answers every request with shutting_down, as a
// revisitd does while it stops.
class FakeServer {
 public:
  enum class Mode { kDrop, kShuttingDown };
  explicit FakeServer(Mode mode) : mode_(mode), acceptor_(io_, {asio::ip::make_address("127.0.0.1"), 0}) {
    thread_ = std::thread([this] { Serve(); });
  }
  ~FakeServer() {
    stop_ = true;
    tcp::socket wake(io_);  // unblocks the accept
    boost::system::error_code ec;
    wake.connect(acceptor_.local_endpoint(), ec);
    thread_.join();
  }
  ServerAddress address() const { return {"127.0.0.1", acceptor_.local_endpoint().port()}; }
  int requests() const { return requests_; }  // whole requests read so far

 private:
  void Serve() {
    while (!stop_) {
      tcp::socket s(io_);
      boost::system::error_code ec;
      acceptor_.accept(s, ec);
      if (ec || stop_) return;
      revisit::proto::FrameDecoder decoder;
      bool open = true;
      while (open) {
        char buf[65536];
        const size_t n = s.read_some(asio::buffer(buf), ec);
        if (ec) break;
        decoder.Append(buf, n);
        for (;;) {
          revisit::proto::DecodeResult r = decoder.Next();
          if (r.status != revisit::proto::DecodeStatus::kFrame) {
            open = r.status == revisit::proto::DecodeStatus::kNeedMore;
            break;
          }
          ++requests_;
          if (mode_ == Mode::kDrop) {
            open = false;
            break;
          }
          const std::string reply = revisit::proto::EncodeFrame(
              revisit::proto::MakeError(r.frame.request_id, "shutting_down", "server is shutting down"));
          asio::write(s, asio::buffer(reply), ec);
        }
      }
      s.close(ec);
    }
  }

  const Mode mode_;
  asio::io_context io_;
  tcp::acceptor acceptor_;
  std::atomic<bool> stop_{false};
  std::atomic<int> requests_{0};
  std::thread thread_;
};

PlaceUpload Place(int i, std::optional<int64_t> seq) {
  PlaceUpload p;
  p.traversal = "day1";
  p.name = "img" + std::to_string(i) + ".jpg";
  p.seq = seq;
  p.image = Jpeg(PlaceImage(i));
  return p;
}

int64_t PlacesOn(const ServerAddress& s, const std::string& map, const std::string& token = {}) {
  Client c(s.host, s.port, {}, token);
  return c.MapInfo(map).places;
}

// A loopback port whose connections never complete, as a host that is down or cut off looks to
// a client: a listener with no room in its accept queue (one connection, never accepted, fills
// it), so the kernel drops every further SYN. With full = false the queue has room for one, so
// the first connection completes at the TCP level but nothing ever answers on it.
class Blackhole {
 public:
  explicit Blackhole(bool full) : acceptor_(io_), filler_(io_) {
    acceptor_.open(tcp::v4());
    acceptor_.bind({asio::ip::make_address("127.0.0.1"), 0});
    acceptor_.listen(0);
    if (full) filler_.connect(acceptor_.local_endpoint());
  }
  ServerAddress address() const { return {"127.0.0.1", acceptor_.local_endpoint().port()}; }

 private:
  asio::io_context io_;
  tcp::acceptor acceptor_;
  tcp::socket filler_;
};

// Runs `fn` on a thread of its own and waits up to `limit` for it: false when it is still
// running (a client that hangs), in which case the thread is left to finish on its own.
template <class F>
bool FinishesWithin(std::chrono::seconds limit, F fn, std::shared_future<void>* result) {
  *result = std::async(std::launch::async, std::move(fn)).share();
  return result->wait_for(limit) == std::future_status::ready;
}

}  // namespace

TEST(ServerList, parses_comma_separated_addresses_and_refuses_bad_entries) {
  auto list = revisit::client::ParseServerList("a.example:7001, b ,[::1]:7003");
  ASSERT_EQ(list.size(), 3u);
  EXPECT_EQ(list[0].host, "a.example");
  EXPECT_EQ(list[0].port, 7001);
  EXPECT_EQ(list[1].host, "b");
  EXPECT_EQ(list[1].port, revisit::proto::kDefaultPort);
  EXPECT_EQ(list[2].host, "::1");
  EXPECT_EQ(list[2].ToString(), "[::1]:7003");
  EXPECT_EQ(revisit::client::ParseServerList("127.0.0.1:9").size(), 1u);
  for (const char* bad : {"", "a:1,", ",a:1", "a:1,,b:2", "a:99999", "a:1,::1:2"})
    ExpectCode("bad_request", [&] { revisit::client::ParseServerList(bad); });
  ExpectCode("bad_request", [] { Client(std::vector<ServerAddress>{}); });
}

TEST(Failover, a_refused_first_server_leaves_the_client_on_the_next) {
  RefusingPort refused;
  Replica b("b");
  b.Start();
  Client c({refused.address(), b.address()});
  EXPECT_EQ(c.server(), b.address().ToString());
  c.CreateMap("m");
  EXPECT_EQ(c.ListMaps().size(), 1u);
  // A lone server that refuses is the plain constructor's connection_failed.
  const std::string why =
      ExpectCode("connection_failed", [&] { Client(refused.address().host, refused.address().port); });
  EXPECT_NE(why.find(refused.address().ToString()), std::string::npos) << why;
}

TEST(Failover, a_call_after_its_server_stopped_is_answered_by_the_next_with_the_token) {
  // Both replicas take the same token; a request without it would be refused, so the answer
  // from B shows that the client said hello with it there too.
  const std::string token = "failover-token-0123456789";
  Replica a("a"), b("b");
  for (Replica* r : {&a, &b}) {
    const fs::path auth = r->dir() / "auth.toml";
    std::ofstream(auth) << "[[token]]\nname = \"ops\"\nsha256 = \"" << revisit::Sha256Hex(token)
                        << "\"\nrole = \"admin\"\nmaps = [\"*\"]\n";
    r->options().auth_file = auth.string();
    r->Start();
    Client(r->address().host, r->address().port, {}, token).CreateMap("m");
  }
  Client c({a.address(), b.address()}, {}, token);
  Client only_a(a.address().host, a.address().port, {}, token);  // one server: no failover
  EXPECT_EQ(c.server(), a.address().ToString());
  ASSERT_NO_THROW(c.Upload("m", Place(0, 0)));
  EXPECT_EQ(c.MapInfo("m").places, 1);
  a.Stop();
  EXPECT_EQ(c.MapInfo("m").places, 0);  // B's map: it had no upload
  EXPECT_EQ(c.server(), b.address().ToString());
  const UploadedPlace r = c.Upload("m", Place(1, 0));
  EXPECT_FALSE(r.duplicate);
  EXPECT_EQ(PlacesOn(b.address(), "m", token), 1);
  ExpectCode("connection_lost", [&] { only_a.MapInfo("m"); });
}

TEST(Failover, upload_many_resends_what_the_stopped_server_did_not_answer) {
  constexpr size_t kPlaces = 48, kStopAfter = 12;
  constexpr int kWindow = 8;
  Replica a("a"), b("b");
  for (Replica* r : {&a, &b}) {
    r->Start();
    Client(r->address().host, r->address().port).CreateMap("m");
  }
  std::vector<PlaceUpload> places;
  for (size_t i = 0; i < kPlaces; ++i) places.push_back(Place(static_cast<int>(i), static_cast<int64_t>(i)));

  // Another thread stops A once kStopAfter answers have come; the client waits in that
  // answer's callback until A is down, so that A is stopped with uploads left to send.
  std::mutex mu;
  std::condition_variable cv;
  bool stop_now = false, stopped = false;
  std::thread stopper([&] {
    {
      std::unique_lock<std::mutex> lock(mu);
      cv.wait(lock, [&] { return stop_now; });
    }
    a.Stop();
    std::lock_guard<std::mutex> lock(mu);
    stopped = true;
    cv.notify_all();
  });

  Client c({a.address(), b.address()});
  std::vector<int> answers(kPlaces, 0);
  std::vector<UploadResult> results(kPlaces);
  std::vector<std::string> answered_by(kPlaces);
  size_t answered = 0;
  c.UploadMany(
      "m", kPlaces, [&](size_t i) { return places[i]; },
      [&](size_t i, const UploadResult& r) {
        ++answers[i];
        results[i] = r;
        answered_by[i] = c.server();
        if (++answered != kStopAfter) return;
        std::unique_lock<std::mutex> lock(mu);
        stop_now = true;
        cv.notify_all();
        cv.wait(lock, [&] { return stopped; });
      },
      kWindow);
  stopper.join();

  size_t by_a = 0, by_b = 0;
  for (size_t i = 0; i < kPlaces; ++i) {
    EXPECT_EQ(answers[i], 1) << "place " << i;
    EXPECT_TRUE(results[i].ok) << "place " << i << ": " << results[i].error_code << " " << results[i].error_message;
    EXPECT_EQ(results[i].seq, static_cast<int64_t>(i));
    if (answered_by[i] == a.address().ToString()) ++by_a;
    if (answered_by[i] == b.address().ToString()) ++by_b;
  }
  EXPECT_EQ(by_a + by_b, kPlaces);
  // A had at most kStopAfter answered and a window in flight when it stopped.
  EXPECT_GE(by_a, kStopAfter);
  EXPECT_LE(by_a, kStopAfter + kWindow);
  EXPECT_EQ(c.server(), b.address().ToString());
  // B stored every place A did not answer (each sent to it once: none is a duplicate there);
  // A kept what it answered (and perhaps some it committed but could not answer).
  EXPECT_EQ(PlacesOn(b.address(), "m"), static_cast<int64_t>(by_b));
  for (size_t i = 0; i < kPlaces; ++i)
    if (answered_by[i] == b.address().ToString()) {
      EXPECT_FALSE(results[i].duplicate) << "place " << i;
    }
  a.Start();
  const int64_t on_a = PlacesOn(a.address(), "m");
  EXPECT_GE(on_a, static_cast<int64_t>(by_a));
  EXPECT_LE(on_a, static_cast<int64_t>(kStopAfter + kWindow));
}

TEST(Failover, every_server_down_is_connection_failed_naming_each) {
  RefusingPort p1, p2;
  std::string why = ExpectCode("connection_failed", [&] { Client({p1.address(), p2.address()}); });
  EXPECT_NE(why.find(p1.address().ToString()), std::string::npos) << why;
  EXPECT_NE(why.find(p2.address().ToString()), std::string::npos) << why;

  // Connected first, then both replicas stop.
  Replica a("a"), b("b");
  a.Start();
  b.Start();
  Client c({a.address(), b.address()});
  EXPECT_EQ(c.ListMaps().size(), 0u);
  a.Stop();
  b.Stop();
  why = ExpectCode("connection_failed", [&] { c.ListMaps(); });
  EXPECT_NE(why.find(a.address().ToString()), std::string::npos) << why;
  EXPECT_NE(why.find(b.address().ToString()), std::string::npos) << why;
}

TEST(Failover, a_dropped_request_is_resent_only_when_repeating_it_is_safe) {
  FakeServer drop(FakeServer::Mode::kDrop);
  Replica b("b");
  b.Start();
  {
    // create_map may have been done by the server that dropped it: not resent.
    Client c({drop.address(), b.address()});
    EXPECT_EQ(c.server(), drop.address().ToString());
    ExpectCode("connection_failed", [&] { c.CreateMap("m"); });
    EXPECT_EQ(c.server(), b.address().ToString());  // already on the next server
    EXPECT_TRUE(c.ListMaps().empty());
    c.CreateMap("m");
  }
  {
    // A read is resent.
    Client c({drop.address(), b.address()});
    EXPECT_EQ(c.MapInfo("m").places, 0);
    EXPECT_EQ(c.server(), b.address().ToString());
  }
  {
    // An upload without a seq is not (it could be stored twice); one with a seq is. One in
    // flight at a time, so the dropped one is the first.
    Client c({drop.address(), b.address()});
    std::vector<UploadResult> results(3);
    std::vector<int> answers(3, 0);
    c.UploadMany(
        "m", 3, [&](size_t i) { return Place(static_cast<int>(i), std::nullopt); },
        [&](size_t i, const UploadResult& r) {
          ++answers[i];
          results[i] = r;
        },
        1);
    EXPECT_EQ(answers, std::vector<int>(3, 1));
    EXPECT_FALSE(results[0].ok);
    EXPECT_EQ(results[0].error_code, "connection_failed") << results[0].error_message;
    EXPECT_TRUE(results[1].ok && results[2].ok);
    EXPECT_EQ(PlacesOn(b.address(), "m"), 2);

    Client d({drop.address(), b.address()});
    const UploadedPlace seq = d.Upload("m", Place(7, 7));
    EXPECT_EQ(seq.seq, 7);
    EXPECT_EQ(PlacesOn(b.address(), "m"), 3);
  }
  EXPECT_EQ(drop.requests(), 4);  // create_map, map_info and two uploads
}

TEST(Failover, requests_answered_shutting_down_go_to_the_next_server) {
  FakeServer stopping(FakeServer::Mode::kShuttingDown);
  Replica b("b");
  b.Start();
  Client c({stopping.address(), b.address()});
  c.CreateMap("m");  // nothing was done by the stopping server: even create_map is resent
  EXPECT_EQ(c.server(), b.address().ToString());

  Client d({stopping.address(), b.address()});
  std::vector<int> answers(6, 0);
  std::vector<UploadResult> results(6);
  d.UploadMany(
      "m", 6, [&](size_t i) { return Place(static_cast<int>(i), std::nullopt); },
      [&](size_t i, const UploadResult& r) {
        ++answers[i];
        results[i] = r;
      },
      4);
  EXPECT_EQ(answers, std::vector<int>(6, 1));
  for (const auto& r : results) EXPECT_TRUE(r.ok) << r.error_code << " " << r.error_message;
  EXPECT_EQ(PlacesOn(b.address(), "m"), 6);

  Client e({stopping.address(), b.address()});
  revisit::client::QueryOptions one;
  one.k = 1;
  auto hits = e.QueryMany(
      "m", 3, [](size_t i) { return Jpeg(PlaceImage(static_cast<int>(i))); }, one, 2);
  ASSERT_EQ(hits.size(), 3u);
  for (const auto& h : hits) {
    EXPECT_TRUE(h.ok) << h.error_code << " " << h.error_message;
    EXPECT_EQ(h.candidates.size(), 1u);
  }
  EXPECT_GE(stopping.requests(), 1 + 4 + 2);  // at least each call's first window
}

TEST(Failover, a_server_that_never_completes_the_connection_is_passed_over_after_the_connect_timeout) {
  Replica b("b");
  b.Start();
  Blackhole hole(true);
  // Alone, it is connection_failed once the timeout has passed (not a hang).
  std::shared_future<void> alone;
  ASSERT_TRUE(FinishesWithin(
      std::chrono::seconds(60), [&] { ExpectCode("connection_failed", [&] { Client c({hole.address()}); }); }, &alone))
      << "the client hung on a server that never completes the connection";
  alone.get();
  // First in a list, the client goes on to the next server and works there.
  std::string server;
  std::shared_future<void> listed;
  ASSERT_TRUE(FinishesWithin(
      std::chrono::seconds(60),
      [&] {
        Client c({hole.address(), b.address()});
        c.CreateMap("m");
        server = c.server();
      },
      &listed));
  listed.get();
  EXPECT_EQ(server, b.address().ToString());
}

TEST(Failover, a_server_that_takes_the_connection_but_never_answers_hello_is_passed_over) {
  Replica b("b");
  b.Start();
  Blackhole silent(false);  // the TCP connection completes; nothing ever reads or answers it
  std::string server, message;
  std::shared_future<void> done;
  ASSERT_TRUE(FinishesWithin(
      std::chrono::seconds(60),
      [&] {
        // With a token the client says hello on connecting (a server without an auth file
        // accepts and ignores it).
        message = ExpectCode("connection_failed", [&] { Client c({silent.address()}, {}, "token"); });
        Client c({silent.address(), b.address()}, {}, "token");
        server = c.server();
        EXPECT_EQ(c.ListMaps().size(), 0u);
      },
      &done))
      << "the client hung on a server that never answers";
  done.get();
  EXPECT_NE(message.find("did not answer"), std::string::npos) << message;
  EXPECT_EQ(server, b.address().ToString());
}
