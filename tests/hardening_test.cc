// Regression tests for revisitd under hostile or careless clients, over loopback: one test per
// attack that once crashed, hung or exhausted the server, named after what it guards. A real
// server (port 0, temporary database, the shipped model), raw sockets where the client library
// would refuse to misbehave.
#include <arpa/inet.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <future>
#include <thread>

#include <gtest/gtest.h>
#include <spdlog/sinks/base_sink.h>
#include <spdlog/spdlog.h>
#include <boost/asio.hpp>

#include "client/raw_call.h"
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
using revisit::client::Client;
using revisit::client::ClientError;
using revisit::proto::MessageType;
using revisit::server::Server;
using revisit::testing::Jpeg;
using revisit::testing::PlaceImage;
using Clock = std::chrono::steady_clock;

namespace {

std::string CodeOf(const std::function<void()>& fn) {
  try {
    fn();
  } catch (const ClientError& e) {
    return e.code();
  }
  return "ok";
}

std::string Frame(MessageType type, uint32_t id, const std::string& header, const std::string& body = {}) {
  revisit::proto::Frame f;
  f.type = static_cast<uint8_t>(type);
  f.request_id = id;
  f.header = header;
  f.body = body;
  return revisit::proto::EncodeFrame(f);
}

// A raw connection to the server.
struct Raw {
  asio::io_context io;
  asio::ip::tcp::socket s{io};
  revisit::proto::FrameDecoder decoder{1u << 30};
  explicit Raw(uint16_t port) { s.connect({asio::ip::make_address("127.0.0.1"), port}); }
  void Send(const std::string& bytes) { asio::write(s, asio::buffer(bytes)); }
  // Reads frames until `n` arrived or the server closed; returns them.
  std::vector<revisit::proto::Frame> Read(size_t n) {
    std::vector<revisit::proto::Frame> out;
    char buf[65536];
    while (out.size() < n) {
      auto r = decoder.Next();
      if (r.status == revisit::proto::DecodeStatus::kFrame) {
        out.push_back(std::move(r.frame));
        continue;
      }
      boost::system::error_code ec;
      size_t got = s.read_some(asio::buffer(buf), ec);
      if (ec) break;
      decoder.Append(buf, got);
    }
    return out;
  }
  // True when the server closes the connection within `limit`.
  bool ClosedWithin(std::chrono::milliseconds limit) {
    s.non_blocking(true);
    const auto end = Clock::now() + limit;
    char buf[4096];
    while (Clock::now() < end) {
      boost::system::error_code ec;
      s.read_some(asio::buffer(buf), ec);
      if (ec == asio::error::would_block) {
        std::this_thread::sleep_for(std::chrono::milliseconds(20));
        continue;
      }
      if (ec) return true;
    }
    return false;
  }
};

std::string CodeOfFrame(const revisit::proto::Frame& f) {
  if (f.type != static_cast<uint8_t>(MessageType::kError)) return "ok";
  return nlohmann::json::parse(f.header).value("code", "?");
}

// Counts the log lines, from any thread, that start with `prefix`. Added to a logger's sinks only
// while no other thread logs (spdlog does not lock the list of sinks).
class LogLineCounter : public spdlog::sinks::base_sink<std::mutex> {
 public:
  explicit LogLineCounter(std::string prefix) : prefix_(std::move(prefix)) {}
  int count() const { return count_.load(); }

 protected:
  void sink_it_(const spdlog::details::log_msg& msg) override {
    if (std::string_view(msg.payload.data(), msg.payload.size()).substr(0, prefix_.size()) == prefix_) ++count_;
  }
  void flush_() override {}

 private:
  const std::string prefix_;
  std::atomic<int> count_{0};
};

class Hardening : public revisit::testing::LoopbackServerTest {
 protected:
  revisit::client::ServerStats Stats() { return Connect().Stats(); }
  // A new connection is accepted and answered.
  bool Served() {
    try {
      Stats();
      return true;
    } catch (const std::exception&) {
      return false;
    }
  }
};

}  // namespace

TEST_F(Hardening, deeply_nested_or_huge_json_headers_are_refused_before_parsing) {
  StartServer();
  Raw raw(port_);
  // 100,000 levels (200 kB) once killed the server; 5,000 levels fit the size limit but not the depth.
  const std::string deep = "{\"map\":\"m\",\"meta\":" + std::string(100000, '[') + std::string(100000, ']') + "}";
  const std::string deep_small = "{\"map\":\"m\",\"meta\":" + std::string(5000, '[') + std::string(5000, ']') + "}";
  raw.Send(Frame(MessageType::kUpload, 1, deep, "x") + Frame(MessageType::kUpload, 2, deep_small, "x"));
  auto replies = raw.Read(2);
  ASSERT_EQ(replies.size(), 2u);
  for (const auto& r : replies) EXPECT_EQ(CodeOfFrame(r), "bad_request") << r.header;
  EXPECT_NE(replies[0].header.find("limit"), std::string::npos) << replies[0].header;
  EXPECT_NE(replies[1].header.find("deeper"), std::string::npos) << replies[1].header;
  EXPECT_EQ(Stats().errors["bad_request"], 2u);
}

