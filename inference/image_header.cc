#include "inference/image_header.h"

#include <csetjmp>
#include <cstdio>
#include <cstring>

#include <jpeglib.h>
#include <webp/decode.h>

namespace revisit::inference {

namespace {

uint32_t Be32(const unsigned char* p) {
  return uint32_t(p[0]) << 24 | uint32_t(p[1]) << 16 | uint32_t(p[2]) << 8 | p[3];
}
int32_t Le32(const unsigned char* p) {
  return static_cast<int32_t>(uint32_t(p[0]) | uint32_t(p[1]) << 8 | uint32_t(p[2]) << 16 | uint32_t(p[3]) << 24);
}

// libjpeg reports errors through a callback that must not return: jump back out of it.
struct JpegError {
  jpeg_error_mgr mgr;
  std::jmp_buf jump;
};

bool JpegSize(const unsigned char* data, size_t size, ImageHeader* out) {
  jpeg_decompress_struct cinfo;
  JpegError err;
  cinfo.err = jpeg_std_error(&err.mgr);
  err.mgr.error_exit = [](j_common_ptr c) { std::longjmp(reinterpret_cast<JpegError*>(c->err)->jump, 1); };
  err.mgr.output_message = [](j_common_ptr) {};
  if (setjmp(err.jump)) {
    jpeg_destroy_decompress(&cinfo);
    return false;
  }
  jpeg_create_decompress(&cinfo);
  jpeg_mem_src(&cinfo, data, static_cast<unsigned long>(size));
  const bool ok = jpeg_read_header(&cinfo, TRUE) == JPEG_HEADER_OK;
  if (ok) {
    out->width = cinfo.image_width;
    out->height = cinfo.image_height;
  }
  jpeg_destroy_decompress(&cinfo);
  return ok;
}

// "P5"/"P6" then width, height and maxval as ASCII, separated by whitespace and # comments.
bool PnmSize(const unsigned char* data, size_t size, ImageHeader* out) {
  size_t i = 2;
  int64_t v[2] = {0, 0};
  for (int k = 0; k < 2; ++k) {
    for (;;) {
      while (i < size && data[i] != 0 && std::strchr(" \t\r\n\v\f", data[i])) ++i;
      if (i < size && data[i] == '#') {
        // As OpenCV reads it: a comment ends at a carriage return or a line feed.
        while (i < size && data[i] != '\n' && data[i] != '\r') ++i;
        continue;
      }
      break;
    }
    if (i >= size || data[i] < '0' || data[i] > '9') return false;
    while (i < size && data[i] >= '0' && data[i] <= '9' && v[k] < (int64_t(1) << 40))
      v[k] = v[k] * 10 + (data[i++] - '0');
  }
  out->width = v[0];
  out->height = v[1];
  return true;
}

}  // namespace

bool InspectImage(const char* bytes, size_t size, ImageHeader* out, std::string* why) {
  const auto* d = reinterpret_cast<const unsigned char*>(bytes);
  auto fail = [&](const std::string& m) {
    *why = m;
    return false;
  };
  *out = {};
  if (size >= 3 && d[0] == 0xFF && d[1] == 0xD8 && d[2] == 0xFF) {
    out->format = "jpeg";
    if (!JpegSize(d, size, out)) return fail("a JPEG whose header cannot be read");
  } else if (size >= 24 && std::memcmp(d, "\x89PNG\r\n\x1a\n", 8) == 0 && std::memcmp(d + 12, "IHDR", 4) == 0) {
    out->format = "png";
    out->width = Be32(d + 16);
    out->height = Be32(d + 20);
  } else if (size >= 26 && d[0] == 'B' && d[1] == 'M') {
    out->format = "bmp";
    out->width = Le32(d + 18);
    out->height = Le32(d + 22);
    if (out->height < 0) out->height = -out->height;  // top-down rows
  } else if (size >= 3 && d[0] == 'P' && (d[1] == '5' || d[1] == '6')) {
    out->format = "pnm";
    if (!PnmSize(d, size, out)) return fail("a PPM/PGM whose header cannot be read");
  } else if (size >= 12 && std::memcmp(d, "RIFF", 4) == 0 && std::memcmp(d + 8, "WEBP", 4) == 0) {
    out->format = "webp";
    int w = 0, h = 0;
    if (!WebPGetInfo(d, size, &w, &h)) return fail("a WebP whose header cannot be read");
    out->width = w;
    out->height = h;
  } else {
    return fail(std::string("not an accepted image format (send ") + kAcceptedImageFormats + ")");
  }
  if (out->width <= 0 || out->height <= 0) return fail("an image header with no size");
  return true;
}

}  // namespace revisit::inference
