// Wire framing of the Revisit protocol (docs: proto/PROTOCOL.md).
//
//   offset size  field
//        0    4  magic "RVST"
//        4    1  version (1)
//        5    1  message type
//        6    2  flags (reserved, 0)
//        8    4  request id
//       12    4  header length (bytes of UTF-8 JSON)
//       16    4  body length (bytes)
//       20    -  header JSON, then body
// All integers big-endian (network order). The decoder never touches a socket: it is a pure
// function of the bytes it is given.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <string_view>

namespace revisit::proto {

inline constexpr char kMagic[4] = {'R', 'V', 'S', 'T'};
inline constexpr uint8_t kVersion = 1;
inline constexpr size_t kFrameHeaderSize = 20;
inline constexpr size_t kDefaultMaxFrameBytes = 32u << 20;  // whole frame, header included

struct Frame {
  uint8_t type = 0;
  uint16_t flags = 0;
  uint32_t request_id = 0;
  std::string header;  // JSON text (may be empty: means {})
  std::string body;    // image bytes or little-endian float32 descriptor, per message
};

// Serialises `frame`. Never fails.
std::string EncodeFrame(const Frame& frame);

enum class DecodeStatus {
  kFrame,     // one whole frame decoded; `consumed` bytes were used
  kNeedMore,  // the bytes so far are a valid prefix
  kError,     // framing is broken (bad magic, unknown version, too long): close after replying
};

struct DecodeResult {
  DecodeStatus status = DecodeStatus::kNeedMore;
  Frame frame;
  size_t consumed = 0;
  std::string error_code;     // kError: "bad_magic", "unsupported_version", "frame_too_large"
  std::string error_message;  // kError: for people
  uint32_t request_id = 0;    // kError: the id when the header got that far, else 0
};

// Decodes the first frame in [data, data+size). Frames longer than `max_frame_bytes` are
// refused as soon as their header is seen, before the body arrives.
DecodeResult DecodeFrame(const char* data, size_t size, size_t max_frame_bytes = kDefaultMaxFrameBytes);

// Incremental decoder for a stream: Append() bytes as they arrive, then call Next() until it
// returns kNeedMore. After a kError it keeps returning that error.
class FrameDecoder {
 public:
  explicit FrameDecoder(size_t max_frame_bytes = kDefaultMaxFrameBytes) : max_frame_bytes_(max_frame_bytes) {}
  void Append(const char* data, size_t size) { buffer_.append(data, size); }
  DecodeResult Next();
  size_t buffered() const { return buffer_.size() - offset_; }
  // Frames longer than this are refused from now on (e.g. raised once a client authenticated).
  void set_max_frame_bytes(size_t n) { max_frame_bytes_ = n; }

 private:
  size_t max_frame_bytes_;
  std::string buffer_;
  size_t offset_ = 0;
  bool failed_ = false;
  DecodeResult error_;
};

}  // namespace revisit::proto
