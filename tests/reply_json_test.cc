// The wire model's replies (proto/replies.h, proto/reply_json.h): every reply round-trips,
// FromJson refuses what does not fit and names the field, older servers' replies read with
// their defaults, and PROTOCOL.md documents every field ToJson writes.
#include <fstream>
#include <functional>
#include <limits>
#include <set>
#include <sstream>
#include <string>

#include <gtest/gtest.h>

#include "proto/reply_json.h"

using namespace revisit::proto;
using nlohmann::json;

namespace {

Place SamplePlace(int64_t id) {
  Place p;
  p.place_id = id;
  p.traversal = "day";
  p.seq = 40 + id;
  p.name = "img" + std::to_string(id) + ".jpg";
  p.meta = R"({"x":1.5,"y":-2.0,"note":"a"})";
  if (id % 2) p.timestamp = 1.7e9 + id;
  return p;
}

// One fully populated sample of every reply (every optional field present).
HelloReply SampleHello() { return {"revisitd", "1.2.3", 1, "token", 64 << 20, {"ab12", "mobilenet_v2", 128, 160, 120}}; }

MapInfoReply SampleMapInfo() {
  MapInfoReply r;
  r.name = "campus";
  r.places = 7;
  r.created_at = 1.75e9;
  r.traversals = {{"day", 4, 0, 3}, {"night", 3, 10, 12}};
  r.model = {"ab12", 128, true};
  r.images = {true, 7, 12345};
  r.redescribe = RedescribeProgress{"running", 2, 7};
  r.rerank = {7, 7680, 7688};
  r.index = {"flann_kdtree_forest", 4, 256, 7, "loaded", true};
  return r;
}

StatsReply SampleStats() {
  StatsReply s;
  s.requests = {{"query", 10}, {"upload", 3}};
  s.errors = {{"bad_image", 1}};
  s.uptime_s = 12.5;
  s.connections = {2, 9};
  s.inflight = 1;
  s.buffered_request_bytes = 100;
  s.queued_reply_bytes = 50;
  s.rss_bytes = 1 << 28;
  s.inference = {13, 5, 2.6, 0, 1, 0, 2, "xnnpack", 16};
  s.maps = 2;
  s.model_identity = "ab12";
  return s;
}

QueryReply SampleQuery() {
  QueryReply q;
  q.map = "campus";
  q.reranked = true;
  q.candidates = {{SamplePlace(1), 0.25f, -4.5f}, {SamplePlace(2), 0.5f, -1.0f}};
  q.confidence = Confidence{0.97f, true};
  return q;
}

QuerySequenceReply SampleSequence() {
  QuerySequenceReply q;
  q.map = "campus";
  q.frames = 3;
  q.dim = 128;
  q.min_velocity = 0.5;
  q.max_velocity = 2;
  q.fused_frames = 2;
  q.candidates = {{SamplePlace(3), 0.3f, -2.5f, 1.25f, 3}};
  q.returned = {{512 + 7688, 7688}, {512, 0}, {512 + 7688, 7688}};
  q.confidence = Confidence{0.5f, false};
  return q;
}

// Every reply type: its name, its sample as JSON, and FromJson then ToJson again of some JSON.
struct Kind {
  std::string message;  // the PROTOCOL.md section that documents it
  json sample;
  std::function<Parsed<json>(const json&)> again;
};

template <typename Reply>
Kind MakeKind(std::string message, const Reply& sample) {
  return {std::move(message), ToJson(sample), [](const json& j) -> Parsed<json> {
            auto r = FromJson<Reply>(j);
            if (!r.ok()) return r.error();
            return ToJson(*r);
          }};
}

std::vector<Kind> Kinds() {
  return {MakeKind("hello", SampleHello()),
          MakeKind("create_map", CreateMapReply{"campus"}),
          MakeKind("list_maps", ListMapsReply{{{"a", 3, 1, true}, {"b", 0, 0, false}}}),
          MakeKind("map_info", SampleMapInfo()),
          MakeKind("delete_map", DeleteMapReply{"campus"}),
          MakeKind("upload", UploadReply{SamplePlace(5), true}),
          MakeKind("query", SampleQuery()),
          MakeKind("describe", DescribeReply{128}),
          MakeKind("stats", SampleStats()),
          MakeKind("delete_places", DeletePlacesReply{"campus", "day", 4}),
          MakeKind("redescribe_map", RedescribeMapReply{"campus", 12}),
          MakeKind("query_sequence", SampleSequence())};
}

std::string Why(const Parsed<json>& p) { return p.ok() ? std::string("ok") : p.error().code + ": " + p.error().message; }

}  // namespace