TEST_F(Hardening, delete_map_while_uploads_are_pipelined_never_deadlocks) {
  options_.work_threads = 4;
  StartServer();
  for (int round = 0; round < 3; ++round) {
    Connect().CreateMap("m");
    auto uploads = std::async(std::launch::async, [&] {
      Client c = Connect();
      int ok = 0, gone = 0;
      c.UploadMany(
          "m", 120,
          [](size_t i) {
            return revisit::client::PlaceUpload{"t",
                                                "p.jpg",
                                                static_cast<int64_t>(i),
                                                {},
                                                "{}",
                                                Jpeg(PlaceImage(static_cast<int>(i % 7)))};
          },
          [&](size_t, const revisit::client::UploadResult& r) { (r.ok ? ok : gone) += 1; }, 32);
      return ok + gone;
    });
    std::this_thread::sleep_for(std::chrono::milliseconds(40 * round + 20));
    Connect().DeleteMap("m");
    // Every upload is answered (stored before the delete, or unknown_map after it) and the
    // server keeps answering.
    ASSERT_EQ(uploads.wait_for(std::chrono::seconds(60)), std::future_status::ready) << "round " << round;
    EXPECT_EQ(uploads.get(), 120);
    EXPECT_EQ(CodeOf([&] { Connect().MapInfo("m"); }), "unknown_map");
  }
}

TEST_F(Hardening, a_header_that_claims_a_huge_image_is_refused_before_decoding) {
  StartServer();
  Client c = Connect();
  c.CreateMap("m");
  // A real 16x16 JPEG whose frame header (SOF0) is made to claim 30000 x 30000 pixels: under a
  // kilobyte that once made the server allocate gigabytes.
  std::string bomb = Jpeg(cv::Mat(16, 16, CV_8UC3, cv::Scalar(90, 120, 150)));
  const size_t sof = bomb.find("\xFF\xC0");
  ASSERT_NE(sof, std::string::npos);
  for (size_t at : {sof + 5, sof + 7}) {
    bomb[at] = static_cast<char>(30000 >> 8);
    bomb[at + 1] = static_cast<char>(30000 & 0xFF);
  }
  ASSERT_LT(bomb.size(), 1024u);
  std::string message;
  try {
    c.Upload("m", {"t", "bomb.jpg", 0, {}, "{}", bomb});
    ADD_FAILURE() << "stored";
  } catch (const ClientError& e) {
    EXPECT_EQ(e.code(), "bad_image");
    message = e.what();
  }
  EXPECT_NE(message.find("30000x30000"), std::string::npos) << message;
  EXPECT_EQ(c.MapInfo("m").places, 0);
  EXPECT_EQ(CodeOf([&] { c.Describe(bomb); }), "bad_image");
  // A PGM whose comment ends in a carriage return (as OpenCV reads it) cannot hide its size.
  const std::string pgm = std::string("P5\n#\r30000 30000\n8 8\n255\n") + std::string(64, 'x');
  message = "";
  try {
    c.Describe(pgm);
  } catch (const ClientError& e) {
    EXPECT_EQ(e.code(), "bad_image");
    message = e.what();
  }
  EXPECT_NE(message.find("30000x30000"), std::string::npos) << message;
  // TIFF and other formats are not accepted; a plain image still is.
  std::vector<uchar> tiff;
  cv::imencode(".tiff", PlaceImage(1), tiff);
  EXPECT_EQ(CodeOf([&] { c.Describe(std::string(tiff.begin(), tiff.end())); }), "bad_image");
  EXPECT_EQ(c.Describe(Jpeg(PlaceImage(1))).size(), 128u);
}

TEST_F(Hardening, stalled_frames_and_idle_connections_are_closed) {
  options_.frame_timeout_ms = 300;
  options_.idle_timeout_s = 1;
  StartServer();
  // A frame that declares 1 MiB and sends 1000 bytes of it, then nothing.
  Raw partial(port_);
  revisit::proto::Frame f;
  f.type = static_cast<uint8_t>(MessageType::kDescribe);
  f.body = std::string(1 << 20, 'x');
  partial.Send(revisit::proto::EncodeFrame(f).substr(0, 1020));
  Raw idle(port_);
  EXPECT_TRUE(partial.ClosedWithin(std::chrono::seconds(5)));
  EXPECT_TRUE(idle.ClosedWithin(std::chrono::seconds(5)));
  // A client that keeps talking is not idle.
  Client c = Connect();
  for (int i = 0; i < 4; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(400));
    EXPECT_NO_THROW(c.Stats());
  }
  EXPECT_EQ(Stats().buffered_request_bytes, 0);
}

TEST_F(Hardening, stalled_frames_cannot_hold_the_server_budget) {
  // Two stalled partial frames fill the budget; they are closed by the frame timeout even
  // though reading paused, and the server serves again.
  options_.max_buffered_bytes = 1u << 20;
  options_.frame_timeout_ms = 500;
  StartServer();
  revisit::proto::Frame f;
  f.type = static_cast<uint8_t>(MessageType::kDescribe);
  f.body = std::string(4u << 20, 'x');
  const std::string big = revisit::proto::EncodeFrame(f).substr(0, 1500000);
  Raw a(port_), b(port_);
  std::thread wa([&] {
    boost::system::error_code ec;
    asio::write(a.s, asio::buffer(big), ec);
  });
  std::thread wb([&] {
    boost::system::error_code ec;
    asio::write(b.s, asio::buffer(big), ec);
  });
  EXPECT_TRUE(a.ClosedWithin(std::chrono::seconds(10)));
  EXPECT_TRUE(b.ClosedWithin(std::chrono::seconds(10)));
  a.s.close();
  b.s.close();
  wa.join();
  wb.join();
  int64_t held = -1;
  for (int i = 0; i < 100 && held != 0; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
    held = Stats().buffered_request_bytes;
  }
  EXPECT_EQ(held, 0);
  EXPECT_EQ(Connect().Describe(Jpeg(PlaceImage(1))).size(), 128u);
}

