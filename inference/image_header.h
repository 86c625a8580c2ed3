// What an uploaded image is, read from its first bytes before anything is decoded, so that a
// small file claiming a huge size (a "decompression bomb") is refused before OpenCV allocates
// for it. Accepted formats: JPEG, PNG, BMP, PPM/PGM (binary) and WebP; the size comes from
// libjpeg's header reader, libwebp's WebPGetInfo, and the fixed header fields of PNG (IHDR),
// BMP (BITMAPINFOHEADER) and PNM.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>

namespace revisit::inference {

struct ImageHeader {
  std::string format;  // "jpeg", "png", "bmp", "pnm", "webp"
  int64_t width = 0, height = 0;
};

// The formats InspectImage accepts, for messages and documentation.
inline constexpr const char* kAcceptedImageFormats = "JPEG, PNG, BMP, PPM/PGM or WebP";

// Fills *out and returns true for an accepted format whose header gives a size; false with
// *why set (for the client) otherwise.
bool InspectImage(const char* data, size_t size, ImageHeader* out, std::string* why);

}  // namespace revisit::inference