TEST(ReplyJson, every_reply_round_trips) {
  for (const Kind& k : Kinds()) {
    const Parsed<json> again = k.again(k.sample);
    ASSERT_TRUE(again.ok()) << k.message << ": " << Why(again);
    EXPECT_EQ(*again, k.sample) << k.message;
  }
}

TEST(ReplyJson, the_written_json_is_what_the_protocol_says) {
  // A few fields by hand, so that a field written under another name fails here too.
  const json q = ToJson(SampleQuery());
  EXPECT_EQ(q["candidates"][0]["meta"]["x"], 1.5);
  EXPECT_FALSE(q["candidates"][1].contains("timestamp"));
  EXPECT_EQ(q["candidates"][0]["timestamp"], 1.7e9 + 1);
  EXPECT_EQ(q["accept"], true);
  const json s = ToJson(SampleSequence());
  EXPECT_EQ(s["velocity"], json::array({0.5, 2.0}));
  EXPECT_EQ(s["returned"][0], json({{"type", "described"}, {"bytes", 512 + 7688}, {"second_stage_bytes", 7688}}));
  EXPECT_EQ(s["returned"][1], json({{"type", "descriptor"}, {"bytes", 512}}));
  EXPECT_EQ(ToJson(CreateMapReply{"m"}), json({{"map", "m"}, {"created", true}}));
  EXPECT_EQ(ToJson(ErrorReply{"bad_image", "no"}), json({{"code", "bad_image"}, {"message", "no"}}));
  // Meta that is not JSON text reads as {} (as the server always wrote it).
  UploadReply u{SamplePlace(1), false};
  u.place.meta = "not json";
  EXPECT_EQ(ToJson(u)["meta"], json::object());
  // Without confidence, neither field.
  QueryReply plain = SampleQuery();
  plain.confidence.reset();
  EXPECT_FALSE(ToJson(plain).contains("confidence"));
  EXPECT_FALSE(ToJson(plain).contains("accept"));
}