TEST_F(Hardening, buffered_request_bytes_stay_within_the_server_budget) {
  options_.max_buffered_bytes = 8u << 20;
  options_.inference.queue_capacity = 1024;
  StartServer();
  Connect().CreateMap("m");
  // Two connections, each pipelining 24 queries of 2 MiB (a JPEG padded with trailing bytes).
  std::string padded = Jpeg(PlaceImage(3));
  padded.resize(2u << 20, '\0');
  std::atomic<bool> done{false};
  int64_t peak = 0;
  std::thread watch([&] {
    Client w = Connect();
    while (!done) {
      peak = std::max<int64_t>(peak, w.Stats().buffered_request_bytes);
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
    }
  });
  std::vector<std::thread> senders;
  std::atomic<int> answered{0};
  for (int t = 0; t < 2; ++t)
    senders.emplace_back([&] {
      Raw raw(port_);
      std::string all;
      for (uint32_t i = 1; i <= 24; ++i) all += Frame(MessageType::kQuery, i, "{\"map\":\"m\",\"k\":1}", padded);
      std::thread writer([&] { raw.Send(all); });
      answered += static_cast<int>(raw.Read(24).size());
      writer.join();
    });
  for (auto& s : senders) s.join();
  done = true;
  watch.join();
  EXPECT_EQ(answered, 48);
  // Over by at most one read (64 KiB) per connection, plus the frame a connection had decoded.
  EXPECT_LE(peak, int64_t(8u << 20) + 2 * (65536 + (2 << 20) + 64)) << "peak " << peak;
  // The budget was reached (the server held requests until it stopped reading), so the bound
  // above was tested, not merely met.
  EXPECT_GE(peak, int64_t(options_.max_buffered_bytes / 2)) << "peak " << peak;
  EXPECT_EQ(Stats().buffered_request_bytes, 0);
}

