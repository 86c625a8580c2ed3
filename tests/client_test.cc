// The client library against a buggy, overloaded or hostile server: a stand-in on loopback
// (port 0, a thread of its own) that answers hello properly or not, and then never answers,
// answers only other request ids, trickles its reply, announces a huge one, or sends malformed
// replies. Every call must end, within its deadline, with a ClientError of a stable code. The
// client's deadline is 1 s here; the tests assert only that calls return (within 10 s), never how
// fast, except for the reply the client must refuse before reading it.
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <functional>
#include <future>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <tuple>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "client/revisit_client.h"
#include "proto/frame.h"
#include "proto/messages.h"

using revisit::client::Client;
using revisit::client::ClientError;
using revisit::client::ClientOptions;
using revisit::client::ServerAddress;
using revisit::proto::Frame;
using revisit::proto::MessageType;

namespace {

constexpr auto kCallBound = std::chrono::seconds(10);  // a call that takes longer hangs

ClientOptions Deadline1s() {
  ClientOptions o;
  o.timeout_s = 1;
  return o;
}

// The code of the ClientError `fn` throws (and its message): a failure when it throws none.
std::string ExpectCode(const std::string& code, const std::function<void()>& fn) {
  try {
    fn();
    ADD_FAILURE() << "expected " << code;
  } catch (const ClientError& e) {
    EXPECT_EQ(e.code(), code) << e.what();
    return e.what();
  }
  return "";
}

// Runs `fn` and gives up on the whole test binary when it does not return within kCallBound (a
// hanging client would otherwise hold the test until ctest's timeout, with less to say).
template <class F>
auto Bounded(const char* what, F fn) {
  auto f = std::async(std::launch::async, std::move(fn));
  if (f.wait_for(kCallBound) != std::future_status::ready) {
    std::fprintf(stderr, "FATAL: %s did not return within %lld s: the client hangs\n", what,
                 static_cast<long long>(kCallBound.count()));
    std::fflush(stderr);
    std::abort();
  }
  return f.get();
}

// One accepted connection of the stand-in server. Every wait polls in steps of 100 ms and ends
// when the server stops, so that no test can leave the thread behind.
class Connection {
 public:
  Connection(int fd, const std::atomic<bool>* stop) : fd_(fd), stop_(stop) {}

  // The next whole request, or nullopt once the client closed the connection (or the server stops).
  std::optional<Frame> Read() {
    for (;;) {
      revisit::proto::DecodeResult r = decoder_.Next();
      if (r.status == revisit::proto::DecodeStatus::kFrame) return std::move(r.frame);
      if (r.status == revisit::proto::DecodeStatus::kError) return std::nullopt;
      char buf[65536];
      const ssize_t n = ReadSome(buf, sizeof buf);
      if (n <= 0) return std::nullopt;
      decoder_.Append(buf, static_cast<size_t>(n));
    }
  }
  // Reads and drops whatever comes until the client closes. True when it did (not the server
  // stopping first).
  bool HoldUntilClientCloses() {
    char buf[65536];
    for (;;) {
      const ssize_t n = ReadSome(buf, sizeof buf);
      if (n == 0) return true;
      if (n < 0) return false;
    }
  }
  // Writes all of `bytes`; false when the client went away (or the server stops) first.
  bool Write(const std::string& bytes) {
    size_t done = 0;
    while (done < bytes.size()) {
      pollfd p{fd_, POLLOUT, 0};
      if (*stop_) return false;
      if (::poll(&p, 1, 100) <= 0) continue;
      const ssize_t n = ::send(fd_, bytes.data() + done, bytes.size() - done, MSG_NOSIGNAL);
      if (n <= 0) return false;
      done += static_cast<size_t>(n);
    }
    return true;
  }
  // A reply frame to `request` as given: any header text, any body, its type or another.
  bool Reply(const Frame& request, const std::string& header, const std::string& body = {},
             std::optional<uint8_t> type = std::nullopt) {
    Frame f;
    f.type = type.value_or(request.type | revisit::proto::kResponseBit);
    f.request_id = request.request_id;
    f.header = header;
    f.body = body;
    return Write(revisit::proto::EncodeFrame(f));
  }
  bool Error(const Frame& request, const std::string& header) {
    return Reply(request, header, {}, static_cast<uint8_t>(MessageType::kError));
  }
  bool stopping() const { return *stop_; }

 private:
  // > 0 bytes read, 0 the client closed, < 0 the server stops (or the socket failed).
  ssize_t ReadSome(char* buf, size_t size) {
    for (;;) {
      if (*stop_) return -1;
      pollfd p{fd_, POLLIN, 0};
      if (::poll(&p, 1, 100) <= 0) continue;
      const ssize_t n = ::recv(fd_, buf, size, 0);
      return n < 0 ? -1 : n;
    }
  }

