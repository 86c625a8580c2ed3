// Protocol codec: round trips and every kind of malformed input.
#include <random>

#include <gtest/gtest.h>

#include "proto/address.h"
#include "proto/frame.h"
#include "proto/messages.h"

using namespace revisit::proto;

namespace {
Frame Sample(uint8_t type, uint32_t id, std::string header, std::string body) {
  Frame f;
  f.type = type;
  f.request_id = id;
  f.header = std::move(header);
  f.body = std::move(body);
  return f;
}
void ExpectSame(const Frame& a, const Frame& b) {
  EXPECT_EQ(a.type, b.type);
  EXPECT_EQ(a.flags, b.flags);
  EXPECT_EQ(a.request_id, b.request_id);
  EXPECT_EQ(a.header, b.header);
  EXPECT_EQ(a.body, b.body);
}
}  // namespace

TEST(Frame, round_trips_every_message_type) {
  const MessageType types[] = {MessageType::kHello,   MessageType::kCreateMap, MessageType::kListMaps,
                               MessageType::kMapInfo, MessageType::kDeleteMap, MessageType::kUpload,
                               MessageType::kQuery,   MessageType::kDescribe,  MessageType::kStats,
                               MessageType::kError};
  uint32_t id = 1;
  for (MessageType t : types) {
    for (uint8_t bit : {uint8_t(0), kResponseBit}) {
      Frame f =
          Sample(uint8_t(t) | bit, id++ * 0x01010101u, R"({"map":"campus","k":10})", std::string("\0\xff\x01", 3));
      std::string bytes = EncodeFrame(f);
      DecodeResult r = DecodeFrame(bytes.data(), bytes.size());
      ASSERT_EQ(r.status, DecodeStatus::kFrame) << MessageName(f.type);
      EXPECT_EQ(r.consumed, bytes.size());
      ExpectSame(r.frame, f);
      EXPECT_NE(std::string(MessageName(f.type)), "unknown");
    }
  }
}

TEST(Frame, header_is_big_endian) {
  std::string bytes = EncodeFrame(Sample(7, 0x01020304, "{}", "abc"));
  ASSERT_EQ(bytes.size(), kFrameHeaderSize + 2 + 3);
  EXPECT_EQ(bytes.substr(0, 4), "RVST");
  EXPECT_EQ(uint8_t(bytes[4]), kVersion);
  EXPECT_EQ(uint8_t(bytes[5]), 7);
  EXPECT_EQ(uint8_t(bytes[8]), 1);
  EXPECT_EQ(uint8_t(bytes[11]), 4);
  EXPECT_EQ(uint8_t(bytes[15]), 2);
  EXPECT_EQ(uint8_t(bytes[19]), 3);
}

TEST(Frame, truncated_input_needs_more_at_every_length) {
  std::string bytes = EncodeFrame(Sample(6, 9, R"({"map":"m"})", std::string(1000, 'x')));
  for (size_t n = 0; n < bytes.size(); ++n) {
    DecodeResult r = DecodeFrame(bytes.data(), n);
    ASSERT_EQ(r.status, DecodeStatus::kNeedMore) << "prefix of " << n << " bytes";
  }
}

TEST(FrameDecoder, split_at_every_byte_gives_the_same_frames) {
  std::string stream;
  std::vector<Frame> frames;
  for (uint32_t i = 0; i < 3; ++i) {
    frames.push_back(Sample(7, i + 1, R"({"k":)" + std::to_string(i) + "}", std::string(i * 7, char('a' + i))));
    stream += EncodeFrame(frames.back());
  }
  for (size_t split = 0; split <= stream.size(); ++split) {
    FrameDecoder d;
    std::vector<Frame> got;
    d.Append(stream.data(), split);
    for (DecodeResult r; (r = d.Next()).status == DecodeStatus::kFrame;) got.push_back(r.frame);
    d.Append(stream.data() + split, stream.size() - split);
    for (DecodeResult r; (r = d.Next()).status == DecodeStatus::kFrame;) got.push_back(r.frame);
    ASSERT_EQ(got.size(), frames.size()) << "split at " << split;
    for (size_t i = 0; i < frames.size(); ++i) ExpectSame(got[i], frames[i]);
    EXPECT_EQ(d.buffered(), 0u);
  }
}

