// The `revisit` CLI run as a user runs it, against a real revisitd in-process: what it does
// around a mistake (a file the server would refuse, a missing map or token, a typo, a bad
// metadata file, a sequence longer than the server takes), and its exit statuses.
#include <sys/wait.h>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <sstream>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include <nlohmann/json.hpp>

#include "client/revisit_client.h"
#include "tests/recordings.h"
#include "tests/synthetic_images.h"
#include "tests/test_server.h"
#include "tests/test_util.h"

namespace {

namespace fs = std::filesystem;
using revisit::client::Client;
using revisit::testing::Jpeg;
using revisit::testing::PlaceImage;
using revisit::testing::Revisit;

struct CliRun {
  int status = -1;  // the exit status
  std::string out, err;
};

std::string Slurp(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

size_t Count(const std::string& text, const std::string& word) {
  size_t n = 0;
  for (size_t at = text.find(word); at != std::string::npos; at = text.find(word, at + 1)) ++n;
  return n;
}

class CliTest : public revisit::testing::LoopbackServerTest {
 protected:
  // Runs `revisit --server <this test's server> ARGS` (no --server with server=false).
  CliRun Cli(const std::string& args, bool server = true) {
    const fs::path err = dir_ / "stderr.txt";
    std::string cmd = std::string(REVISIT_CLI);
    if (server) cmd += " --server 127.0.0.1:" + std::to_string(port_);
    cmd += " " + args + " 2>" + err.string();
    CliRun r;
    FILE* out = popen(cmd.c_str(), "r");
    if (!out) return r;
    char buf[65536];
    size_t n;
    while ((n = std::fread(buf, 1, sizeof buf, out)) > 0) r.out.append(buf, n);
    const int s = pclose(out);
    r.status = WIFEXITED(s) ? WEXITSTATUS(s) : -1;
    r.err = Slurp(err);
    return r;
  }
  // A folder of `n` distinct JPEGs, img000.jpg ...
  fs::path ImageFolder(const std::string& name, int n) {
    const fs::path d = dir_ / name;
    fs::create_directories(d);
    for (int i = 0; i < n; ++i) {
      char file[32];
      std::snprintf(file, sizeof file, "img%03d.jpg", i);
      std::ofstream(d / file, std::ios::binary) << Jpeg(PlaceImage(i));
    }
    return d;
  }
  int64_t Places(const std::string& map, const std::string& token = {}) { return Connect(token).MapInfo(map).places; }
};

TEST_F(CliTest, upload_refuses_oversized_and_non_image_files_by_name_stores_the_rest_and_exits_3) {
  options_.max_frame_bytes = 1 << 20;
  StartServer();
  Connect().CreateMap("m");
  const fs::path d = ImageFolder("folder", 4);
  // img001.jpg: a JPEG too large for one frame; img003.png: text under an image's name.
  std::ofstream(d / "img001.jpg", std::ios::binary) << Jpeg(PlaceImage(1)) << std::string(2 << 20, 'x');
  std::ofstream(d / "img003.png", std::ios::binary) << "this is not an image\n";
  CliRun r = Cli("upload --quiet --map m --traversal t " + d.string());
  EXPECT_EQ(r.status, 3) << r.err;
  EXPECT_EQ(Places("m"), 3);  // img000, img002, img003.jpg: the connection was kept
  EXPECT_NE(r.err.find("img001.jpg: too_large"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("--max-frame-bytes is 1.0 MiB"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("img003.png: bad_image"), std::string::npos) << r.err;
  // Each failure listed again at the end.
  const size_t tail = r.err.find("2 files not stored:");
  ASSERT_NE(tail, std::string::npos) << r.err;
  EXPECT_NE(r.err.find("img001.jpg", tail), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("img003.png", tail), std::string::npos) << r.err;
  // The stored files keep their seq (their place in the folder), so a rerun finds them.
  const auto t = Connect().MapInfo("m").traversals.at(0);
  EXPECT_EQ(t.first_seq, 0);
  EXPECT_EQ(t.last_seq, 3);
  r = Cli("upload --quiet --map m --traversal t " + d.string());
  EXPECT_EQ(r.status, 3) << r.err;  // duplicates count as stored
  EXPECT_NE(r.err.find("3 already stored"), std::string::npos) << r.err;

  // Nothing stored: exit 1. All stored (a rerun's duplicates too): exit 0.
  const fs::path bad = dir_ / "bad";
  fs::create_directories(bad);
  std::ofstream(bad / "x.jpg", std::ios::binary) << "GIF89a not accepted";
  r = Cli("upload --quiet --map m --traversal u " + bad.string());
  EXPECT_EQ(r.status, 1) << r.err;
  EXPECT_NE(r.err.find("x.jpg: bad_image"), std::string::npos) << r.err;
  const fs::path good = ImageFolder("good", 2);
  EXPECT_EQ(Cli("upload --quiet --map m --traversal v " + good.string()).status, 0);
  EXPECT_EQ(Cli("upload --quiet --map m --traversal v " + good.string()).status, 0);
}

TEST_F(CliTest, upload_or_query_of_a_missing_map_fails_once_before_sending_anything) {
  StartServer();
  const fs::path d = ImageFolder("folder", 5);
  const CliRun r = Cli("upload --quiet --map nope --traversal t " + d.string());
  EXPECT_EQ(r.status, 1) << r.err;
  EXPECT_EQ(Count(r.err, "unknown_map"), 1u) << r.err;
  EXPECT_NE(r.err.find("revisit map create"), std::string::npos) << r.err;
  EXPECT_EQ(Count(r.err, "img00"), 0u) << r.err;  // no file was tried
  // Queries of several images too.
  const CliRun q = Cli("query --map nope " + (d / "img000.jpg").string() + " " + (d / "img001.jpg").string());
  EXPECT_EQ(q.status, 1) << q.err;
  EXPECT_EQ(Count(q.err, "unknown_map"), 1u) << q.err;
}

TEST_F(CliTest, a_saved_token_new_works_as_token_file_and_a_missing_token_names_the_flags) {
  // `token new`: the token alone on stdout, the auth-file entry on stderr: both saved as files.
  const fs::path tok = dir_ / "robot.token", entry = dir_ / "auth.toml";
  CliRun r = Cli("token new --name robot --role admin --map '*'", false);
  ASSERT_EQ(r.status, 0);
  std::ofstream(tok) << r.out;    // revisit token new ... > robot.token
  std::ofstream(entry) << r.err;  // 2> auth.toml
  const std::string token = Slurp(tok);
  ASSERT_EQ(token.size(), 65u) << token;  // 64 hex digits and a newline
  options_.auth_file = entry.string();
  StartServer();
  Connect(token.substr(0, 64)).CreateMap("m");
  const fs::path d = ImageFolder("folder", 3);

  // No token: one error, naming the flags; nothing sent.
  r = Cli("upload --quiet --map m --traversal t " + d.string());
  EXPECT_EQ(r.status, 1) << r.err;
  EXPECT_EQ(Count(r.err, "unauthorized"), 1u) << r.err;
  for (const char* flag : {"--token TOKEN", "--token-file FILE", "$REVISIT_TOKEN"})
    EXPECT_NE(r.err.find(flag), std::string::npos) << flag << "\n" << r.err;
  // A wrong token: said so, with the same flags.
  r = Cli("--token 00ff map list");
  EXPECT_EQ(r.status, 1) << r.err;
  EXPECT_NE(r.err.find("refused this token"), std::string::npos) << r.err;

  // The saved file as --token-file; a file holding the token amid whitespace; an earlier
  // release's whole output ("token: ..." first).
  r = Cli("--token-file " + tok.string() + " upload --quiet --map m --traversal t " + d.string());
  EXPECT_EQ(r.status, 0) << r.err;
  EXPECT_EQ(Places("m", token.substr(0, 64)), 3);
  std::ofstream(dir_ / "spaced.token") << "  \t" << token.substr(0, 64) << " \r\n\n";
  std::ofstream(dir_ / "old.token") << "token: " << token.substr(0, 64) << "\n\n# add to the server's auth file\n";
  for (const char* f : {"spaced.token", "old.token"}) {
    r = Cli("--token-file " + (dir_ / f).string() + " map list");
    EXPECT_EQ(r.status, 0) << f << ": " << r.err;
    EXPECT_NE(r.out.find("m"), std::string::npos) << r.out;
  }
}

TEST_F(CliTest, typos_are_named_with_the_nearest_valid_word_and_exit_2) {
  StartServer();
  const fs::path d = ImageFolder("folder", 1);
  CliRun r = Cli("qurey --map m x.jpg");
  EXPECT_EQ(r.status, 2);
  EXPECT_NE(r.err.find("unknown subcommand 'qurey'; did you mean 'query'?"), std::string::npos) << r.err;
  r = Cli("upload --map m --travesal x " + d.string());
  EXPECT_EQ(r.status, 2);
  EXPECT_NE(r.err.find("unknown option '--travesal'; did you mean '--traversal'?"), std::string::npos) << r.err;
  r = Cli("map lsit");
  EXPECT_EQ(r.status, 2);
  EXPECT_NE(r.err.find("unknown subcommand 'lsit'; did you mean 'list'?"), std::string::npos) << r.err;
  r = Cli("--sever 127.0.0.1:1 map list", false);
  EXPECT_EQ(r.status, 2);
  EXPECT_NE(r.err.find("did you mean '--server'?"), std::string::npos) << r.err;
  // Nothing near: named alone.
  r = Cli("frobnicate");
  EXPECT_EQ(r.status, 2);
  EXPECT_NE(r.err.find("unknown subcommand 'frobnicate' ("), std::string::npos) << r.err;
}

TEST_F(CliTest, query_reads_the_descriptor_files_describe_writes) {
  StartServer();
  Client c = Connect();
  c.CreateMap("m");
  const fs::path d = ImageFolder("folder", 4);
  ASSERT_EQ(Cli("upload --quiet --map m --traversal t " + d.string()).status, 0);
  const std::string img = (dir_ / "q.jpg").string();
  std::ofstream(img, std::ios::binary) << Jpeg(Revisit(PlaceImage(2), 7));
  for (const std::string json : {"--json", ""}) {
    const fs::path desc = dir_ / ("d" + json + ".txt");
    ASSERT_EQ(Cli("describe " + json + " " + img + " > " + desc.string()).status, 0);
    const CliRun r = Cli("query --map m -k 1 --json --descriptor " + desc.string());
    EXPECT_EQ(r.status, 0) << json << ": " << r.err;
    const auto line = nlohmann::json::parse(r.out);
    EXPECT_EQ(line["candidates"].at(0)["seq"], 2) << r.out;
  }
  // Not a descriptor: the file named.
  std::ofstream(dir_ / "junk.txt") << "0.5 0.25 hello";
  const CliRun r = Cli("query --map m --descriptor " + (dir_ / "junk.txt").string());
  EXPECT_EQ(r.status, 1);
  EXPECT_NE(r.err.find("junk.txt: 'hello' after 2 floats is not a number"), std::string::npos) << r.err;
  std::ofstream(dir_ / "empty.txt") << "\n";
  EXPECT_NE(Cli("query --map m --descriptor " + (dir_ / "empty.txt").string()).err.find("holds no descriptor"),
            std::string::npos);
}

TEST_F(CliTest, meta_rows_that_match_no_file_are_warned_of_and_a_non_number_is_refused_before_sending) {
  StartServer();
  Connect().CreateMap("m");
  const fs::path d = ImageFolder("folder", 3);
  const fs::path csv = dir_ / "poses.csv";
  std::ofstream(csv) << "name,x,y\nframe0.jpg,1,2\nframe1.jpg,3,4\n";
  CliRun r = Cli("upload --quiet --map m --traversal a --meta " + csv.string() + " " + d.string());
  EXPECT_EQ(r.status, 0) << r.err;
  EXPECT_NE(r.err.find("warning: 0 of 3 files have a row in " + csv.string()), std::string::npos) << r.err;
  std::ofstream(csv) << "name,x,y,note\nimg000.jpg,1,2,ok\nimg002.jpg, 3.5 ,,fine\n";
  r = Cli("upload --quiet --map m --traversal b --meta " + csv.string() + " " + d.string());
  EXPECT_EQ(r.status, 0) << r.err;
  EXPECT_NE(r.err.find("warning: 2 of 3 files have a row"), std::string::npos) << r.err;
  // Every file has a row: no warning.
  std::ofstream(csv) << "name,x\nimg000.jpg,1\nimg001.jpg,2\nimg002.jpg,3\n";
  r = Cli("upload --quiet --map m --traversal c --meta " + csv.string() + " " + d.string());
  EXPECT_EQ(r.status, 0) << r.err;
  EXPECT_EQ(r.err.find("warning"), std::string::npos) << r.err;
  const int64_t before = Places("m");
  EXPECT_EQ(before, 9);

  std::ofstream(csv) << "name,x,y\nimg000.jpg,1,2\nimg001.jpg,abc,4\n";
  r = Cli("upload --quiet --map m --traversal d --meta " + csv.string() + " " + d.string());
  EXPECT_EQ(r.status, 1) << r.err;
  EXPECT_NE(r.err.find("poses.csv:3: column 'x' holds 'abc', not a number"), std::string::npos) << r.err;
  EXPECT_EQ(Places("m"), before);  // nothing sent
  std::ofstream(csv) << "img000.jpg,1,2\n";  // no header row
  r = Cli("upload --quiet --map m --traversal d --meta " + csv.string() + " " + d.string());
  EXPECT_EQ(r.status, 1) << r.err;
  EXPECT_NE(r.err.find("header row"), std::string::npos) << r.err;
}

TEST_F(CliTest, a_sequence_longer_than_the_server_takes_is_refused_before_sending_in_terms_of_the_flag) {
  StartServer();
  Connect().CreateMap("m");
  const fs::path d = ImageFolder("folder", 3);
  ASSERT_EQ(Cli("upload --quiet --map m --traversal t " + d.string()).status, 0);
  const std::string files = (d / "img000.jpg").string() + " " + (d / "img001.jpg").string();
  CliRun r = Cli("query --map m --sequence 40 " + files);
  EXPECT_EQ(r.status, 1) << r.err;
  EXPECT_TRUE(r.out.empty()) << r.out;
  EXPECT_EQ(Count(r.err, "error"), 1u) << r.err;
  EXPECT_NE(r.err.find("--sequence 40 is longer than this server takes"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("give --sequence 32 or fewer"), std::string::npos) << r.err;
  EXPECT_EQ(Cli("query --map m --sequence 32 " + files).status, 0);
  // A server that takes more: the same command runs.
  StopServer();
  options_.max_sequence = 64;
  StartServer();
  r = Cli("query --map m --json --sequence 40 " + files);
  EXPECT_EQ(r.status, 0) << r.err;
  EXPECT_EQ(Count(r.out, "\"query\""), 2u) << r.out;
}

TEST_F(CliTest, exit_statuses_follow_the_documented_table) {
  StartServer();
  // 0: success, --help and --version.
  EXPECT_EQ(Cli("map list").status, 0);
  const CliRun help = Cli("--help", false);
  EXPECT_EQ(help.status, 0);
  EXPECT_NE(help.out.find("Exit status: 0 success; 1 an error"), std::string::npos) << help.out;
  EXPECT_NE(help.out.find("2 a usage error"), std::string::npos) << help.out;
  EXPECT_NE(help.out.find("3 an upload that stored some files"), std::string::npos) << help.out;
  EXPECT_EQ(Cli("--version", false).status, 0);
  EXPECT_EQ(Cli("query --help", false).status, 0);
  // 1: an error the server or a file gives.
  EXPECT_EQ(Cli("map info nope").status, 1);
  EXPECT_EQ(Cli("map delete nope").status, 1);
  const CliRun down = Cli("--server 127.0.0.1:1 map list", false);
  EXPECT_EQ(down.status, 1);
  EXPECT_NE(down.err.find("--server HOST:PORT"), std::string::npos) << down.err;
  // 2: every usage error (CLI11's own codes were 105-114).
  for (const char* usage : {"", "map", "upload --map m", "query --map m", "query --map m -k x a.jpg",
                            "upload --map m --traversal t /no/such/folder", "token new --name a --map m --role god",
                            "qurey", "map list --bogus", "stats extra"})
    EXPECT_EQ(Cli(usage).status, 2) << usage;
  // 3: some files stored, some not (upload_refuses_oversized_... checks it in full).
  Connect().CreateMap("m");
  const fs::path d = ImageFolder("folder", 2);
  std::ofstream(d / "z.png") << "not an image";
  EXPECT_EQ(Cli("upload --quiet --map m --traversal t " + d.string()).status, 3);
}


// With a calibrated model (tests/test_server.h's CalibratedModel): the table heads each answer with
// its confidence and ACCEPT or REJECT, --json carries "confidence" and "accept"; answers the
// server gives none (--no-rerank, --descriptor) have neither.
TEST_F(CliTest, cli_query_shows_the_confidence_and_accept_or_reject) {
  options_.model_path = revisit::testing::CalibratedModel(dir_ / "calibrated");
  StartServer();
  Connect().CreateMap("m");
  const fs::path d = ImageFolder("folder", 30);
  ASSERT_EQ(Cli("upload --quiet --map m --traversal t " + d.string()).status, 0);
  std::string files;
  for (int p = 10; p <= 14; ++p) {
    const fs::path f = dir_ / ("frame" + std::to_string(p) + ".jpg");
    std::ofstream(f, std::ios::binary) << Jpeg(Revisit(PlaceImage(p), p + 1000));
    files += " " + f.string();
  }
  const fs::path grey = dir_ / "grey.jpg";
  std::ofstream(grey, std::ios::binary) << Jpeg(cv::Mat(240, 320, CV_8UC3, cv::Scalar(128, 128, 128)));
  const fs::path frame10 = dir_ / "frame10.jpg";

  // --json: one line per image, the confidence and its verdict before the candidates.
  CliRun r = Cli("query --map m -k 3 --json" + files + " " + grey.string());
  ASSERT_EQ(r.status, 0) << r.err;
  std::istringstream lines(r.out);
  std::string line;
  std::vector<nlohmann::ordered_json> answers;
  while (std::getline(lines, line)) answers.push_back(nlohmann::ordered_json::parse(line));
  ASSERT_EQ(answers.size(), 6u) << r.out;
  for (size_t i = 0; i < answers.size(); ++i) {
    const auto& a = answers[i];
    ASSERT_TRUE(a.contains("confidence")) << a.dump();
    const float p = a["confidence"].get<float>();
    EXPECT_GE(p, 0.0f);
    EXPECT_LE(p, 1.0f);
    EXPECT_EQ(a["accept"].get<bool>(), p >= revisit::testing::kTestAcceptAt) << a.dump();
    EXPECT_EQ(std::vector<std::string>({a.begin().key(), std::next(a.begin(), 1).key(), std::next(a.begin(), 2).key(),
                                        std::next(a.begin(), 3).key()}),
              (std::vector<std::string>{"query", "confidence", "accept", "candidates"}));
    if (i < 5) {
      EXPECT_EQ(a["candidates"][0]["seq"], 10 + static_cast<int>(i));
      EXPECT_TRUE(a["accept"].get<bool>()) << a.dump();
    } else {
      EXPECT_FALSE(a["accept"].get<bool>()) << a.dump();  // a grey frame
    }
  }
  // The table: the verdict beside each query's name.
  r = Cli("query --map m -k 3 " + frame10.string() + " " + grey.string());
  ASSERT_EQ(r.status, 0) << r.err;
  EXPECT_NE(r.out.find("frame10.jpg  confidence 0."), std::string::npos) << r.out;
  EXPECT_NE(r.out.find(" ACCEPT\n"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("grey.jpg  confidence 0."), std::string::npos) << r.out;
  EXPECT_NE(r.out.find(" REJECT\n"), std::string::npos) << r.out;
  // No confidence without re-ranking, or by descriptor.
  r = Cli("query --map m -k 3 --json --no-rerank " + frame10.string());
  ASSERT_EQ(r.status, 0) << r.err;
  EXPECT_FALSE(nlohmann::json::parse(r.out).contains("confidence")) << r.out;
  EXPECT_FALSE(nlohmann::json::parse(r.out).contains("accept")) << r.out;
  r = Cli("query --map m -k 3 --no-rerank " + frame10.string());
  EXPECT_EQ(r.out.find("confidence"), std::string::npos) << r.out;
  EXPECT_EQ(r.out.rfind("frame10.jpg\n", 0), 0u) << r.out;
  const fs::path desc = dir_ / "d.txt";
  ASSERT_EQ(Cli("describe " + frame10.string() + " > " + desc.string()).status, 0);
  r = Cli("query --map m -k 3 --json --descriptor " + desc.string());
  ASSERT_EQ(r.status, 0) << r.err;
  EXPECT_FALSE(nlohmann::json::parse(r.out).contains("confidence")) << r.out;

  // Sequences: every window's frames keep their second stage, so each answer has one.
  r = Cli("query --map m -k 3 --sequence 3 --json" + files);
  ASSERT_EQ(r.status, 0) << r.err;
  std::istringstream seq_lines(r.out);
  int n = 0;
  while (std::getline(seq_lines, line)) {
    const auto a = nlohmann::json::parse(line);
    ASSERT_TRUE(a.contains("confidence")) << line;
    EXPECT_TRUE(a["accept"].get<bool>()) << line;
    EXPECT_EQ(a["candidates"][0]["seq"], 10 + n);
    ++n;
  }
  EXPECT_EQ(n, 5);
  r = Cli("query --map m -k 3 --sequence 3" + files);
  ASSERT_EQ(r.status, 0) << r.err;
  EXPECT_EQ(Count(r.out, " ACCEPT\n"), 5u) << r.out;
  EXPECT_NE(r.out.find("seq_score"), std::string::npos) << r.out;
  // Descriptor files carry no second stage: such a sequence has no confidence.
  r = Cli("query --map m -k 3 --sequence 3 --json --descriptor " + desc.string() + " " + desc.string());
  ASSERT_EQ(r.status, 0) << r.err;
  EXPECT_EQ(Count(r.out, "\"confidence\""), 0u) << r.out;

  // --help says so.
  r = Cli("query --help", false);
  EXPECT_NE(r.out.find("ACCEPT or REJECT"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("{query, confidence, accept, candidates}"), std::string::npos) << r.out;
}

}  // namespace

namespace {

// Eight frames 0.1 s apart, 2 m apart along x, each its own synthetic place.
std::vector<revisit::testing::RecordedFrame> Drive(int n) {
  std::vector<revisit::testing::RecordedFrame> frames;
  for (int i = 0; i < n; ++i) {
    revisit::testing::RecordedFrame f;
    f.stamp = 1700000000.0 + 0.1 * i;
    f.image = PlaceImage(100 + i);
    f.x = 2.0 * i;
    f.y = 1.0;
    f.lat = -27.47 + 1e-4 * i;  // about 11 m a frame
    f.lon = 153.02;
    frames.push_back(f);
  }
  return frames;
}

}  // namespace

TEST_F(CliTest, upload_from_a_ros1_bag_stores_its_stamps_and_poses_and_a_rerun_stores_nothing_twice) {
  StartServer();
  Connect().CreateMap("m");
  const auto frames = Drive(8);
  const std::string bag = (dir_ / "drive.bag").string();
  revisit::testing::WriteRos1Bag(bag, "/camera/image/compressed", frames, revisit::testing::Carriage::kJpeg);
  const std::string upload = "upload --quiet --map m --traversal drive --bag " + bag +
                             " --topic /camera/image/compressed --pose-topic /odom --gps-topic /fix";
  CliRun r = Cli(upload);
  ASSERT_EQ(r.status, 0) << r.err;
  EXPECT_NE(r.err.find("ROS 1 bag"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("8 of 8 images have a pose from /odom"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("8 of 8 images have a fix from /fix"), std::string::npos) << r.err;
  const auto info = Connect().MapInfo("m");
  ASSERT_EQ(info.places, 8);
  EXPECT_EQ(info.traversals.at(0).first_seq, 0);
  EXPECT_EQ(info.traversals.at(0).last_seq, 7);

  // Frame 5 again, filtered to 1 m around x = 10: its own place, with the bag's stamp and pose.
  const fs::path q = dir_ / "q5.jpg";
  std::ofstream(q, std::ios::binary) << Jpeg(Revisit(frames[5].image, 1));
  r = Cli("query --json -k 3 --map m --near 10 1 1 " + q.string());
  ASSERT_EQ(r.status, 0) << r.err;
  const auto answer = nlohmann::json::parse(r.out);
  ASSERT_EQ(answer["candidates"].size(), 1u) << r.out;  // the only place within 1 m
  const auto& best = answer["candidates"][0];
  EXPECT_EQ(best["seq"], 5);
  EXPECT_NEAR(best["meta"]["x"].get<double>(), 10.0, 1e-3);
  EXPECT_NEAR(best["meta"]["lat"].get<double>(), -27.47 + 5e-4, 1e-9);
  ASSERT_TRUE(best.contains("timestamp")) << best.dump();
  EXPECT_NEAR(best["timestamp"].get<double>(), frames[5].stamp, 1e-3);
  // By GNSS: 20 m around frame 5's fix holds frames 4, 5 and 6.
  r = Cli("query --json -k 10 --map m --near-latlon " + std::to_string(-27.47 + 5e-4) + " 153.02 20 " + q.string());
  ASSERT_EQ(r.status, 0) << r.err;
  EXPECT_EQ(nlohmann::json::parse(r.out)["candidates"].size(), 3u) << r.out;

  // A rerun (an interrupted upload resumed) stores nothing twice.
  r = Cli(upload);
  EXPECT_EQ(r.status, 0) << r.err;
  EXPECT_NE(r.err.find("8 already stored"), std::string::npos) << r.err;
  EXPECT_EQ(Places("m"), 8);
  // Every second frame into another traversal: seqs 0..3 for frames 0, 2, 4, 6.
  r = Cli("upload --quiet --map m --traversal half --every-frames 2 --bag " + bag + " --topic /camera/image/compressed");
  EXPECT_EQ(r.status, 0) << r.err;
  EXPECT_EQ(Places("m"), 12);
}

TEST_F(CliTest, upload_from_a_ros2_bag_of_raw_images_and_from_a_video) {
  StartServer();
  Connect().CreateMap("m");
  const auto frames = Drive(6);
  const fs::path folder = dir_ / "drive2";
  revisit::testing::WriteRos2Bag(folder.string(), "/camera/image_raw", frames, revisit::testing::Carriage::kRawRgb8);
  CliRun r = Cli("upload --quiet --map m --traversal raw --bag " + folder.string() + " --topic /camera/image_raw");
  ASSERT_EQ(r.status, 0) << r.err;
  EXPECT_NE(r.err.find("ROS 2 bag"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("sensor_msgs/msg/Image"), std::string::npos) << r.err;
  EXPECT_EQ(Places("m"), 6);
  // The raw frames were stored as the pictures they are: each one's revisit finds it.
  for (int i : {1, 4}) {
    const fs::path q = dir_ / ("q" + std::to_string(i) + ".jpg");
    std::ofstream(q, std::ios::binary) << Jpeg(Revisit(frames[i].image, 2));
    r = Cli("query --json -k 1 --map m " + q.string());
    ASSERT_EQ(r.status, 0) << r.err;
    EXPECT_EQ(nlohmann::json::parse(r.out)["candidates"][0]["seq"], i) << r.out;
  }
  // export (no server) writes the same images and a meta.csv that upload FOLDER --meta reads.
  const fs::path exported = dir_ / "exported";
  r = Cli("export --bag " + folder.string() + " --topic /camera/image_raw --pose-topic /odom " + exported.string(),
          false);
  ASSERT_EQ(r.status, 0) << r.err;
  EXPECT_NE(r.err.find("wrote 6 of 6 images"), std::string::npos) << r.err;
  r = Cli("upload --quiet --map m --traversal raw --meta " + (exported / "meta.csv").string() + " " + exported.string());
  // The folder holds the very bytes the bag upload sent, in the same order: all duplicates.
  EXPECT_EQ(r.status, 0) << r.err;
  EXPECT_NE(r.err.find("6 already stored"), std::string::npos) << r.err;
  EXPECT_EQ(Places("m"), 6);
  const fs::path video = dir_ / "drive.avi";
  revisit::testing::WriteVideo(video.string(), Drive(10), 10);
  r = Cli("upload --quiet --map m --traversal video --every-frames 2 --video " + video.string());
  ASSERT_EQ(r.status, 0) << r.err;
  EXPECT_NE(r.err.find("10 images, 5 kept"), std::string::npos) << r.err;
  EXPECT_EQ(Places("m"), 11);
  // A topic names a bag's, not a video's: a usage error before anything is read.
  r = Cli("upload --quiet --map m --traversal video --topic /x --video " + video.string());
  EXPECT_EQ(r.status, 2) << r.err;
  EXPECT_EQ(Places("m"), 11);
}

TEST_F(CliTest, a_bag_cut_short_or_a_wrong_topic_is_a_clear_error_and_the_map_keeps_its_places) {
  StartServer();
  Connect().CreateMap("m");
  const std::string bag = (dir_ / "drive.bag").string();
  revisit::testing::WriteRos1Bag(bag, "/cam", Drive(8), revisit::testing::Carriage::kJpeg);
  ASSERT_EQ(Cli("upload --quiet --map m --traversal drive --bag " + bag + " --topic /cam").status, 0);
  CliRun r = Cli("upload --quiet --map m --traversal drive --bag " + bag + " --topic /cma");
  EXPECT_EQ(r.status, 1) << r.err;
  EXPECT_NE(r.err.find("has no topic /cma; its topics: /cam (sensor_msgs/CompressedImage)"), std::string::npos)
      << r.err;
  const std::string cut = (dir_ / "cut.bag").string();
  fs::copy_file(bag, cut);
  fs::resize_file(cut, fs::file_size(cut) * 2 / 3);
  r = Cli("upload --quiet --map m --traversal drive --bag " + cut + " --topic /cam");
  EXPECT_EQ(r.status, 1) << r.err;
  EXPECT_NE(r.err.find("cut.bag"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("rosbag reindex"), std::string::npos) << r.err;
  EXPECT_EQ(Places("m"), 8);
}
