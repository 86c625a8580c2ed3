// Raw camera pixels (a sensor_msgs/Image, ROS 1 or ROS 2) made into an encoded image that
// revisitd takes. Shared by the bag readers and revisit-ros2.
#pragma once

#include <cstdint>
#include <string>

#include "common/status.h"

namespace revisit::recording {

// The fields of a sensor_msgs/Image. `data` points at height * step bytes (more are ignored).
struct RawImage {
  uint32_t width = 0;   // pixels
  uint32_t height = 0;  // pixels
  std::string encoding;  // "rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16", "bayer_rggb8", ...
  bool big_endian = false;  // of 16-bit pixels
  uint32_t step = 0;        // bytes per row
  const uint8_t* data = nullptr;
  size_t size = 0;  // bytes at `data`
};

enum class ImageCodec {
  kPng,   // lossless, and the same bytes for the same pixels (a rerun upload is recognised)
  kJpeg,  // quality 95: about a tenth of PNG's bytes, for streaming queries
};

// The encodings Encode takes, comma-separated, for error messages and --help.
const char* SupportedRawEncodings();

// Limits that hold whatever a message claims.
inline constexpr uint32_t kMaxRawSide = 16384;           // pixels, either side
inline constexpr uint64_t kMaxRawPixels = 64ull << 20;  // width * height

// Encodes `image` (colour as BGR, mono as grey; mono16 scaled to 8 bits by its top byte; Bayer
// patterns demosaiced) into `out`. kInvalidArgument, naming the problem, for an encoding not in
// SupportedRawEncodings(), a zero or oversized side, a step shorter than a row, or fewer bytes
// than height * step.
Status EncodeRawImage(const RawImage& image, ImageCodec codec, std::string* out);

// A sensor_msgs/CompressedImage's `format` ("jpeg", "png", "rgb8; jpeg compressed bgr8",
// "16UC1; compressedDepth png"): kInvalidArgument for depth images (compressedDepth: not camera
// pictures) and for codecs other than JPEG, PNG and WebP, naming them; revisitd checks the bytes.
Status CheckCompressedFormat(const std::string& format);

}  // namespace revisit::recording