TEST(ReplyJson, a_missing_or_mistyped_field_is_named) {
  struct Case {
    std::function<void(json&)> damage;
    std::string message;  // of the protocol error
  };
  const std::vector<std::pair<Kind, Case>> cases = {
      {Kinds()[0], {[](json& j) { j.erase("server_version"); }, "'server_version' is missing"}},
      {Kinds()[0], {[](json& j) { j["model"]["dim"] = "128"; }, "'model.dim' is not an integer"}},
      {Kinds()[0], {[](json& j) { j["protocol"] = 1e12; }, "'protocol' is not an integer"}},
      {Kinds()[0], {[](json& j) { j["protocol"] = int64_t(1) << 40; }, "'protocol' is out of range"}},
      {Kinds()[0], {[](json& j) { j["model"] = nullptr; }, "'model' is missing"}},
      {Kinds()[3], {[](json& j) { j["index"].erase("state"); }, "'index.state' is missing"}},
      {Kinds()[3], {[](json& j) { j["traversals"][1]["last_seq"] = true; }, "'traversals[1].last_seq' is not an integer"}},
      {Kinds()[3], {[](json& j) { j["traversals"] = json::object(); }, "'traversals' is not an array"}},
      {Kinds()[3], {[](json& j) { j["redescribe"].erase("done"); }, "'redescribe.done' is missing"}},
      {Kinds()[8], {[](json& j) { j["requests"]["query"] = -1; }, "'requests.query' is not an integer >= 0"}},
      {Kinds()[8], {[](json& j) { j["inference"]["engine"] = 1; }, "'inference.engine' is not a string"}},
      {Kinds()[8], {[](json& j) { j["uptime_s"] = "1"; }, "'uptime_s' is not a number"}},
      {Kinds()[6], {[](json& j) { j["candidates"][1]["distance"] = 1e300; }, "'candidates[1].distance' is out of range"}},
      {Kinds()[6], {[](json& j) { j["candidates"][0]["meta"] = json::array(); }, "'candidates[0].meta' is not an object"}},
      {Kinds()[6], {[](json& j) { j["confidence"] = 1.5; }, "'confidence' is not a probability (0..1)"}},
      {Kinds()[6], {[](json& j) { j.erase("accept"); }, "'accept' is missing"}},  // both or neither
      {Kinds()[7], {[](json& j) { j["dim"] = 0; }, "'dim' is not a positive number of floats"}},
      {Kinds()[11], {[](json& j) { j["fused_frames"] = 4; }, "'fused_frames' is not 0 .. 3 (the frames sent)"}},
      {Kinds()[11], {[](json& j) { j["returned"].erase(0); }, "'returned' lists 2 frames, not the 3 of 'frames'"}},
      {Kinds()[11], {[](json& j) { j["returned"][1]["bytes"] = 511; }, "'returned[1].bytes' is 511, not 4 x dim (512)"}},
      {Kinds()[11], {[](json& j) { j["returned"][0]["type"] = "image"; }, "'returned[0].type' is \"image\""}},
      {Kinds()[11],
       {[](json& j) { j["returned"][0]["second_stage_bytes"] = 0; }, "'returned[0].second_stage_bytes' is not 1 or more"}},
      {Kinds()[11], {[](json& j) { j["velocity"] = json::array({1}); }, "'velocity' does not hold 2 numbers"}},
      // A sum that would overflow int64 (a hostile server's values) is refused, not wrapped.
      {Kinds()[11],
       {[](json& j) {
          j["returned"][0]["second_stage_bytes"] = std::numeric_limits<int64_t>::max();
          j["returned"][0]["bytes"] = std::numeric_limits<int64_t>::min() + 3;
        },
        "'returned[0].bytes' is -9223372036854775805"}},
      {Kinds()[11],
       {[](json& j) { j["returned"][0]["second_stage_bytes"] = std::numeric_limits<int64_t>::max(); },
        "'returned[0].bytes' is 8200"}},
      {Kinds()[11], {[](json& j) { j["candidates"][0].erase("frames_matched"); }, "'candidates[0].frames_matched' is missing"}},
  };
  for (const auto& [kind, c] : cases) {
    json j = kind.sample;
    c.damage(j);
    const Parsed<json> r = kind.again(j);
    ASSERT_FALSE(r.ok()) << kind.message << ": accepted " << j.dump();
    EXPECT_EQ(r.error().code, errc::kProtocolError);
    EXPECT_NE(r.error().message.find(c.message), std::string::npos) << kind.message << ": " << r.error().message;
  }
  for (const Kind& k : Kinds()) {
    const Parsed<json> r = k.again(json::array());
    ASSERT_FALSE(r.ok()) << k.message;
    EXPECT_EQ(r.error().message, "the reply is not an object");
  }
  EXPECT_FALSE(FromJson<ErrorReply>(json({{"code", "x"}})).ok());
}

TEST(ReplyJson, fields_a_newer_server_adds_are_ignored) {
  for (const Kind& k : Kinds()) {
    json j = k.sample;
    j["added_later"] = {{"anything", 1}};
    const Parsed<json> r = k.again(j);
    ASSERT_TRUE(r.ok()) << k.message << ": " << Why(r);
    EXPECT_EQ(*r, k.sample) << k.message;
  }
}