TEST_F(Hardening, a_client_that_never_reads_its_replies_holds_bounded_memory) {
  options_.max_queued_reply_bytes = 256u << 10;
  StartServer();
  Client c = Connect();
  c.CreateMap("m");
  c.UploadMany(
      "m", 100,
      [](size_t i) {
        return revisit::client::PlaceUpload{"t",
                                            "p.jpg",
                                            static_cast<int64_t>(i),
                                            {},
                                            nlohmann::json{{"pad", std::string(3000, 'x')}}.dump(),
                                            Jpeg(PlaceImage(static_cast<int>(i)))};
      },
      [](size_t, const revisit::client::UploadResult& r) { ASSERT_TRUE(r.ok); }, 16);
  const auto d = c.Describe(Jpeg(PlaceImage(5)));
  // 20,000 queries of k = 100 (about 330 kB of reply each), written and never read.
  Raw raw(port_);
  std::string one = Frame(MessageType::kQuery, 1, "{\"map\":\"m\",\"k\":100,\"descriptor\":true}",
                          revisit::proto::EncodeDescriptor(d));
  raw.s.non_blocking(true);
  size_t sent = 0;
  const auto end = Clock::now() + std::chrono::seconds(3);
  std::string all;
  for (int i = 0; i < 20000; ++i) all += one;
  while (sent < all.size() && Clock::now() < end) {
    boost::system::error_code ec;
    sent += raw.s.write_some(asio::buffer(all.data() + sent, all.size() - sent), ec);
    if (ec == asio::error::would_block) std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  // Until the server has answered what it took: its queued reply bytes stop changing.
  int64_t queued = -1;
  EXPECT_TRUE(revisit::testing::WaitUntil(
      [&] {
        const int64_t now = Stats().queued_reply_bytes;
        const bool settled = now > 0 && now == queued;
        queued = now;
        return settled;
      },
      std::chrono::seconds(10), std::chrono::milliseconds(100)));
  // The server stopped reading: far from all were taken, and its queued replies are near the
  // bound, plus what the requests in flight when it crossed it produced (64 x 330 kB).
  EXPECT_LT(sent, all.size());
  EXPECT_LE(queued, int64_t(256u << 10) + 64 * 400000) << queued;
}

TEST_F(Hardening, pipelined_requests_beyond_the_inflight_limit_all_get_replies) {
  options_.max_inflight_per_connection = 16;
  StartServer();
  const int64_t open_before = Stats().connections.open;
  {
    Raw raw(port_);
    std::string all;
    for (uint32_t i = 1; i <= 200; ++i) all += Frame(MessageType::kDescribe, i, "", Jpeg(PlaceImage(int(i % 5))));
    std::thread writer([&] { raw.Send(all); });
    auto replies = raw.Read(200);
    writer.join();
    ASSERT_EQ(replies.size(), 200u);
    std::set<uint32_t> ids;
    for (const auto& r : replies) {
      EXPECT_EQ(CodeOfFrame(r), "ok");
      ids.insert(r.request_id);
    }
    EXPECT_EQ(ids.size(), 200u);
  }
  // The closed connection is counted out again.
  int64_t open = -1;
  for (int i = 0; i < 100 && open != open_before; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
    open = Stats().connections.open;
  }
  EXPECT_EQ(open, open_before);
}

TEST_F(Hardening, a_half_closed_client_still_gets_every_reply) {
  StartServer();
  Connect().CreateMap("m");
  Raw raw(port_);
  std::string all;
  for (uint32_t i = 1; i <= 5; ++i)
    all += Frame(MessageType::kUpload, i, nlohmann::json{{"map", "m"}, {"traversal", "t"}, {"seq", i}}.dump(),
                 Jpeg(PlaceImage(int(i))));
  raw.Send(all);
  raw.s.shutdown(asio::ip::tcp::socket::shutdown_send);
  auto replies = raw.Read(5);
  ASSERT_EQ(replies.size(), 5u);
  for (const auto& r : replies) EXPECT_EQ(CodeOfFrame(r), "ok") << r.header;
  EXPECT_TRUE(raw.ClosedWithin(std::chrono::seconds(5)));
  EXPECT_EQ(Connect().MapInfo("m").places, 5);
}

TEST_F(Hardening, names_meta_and_control_characters_are_bounded) {
  StartServer();
  Client c = Connect();
  c.CreateMap("m");
  const std::string img = Jpeg(PlaceImage(2));
  auto upload = [&](const std::string& name, nlohmann::json meta) {
    return CodeOf([&] { c.Upload("m", {"t", name, std::nullopt, {}, meta.dump(), img}); });
  };
  EXPECT_EQ(upload(std::string(300, 'a'), nlohmann::json::object()), "bad_request");
  EXPECT_EQ(upload(std::string("evil\x1b[2Jname"), nlohmann::json::object()), "bad_request");
  EXPECT_EQ(upload(std::string("nul\0name", 8), nlohmann::json::object()), "bad_request");
  EXPECT_EQ(upload("c1\xc2\x9bname", nlohmann::json::object()), "bad_request");
  EXPECT_EQ(upload("ok.jpg", {{"pad", std::string(5000, 'x')}}), "bad_request");
  EXPECT_EQ(upload(std::string(256, 'a'), {{"pose", {1, 2, 3}}}), "ok");
  EXPECT_EQ(upload("straße 7 ✓.jpg", nlohmann::json::object()), "ok");
  EXPECT_EQ(c.MapInfo("m").places, 2);
}

TEST_F(Hardening, integers_must_be_json_integers_in_range) {
  StartServer();
  Client c = Connect();
  c.CreateMap("m");
  const std::string img = Jpeg(PlaceImage(2));
  const auto q = uint8_t(MessageType::kQuery);
  const auto up = uint8_t(MessageType::kUpload);
  for (nlohmann::json k :
       {nlohmann::json(4294967297ULL), nlohmann::json(2.9), nlohmann::json(true), nlohmann::json(-1)})
    EXPECT_EQ(CodeOf([&] { revisit::client::RawCall(c, q, {{"map", "m"}, {"k", k}}, img); }), "bad_request") << k;
  for (nlohmann::json seq : {nlohmann::json(1.5), nlohmann::json(9223372036854775807LL), nlohmann::json("3")})
    EXPECT_EQ(CodeOf([&] {
                revisit::client::RawCall(c, up, {{"map", "m"}, {"traversal", "t"}, {"seq", seq}}, img);
              }),
              "bad_request")
        << seq;
  EXPECT_EQ(CodeOf([&] {
              revisit::client::RawCall(c, up, {{"map", "m"}, {"traversal", "t"}, {"timestamp", "noon"}}, img);
            }),
            "bad_request");
  EXPECT_EQ(CodeOf([&] {
              revisit::client::RawCall(c, up, {{"map", "m"}, {"traversal", "t"}, {"seq", 9007199254740992LL}}, img);
            }),
            "ok");
  EXPECT_EQ(c.MapInfo("m").places, 1);
}

TEST_F(Hardening, connections_beyond_the_limit_are_refused_with_overloaded) {
  options_.max_connections = 3;
  StartServer();
  std::vector<std::unique_ptr<Raw>> held;
  for (int i = 0; i < 3; ++i) held.push_back(std::make_unique<Raw>(port_));
  // No wait needed: the kernel queues connections in order and the server accepts them in that
  // order, so the fourth is counted after the three.
  Raw extra(port_);
  auto r = extra.Read(1);
  ASSERT_EQ(r.size(), 1u);
  EXPECT_EQ(CodeOfFrame(r[0]), "overloaded");
  EXPECT_TRUE(extra.ClosedWithin(std::chrono::seconds(5)));
  held.clear();
  // Once the server has seen them close, a new connection is served.
  EXPECT_TRUE(
      revisit::testing::WaitUntil([&] { return Served(); }, std::chrono::seconds(5), std::chrono::milliseconds(50)));
}

TEST_F(Hardening, running_out_of_file_descriptors_backs_off_instead_of_spinning) {
  // The server logs one line per failed accept; counting them counts its attempts, which a loaded
  // machine can only make fewer (its retry timers fire late, never early).
  auto failures = std::make_shared<LogLineCounter>("accept failed");
  spdlog::default_logger()->sinks().push_back(failures);  // before any thread of the server logs
  StartServer();
  rlimit old{};
  ASSERT_EQ(getrlimit(RLIMIT_NOFILE, &old), 0);
  size_t open_fds = 0;
  for (const auto& e : fs::directory_iterator("/proc/self/fd")) (void)e, ++open_fds;
  rlimit tight = old;
  tight.rlim_cur = open_fds + 16;
  ASSERT_EQ(setrlimit(RLIMIT_NOFILE, &tight), 0);
  // Every descriptor below the limit taken, then one given back for a client socket: the
  // connection waits in the backlog and the server has no descriptor to accept it with.
  std::vector<int> held;
  for (int fd; (fd = open("/dev/null", O_RDONLY)) >= 0;) held.push_back(fd);
  const int open_error = errno;
  if (!held.empty()) close(held.back()), held.pop_back();
  const int before = failures->count();
  const auto start = Clock::now();
  const int client = socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(port_);
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  const bool connected = client >= 0 && connect(client, reinterpret_cast<sockaddr*>(&addr), sizeof addr) == 0;
  std::this_thread::sleep_for(std::chrono::seconds(1));
  const int attempts = failures->count() - before;
  const double elapsed_s = std::chrono::duration<double>(Clock::now() - start).count();
  if (client >= 0) close(client);
  for (int fd : held) close(fd);
  ASSERT_EQ(setrlimit(RLIMIT_NOFILE, &old), 0);
  ASSERT_EQ(open_error, EMFILE);
  ASSERT_TRUE(connected);
  // Retries 10 ms after the first failure, doubling to 1 s: at most 8 attempts in the first 1.27 s
  // and one a second after that (2 more allowed). Accepting again at once would be thousands.
  EXPECT_GE(attempts, 1) << "the server never ran out of descriptors";
  EXPECT_LE(attempts, 10 + static_cast<int>(elapsed_s)) << "accept attempts in " << elapsed_s << " s of EMFILE";
  // Once descriptors are free again the server accepts as before (after its backoff, at most 1 s).
  EXPECT_TRUE(
      revisit::testing::WaitUntil([&] { return Served(); }, std::chrono::seconds(5), std::chrono::milliseconds(50)));
  StopServer();  // no thread of the server logs now
  auto& sinks = spdlog::default_logger()->sinks();
  sinks.erase(std::remove(sinks.begin(), sinks.end(), failures), sinks.end());
}

TEST_F(Hardening, a_second_server_on_the_same_database_refuses_to_start) {
  StartServer();
  Server second(options_);
  try {
    second.Start();
    ADD_FAILURE() << "two servers on one database";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("already served"), std::string::npos) << e.what();
  }
  StopServer();
  Server third(options_);
  EXPECT_NO_THROW(third.Start());
  third.Stop();
  third.Wait(false);
}

