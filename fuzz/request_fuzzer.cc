// libFuzzer target for what a client controls before any model or database is touched: the
// frame decoder (fed in pieces, as a socket delivers them), the JSON header checks and parser,
// every typed request parser (proto/requests.h) with the frame's body, descriptor bodies, names,
// and the image header reader that gates decoding, and the bounded image decoder itself
// (inference/image_decoder.h, with the server's scan and memory limits and a smaller pixel limit
// so that each input stays fast). Built with clang
// and AddressSanitizer + UndefinedBehaviorSanitizer by fuzz/run.sh.
#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "inference/image_decoder.h"
#include "inference/image_header.h"
#include "proto/frame.h"
#include "proto/messages.h"
#include "proto/requests.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size == 0) return 0;
  // The first byte picks how the stream is split into reads.
  const size_t chunk = 1 + data[0] % 64;
  const char* bytes = reinterpret_cast<const char*>(data + 1);
  const size_t n = size - 1;
  revisit::proto::FrameDecoder decoder(1u << 20);
  for (size_t off = 0; off < n; off += chunk) {
    decoder.Append(bytes + off, std::min(chunk, n - off));
    for (;;) {
      revisit::proto::DecodeResult r = decoder.Next();
      if (r.status != revisit::proto::DecodeStatus::kFrame) break;
      auto header = revisit::proto::ParseHeader(r.frame, {4096, 16});
      if (header.ok()) {
        // Every message's parser, whatever the frame's type (each must refuse what it cannot take).
        namespace p = revisit::proto;
        const p::RequestLimits limits;
        p::ParseHello(*header).ok();
        p::ParseMapRequest(*header).ok();
        p::ParseDeletePlaces(*header).ok();
        p::ParseUpload(*header, limits).ok();
        p::ParseQuery(*header, limits).ok();
        p::ParseDescriptorBody(r.frame.body).ok();
        p::ParseCreateMap(*header).ok();
        if (auto sequence = p::ParseQuerySequence(*header, r.frame.body, limits); sequence.ok()) {
          size_t covered = 0;  // a parsed sequence's frames cover the body exactly
          for (const auto& f : sequence->frames) covered += f.size;
          if (covered != r.frame.body.size()) __builtin_trap();
        }
        // What the handler reads from a header: names and a few typed fields.
        for (const char* key : {"map", "traversal", "name"}) {
          auto it = header->find(key);
          if (it != header->end() && it->is_string()) {
            revisit::proto::IsValidName(it->get<std::string>());
            revisit::proto::IsValidPlaceName(it->get<std::string>());
          }
        }
        (void)header->dump();  // what a reply or a log line would do with it
      }
      std::vector<float> d;
      revisit::proto::DecodeDescriptor(r.frame.body, &d);
      revisit::inference::ImageHeader info;
      std::string why;
      revisit::inference::InspectImage(r.frame.body.data(), r.frame.body.size(), &info, &why);
      revisit::proto::EncodeFrame(r.frame);
    }
  }
  // Any bytes at all as an image body: inspected, then decoded within the limits.
  revisit::inference::ImageHeader info;
  std::string why;
  revisit::inference::InspectImage(bytes, n, &info, &why);
  revisit::inference::DecodeOptions options;
  options.limits.max_pixels = 1 << 20;
  options.reduce_to_width = 160, options.reduce_to_height = 120;
  revisit::inference::DecodedImage decoded;
  const revisit::Status s = revisit::inference::DecodeImage(bytes, n, options, &decoded);
  if (s.ok() && (decoded.bgr.empty() || decoded.bgr.type() != CV_8UC3 || decoded.encoded_size > n)) __builtin_trap();
  return 0;
}
