// ImageDecoder: the one place where untrusted encoded images become pixels, bounded in CPU and
// memory whatever the bytes. Uploads, queries, re-describe, the trainer and the evaluator all
// decode through it.
//
// Before anything is decoded the bytes are walked:
//   - the header gives the format and the size (InspectImage), refused above limits.max_pixels;
//   - JPEG: every marker segment up to EOI; more than limits.max_jpeg_scans scans (SOS) is
//     refused (a progressive "scan bomb" repeats empty refinement scans over every block);
//   - PNG: every chunk up to IEND; only IHDR, PLTE, tRNS, IDAT and IEND are passed to the
//     decoder (text, ICC and other ancillary chunks are skipped, so a zTXt/iTXt/iCCP
//     "inflate bomb" costs nothing), and more than limits.max_png_chunks chunks is refused;
//   - WebP: the RIFF container; an animation is refused;
//   - BMP and PNM: the pixel array's extent from their headers.
// Then JPEG is decoded by libjpeg itself, with a progress monitor that stops at the scan
// limit and a cap on libjpeg's working memory (limits.max_jpeg_memory_bytes); the other formats
// by OpenCV over the checked (and for PNG, reduced) bytes.
//
// The walk also finds where the image ends: `encoded_size` is the image's own length, so that
// a map that keeps images stores the image and not whatever an uploader appended to it.
//
// Thread-safe: no shared state.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>

#include <opencv2/core.hpp>

#include "common/status.h"
#include "inference/image_header.h"

namespace revisit::inference {

struct DecodeLimits {
  int64_t max_pixels = 16'000'000;              // width x height read from the header
  int max_jpeg_scans = 64;                       // SOS segments in a JPEG (progressive: ~10)
  int64_t max_jpeg_memory_bytes = 256ll << 20;   // libjpeg's working memory for one image
  int max_png_chunks = 100'000;                  // chunks in a PNG (IDAT included)
  // Named after the figure in a refusal when set (e.g. the server's flags), so that the message
  // says what sets the limit.
  std::string max_pixels_name, max_jpeg_scans_name;
};

struct DecodeOptions {
  DecodeLimits limits;
  // > 0: a JPEG at least twice this size (on both sides) at 1/2, 1/4 or 1/8 scale is decoded
  // at that scale by libjpeg (DCT scaling), never below twice this size. 0: full size.
  int reduce_to_width = 0, reduce_to_height = 0;
  int min_side = 8;  // a decoded image smaller than this on either side is refused
};

struct DecodedImage {
  ImageHeader header;      // format and size from the header
  size_t encoded_size = 0; // bytes of the image itself, from the start of the data
  cv::Mat bgr;             // 8-bit, 3 channels, BGR (DecodeImage only)
};

// Format, size and extent of the image in data[0, size), checked against `limits`, without
// decoding the pixels. kInvalidArgument with a message for the client (it names the limit)
// when the bytes are not an accepted, well-formed image within the limits.
Status InspectEncodedImage(const char* data, size_t size, const DecodeLimits& limits, DecodedImage* out);

// InspectEncodedImage, then the pixels. kInvalidArgument as above, or when the image does not
// decode; EXIF orientation of a JPEG is applied as cv::imdecode would.
Status DecodeImage(const char* data, size_t size, const DecodeOptions& options, DecodedImage* out);

// Reads a file (at most max_file_bytes) and decodes it as above: for the trainer and the
// evaluator, which read images from disk.
Status DecodeImageFile(const std::string& path, const DecodeOptions& options, DecodedImage* out,
                       int64_t max_file_bytes = 64ll << 20);
// DecodeImageFile at full size with the default limits, as cv::imread(path, IMREAD_COLOR) would
// be used: the BGR image, or an empty one with *why (naming the path) set.
cv::Mat ReadImageFile(const std::string& path, std::string* why = nullptr);

}  // namespace revisit::inference