TEST(ReplyJson, an_older_servers_reply_reads_with_the_defaults) {
  json info = ToJson(SampleMapInfo());
  info.erase("images");
  info.erase("redescribe");
  info.erase("rerank");
  const auto d = FromJson<MapInfoReply>(info);
  ASSERT_TRUE(d.ok()) << d.error().message;
  EXPECT_FALSE(d->images.kept);
  EXPECT_FALSE(d->redescribe.has_value());
  EXPECT_EQ(d->rerank.dim, 0);
  EXPECT_EQ(d->index.points, 7);

  json q = ToJson(SampleQuery());
  q.erase("reranked");
  q.erase("confidence");
  q.erase("accept");
  for (auto& c : q["candidates"]) c.erase("score");
  const auto r = FromJson<QueryReply>(q);
  ASSERT_TRUE(r.ok()) << r.error().message;
  EXPECT_FALSE(r->reranked);
  EXPECT_FALSE(r->confidence.has_value());
  EXPECT_EQ(r->candidates[1].score, r->candidates[1].distance);  // single-stage: the distance ranked it

  json s = ToJson(SampleSequence());
  s.erase("returned");
  s.erase("fused_frames");
  const auto seq = FromJson<QuerySequenceReply>(s);
  ASSERT_TRUE(seq.ok()) << seq.error().message;
  EXPECT_TRUE(seq->returned.empty());
  EXPECT_EQ(seq->fused_frames, 0);

  json st = ToJson(SampleStats());
  st.erase("rss_bytes");
  const auto stats = FromJson<StatsReply>(st);
  ASSERT_TRUE(stats.ok());
  EXPECT_FALSE(stats->rss_bytes.has_value());

  json place = ToJson(UploadReply{SamplePlace(2), false});
  place.erase("meta");
  const auto up = FromJson<UploadReply>(place);
  ASSERT_TRUE(up.ok());
  EXPECT_EQ(up->place.meta, "{}");
}

TEST(ReplyJson, protocol_md_documents_every_field) {
  std::ifstream in(REVISIT_SOURCE_DIR "/proto/PROTOCOL.md");
  ASSERT_TRUE(in) << "proto/PROTOCOL.md";
  std::stringstream text;
  text << in.rdbuf();
  const std::string doc = text.str();
  // The place fields are documented once, in the paragraph on places.
  const size_t place_at = doc.find("A **place** in a response is");
  ASSERT_NE(place_at, std::string::npos);
  const std::string place_doc = doc.substr(place_at, doc.find("\n\n", place_at) - place_at);
  for (const Kind& k : Kinds()) {
    // Its section: from the heading "### `0xNN name`" to the next heading.
    const std::string heading_end = " " + k.message + "`";
    size_t start = std::string::npos;
    for (size_t p = doc.find("### `0x"); p != std::string::npos; p = doc.find("### `0x", p + 1)) {
      const std::string line = doc.substr(p, doc.find('\n', p) - p);
      if (line.size() > heading_end.size() && line.compare(line.size() - heading_end.size(), heading_end.size(), heading_end) == 0)
        start = p;
    }
    ASSERT_NE(start, std::string::npos) << "no section for " << k.message;
    const size_t end = doc.find("\n### ", start + 1);
    const std::string section = doc.substr(start, end == std::string::npos ? std::string::npos : end - start);
    std::set<std::string> keys;
    std::function<void(const json&, bool)> collect = [&](const json& j, bool in_meta) {
      if (j.is_array())
        for (const json& e : j) collect(e, false);
      if (!j.is_object() || in_meta) return;
      for (const auto& [key, value] : j.items()) {
        keys.insert(key);
        // Meta is the uploader's; requests and errors are keyed by message and code names.
        collect(value, key == "meta" || key == "requests" || key == "errors");
      }
    };
    collect(k.sample, false);
    for (const std::string& key : keys) {
      const bool documented = section.find("\"" + key + "\"") != std::string::npos ||
                              section.find("`" + key) != std::string::npos ||
                              section.find(key + " ") != std::string::npos || section.find(key + ",") != std::string::npos ||
                              section.find(key + "}") != std::string::npos ||
                              place_doc.find("\"" + key + "\"") != std::string::npos;
      EXPECT_TRUE(documented) << "PROTOCOL.md's " << k.message << " section does not name the field '" << key << "'";
    }
  }
}

