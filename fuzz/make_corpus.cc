// Writes the fuzzer's seed corpus into a folder: one valid frame of each request type (with the
// headers the server reads), and synthetic images of every accepted format (and TIFF, which is
// refused) as frame bodies and as raw bytes. Each seed starts with the byte that picks the read
// size (see request_fuzzer.cc). Built and run by fuzz/run.sh.
#include <cstdio>
#include <fstream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "proto/frame.h"
#include "proto/messages.h"
#include "tests/synthetic_images.h"

using revisit::proto::MessageType;

namespace {
void Write(const std::string& dir, const std::string& name, const std::string& bytes) {
  std::ofstream(dir + "/" + name, std::ios::binary) << '\x07' << bytes;
}
std::string Frame(MessageType t, const nlohmann::json& h, const std::string& body = {}) {
  revisit::proto::Frame f;
  f.type = static_cast<uint8_t>(t);
  f.request_id = 7;
  f.header = h.dump();
  f.body = body;
  return revisit::proto::EncodeFrame(f);
}
}  // namespace

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: make_corpus DIR\n");
    return 2;
  }
  const std::string dir = argv[1];
  cv::Mat small;
  cv::resize(revisit::testing::PlaceImage(1), small, cv::Size(32, 24));
  for (const char* ext : {".jpg", ".png", ".bmp", ".ppm", ".pgm", ".webp", ".tiff"}) {
    std::vector<uchar> buf;
    cv::Mat gray;
    cv::cvtColor(small, gray, cv::COLOR_BGR2GRAY);
    if (!cv::imencode(ext, std::string(ext) == ".pgm" ? gray : small, buf)) continue;
    const std::string img(buf.begin(), buf.end());
    Write(dir, std::string("image") + ext, img);
    Write(dir, std::string("upload") + ext,
          Frame(MessageType::kUpload,
                {{"map", "m"},
                 {"traversal", "t"},
                 {"name", "a.jpg"},
                 {"seq", 3},
                 {"meta", {{"x", 1.5}, {"tags", {"a", "b"}}}}},
                img));
  }
  Write(dir, "hello", Frame(MessageType::kHello, {{"client", "fuzz"}, {"protocol", 1}, {"token", "abc"}}));
  Write(dir, "query",
        Frame(MessageType::kQuery, {{"map", "m"}, {"k", 5}, {"descriptor", true}, {"exclude_traversals", {"x"}}},
              revisit::proto::EncodeDescriptor(std::vector<float>(128, 0.1f))));
  Write(dir, "sequence",
        Frame(MessageType::kQuerySequence,
              {{"map", "m"}, {"velocity", {0.5, 2.0}}, {"frames", {{{"type", "descriptor"}, {"bytes", 512}}}}},
              revisit::proto::EncodeDescriptor(std::vector<float>(128, 0.2f))));
  Write(dir, "two_frames",
        Frame(MessageType::kStats, nlohmann::json::object()) + Frame(MessageType::kListMaps, nullptr));
  return 0;
}