TEST_F(Hardening, tokens_grant_rights_per_map_and_a_reload_revokes_them) {
  const std::string reader = "read-token-0123456789", writer = "write-token-0123456789", admin = "admin-token-01234";
  auto entry = [](const std::string& name, const std::string& token, const std::string& role, const std::string& maps) {
    return "[[token]]\nname = \"" + name + "\"\nsha256 = \"" + revisit::Sha256Hex(token) + "\"\nrole = \"" + role +
           "\"\nmaps = " + maps + "\n";
  };
  const fs::path auth = dir_ / "auth.toml";
  std::ofstream(auth) << entry("viewer", reader, "read", "[\"campus\"]")
                      << entry("robot7", writer, "write", "[\"campus\"]") << entry("ops", admin, "admin", "[\"*\"]");
  options_.auth_file = auth.string();
  StartServer();
  const std::string img = Jpeg(PlaceImage(4));
  // Nothing without a token, and not with a wrong one.
  {
    Client anon = Connect();
    EXPECT_EQ(CodeOf([&] { anon.ListMaps(); }), "unauthorized");
    EXPECT_EQ(CodeOf([&] { anon.DeleteMap("campus"); }), "unauthorized");
    EXPECT_EQ(CodeOf([&] { Connect("not-a-token"); }), "unauthorized");
  }
  Client ops = Connect(admin);
  EXPECT_EQ(ops.Hello().auth, "token");
  ops.CreateMap("campus");
  ops.CreateMap("lab");
  Client robot = Connect(writer);
  EXPECT_EQ(robot.Upload("campus", {"t", "a.jpg", 0, {}, "{}", img}).seq, 0);
  EXPECT_EQ(CodeOf([&] { robot.Upload("lab", {"t", "a.jpg", 0, {}, "{}", img}); }), "forbidden");
  EXPECT_EQ(CodeOf([&] { robot.DeleteMap("campus"); }), "forbidden");
  EXPECT_EQ(CodeOf([&] { robot.CreateMap("mine"); }), "forbidden");
  Client viewer = Connect(reader);
  EXPECT_EQ(viewer.Query("campus", img, {1}).size(), 1u);
  EXPECT_EQ(CodeOf([&] { viewer.Query("lab", img, {1}); }), "forbidden");
  EXPECT_EQ(CodeOf([&] {
              viewer.Upload("campus", {"t", "b.jpg", 1, {}, "{}", img});
            }),
            "forbidden");
  EXPECT_EQ(CodeOf([&] { viewer.DeletePlaces("campus", "t"); }), "forbidden");
  auto maps = viewer.ListMaps();
  ASSERT_EQ(maps.size(), 1u);
  EXPECT_EQ(maps[0].name, "campus");
  EXPECT_EQ(ops.ListMaps().size(), 2u);
  // The writer's token is removed and the file reloaded: its open connection loses its rights.
  std::ofstream(auth) << entry("viewer", reader, "read", "[\"campus\"]") << entry("ops", admin, "admin", "[\"*\"]");
  server_->ReloadAuth();
  EXPECT_EQ(CodeOf([&] {
              robot.Upload("campus", {"t", "c.jpg", 2, {}, "{}", img});
            }),
            "unauthorized");
  EXPECT_EQ(viewer.Query("campus", img, {1}).size(), 1u);
  // A broken file leaves the tokens in force.
  std::ofstream(auth) << "[[token]\nname = ";
  server_->ReloadAuth();
  EXPECT_EQ(ops.ListMaps().size(), 2u);
  EXPECT_EQ(ops.MapInfo("campus").places, 1);
}