  int fd_;
  const std::atomic<bool>* stop_;
  revisit::proto::FrameDecoder decoder_;
};

// The stand-in server: `serve` runs for each connection, one at a time, on the server's thread.
class HostileServer {
 public:
  explicit HostileServer(std::function<void(Connection&)> serve) : serve_(std::move(serve)) {
    listener_ = ::socket(AF_INET, SOCK_STREAM, 0);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    a.sin_port = 0;
    if (listener_ < 0 || ::bind(listener_, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0 ||
        ::listen(listener_, 8) != 0)
      throw std::runtime_error("cannot listen on loopback");
    socklen_t len = sizeof a;
    ::getsockname(listener_, reinterpret_cast<sockaddr*>(&a), &len);
    port_ = ntohs(a.sin_port);
    thread_ = std::thread([this] { Run(); });
  }
  ~HostileServer() {
    stop_ = true;
    thread_.join();
    ::close(listener_);
  }
  ServerAddress address() const { return {"127.0.0.1", port_}; }
  int connections() const { return connections_; }

 private:
  void Run() {
    while (!stop_) {
      pollfd p{listener_, POLLIN, 0};
      if (::poll(&p, 1, 100) <= 0) continue;
      const int fd = ::accept(listener_, nullptr, nullptr);
      if (fd < 0) continue;
      ++connections_;
      Connection c(fd, &stop_);
      serve_(c);
      ::close(fd);
    }
  }

  std::function<void(Connection&)> serve_;
  int listener_ = -1;
  uint16_t port_ = 0;
  std::atomic<bool> stop_{false};
  std::atomic<int> connections_{0};
  std::thread thread_;
};

// What a revisitd answers to hello, announcing `max_frame_bytes`.
std::string HelloReply(int64_t max_frame_bytes = 32 << 20) {
  return nlohmann::json{{"server", "revisitd"},
                        {"server_version", "1.0.0"},
                        {"protocol", 1},
                        {"auth", "token"},
                        {"max_frame_bytes", max_frame_bytes},
                        {"model",
                         {{"identity", "ab"},
                          {"architecture", "test"},
                          {"dim", 128},
                          {"input_width", 224},
                          {"input_height", 160}}}}
      .dump();
}

nlohmann::json StatsReply() {
  return {{"requests", {{"stats", 1}}},
          {"errors", nlohmann::json::object()},
          {"uptime_s", 1.5},
          {"connections", {{"open", 1}, {"total", 1}}},
          {"inflight", 0},
          {"buffered_request_bytes", 0},
          {"queued_reply_bytes", 0},
          {"inference",
           {{"images", 0},
            {"batches", 0},
            {"mean_batch", 0},
            {"queued", 0},
            {"rejected_overloaded", 0},
            {"failures", 0},
            {"workers", 1},
            {"engine", "opencv"},
            {"max_batch", 16}}},
          {"maps", 0},
          {"model", "ab"}};
}

nlohmann::json Place(int64_t id) {
  return {{"place_id", id}, {"traversal", "day1"}, {"seq", id}, {"name", "img.jpg"}, {"meta", nlohmann::json::object()}};
}

nlohmann::json QueryReply(int64_t place_id) {
  nlohmann::json c = Place(place_id);
  c["distance"] = 0.5;
  c["score"] = 0.5;
  return {{"map", "m"}, {"reranked", false}, {"candidates", {c}}};
}

bool IsHello(const Frame& f) { return f.type == static_cast<uint8_t>(MessageType::kHello); }

// Answers the token's hello properly; returns the first request after it (nullopt: none came).
std::optional<Frame> AfterHello(Connection& c) {
  auto f = c.Read();
  if (f && IsHello(*f)) {
    c.Reply(*f, HelloReply());
    f = c.Read();
  }
  return f;
}

// The process's peak resident memory, bytes (VmHWM of /proc/self/status); 0 where unknown.
int64_t PeakRss() {
  std::ifstream in("/proc/self/status");
  std::string line;
  while (std::getline(in, line))
    if (line.rfind("VmHWM:", 0) == 0) return std::atoll(line.c_str() + 6) * 1024;
  return 0;
}

}  // namespace

TEST(ClientOptions, refuses_deadlines_out_of_range_before_connecting) {
  for (double t : {0.0, -1.0, 60.5, 1e9, std::nan("")}) {
    ClientOptions o;
    o.timeout_s = t;
    const std::string why = ExpectCode("bad_request", [&] { Client c("127.0.0.1", 9, {}, {}, o); });
    EXPECT_NE(why.find("timeout_s"), std::string::npos) << why;
  }
  ClientOptions o;
  o.max_reply_bytes = 100;
  ExpectCode("bad_request", [&] { Client c("127.0.0.1", 9, {}, {}, o); });
  EXPECT_EQ(ClientOptions{}.timeout_s, 30);
  EXPECT_EQ(ClientOptions{}.max_reply_bytes, size_t{16} << 20);
}

TEST(ClientDeadline, a_call_the_server_never_answers_is_a_timeout_and_closes_the_connection) {
  std::atomic<bool> client_closed{false};
  std::atomic<int> requests{0};
  HostileServer server([&](Connection& c) {
    if (!AfterHello(c)) return;  // the hello is answered, the stats request never is
    ++requests;
    client_closed = c.HoldUntilClientCloses();
  });
  Client c({server.address()}, {}, "token", Deadline1s());
  const std::string why = Bounded("stats", [&] { return ExpectCode("timeout", [&] { c.Stats(); }); });
  EXPECT_NE(why.find("did not answer within 1 s"), std::string::npos) << why;
  // Closed, not reused: nothing sent on it can be answered by a late reply.
  const std::string later = Bounded("list_maps", [&] { return ExpectCode("connection_lost", [&] { c.ListMaps(); }); });
  EXPECT_NE(later.find("deadline"), std::string::npos) << later;
  for (int i = 0; i < 100 && !client_closed; ++i) std::this_thread::sleep_for(std::chrono::milliseconds(50));
  EXPECT_TRUE(client_closed);
  EXPECT_EQ(requests, 1);
}

TEST(ClientDeadline, answers_to_other_request_ids_do_not_keep_a_call_waiting) {
  HostileServer server([](Connection& c) {
    auto f = AfterHello(c);
    if (!f) return;
    // Stale answers, 20 a second, to ids the client never waits for: none is its answer.
    Frame stale = *f;
    stale.request_id += 1000;
    while (c.Reply(stale, StatsReply().dump())) {
      if (c.stopping()) return;
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
  });
  Client c({server.address()}, {}, "token", Deadline1s());
  Bounded("stats", [&] { ExpectCode("timeout", [&] { c.Stats(); }); });
}

TEST(ClientDeadline, a_reply_trickling_in_one_byte_per_100_ms_is_a_timeout) {
  HostileServer server([](Connection& c) {
    auto f = AfterHello(c);
    if (!f) return;
    Frame reply;
    reply.type = f->type | revisit::proto::kResponseBit;
    reply.request_id = f->request_id;
    reply.header = StatsReply().dump();  // about 400 bytes: 40 s at this pace
    const std::string bytes = revisit::proto::EncodeFrame(reply);
    for (char b : bytes) {
      if (!c.Write(std::string(1, b))) return;
      std::this_thread::sleep_for(std::chrono::milliseconds(100));
    }
  });
  Client c({server.address()}, {}, "token", Deadline1s());
  Bounded("stats", [&] { ExpectCode("timeout", [&] { c.Stats(); }); });
}

TEST(ClientDeadline, without_a_hello_a_server_that_never_answers_is_a_timeout_too) {
  HostileServer server([](Connection& c) { c.HoldUntilClientCloses(); });
  Client c(server.address().host, server.address().port, {}, {}, Deadline1s());
  Bounded("describe", [&] { ExpectCode("timeout", [&] { c.Describe("image"); }); });
}

TEST(ClientDeadline, query_many_times_out_when_no_reply_comes_and_has_the_deadline_for_each_reply) {
  // Answers only the first of the queries in flight, then nothing.
  {
    HostileServer server([](Connection& c) {
      auto f = AfterHello(c);
      if (!f) return;
      c.Reply(*f, QueryReply(1).dump());
      c.HoldUntilClientCloses();
    });
    Client c({server.address()}, {}, "token", Deadline1s());
    Bounded("query_many", [&] {
      ExpectCode("timeout", [&] { c.QueryMany("m", 3, [](size_t) { return std::string("image"); }); });
    });
  }
  // Answers one query every 250 ms, 12 in all (3 s): each within the 2 s deadline, so all are.
  {
    HostileServer server([](Connection& c) {
      auto f = AfterHello(c);
      for (int64_t i = 0; f; ++i) {
        std::this_thread::sleep_for(std::chrono::milliseconds(250));
        if (!c.Reply(*f, QueryReply(i).dump())) return;
        f = c.Read();
      }
    });
    ClientOptions o;
    o.timeout_s = 2;
    Client c({server.address()}, {}, "token", o);
    const auto results = Bounded("query_many", [&] {
      return c.QueryMany(
          "m", 12, [](size_t) { return std::string("image"); }, {}, /*window=*/1);
    });
    ASSERT_EQ(results.size(), 12u);
    for (const auto& r : results) EXPECT_TRUE(r.ok) << r.error_code << " " << r.error_message;
  }
}

TEST(ClientDeadline, a_timeout_with_replicas_moves_the_next_call_to_the_next_server_without_resending) {
  std::atomic<int> a_requests{0}, b_requests{0};
  HostileServer a([&](Connection& c) {
    while (c.Read()) ++a_requests;  // reads every request, answers none
  });
  HostileServer b([&](Connection& c) {
    while (auto f = c.Read()) {
      ++b_requests;
      c.Reply(*f, StatsReply().dump());
    }
  });
  Client c({a.address(), b.address()}, {}, {}, Deadline1s());
  Bounded("stats", [&] { ExpectCode("timeout", [&] { c.Stats(); }); });
  EXPECT_EQ(b_requests, 0);  // the timed-out call is not resent
  const auto stats = Bounded("stats", [&] { return c.Stats(); });
  EXPECT_EQ(stats.model_identity, "ab");
  EXPECT_EQ(c.server(), b.address().ToString());
  EXPECT_EQ(a_requests, 1);
  EXPECT_EQ(b_requests, 1);
}

TEST(ClientReplyLimit, a_reply_announcing_1000_MiB_is_refused_before_its_body_is_read) {
  constexpr uint32_t kBody = 1000u << 20;
  HostileServer server([&](Connection& c) {
    auto f = AfterHello(c);  // announces 32 MiB
    if (!f) return;
    std::string prefix = "RVST";
    prefix += char(1);
    prefix += char(f->type | revisit::proto::kResponseBit);
    prefix += std::string(2, '\0');
    for (uint32_t v : {f->request_id, 2u, kBody})
      for (int shift : {24, 16, 8, 0}) prefix += char((v >> shift) & 0xFF);
    // The header and the first MiB of the body; the rest would follow were it read.
    if (!c.Write(prefix + "{}" + std::string(1u << 20, 'x'))) return;
    c.HoldUntilClientCloses();
  });
  Client c({server.address()}, {}, "token", Deadline1s());
  const int64_t peak_before = PeakRss();
  // protocol_error, not timeout: refused from the frame's first bytes, not read to the deadline.
  const std::string why = Bounded("describe", [&] { return ExpectCode("protocol_error", [&] { c.Describe("x"); }); });
  EXPECT_NE(why.find(std::to_string(kBody)), std::string::npos) << why;  // names the sizes
  EXPECT_NE(why.find(std::to_string((16u << 20) + (32u << 20))), std::string::npos) << why;
  if (peak_before > 0) {
    EXPECT_LT(PeakRss() - peak_before, int64_t{64} << 20);
  }
  Bounded("list_maps", [&] { ExpectCode("connection_lost", [&] { c.ListMaps(); }); });  // closed
}

TEST(ClientReplyLimit, a_hello_raises_the_limit_by_the_server_max_frame_bytes) {
  // A describe reply of 20 MiB (a 5 Mi-float descriptor): more than the 16 MiB taken before a
  // hello, less than 16 MiB plus the 32 MiB the hello announces.
  constexpr int kDim = 5 << 20;
  const std::string body(size_t{kDim} * 4, '\0');
  auto serve = [&](Connection& c) {
    while (auto f = c.Read()) {
      if (IsHello(*f))
        c.Reply(*f, HelloReply());
      else
        c.Reply(*f, nlohmann::json{{"dim", kDim}}.dump(), body);
    }
  };
  HostileServer plain(serve), with_hello(serve);
  Client before(plain.address().host, plain.address().port, {}, {}, Deadline1s());
  const std::string why =
      Bounded("describe", [&] { return ExpectCode("protocol_error", [&] { before.Describe("x"); }); });
  EXPECT_NE(why.find(std::to_string(16u << 20)), std::string::npos) << why;

  ClientOptions o;
  o.timeout_s = 5;
  {
    // The server serves one connection at a time: this one ends before the next comes.
    Client after({with_hello.address()}, {}, "token", o);
    EXPECT_EQ(Bounded("describe", [&] { return after.Describe("x"); }).size(), size_t{kDim});
  }
  Client explicit_hello(with_hello.address().host, with_hello.address().port, {}, {}, o);
  EXPECT_EQ(explicit_hello.Hello().max_frame_bytes, 32 << 20);
  EXPECT_EQ(Bounded("describe", [&] { return explicit_hello.Describe("x"); }).size(), size_t{kDim});
}

// Each malformed reply is protocol_error naming what is wrong; the connection stays usable.
TEST(ClientMalformedReplies, are_protocol_errors_naming_the_field) {
  std::mutex mu;
  std::function<void(Connection&, const Frame&)> next;  // how the next request is answered
  HostileServer server([&](Connection& c) {
    while (auto f = c.Read()) {
      if (IsHello(*f)) {
        c.Reply(*f, HelloReply());
        continue;
      }
      std::lock_guard<std::mutex> lock(mu);
      next(c, *f);
    }
  });
  Client c({server.address()}, {}, "token", Deadline1s());
  auto answer = [&](std::function<void(Connection&, const Frame&)> how) {
    std::lock_guard<std::mutex> lock(mu);
    next = std::move(how);
  };
  auto reply = [&](std::string header, std::string body = {}) {
    answer([header, body](Connection& conn, const Frame& f) { conn.Reply(f, header, body); });
  };
  auto expect = [&](const char* call, const std::function<void()>& fn, const std::string& names) {
    const std::string why = Bounded(call, [&] { return ExpectCode("protocol_error", fn); });
    EXPECT_NE(why.find(names), std::string::npos) << call << ": " << why;
  };
  auto query = [&] { c.Query("m", "image"); };

  // Error frames.
  answer([](Connection& conn, const Frame& f) { conn.Error(f, "[]"); });
  expect("query", query, "error reply from the server: its header is not a JSON object");
  answer([](Connection& conn, const Frame& f) { conn.Error(f, R"({"code": 5, "message": "x"})"); });
  expect("query", query, "'code' is not a string");
  answer([](Connection& conn, const Frame& f) { conn.Error(f, R"({"code": "bad_image"})"); });
  expect("query", query, "'message' is missing");

  // Headers that are not JSON objects, or nest too deep.
  reply("{\"candidates\": [");
  expect("query", query, "query reply from the server: its header is not JSON");
  reply("[1, 2]");
  expect("query", query, "its header is not a JSON object");
  reply("\"text\"");
  expect("query", query, "its header is not a JSON object");
  reply("\xff\xfe");
  expect("query", query, "its header is not JSON");
  reply(R"({"candidates": [{"meta": )" + std::string(100000, '[') + std::string(100000, ']') + "}]}");
  expect("query", query, "nests deeper than 64 levels");
  reply(std::string(200000, '['));  // not even closed: refused before parsing
  expect("query", query, "nests deeper than 64 levels");

  // Query candidates.
  nlohmann::json q = QueryReply(7);
  q["candidates"][0]["place_id"] = "seven";
  reply(q.dump());
  expect("query", query, "'candidates[0].place_id' is not an integer");
  q = QueryReply(7);
  q["candidates"] = 5;
  reply(q.dump());
  expect("query", query, "'candidates' is not an array");
  q = QueryReply(7);
  q.erase("candidates");
  reply(q.dump());
  expect("query", query, "'candidates' is missing");
  q = QueryReply(7);
  q["candidates"][0]["distance"] = 1e300;
  reply(q.dump());
  expect("query", query, "'candidates[0].distance' is out of range");
  q = QueryReply(7);
  q["candidates"][0]["meta"] = "pose";
  reply(q.dump());
  expect("query", query, "'candidates[0].meta' is not an object");
  q = QueryReply(7);
  q["candidates"].push_back(5);
  reply(q.dump());
  expect("query", query, "'candidates[1]' is not an object");
  q = QueryReply(7);
  q["reranked"] = "yes";
  reply(q.dump());
  expect("query", query, "'reranked' is not a boolean");
  // A reply of another message type than the request's.
  answer([](Connection& conn, const Frame& f) {
    conn.Reply(f, QueryReply(7).dump(), {}, static_cast<uint8_t>(MessageType::kStats) | revisit::proto::kResponseBit);
  });
  expect("query", query, "answers a query request");

  // Sequence replies: the candidates and the descriptors of the frames.
  const std::vector<revisit::client::SequenceFrame> frames = {{"image", {}, {}}, {"image", {}, {}}};
  auto sequence = [&] { c.QuerySequence("m", frames); };
  nlohmann::json cand = Place(3);
  cand["distance"] = 0.5;
  cand["sequence_score"] = -1.5;
  cand["velocity"] = 1.0;
  cand["frames_matched"] = 2;
  const nlohmann::json seq = {
      {"map", "m"}, {"frames", 2}, {"dim", 128}, {"velocity", {0.5, 2.0}}, {"candidates", {cand}}};
  const std::string two(2 * 128 * 4, '\0');
  nlohmann::json s = seq;
  s["candidates"][0].erase("sequence_score");
  reply(s.dump(), two);
  expect("query_sequence", sequence, "'candidates[0].sequence_score' is missing");
  s = seq;
  s["candidates"][0]["frames_matched"] = 2.5;
  reply(s.dump(), two);
  expect("query_sequence", sequence, "'candidates[0].frames_matched' is not an integer");
  s = seq;
  s["dim"] = "128";
  reply(s.dump(), two);
  expect("query_sequence", sequence, "'dim' is not an integer");
  reply(seq.dump(), std::string(128 * 4, '\0'));  // one descriptor for two frames
  expect("query_sequence", sequence, "one descriptor of 'dim' 128 floats per frame");
  reply(seq.dump(), two);
  const auto ok = Bounded("query_sequence", [&] { return c.QuerySequence("m", frames); });
  ASSERT_EQ(ok.candidates.size(), 1u);
  EXPECT_EQ(ok.candidates[0].frames_matched, 2);
  EXPECT_EQ(ok.descriptors.size(), 2u);

  // The other typed replies.
  nlohmann::json st = StatsReply();
  st["uptime_s"] = "long";
  reply(st.dump());
  expect("stats", [&] { c.Stats(); }, "'uptime_s' is not a number");
  reply(R"({"dim": "128"})", std::string(512, '\0'));
  expect("describe", [&] { c.Describe("x"); }, "'dim' is not an integer");
  reply(R"({"dim": 128})", std::string(511, '\0'));
  expect("describe", [&] { c.Describe("x"); }, "not one descriptor of 'dim' 128 floats");
  reply(R"({"map": "m", "started": true, "total": "x"})");
  expect("redescribe_map", [&] { c.RedescribeMap("m"); }, "'total' is not an integer");
  reply(R"({"map": "m", "traversal": "t", "deleted": null})");
  expect("delete_places", [&] { c.DeletePlaces("m", "t"); }, "'deleted' is missing");
  nlohmann::json up = Place(1);
  up["place_id"] = "seven";
  up["duplicate"] = false;
  reply(up.dump());
  revisit::client::PlaceUpload place;
  place.traversal = "t";
  place.name = "n";
  place.image = "x";
  expect("upload", [&] { c.Upload("m", place); }, "'place_id'");
  reply(R"({"maps": {"name": "m"}})");
  expect("list_maps", [&] { c.ListMaps(); }, "'maps' is not an array");

  // The connection is still in step after all of them.
  reply(QueryReply(9).dump());
  const auto hits = Bounded("query", [&] { return c.Query("m", "image"); });
  ASSERT_EQ(hits.size(), 1u);
  EXPECT_EQ(hits[0].place_id, 9);

  // Broken framing cannot be followed: protocol_error, and the connection is closed.
  answer([](Connection& conn, const Frame&) { conn.Write("XVST" + std::string(16, '\0')); });
  expect("query", query, "bad frame from server");
  Bounded("query", [&] { ExpectCode("connection_lost", query); });
}

// Described frames (a descriptor and its second stage) go out as the server returned them, and the
// confidence, fused_frames and "returned" of the replies are taken strictly.
TEST(ClientSequence, sends_described_frames_and_takes_confidence_and_returned_frames_strictly) {
  using revisit::proto::EncodeDescriptor;
  std::mutex mu;
  std::vector<Frame> requests;                  // every request after hello
  std::function<std::pair<std::string, std::string>(const Frame&)> answer;  // header and body
  HostileServer server([&](Connection& c) {
    while (auto f = c.Read()) {
      if (IsHello(*f)) {
        c.Reply(*f, HelloReply());
        continue;
      }
      std::lock_guard<std::mutex> lock(mu);
      requests.push_back(*f);
      const auto [header, body] = answer(*f);
      c.Reply(*f, header, body);
    }
  });
  auto reply = [&](nlohmann::json header, std::string body) {
    std::lock_guard<std::mutex> lock(mu);
    answer = [header, body](const Frame&) { return std::pair{header.dump(), body}; };
  };
  auto last_request = [&] {
    std::lock_guard<std::mutex> lock(mu);
    return requests.back();
  };
  Client c({server.address()}, {}, "token", Deadline1s());
  auto descriptor = [](float v) { return std::vector<float>(128, v); };
  nlohmann::json cand = Place(3);
  cand["distance"] = 0.5;
  cand["sequence_score"] = -1.5;
  cand["velocity"] = 1.0;
  cand["frames_matched"] = 2;
  nlohmann::json second = cand;
  second["place_id"] = 4;
  // Two frames back: the first described (16 bytes of second stage), the second a plain descriptor.
  const std::string stage(16, 's');
  const nlohmann::json seq = {{"map", "m"},
                              {"frames", 2},
                              {"dim", 128},
                              {"velocity", {0.5, 2.0}},
                              {"fused_frames", 1},
                              {"confidence", 0.75},
                              {"accept", false},
                              {"candidates", {cand, second}},
                              {"returned",
                               {{{"type", "described"}, {"bytes", 512 + 16}, {"second_stage_bytes", 16}},
                                {{"type", "descriptor"}, {"bytes", 512}}}}};
  const std::string body = EncodeDescriptor(descriptor(1)) + stage + EncodeDescriptor(descriptor(2));
  reply(seq, body);
  revisit::client::SequenceFrame image, described;
  image.image = "img1";
  described.descriptor = descriptor(0.5f);
  described.second_stage = std::string(10, 'x');
  const auto r = Bounded("query_sequence", [&] { return c.QuerySequence("m", {image, described}); });
  // The request: the second stages asked for, the described frame laid out as one.
  const Frame sent = last_request();
  const auto h = nlohmann::json::parse(sent.header);
  EXPECT_EQ(h["second_stage"], true);
  EXPECT_EQ(h["frames"], nlohmann::json::parse(R"([{"type": "image", "bytes": 4},
      {"type": "described", "bytes": 522, "second_stage_bytes": 10}])"));
  EXPECT_EQ(sent.body, "img1" + EncodeDescriptor(descriptor(0.5f)) + std::string(10, 'x'));
  // The reply.
  ASSERT_EQ(r.descriptors.size(), 2u);
  EXPECT_EQ(r.descriptors[0], descriptor(1));
  EXPECT_EQ(r.descriptors[1], descriptor(2));
  EXPECT_EQ(r.second_stages, (std::vector<std::string>{stage, ""}));
  EXPECT_EQ(r.fused_frames, 1);
  EXPECT_EQ(r.confidence, std::optional<float>(0.75f));
  EXPECT_FALSE(r.accept);
  ASSERT_EQ(r.candidates.size(), 2u);
  EXPECT_EQ(r.candidates[0].confidence, std::optional<float>(0.75f));  // the answer's, on its best candidate
  EXPECT_FALSE(r.candidates[1].confidence.has_value());
  // A reply without them (a server older than confidence and described frames).
  nlohmann::json old = seq;
  for (const char* key : {"fused_frames", "confidence", "accept", "returned"}) old.erase(key);
  reply(old, EncodeDescriptor(descriptor(1)) + EncodeDescriptor(descriptor(2)));
  const auto o = Bounded("query_sequence", [&] { return c.QuerySequence("m", {image, image}); });
  EXPECT_EQ(o.second_stages, (std::vector<std::string>{"", ""}));
  EXPECT_EQ(o.fused_frames, 0);
  EXPECT_FALSE(o.confidence.has_value());
  EXPECT_FALSE(o.candidates[0].confidence.has_value());

  // Malformed: each is a protocol_error naming what is wrong.
  auto expect = [&](const nlohmann::json& header, const std::string& b, const std::string& names) {
    reply(header, b);
    const std::string why = Bounded("query_sequence", [&] {
      return ExpectCode("protocol_error", [&] { c.QuerySequence("m", {image, image}); });
    });
    EXPECT_NE(why.find(names), std::string::npos) << header.dump() << ": " << why;
  };
  nlohmann::json bad = seq;
  bad["returned"].push_back({{"type", "descriptor"}, {"bytes", 512}});
  expect(bad, body, "'returned' lists 3 frames, not the 2 of 'frames'");
  bad = seq;
  bad["returned"][1]["bytes"] = 511;
  expect(bad, body, "'returned[1].bytes' is 511");
  bad = seq;
  bad["returned"][0]["bytes"] = 512 + 15;
  expect(bad, body, "'returned[0].bytes'");
  bad = seq;
  bad["returned"][1]["type"] = "image";
  expect(bad, body, "'returned[1].type' is \"image\"");
  bad = seq;
  bad["returned"][0]["second_stage_bytes"] = 0;
  expect(bad, body, "'returned[0].second_stage_bytes' is not 1 or more");
  bad = seq;
  bad["returned"][0].erase("second_stage_bytes");
  expect(bad, body, "'returned[0].second_stage_bytes' is missing");
  bad = seq;
  bad["returned"] = {{"type", "descriptor"}};
  expect(bad, body, "'returned' is not an array");
  expect(seq, body + "x", "is longer than the frames 'returned' lists");
  expect(seq, body.substr(0, body.size() - 4), "ends before the frames 'returned' lists");
  bad = seq;
  bad["fused_frames"] = 3;
  expect(bad, body, "'fused_frames' is not 0 .. 2");
  bad = seq;
  bad["fused_frames"] = 1.0;
  expect(bad, body, "'fused_frames' is not an integer");
  bad = seq;
  bad["confidence"] = 1.5;
  expect(bad, body, "'confidence' is not a probability (0..1)");
  bad = seq;
  bad["confidence"] = "high";
  expect(bad, body, "'confidence' is not a number");
  bad = seq;
  bad.erase("confidence");
  expect(bad, body, "'confidence' is missing");
  bad = seq;
  bad.erase("accept");
  expect(bad, body, "'accept' is missing");
  bad = seq;
  bad["accept"] = 1;
  expect(bad, body, "'accept' is not a boolean");

  // A query's confidence: on its first candidate; malformed ones are errors too.
  nlohmann::json q = QueryReply(7);
  q["reranked"] = true;
  q["candidates"].push_back(QueryReply(8)["candidates"][0]);
  q["confidence"] = 0.96;
  q["accept"] = true;
  reply(q, "");
  const auto hits = Bounded("query", [&] { return c.Query("m", "image"); });
  ASSERT_EQ(hits.size(), 2u);
  EXPECT_EQ(hits[0].confidence, std::optional<float>(0.96f));
  EXPECT_TRUE(hits[0].accept);
  EXPECT_FALSE(hits[1].confidence.has_value());
  EXPECT_FALSE(hits[1].accept);
  for (const auto& [key, value, names] :
       std::vector<std::tuple<const char*, nlohmann::json, std::string>>{{"confidence", -0.1, "is not a probability"},
                                                                         {"confidence", nullptr, "'confidence' is missing"},
                                                                         {"accept", "yes", "'accept' is not a boolean"}}) {
    nlohmann::json b = q;
    b[key] = value;
    reply(b, "");
    const std::string why =
        Bounded("query", [&] { return ExpectCode("protocol_error", [&] { c.Query("m", "image"); }); });
    EXPECT_NE(why.find(names), std::string::npos) << why;
  }

  // A SequenceWindow sends each earlier frame back as the reply returned it: its descriptor and
  // second stage. This server returns push k's frame as descriptor k and a second stage of 16 x 'a' + k.
  int push = 0;
  {
    std::lock_guard<std::mutex> lock(mu);
    answer = [&, cand](const Frame& f) {
      const size_t n = nlohmann::json::parse(f.header)["frames"].size();
      nlohmann::json returned = nlohmann::json::array();
      std::string b;
      for (size_t i = 0; i < n; ++i) {
        returned.push_back({{"type", "described"}, {"bytes", 512 + 16}, {"second_stage_bytes", 16}});
        b += EncodeDescriptor(descriptor(static_cast<float>(push))) + std::string(16, static_cast<char>('a' + push));
      }
      ++push;
      return std::pair{nlohmann::json{{"map", "m"},
                                      {"frames", n},
                                      {"dim", 128},
                                      {"velocity", {0.5, 2.0}},
                                      {"fused_frames", n},
                                      {"confidence", 0.5},
                                      {"accept", false},
                                      {"candidates", {cand}},
                                      {"returned", returned}}
                           .dump(),
                       b};
    };
  }
  revisit::client::SequenceWindow w(c, "m", 3);
  for (const char* img : {"i0", "i1", "i2", "i3"}) Bounded("push", [&] { return w.Push(img); });
  EXPECT_EQ(w.size(), 2u);
  EXPECT_EQ(w.last().fused_frames, 3);
  EXPECT_EQ(w.last().confidence, std::optional<float>(0.5f));
  const Frame fourth = last_request();
  EXPECT_EQ(nlohmann::json::parse(fourth.header)["frames"], nlohmann::json::parse(R"([
      {"type": "described", "bytes": 528, "second_stage_bytes": 16},
      {"type": "described", "bytes": 528, "second_stage_bytes": 16}, {"type": "image", "bytes": 2}])"));
  EXPECT_EQ(fourth.body, EncodeDescriptor(descriptor(1)) + std::string(16, 'b') + EncodeDescriptor(descriptor(2)) +
                             std::string(16, 'c') + "i3");
  // A descriptor pushed with its second stage goes as described too; without, as a plain descriptor.
  Bounded("push", [&] { return w.PushDescriptor(descriptor(9), std::string(16, 'z')); });
  Bounded("push", [&] { return w.PushDescriptor(descriptor(8)); });
  const auto frames = nlohmann::json::parse(last_request().header)["frames"];
  EXPECT_EQ(frames.back(), nlohmann::json::parse(R"({"type": "descriptor", "bytes": 512})"));
  EXPECT_EQ(frames[1], nlohmann::json::parse(R"({"type": "described", "bytes": 528, "second_stage_bytes": 16})"));
}

TEST(ClientQueryMany, a_malformed_or_failed_reply_is_that_query_failure_alone) {
  // Query 1 of 3 gets a malformed reply (or a malformed error frame, or a real error); queries
  // 0 and 2 are answered, in reverse order.
  for (const std::string bad : {"malformed", "malformed_error", "error"}) {
    SCOPED_TRACE(bad);
    HostileServer server([&](Connection& c) {
      std::vector<Frame> queries;
      while (queries.size() < 3) {
        auto f = c.Read();
        if (!f) return;
        if (IsHello(*f))
          c.Reply(*f, HelloReply());
        else
          queries.push_back(std::move(*f));
      }
      c.Reply(queries[2], QueryReply(2).dump());
      if (bad == "malformed") {
        nlohmann::json q = QueryReply(1);
        q["candidates"] = 5;
        c.Reply(queries[1], q.dump());
      } else if (bad == "malformed_error") {
        c.Error(queries[1], "[]");
      } else {
        c.Error(queries[1], R"({"code": "bad_image", "message": "does not decode"})");
      }
      c.Reply(queries[0], QueryReply(0).dump());
      while (auto f = c.Read()) c.Reply(*f, QueryReply(9).dump());
    });
    Client c({server.address()}, {}, "token", Deadline1s());
    const auto r =
        Bounded("query_many", [&] { return c.QueryMany("m", 3, [](size_t) { return std::string("image"); }); });
    ASSERT_EQ(r.size(), 3u);
    EXPECT_TRUE(r[0].ok) << r[0].error_message;
    EXPECT_TRUE(r[2].ok) << r[2].error_message;
    ASSERT_EQ(r[0].candidates.size(), 1u);
    EXPECT_EQ(r[0].candidates[0].place_id, 0);
    ASSERT_EQ(r[2].candidates.size(), 1u);
    EXPECT_EQ(r[2].candidates[0].place_id, 2);
    EXPECT_FALSE(r[1].ok);
    if (bad == "error") {
      EXPECT_EQ(r[1].error_code, "bad_image");
    } else {
      EXPECT_EQ(r[1].error_code, "protocol_error");
      EXPECT_NE(r[1].error_message.find(bad == "malformed" ? "'candidates'" : "not a JSON object"), std::string::npos)
          << r[1].error_message;
    }
    // The connection stays usable.
    EXPECT_EQ(Bounded("query", [&] { return c.Query("m", "image"); }).at(0).place_id, 9);
  }
}

TEST(ClientUploadMany, a_malformed_reply_is_that_place_failure_alone) {
  HostileServer server([](Connection& c) {
    for (int i = 0; auto f = c.Read(); ++i) {
      nlohmann::json up = Place(i);
      up["duplicate"] = false;
      if (i == 1) up["seq"] = "one";
      c.Reply(*f, up.dump());
    }
  });
  Client c(server.address().host, server.address().port, {}, {}, Deadline1s());
  std::vector<revisit::client::UploadResult> results(3);
  Bounded("upload_many", [&] {
    c.UploadMany(
        "m", 3,
        [](size_t i) {
          revisit::client::PlaceUpload p;
          p.traversal = "t";
          p.name = "n";
          p.seq = static_cast<int64_t>(i);
          p.image = "x";
          return p;
        },
        [&](size_t i, const revisit::client::UploadResult& r) { results[i] = r; }, /*window=*/1);
  });
  EXPECT_TRUE(results[0].ok);
  EXPECT_FALSE(results[1].ok);
  EXPECT_EQ(results[1].error_code, "protocol_error");
  EXPECT_NE(results[1].error_message.find("'seq'"), std::string::npos) << results[1].error_message;
  EXPECT_TRUE(results[2].ok);
}

// The CLI's --timeout: shown in --help, checked, and a server that never answers ends the command.
TEST(ClientCli, timeout_flag_ends_a_command_the_server_never_answers) {
  auto run = [](const std::string& args, int* status) {
    FILE* out = popen((std::string(REVISIT_CLI) + " " + args + " 2>&1").c_str(), "r");
    std::string text;
    char buf[4096];
    while (out && std::fgets(buf, sizeof buf, out)) text += buf;
    *status = out ? pclose(out) : -1;
    return text;
  };
  int status = 0;
  const std::string help = run("--help", &status);
  EXPECT_EQ(status, 0);
  EXPECT_NE(help.find("--timeout"), std::string::npos) << help;
  run("--timeout 61 stats", &status);
  EXPECT_NE(status, 0);

  HostileServer server([](Connection& c) { c.HoldUntilClientCloses(); });
  const std::string out = Bounded("revisit stats", [&] {
    return run("--server " + server.address().ToString() + " --timeout 1 stats", &status);
  });
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 1) << status << " " << out;
  EXPECT_NE(out.find("error: timeout"), std::string::npos) << out;
}
