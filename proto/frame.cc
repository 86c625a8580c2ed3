#include "proto/frame.h"

#include <cstring>

#include "proto/messages.h"

namespace revisit::proto {

namespace {
void PutU32(std::string& out, uint32_t v) {
  const char b[4] = {char(v >> 24), char(v >> 16), char(v >> 8), char(v)};
  out.append(b, 4);
}
uint32_t GetU32(const char* p) {
  auto u = reinterpret_cast<const unsigned char*>(p);
  return (uint32_t(u[0]) << 24) | (uint32_t(u[1]) << 16) | (uint32_t(u[2]) << 8) | uint32_t(u[3]);
}
uint16_t GetU16(const char* p) {
  auto u = reinterpret_cast<const unsigned char*>(p);
  return uint16_t((u[0] << 8) | u[1]);
}
}  // namespace

std::string EncodeFrame(const Frame& f) {
  std::string out;
  out.reserve(kFrameHeaderSize + f.header.size() + f.body.size());
  out.append(kMagic, 4);
  out.push_back(char(kVersion));
  out.push_back(char(f.type));
  out.push_back(char(f.flags >> 8));
  out.push_back(char(f.flags));
  PutU32(out, f.request_id);
  PutU32(out, static_cast<uint32_t>(f.header.size()));
  PutU32(out, static_cast<uint32_t>(f.body.size()));
  out += f.header;
  out += f.body;
  return out;
}

DecodeResult DecodeFrame(const char* data, size_t size, size_t max_frame_bytes) {
  DecodeResult r;
  // Reject a wrong magic as early as its first differing byte.
  for (size_t i = 0; i < 4 && i < size; ++i) {
    if (data[i] != kMagic[i]) {
      r.status = DecodeStatus::kError;
      r.error_code = errc::kBadMagic;
      r.error_message = "frame does not start with the magic \"RVST\"";
      return r;
    }
  }
  if (size >= 5 && uint8_t(data[4]) != kVersion) {
    r.status = DecodeStatus::kError;
    r.error_code = errc::kUnsupportedVersion;
    r.error_message = "protocol version " + std::to_string(uint8_t(data[4])) +
                      " is not supported (this server speaks " + std::to_string(kVersion) + ")";
    return r;
  }
  if (size < kFrameHeaderSize) return r;
  const uint32_t request_id = GetU32(data + 8);
  const uint64_t header_len = GetU32(data + 12), body_len = GetU32(data + 16);
  const uint64_t total = kFrameHeaderSize + header_len + body_len;
  if (total > max_frame_bytes) {
    r.status = DecodeStatus::kError;
    r.request_id = request_id;
    r.error_code = errc::kFrameTooLarge;
    r.error_message =
        "frame of " + std::to_string(total) + " bytes exceeds the limit of " + std::to_string(max_frame_bytes);
    return r;
  }
  if (size < total) return r;
  r.status = DecodeStatus::kFrame;
  r.consumed = static_cast<size_t>(total);
  r.frame.type = uint8_t(data[5]);
  r.frame.flags = GetU16(data + 6);
  r.frame.request_id = request_id;
  r.frame.header.assign(data + kFrameHeaderSize, header_len);
  r.frame.body.assign(data + kFrameHeaderSize + header_len, body_len);
  return r;
}

DecodeResult FrameDecoder::Next() {
  if (failed_) return error_;
  DecodeResult r = DecodeFrame(buffer_.data() + offset_, buffer_.size() - offset_, max_frame_bytes_);
  if (r.status == DecodeStatus::kError) {
    failed_ = true;
    error_ = r;
    buffer_.clear();
    offset_ = 0;
  } else if (r.status == DecodeStatus::kFrame) {
    offset_ += r.consumed;
    if (offset_ == buffer_.size()) {
      // Drained: give a large buffer's memory back, so an idle connection that once sent a big
      // frame does not keep it.
      buffer_.clear();
      if (buffer_.capacity() > 65536) std::string().swap(buffer_);
      offset_ = 0;
    } else if (offset_ > 65536 && offset_ * 2 > buffer_.size()) {
      // Compact once the consumed prefix dominates, so the buffer does not grow forever.
      buffer_.erase(0, offset_);
      buffer_.shrink_to_fit();
      offset_ = 0;
    }
  }
  return r;
}

}  // namespace revisit::proto