TEST_F(Hardening, before_a_valid_hello_frames_are_small_and_time_is_short) {
  const std::string token = "hello-token-0123456789";
  std::ofstream(dir_ / "auth.toml") << "[[token]]\nname = \"r\"\nsha256 = \"" << revisit::Sha256Hex(token)
                                    << "\"\nrole = \"read\"\nmaps = [\"*\"]\n";
  options_.auth_file = (dir_ / "auth.toml").string();
  options_.hello_timeout_ms = 400;
  StartServer();
  // Trailing bytes: over kPreAuthFrameBytes.
  const std::string img = Jpeg(PlaceImage(2)) + std::string(revisit::server::kPreAuthFrameBytes, '\0');
  // Unauthenticated: a frame of kPreAuthFrameBytes is read (and refused for want of a token); one
  // byte more is too large, and the connection is closed.
  const size_t largest_body = revisit::server::kPreAuthFrameBytes - revisit::proto::kFrameHeaderSize;
  for (size_t body : {largest_body, largest_body + 1}) {
    Raw raw(port_);
    raw.Send(Frame(MessageType::kDescribe, 1, "", std::string(body, 'x')));
    auto r = raw.Read(1);
    ASSERT_EQ(r.size(), 1u) << body;
    EXPECT_EQ(CodeOfFrame(r[0]), body == largest_body ? "unauthorized" : "frame_too_large") << body;
  }
  // Saying nothing, or only failing hellos, ends the connection after --hello-timeout-ms.
  Raw silent(port_);
  EXPECT_TRUE(silent.ClosedWithin(std::chrono::seconds(5)));
  // Once authenticated: full-size frames, and no hello deadline.
  Client c = Connect(token);
  std::this_thread::sleep_for(std::chrono::milliseconds(600));
  EXPECT_EQ(c.Describe(img).size(), 128u);
  // A read token cannot send an admin request even without naming a map.
  EXPECT_EQ(CodeOf([&] { revisit::client::RawCall(c, uint8_t(MessageType::kCreateMap), nlohmann::json::object()); }),
            "forbidden");
}

TEST_F(Hardening, number_fields_refuse_booleans_and_absurd_values) {
  StartServer();
  Client c = Connect();
  c.CreateMap("m");
  c.Upload("m", {"t", "a.jpg", 0, {}, "{}", Jpeg(PlaceImage(1))});
  const auto qs = uint8_t(MessageType::kQuerySequence);
  const auto d = revisit::proto::EncodeDescriptor(c.Describe(Jpeg(PlaceImage(1))));
  const nlohmann::json frames = nlohmann::json::array({{{"type", "descriptor"}, {"bytes", d.size()}}});
  EXPECT_EQ(CodeOf([&] {
              revisit::client::RawCall(c, qs, {{"map", "m"}, {"velocity", {true, true}}, {"frames", frames}}, d);
            }),
            "bad_request");
  EXPECT_EQ(CodeOf([&] { revisit::client::RawCall(c, qs, {{"map", "m"}, {"frames", frames}}, d); }), "ok");
  // A null seq is no seq; an enormous max_distance is no cut-off.
  EXPECT_EQ(CodeOf([&] {
              revisit::client::RawCall(c, uint8_t(MessageType::kUpload),
                                       {{"map", "m"}, {"traversal", "t"}, {"seq", nullptr}}, Jpeg(PlaceImage(2)));
            }),
            "ok");
  EXPECT_EQ(c.QueryDescriptor("m", c.Describe(Jpeg(PlaceImage(1))), {.k = 5, .max_distance = 1e38f}).size(), 2u);
}

TEST(HardeningStart, no_authentication_means_loopback_only) {
  const fs::path dir = revisit::testing::FreshTempDir("revisit_hardening_start");
  auto o = revisit::testing::LoopbackServerOptions(dir);
  o.host = "0.0.0.0";
  Server s(o);
  try {
    s.Start();
    ADD_FAILURE() << "listened on 0.0.0.0 without authentication";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("--auth-file"), std::string::npos) << e.what();
  }
  o.auth_file = (dir / "missing.toml").string();
  Server t(o);
  EXPECT_THROW(t.Start(), std::runtime_error);
  fs::remove_all(dir);
}

// ---- Issue 29: the second attacker's review ----

namespace {

std::string TokenEntry(const std::string& name, const std::string& token, const std::string& role,
                       const std::string& maps) {
  return "[[token]]\nname = \"" + name + "\"\nsha256 = \"" + revisit::Sha256Hex(token) + "\"\nrole = \"" + role +
         "\"\nmaps = " + maps + "\n";
}

std::string Encoded(const std::string& ext, const cv::Mat& img) {
  std::vector<uchar> out;
  cv::imencode(ext, img, out);
  return std::string(out.begin(), out.end());
}

}  // namespace

TEST_F(Hardening, a_failed_hello_ends_the_login_an_earlier_hello_gave) {
  const std::string token = "good-token-0123456789";
  std::ofstream(dir_ / "auth.toml") << TokenEntry("r", token, "read", "[\"*\"]");
  options_.auth_file = (dir_ / "auth.toml").string();
  StartServer();
  Raw raw(port_);
  // One at a time: list_maps is answered from the work pool, hello at once.
  auto call = [&](MessageType type, uint32_t id, const std::string& header) {
    raw.Send(Frame(type, id, header));
    auto r = raw.Read(1);
    return r.size() == 1 ? CodeOfFrame(r[0]) : std::string("closed");
  };
  EXPECT_EQ(call(MessageType::kHello, 1, R"({"protocol":1,"token":")" + token + "\"}"), "ok");
  EXPECT_EQ(call(MessageType::kListMaps, 2, "{}"), "ok");
  EXPECT_EQ(call(MessageType::kHello, 3, R"({"protocol":1,"token":"wrong-token-0123456789"})"), "unauthorized");
  EXPECT_EQ(call(MessageType::kListMaps, 4, "{}"), "unauthorized");  // the first hello's rights are gone
}