TEST(FrameDecoder, byte_by_byte_feeding) {
  std::string bytes = EncodeFrame(Sample(8, 42, "", std::string(300, 'z')));
  FrameDecoder d;
  int frames = 0;
  for (char c : bytes) {
    d.Append(&c, 1);
    DecodeResult r = d.Next();
    ASSERT_NE(r.status, DecodeStatus::kError);
    if (r.status == DecodeStatus::kFrame) ++frames;
  }
  EXPECT_EQ(frames, 1);
}

TEST(Frame, rejects_wrong_magic_at_first_byte) {
  const char garbage[] = "GET / HTTP/1.1\r\n";
  DecodeResult r = DecodeFrame(garbage, 1);
  EXPECT_EQ(r.status, DecodeStatus::kError);
  EXPECT_EQ(r.error_code, "bad_magic");
}

TEST(Frame, rejects_unknown_version) {
  std::string bytes = EncodeFrame(Sample(1, 1, "{}", ""));
  bytes[4] = 9;
  DecodeResult r = DecodeFrame(bytes.data(), bytes.size());
  EXPECT_EQ(r.status, DecodeStatus::kError);
  EXPECT_EQ(r.error_code, "unsupported_version");
}

TEST(Frame, rejects_frame_longer_than_limit_before_its_body_arrives) {
  Frame f = Sample(6, 77, "{}", std::string(2000, 'b'));
  std::string bytes = EncodeFrame(f);
  DecodeResult r = DecodeFrame(bytes.data(), kFrameHeaderSize, /*max_frame_bytes=*/1024);
  EXPECT_EQ(r.status, DecodeStatus::kError);
  EXPECT_EQ(r.error_code, "frame_too_large");
  EXPECT_EQ(r.request_id, 77u);
  // Lengths near 4 GiB must not overflow the check.
  std::string huge = bytes.substr(0, kFrameHeaderSize);
  for (int i = 12; i < 20; ++i) huge[i] = char(0xff);
  EXPECT_EQ(DecodeFrame(huge.data(), huge.size()).error_code, "frame_too_large");
}

TEST(FrameDecoder, stays_failed_after_garbage) {
  FrameDecoder d;
  std::mt19937 rng(3);
  std::string junk(256, '\0');
  for (auto& c : junk) c = char(rng());
  junk[0] = 'X';
  d.Append(junk.data(), junk.size());
  EXPECT_EQ(d.Next().status, DecodeStatus::kError);
  std::string good = EncodeFrame(Sample(1, 1, "{}", ""));
  d.Append(good.data(), good.size());
  EXPECT_EQ(d.Next().status, DecodeStatus::kError);
}

TEST(FrameDecoder, random_garbage_never_crashes) {
  std::mt19937 rng(11);
  for (int trial = 0; trial < 2000; ++trial) {
    std::string junk(rng() % 64, '\0');
    for (auto& c : junk) c = char(rng());
    if (trial % 2 && junk.size() >= 5) std::memcpy(junk.data(), "RVST\x01", 5);  // valid prefix, random rest
    DecodeResult r = DecodeFrame(junk.data(), junk.size(), 4096);
    if (r.status == DecodeStatus::kFrame) {
      EXPECT_LE(r.consumed, junk.size());
    }
  }
}

TEST(Messages, header_must_be_a_json_object) {
  Frame f = Sample(7, 1, "{not json", "");
  ASSERT_FALSE(ParseHeader(f).ok());
  EXPECT_EQ(ParseHeader(f).error().code, "bad_request");
  f.header = "[1,2]";
  EXPECT_FALSE(ParseHeader(f).ok());
  f.header = "";
  ASSERT_TRUE(ParseHeader(f).ok());
  EXPECT_EQ(*ParseHeader(f), nlohmann::json::object());
  f.header = R"({"map":"a"})";
  EXPECT_EQ((*ParseHeader(f))["map"], "a");
  EXPECT_THROW(ParseHeader(Sample(7, 1, "[", "")).value(), std::logic_error);  // no value to take
}