// ---- Recorded replies ----
// tests/data/replies/: the JSON headers a real revisitd sent, one per file (tests/record_replies.py
// recorded them; index.json says which message each answers). Each reads with the reply type of its
// message, and ToJson writes it again exactly as the server sent it.

namespace {

std::string ReadText(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream text;
  text << in.rdbuf();
  return text.str();
}

// FromJson<the message's reply type>, then ToJson; "error" is an error frame's header.
Parsed<json> ReadAndWriteAgain(const std::string& message, const json& header) {
  if (message == "error") return MakeKind("error", ErrorReply{}).again(header);
  for (const Kind& k : Kinds())
    if (k.message == message) return k.again(header);
  return Error{errc::kProtocolError, "no reply type for the message '" + message + "'"};
}

}  // namespace

TEST(ReplyJson, the_recorded_replies_of_a_real_server_round_trip) {
  const std::string dir = REVISIT_SOURCE_DIR "/tests/data/replies/";
  const json index = json::parse(ReadText(dir + "index.json"));
  ASSERT_TRUE(index.is_array());
  std::set<std::string> messages;
  for (const json& entry : index) {
    const std::string file = entry.at("file"), message = entry.at("message");
    SCOPED_TRACE(file);
    std::string text = ReadText(dir + file);
    ASSERT_FALSE(text.empty());
    while (!text.empty() && text.back() == '\n') text.pop_back();  // the recorder's newline
    const json recorded = json::parse(text);
    const Parsed<json> again = ReadAndWriteAgain(message, recorded);
    ASSERT_TRUE(again.ok()) << message << ": " << Why(again);
    EXPECT_EQ(*again, recorded) << message;
    EXPECT_EQ(again->dump(), text) << message << ": the same values, written otherwise";
    const int64_t body = entry.at("body_bytes");
    if (message == "describe") {
      EXPECT_EQ(body, 4 * recorded.at("dim").get<int64_t>());
    }
    if (message == "query_sequence") {
      int64_t laid_out = 0;
      for (const json& f : recorded.at("returned")) laid_out += f.at("bytes").get<int64_t>();
      EXPECT_EQ(body, laid_out) << "the body is the frames as 'returned' lays them out";
    }
    messages.insert(message);
  }
  // Every message has at least one recorded reply, and an error frame too.
  for (const Kind& k : Kinds()) EXPECT_TRUE(messages.count(k.message)) << "no recorded " << k.message << " reply";
  EXPECT_TRUE(messages.count("error")) << "no recorded error frame";
}

TEST(ReplyJson, a_damaged_recorded_reply_is_named_as_the_python_client_names_it) {
  // tests/data/replies/damaged.json: a JSON Patch on a recorded reply and the error it must give,
  // word for word; client/python/tests/test_recorded_replies.py checks the Python reader against
  // the same list.
  const std::string dir = REVISIT_SOURCE_DIR "/tests/data/replies/";
  std::map<std::string, std::string> message_of;
  for (const json& entry : json::parse(ReadText(dir + "index.json"))) message_of[entry.at("file")] = entry.at("message");
  const json cases = json::parse(ReadText(dir + "damaged.json"));
  ASSERT_GT(cases.size(), 0u);
  for (const json& c : cases) {
    const std::string file = c.at("file");
    SCOPED_TRACE(file + " " + c.at("patch").dump());
    ASSERT_TRUE(message_of.count(file));
    const json damaged = json::parse(ReadText(dir + file)).patch(c.at("patch"));
    const Parsed<json> r = ReadAndWriteAgain(message_of[file], damaged);
    ASSERT_FALSE(r.ok()) << "accepted " << damaged.dump();
    EXPECT_EQ(r.error().code, errc::kProtocolError);
    EXPECT_EQ(r.error().message, c.at("error").get<std::string>());
  }
}