TEST_F(Hardening, failed_authentication_slows_down_and_then_closes_the_connection) {
  std::ofstream(dir_ / "auth.toml") << TokenEntry("r", "good-token-0123456789", "read", "[\"*\"]");
  options_.auth_file = (dir_ / "auth.toml").string();
  options_.hello_timeout_ms = 60000;  // not what closes it here
  StartServer();
  Raw raw(port_);
  std::string flood;
  for (uint32_t i = 1; i <= 50; ++i) flood += Frame(MessageType::kHello, i, R"({"protocol":1,"token":"guess"})");
  const auto start = Clock::now();
  raw.Send(flood);
  auto r = raw.Read(50);  // until the server closes
  const auto took = Clock::now() - start;
  ASSERT_EQ(r.size(), 5u) << "answered before the connection was closed";
  for (const auto& f : r) EXPECT_EQ(CodeOfFrame(f), "unauthorized");
  // 0.2 + 0.4 + 0.8 + 1.6 s held back between them (a lower bound: load only adds to it).
  EXPECT_GE(took, std::chrono::milliseconds(3000));
  // Another client is served meanwhile and after.
  EXPECT_EQ(Connect("good-token-0123456789").ListMaps().size(), 0u);
}

TEST_F(Hardening, a_negative_max_distance_is_refused) {
  StartServer();
  Client c = Connect();
  c.CreateMap("m");
  for (double d : {-1.0, -1e300}) {
    EXPECT_EQ(CodeOf([&] {
                revisit::client::RawCall(c, uint8_t(MessageType::kQuery), {{"map", "m"}, {"max_distance", d}},
                                         Jpeg(PlaceImage(1)));
              }),
              "bad_request")
        << d;
  }
}