TEST(Messages, descriptor_body_is_little_endian_float32) {
  std::vector<float> d = {1.0f, -2.5f, 0.0f, 3.25e-7f};
  std::string body = EncodeDescriptor(d);
  ASSERT_EQ(body.size(), 16u);
  EXPECT_EQ(uint8_t(body[3]), 0x3f);  // 1.0f = 0x3f800000, LE
  EXPECT_EQ(uint8_t(body[2]), 0x80);
  std::vector<float> back;
  ASSERT_TRUE(DecodeDescriptor(body, &back));
  EXPECT_EQ(back, d);
  EXPECT_FALSE(DecodeDescriptor(std::string(5, '\0'), &back));
}

TEST(Messages, error_and_response_frames) {
  Frame req = Sample(uint8_t(MessageType::kQuery), 5, "{}", "");
  Frame resp = MakeResponse(req.type, req.request_id, {{"ok", true}});
  EXPECT_EQ(resp.type, uint8_t(MessageType::kQuery) | kResponseBit);
  EXPECT_EQ(resp.request_id, 5u);
  Frame err = MakeError(5, errc::kUnknownMap, "no map named 'x'");
  EXPECT_EQ(err.type, uint8_t(MessageType::kError));
  EXPECT_EQ(nlohmann::json::parse(err.header)["code"], "unknown_map");
}

TEST(Messages, names) {
  EXPECT_TRUE(IsValidName("campus_day-1.v2"));
  EXPECT_FALSE(IsValidName(""));
  EXPECT_FALSE(IsValidName("-x"));
  EXPECT_FALSE(IsValidName("a b"));
  EXPECT_FALSE(IsValidName(std::string(65, 'a')));
}

TEST(Address, host_port_with_brackets_defaults_and_bad_ports) {
  std::string host;
  uint16_t port = 0;
  ASSERT_TRUE(revisit::proto::ParseAddress("robot-hub:7000", std::nullopt, false, &host, &port));
  EXPECT_EQ(host, "robot-hub");
  EXPECT_EQ(port, 7000);
  ASSERT_TRUE(revisit::proto::ParseAddress("[::1]:7878", std::nullopt, false, &host, &port));
  EXPECT_EQ(host, "::1");
  ASSERT_TRUE(revisit::proto::ParseAddress("[fe80::1]", uint16_t{7878}, false, &host, &port));
  EXPECT_EQ(host, "fe80::1");
  EXPECT_EQ(port, 7878);
  ASSERT_TRUE(revisit::proto::ParseAddress("0.0.0.0:0", std::nullopt, true, &host, &port));
  EXPECT_EQ(port, 0);
  EXPECT_FALSE(revisit::proto::ParseAddress("0.0.0.0:0", std::nullopt, false, &host, &port));
  EXPECT_FALSE(revisit::proto::ParseAddress("hub", std::nullopt, true, &host, &port));  // port needed
  EXPECT_FALSE(revisit::proto::ParseAddress("hub:", uint16_t{7878}, false, &host, &port));
  EXPECT_FALSE(revisit::proto::ParseAddress(":7878", std::nullopt, false, &host, &port));
  EXPECT_FALSE(revisit::proto::ParseAddress("hub:65536", std::nullopt, false, &host, &port));
  EXPECT_FALSE(revisit::proto::ParseAddress("hub:78x", std::nullopt, false, &host, &port));
  EXPECT_FALSE(revisit::proto::ParseAddress("hub:-1", std::nullopt, false, &host, &port));
  EXPECT_FALSE(revisit::proto::ParseAddress("::1", uint16_t{7878}, false, &host, &port));  // brackets needed
  EXPECT_FALSE(revisit::proto::ParseAddress("fe80::1:7878", std::nullopt, false, &host, &port));
  EXPECT_FALSE(revisit::proto::ParseAddress("[::1:7878", std::nullopt, false, &host, &port));
}