TEST_F(Hardening, the_http_port_caps_its_connections_and_the_protocol_port_keeps_serving) {
  options_.http_host = "127.0.0.1";
  options_.http_port = 0;
  options_.http_max_connections = 4;
  StartServer();
  const uint16_t http = server_->http_port();
  std::vector<std::unique_ptr<Raw>> idle;
  for (int i = 0; i < 4; ++i) idle.push_back(std::make_unique<Raw>(http));
  // Accepted sessions are counted once the server has taken them from the backlog.
  for (int i = 0; i < 100 && server_->http_open_connections() < 4; ++i)
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  ASSERT_EQ(server_->http_open_connections(), 4);
  Raw extra(http);
  EXPECT_TRUE(extra.ClosedWithin(std::chrono::seconds(5)));
  EXPECT_EQ(Connect().ListMaps().size(), 0u);
  // One idle connection leaves: a new one is served.
  idle.pop_back();
  for (int i = 0; i < 100 && server_->http_open_connections() >= 4; ++i)
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  Raw probe(http);
  probe.Send("GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
  char buf[256];
  boost::system::error_code ec;
  const size_t n = asio::read(probe.s, asio::buffer(buf), ec);
  EXPECT_NE(std::string(buf, n).find("200 OK"), std::string::npos) << std::string(buf, n);
}

TEST_F(Hardening, stats_counts_only_the_maps_the_token_may_see) {
  const std::string viewer = "viewer-token-0123456789", admin = "admin-token-0123456789";
  std::ofstream(dir_ / "auth.toml") << TokenEntry("viewer", viewer, "read", "[\"campus\"]")
                                    << TokenEntry("ops", admin, "admin", "[\"*\"]");
  options_.auth_file = (dir_ / "auth.toml").string();
  StartServer();
  Client ops = Connect(admin);
  ops.CreateMap("campus");
  ops.CreateMap("secret");
  EXPECT_EQ(ops.Stats().maps, 2);
  EXPECT_EQ(Connect(viewer).Stats().maps, 1);
}

TEST_F(Hardening, a_jpeg_scan_bomb_is_refused_by_its_scan_count_before_decoding) {
  StartServer();
  Client c = Connect();
  c.CreateMap("m");
  // A real progressive JPEG whose last (refinement) scan is repeated 3000 times.
  cv::Mat grey;
  cv::cvtColor(PlaceImage(6), grey, cv::COLOR_BGR2GRAY);
  cv::resize(grey, grey, {1000, 1000});
  std::vector<uchar> out;
  cv::imencode(".jpg", grey, out, {cv::IMWRITE_JPEG_PROGRESSIVE, 1});
  const std::string jpeg(out.begin(), out.end());
  const size_t last_sos = jpeg.rfind("\xFF\xDA");
  ASSERT_NE(last_sos, std::string::npos);
  const std::string scan = jpeg.substr(last_sos, jpeg.size() - 2 - last_sos);
  std::string bomb = jpeg.substr(0, jpeg.size() - 2);
  for (int i = 0; i < 3000; ++i) bomb += scan;
  bomb += "\xFF\xD9";
  std::string message;
  try {
    c.Upload("m", {"t", "bomb.jpg", 0, {}, "{}", bomb});
  } catch (const ClientError& e) {
    EXPECT_EQ(e.code(), "bad_image");
    message = e.what();
  }
  EXPECT_NE(message.find("--max-jpeg-scans"), std::string::npos) << message;
  EXPECT_EQ(c.MapInfo("m").places, 0);
  EXPECT_EQ(c.Describe(jpeg).size(), 128u);  // the honest file
}

TEST_F(Hardening, kept_images_are_the_image_without_what_follows_and_within_the_quota) {
  const std::string a = Encoded(".ppm", PlaceImage(1)), b = Encoded(".ppm", PlaceImage(2)),
                    d = Encoded(".ppm", PlaceImage(3));
  ASSERT_EQ(a.size(), b.size());
  options_.max_kept_image_bytes = static_cast<int64_t>(a.size() * 5 / 2);  // two images, not three
  StartServer();
  Client c = Connect();
  c.CreateMap("m", /*keep_images=*/true);
  c.Upload("m", {"t", "a.ppm", 0, {}, "{}", a + std::string(1 << 20, 'J')});
  auto info = c.MapInfo("m");
  EXPECT_EQ(info.images.count, 1);
  EXPECT_EQ(info.images.bytes, static_cast<int64_t>(a.size()));  // not the 1 MiB that followed
  c.Upload("m", {"t", "b.ppm", 1, {}, "{}", b});
  std::string message;
  try {
    c.Upload("m", {"t", "d.ppm", 2, {}, "{}", d});
    ADD_FAILURE() << "stored past the quota";
  } catch (const ClientError& e) {
    EXPECT_EQ(e.code(), "quota_exceeded");
    message = e.what();
  }
  EXPECT_NE(message.find("--max-kept-image-bytes"), std::string::npos) << message;
  EXPECT_EQ(c.MapInfo("m").places, 2);
  // Deleting a place makes room again.
  c.DeletePlaces("m", "t", 0);
  c.Upload("m", {"t", "d.ppm", 2, {}, "{}", d});
  EXPECT_EQ(c.MapInfo("m").images.count, 2);
}

TEST_F(Hardening, concurrent_uploads_cannot_pass_the_kept_image_quota_together) {
  std::vector<std::string> images;
  for (int i = 0; i < 12; ++i) images.push_back(Encoded(".ppm", PlaceImage(20 + i)));
  const int64_t one = static_cast<int64_t>(images[0].size());
  options_.max_kept_image_bytes = one * 5 + one / 2;  // room for five
  options_.work_threads = 4;
  StartServer();
  Connect().CreateMap("m", /*keep_images=*/true);
  std::vector<std::thread> robots;
  for (int r = 0; r < 4; ++r)
    robots.emplace_back([&, r] {
      Client c = Connect();
      std::vector<revisit::client::PlaceUpload> batch;
      for (int i = 0; i < 3; ++i)
        batch.push_back({"robot" + std::to_string(r), "i.ppm", i, {}, "{}", images[r * 3 + i]});
      // Pipelined: the server has several in flight at once.
      c.UploadMany(
          "m", batch.size(), [&](size_t i) { return batch[i]; }, [](size_t, const revisit::client::UploadResult&) {});
    });
  for (auto& t : robots) t.join();
  const auto info = Connect().MapInfo("m");
  EXPECT_LE(info.images.bytes, options_.max_kept_image_bytes);
  EXPECT_EQ(info.images.count, 5);
}

TEST_F(Hardening, requests_that_decode_nothing_do_not_wait_behind_another_clients_images) {
  // Issue 29 review: two sequences of large JPEGs held both work threads, and another client's
  // map_info waited seconds. Decoding now has threads of its own.
  options_.work_threads = 1;
  options_.reduced_decode = false;  // full 16-megapixel decodes: the slow, accepted case
  StartServer();
  Client c = Connect();
  c.CreateMap("m");
  cv::Mat big;
  cv::resize(PlaceImage(30), big, {4000, 4000});
  std::vector<uchar> out;
  cv::imencode(".jpg", big, out, {cv::IMWRITE_JPEG_PROGRESSIVE, 1});
  const std::string jpeg(out.begin(), out.end());
  nlohmann::json frames = nlohmann::json::array();
  std::string body;
  for (int i = 0; i < 2; ++i) {  // 2 x 16 MP: the request limit (2 x --max-image-pixels)
    frames.push_back({{"type", "image"}, {"bytes", jpeg.size()}});
    body += jpeg;
  }
  Raw sequence(port_);
  const auto sent = Clock::now();
  sequence.Send(Frame(MessageType::kQuerySequence, 1, nlohmann::json{{"map", "m"}, {"frames", frames}}.dump(), body));
  // Wait until the server holds it (the stats reply counts requests in flight, less itself).
  for (int i = 0; i < 500 && c.Stats().inflight < 1; ++i) std::this_thread::sleep_for(std::chrono::milliseconds(2));
  ASSERT_GE(c.Stats().inflight, 1);
  const auto asked = Clock::now();
  EXPECT_EQ(c.MapInfo("m").places, 0);
  const auto map_info = Clock::now() - asked;
  auto r = sequence.Read(1);
  const auto whole = Clock::now() - sent;
  ASSERT_EQ(r.size(), 1u);
  EXPECT_EQ(CodeOfFrame(r[0]), "ok");
  // Before, map_info waited for the decodes, most of the sequence's time; now it waits for
  // none of them (a ratio of two times measured in the same run, not a time limit).
  EXPECT_LT(map_info * 4, whole) << std::chrono::duration<double>(map_info).count() << " s for map_info, "
                                 << std::chrono::duration<double>(whole).count() << " s for the sequence";
}

TEST_F(Hardening, a_sequence_over_the_request_pixel_limit_is_refused_before_any_frame_is_decoded) {
  StartServer();
  Client c = Connect();
  c.CreateMap("m");
  // Three frames whose headers claim 16 megapixels each (and whose pixels are missing): the third
  // passes 2 x --max-image-pixels. Were anything decoded first, frame 0 would fail to decode.
  const std::string frame = "P5\n4000 4000\n255\n" + std::string(64, 'x');
  nlohmann::json frames = nlohmann::json::array();
  for (int i = 0; i < 3; ++i) frames.push_back({{"type", "image"}, {"bytes", frame.size()}});
  std::string message;
  try {
    revisit::client::RawCall(c, uint8_t(MessageType::kQuerySequence), {{"map", "m"}, {"frames", frames}},
                             frame + frame + frame);
    ADD_FAILURE() << "answered";
  } catch (const ClientError& e) {
    EXPECT_EQ(e.code(), "bad_image");
    message = e.what();
  }
  EXPECT_NE(message.find("frame 2: the request's images add up to more than 2 x --max-image-pixels"),
            std::string::npos)
      << message;
}
