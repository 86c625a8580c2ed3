#include "inference/image_decoder.h"

#include <csetjmp>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <memory>
#include <string>
#include <vector>

#include <jpeglib.h>
#include <opencv2/imgcodecs.hpp>
#include <webp/decode.h>
#include <zlib.h>

namespace revisit::inference {

namespace {

Status Refuse(std::string message) { return Status::Error(StatusCode::kInvalidArgument, std::move(message)); }

// " (NAME)" for a limit that has a name (DecodeLimits), else nothing.
std::string NameOf(const std::string& name) { return name.empty() ? std::string() : " (" + name + ")"; }

uint32_t Be16(const unsigned char* p) { return uint32_t(p[0]) << 8 | p[1]; }
uint32_t Be32(const unsigned char* p) { return Be16(p) << 16 | Be16(p + 2); }
uint32_t Le16(const unsigned char* p) { return uint32_t(p[0]) | uint32_t(p[1]) << 8; }
uint32_t Le32(const unsigned char* p) { return Le16(p) | Le16(p + 2) << 16; }

// ---- JPEG: the marker walk ----

struct JpegLayout {
  int scans = 0;
  int orientation = 1;  // EXIF orientation of IFD0 (1: as stored)
  size_t end = 0;       // just past EOI, or the data's size for a truncated file
};

// The EXIF orientation tag (0x0112) of IFD0 in an APP1 segment's payload, or 0.
int ExifOrientation(const unsigned char* p, size_t n) {
  if (n < 14 || std::memcmp(p, "Exif\0\0", 6) != 0) return 0;
  p += 6, n -= 6;
  const bool le = p[0] == 'I' && p[1] == 'I';
  if (!le && !(p[0] == 'M' && p[1] == 'M')) return 0;
  auto u16 = [&](size_t at) { return le ? Le16(p + at) : Be16(p + at); };
  auto u32 = [&](size_t at) { return le ? Le32(p + at) : Be32(p + at); };
  const size_t ifd = u32(4);
  if (ifd > n || n - ifd < 2) return 0;
  const size_t entries = u16(ifd);
  for (size_t e = 0; e < entries; ++e) {
    const size_t at = ifd + 2 + 12 * e;
    if (at > n || n - at < 12) return 0;
    if (u16(at) == 0x0112 && u16(at + 2) == 3) {  // SHORT
      const int v = static_cast<int>(u16(at + 8));
      return v >= 1 && v <= 8 ? v : 0;
    }
  }
  return 0;
}

// Walks the segments as libjpeg reads them: a marker is 0xFF (any number) then a code; the
// entropy-coded data after SOS runs to the next marker that is not a restart or a stuffed
// 0xFF00. Bytes between segments that are not a marker are skipped, as libjpeg does.
Status WalkJpeg(const unsigned char* d, size_t n, const DecodeLimits& limits, JpegLayout* out) {
  size_t i = 2;  // after SOI
  for (;;) {
    while (i < n && d[i] != 0xFF) ++i;
    while (i < n && d[i] == 0xFF) ++i;
    if (i >= n) break;  // truncated: libjpeg warns and ends the image
    const unsigned char m = d[i++];
    if (m == 0xD9) {  // EOI
      out->end = i;
      return Status::Ok();
    }
    if (m == 0x00) continue;  // a stuffed zero outside a scan: garbage, which libjpeg skips too
    if (m == 0xD8) return Refuse("a JPEG with a second start-of-image marker");
    // Arithmetic coding (SOF9-11, SOF13-15, DAC) can describe near-certain decisions in almost
    // no bits, so its decoding work is not bounded by the file's size; cameras do not use it.
    if ((m >= 0xC9 && m <= 0xCB) || (m >= 0xCD && m <= 0xCF) || m == 0xCC)
      return Refuse("an arithmetic-coded JPEG (not accepted: send a Huffman-coded one, as cameras write)");
    if (m == 0x01 || (m >= 0xD0 && m <= 0xD7)) continue;  // TEM, RSTn: no length
    if (n - i < 2) break;
    const size_t len = Be16(d + i);
    if (len < 2) return Refuse("a JPEG segment with a length below 2");
    const size_t seg_end = i + len;
    if (seg_end > n) break;
    if (m == 0xE1 && out->orientation == 1) {
      const int o = ExifOrientation(d + i + 2, len - 2);
      if (o) out->orientation = o;
    }
    i = seg_end;
    if (m != 0xDA) continue;  // SOS: a scan's entropy-coded data follows
    if (++out->scans > limits.max_jpeg_scans)
      return Refuse("a JPEG of more than " + std::to_string(limits.max_jpeg_scans) +
                    " scans (the decode limit; a progressive JPEG has about 10)" + NameOf(limits.max_jpeg_scans_name));
    while (i < n) {
      const void* ff = std::memchr(d + i, 0xFF, n - i);
      if (!ff) {
        i = n;
        break;
      }
      i = static_cast<const unsigned char*>(ff) - d;
      if (i + 1 >= n) {
        i = n;
        break;
      }
      const unsigned char c = d[i + 1];
      if (c == 0x00 || (c >= 0xD0 && c <= 0xD7)) {
        i += 2;
      } else if (c == 0xFF) {
        ++i;  // fill byte
      } else {
        break;  // a marker: the outer loop reads it
      }
    }
  }
  out->end = n;
  return Status::Ok();
}

// ---- JPEG: decoding with libjpeg under the limits ----

struct JpegContext {
  jpeg_error_mgr err;
  jpeg_progress_mgr progress;
  std::jmp_buf jump;
  int max_scans = 0;
  bool scan_limit = false;  // the progress monitor stopped it
  int warnings = 0;
  char message[JMSG_LENGTH_MAX] = {0};
  cv::Mat pixels;  // what libjpeg writes: BGR, or CMYK for 4-component images
};

constexpr int kMaxJpegWarnings = 1000;  // corrupt-data warnings before the decode is stopped

JpegContext* ContextOf(j_common_ptr c) { return reinterpret_cast<JpegContext*>(c->err); }

Status DecodeJpeg(const unsigned char* d, size_t n, const DecodeOptions& options, const JpegLayout& layout,
                  cv::Mat* bgr) {
  // Held on the heap and touched after a longjmp only through this pointer.
  auto ctx = std::make_unique<JpegContext>();
  ctx->max_scans = options.limits.max_jpeg_scans;
  jpeg_decompress_struct cinfo;
  cinfo.err = jpeg_std_error(&ctx->err);
  ctx->err.error_exit = [](j_common_ptr c) {
    c->err->format_message(c, ContextOf(c)->message);
    std::longjmp(ContextOf(c)->jump, 1);
  };
  ctx->err.output_message = [](j_common_ptr) {};
  ctx->err.emit_message = [](j_common_ptr c, int level) {
    if (level < 0 && ++ContextOf(c)->warnings > kMaxJpegWarnings) {
      std::snprintf(ContextOf(c)->message, JMSG_LENGTH_MAX, "more than %d corrupt-data warnings", kMaxJpegWarnings);
      std::longjmp(ContextOf(c)->jump, 1);
    }
  };
  // The walk counted the scans; this stops libjpeg too, should it ever see more.
  ctx->progress.progress_monitor = [](j_common_ptr c) {
    auto* dinfo = reinterpret_cast<j_decompress_ptr>(c);
    if (dinfo->input_scan_number > ContextOf(c)->max_scans) {
      ContextOf(c)->scan_limit = true;
      std::snprintf(ContextOf(c)->message, JMSG_LENGTH_MAX, "more than %d scans (the decode limit)",
                    ContextOf(c)->max_scans);
      std::longjmp(ContextOf(c)->jump, 1);
    }
  };
  if (setjmp(ctx->jump)) {
    jpeg_destroy_decompress(&cinfo);
    return Refuse(std::string("a JPEG that does not decode (") + ctx->message + ")" +
                  (ctx->scan_limit ? NameOf(options.limits.max_jpeg_scans_name) : std::string()));
  }
  jpeg_create_decompress(&cinfo);
  cinfo.mem->max_memory_to_use = static_cast<long>(options.limits.max_jpeg_memory_bytes);
  cinfo.progress = &ctx->progress;
  jpeg_mem_src(&cinfo, d, static_cast<unsigned long>(n));
  jpeg_read_header(&cinfo, TRUE);
  cinfo.scale_num = 1;
  cinfo.scale_denom = 1;
  if (options.reduce_to_width > 0 && options.reduce_to_height > 0) {
    for (unsigned f : {8u, 4u, 2u})
      if (cinfo.image_width / f >= 2u * options.reduce_to_width &&
          cinfo.image_height / f >= 2u * options.reduce_to_height) {
        cinfo.scale_denom = f;
        break;
      }
  }
  const bool cmyk = cinfo.num_components == 4;
  cinfo.out_color_space = cmyk ? JCS_CMYK : JCS_EXT_BGR;
  jpeg_start_decompress(&cinfo);
  try {
    ctx->pixels.create(static_cast<int>(cinfo.output_height), static_cast<int>(cinfo.output_width),
                       cmyk ? CV_8UC4 : CV_8UC3);
  } catch (const cv::Exception&) {
    jpeg_destroy_decompress(&cinfo);
    return Refuse("a JPEG too large to decode here");
  }
  while (cinfo.output_scanline < cinfo.output_height) {
    JSAMPROW row = ctx->pixels.ptr(static_cast<int>(cinfo.output_scanline));
    jpeg_read_scanlines(&cinfo, &row, 1);
  }
  jpeg_destroy_decompress(&cinfo);  // not finish: nothing after the last row is needed
  if (cmyk) {
    // As OpenCV converts (Adobe's inverted CMYK, which is what libjpeg gives).
    cv::Mat out(ctx->pixels.rows, ctx->pixels.cols, CV_8UC3);
    for (int y = 0; y < out.rows; ++y) {
      const uchar* s = ctx->pixels.ptr(y);
      uchar* o = out.ptr(y);
      for (int x = 0; x < out.cols; ++x, s += 4, o += 3) {
        const int k = s[3];
        o[2] = static_cast<uchar>(k - ((255 - s[0]) * k >> 8));
        o[1] = static_cast<uchar>(k - ((255 - s[1]) * k >> 8));
        o[0] = static_cast<uchar>(k - ((255 - s[2]) * k >> 8));
      }
    }
    ctx->pixels = out;
  }
  *bgr = ctx->pixels;
  // EXIF orientation, as cv::imdecode applies it.
  switch (layout.orientation) {
    case 2: cv::flip(*bgr, *bgr, 1); break;
    case 3: cv::flip(*bgr, *bgr, -1); break;
    case 4: cv::flip(*bgr, *bgr, 0); break;
    case 5: cv::transpose(*bgr, *bgr); break;
    case 6: cv::transpose(*bgr, *bgr), cv::flip(*bgr, *bgr, 1); break;
    case 7: cv::transpose(*bgr, *bgr), cv::flip(*bgr, *bgr, -1); break;
    case 8: cv::transpose(*bgr, *bgr), cv::flip(*bgr, *bgr, 0); break;
    default: break;
  }
  return Status::Ok();
}

// ---- PNG: the chunk walk ----

// The chunks the decoder needs, and eXIf (not compressed: OpenCV applies its orientation); every
// other chunk is ancillary and skipped.
bool PngChunkKept(const unsigned char* type) {
  for (const char* k : {"IHDR", "PLTE", "tRNS", "IDAT", "IEND", "eXIf"})
    if (std::memcmp(type, k, 4) == 0) return true;
  return false;
}

// Bytes the image data of a PNG inflates to, from IHDR (each row is a filter byte and its
// samples; an interlaced image has seven passes of smaller rows); 0 for an invalid colour type.
uint64_t PngRawBytes(const unsigned char* d) {
  const uint64_t w = Be32(d + 16), h = Be32(d + 20), depth = d[24];
  const int type = d[25];
  const uint64_t channels = type == 0 || type == 3 ? 1 : type == 2 ? 3 : type == 4 ? 2 : type == 6 ? 4 : 0;
  const uint64_t bits = channels * depth;
  auto rows = [&](uint64_t pw, uint64_t ph) { return pw == 0 || ph == 0 ? 0 : ph * (1 + (pw * bits + 7) / 8); };
  if (d[28] == 0) return rows(w, h);
  static constexpr uint64_t kAdam7[7][4] = {{0, 0, 8, 8}, {4, 0, 8, 8}, {0, 4, 4, 8}, {2, 0, 4, 4},
                                            {0, 2, 2, 4}, {1, 0, 2, 2}, {0, 1, 1, 2}};  // x0, y0, dx, dy
  uint64_t total = 0;
  for (const auto& p : kAdam7)
    total += rows(w > p[0] ? (w - p[0] + p[2] - 1) / p[2] : 0, h > p[1] ? (h - p[1] + p[3] - 1) / p[3] : 0);
  return total;
}

// Inflates a PNG's IDAT stream (into a scratch buffer, thrown away) to check that it ends within
// the size its IHDR gives: libpng inflates whatever follows the image's data to the stream's end,
// so a few MB of compressed zeros after it would otherwise cost seconds of CPU.
class PngDataCheck {
 public:
  explicit PngDataCheck(uint64_t raw_bytes) : limit_(raw_bytes + kSlack) { ok_ = inflateInit(&z_) == Z_OK; }
  ~PngDataCheck() { inflateEnd(&z_); }
  Status Feed(const unsigned char* data, size_t size) {
    if (!ok_) return Refuse("a PNG that cannot be checked (zlib)");
    if (ended_) return Status::Ok();  // libpng ignores data after the stream's end too
    z_.next_in = const_cast<Bytef*>(data);
    z_.avail_in = static_cast<uInt>(size);
    while (z_.avail_in > 0) {
      z_.next_out = scratch_;
      z_.avail_out = sizeof scratch_;
      const int r = inflate(&z_, Z_NO_FLUSH);
      if (z_.total_out > limit_)
        return Refuse("a PNG whose image data inflates to more than its " + std::to_string(limit_ - kSlack) +
                      " bytes (the decode limit)");
      if (r == Z_STREAM_END) {
        ended_ = true;
        break;
      }
      if (r != Z_OK && r != Z_BUF_ERROR) return Refuse("a PNG whose image data does not inflate");
      if (r == Z_BUF_ERROR && z_.avail_out > 0) break;  // needs the next chunk
    }
    return Status::Ok();
  }

 private:
  static constexpr uint64_t kSlack = 64 << 10;
  z_stream z_{};
  bool ok_ = false, ended_ = false;
  uint64_t limit_;
  Bytef scratch_[64 << 10];
};

// Finds IEND; with `kept`, copies the signature and the kept chunks there, and checks that the
// image data inflates to no more than the image needs.
Status WalkPng(const unsigned char* d, size_t n, const DecodeLimits& limits, size_t* end,
               std::vector<unsigned char>* kept) {
  size_t i = 8;
  // PngRawBytes reads IHDR's 13 bytes: the first chunk must be a whole one.
  if (n < 8 + 12 + 13 || Be32(d + 8) != 13 || std::memcmp(d + 12, "IHDR", 4) != 0)
    return Refuse("a PNG that does not start with a whole IHDR chunk");
  std::unique_ptr<PngDataCheck> data_check;
  if (kept) {
    kept->assign(d, d + 8);
    data_check = std::make_unique<PngDataCheck>(PngRawBytes(d));
  }
  for (int chunks = 1;; ++chunks) {
    if (chunks > limits.max_png_chunks)
      return Refuse("a PNG of more than " + std::to_string(limits.max_png_chunks) + " chunks (the decode limit)");
    if (n - i < 12) return Refuse("a PNG that ends before its IEND chunk");
    const size_t len = Be32(d + i);
    if (len > 0x7FFFFFFFu) return Refuse("a PNG chunk longer than 2^31 - 1 bytes");
    if (n - i - 12 < len) return Refuse("a PNG that ends inside a chunk");
    const unsigned char* type = d + i + 4;
    const size_t next = i + 12 + len;
    if (kept && PngChunkKept(type)) kept->insert(kept->end(), d + i, d + next);
    if (data_check && std::memcmp(type, "IDAT", 4) == 0) {
      if (Status s = data_check->Feed(d + i + 8, len); !s.ok()) return s;
    }
    i = next;
    if (std::memcmp(type, "IEND", 4) == 0) break;
  }
  *end = i;
  return Status::Ok();
}

// ---- The other formats' extents ----

// Where a BMP's pixel array ends, from its headers; the data's size when they do not say.
size_t BmpEnd(const unsigned char* d, size_t n, const ImageHeader& header) {
  if (n < 54 || Le32(d + 14) < 40) return n;
  const uint64_t offset = Le32(d + 10), bpp = Le16(d + 28), compression = Le32(d + 30), image = Le32(d + 34);
  uint64_t end = 0;
  if (compression == 0 || compression == 3) {  // BI_RGB, BI_BITFIELDS: rows padded to 4 bytes
    const uint64_t stride = (static_cast<uint64_t>(header.width) * bpp + 31) / 32 * 4;
    end = offset + stride * static_cast<uint64_t>(header.height);
  } else if (image > 0) {
    end = offset + image;
  }
  return end >= 54 && end <= n ? static_cast<size_t>(end) : n;
}

// Where a binary PPM/PGM's samples end: after the header's one whitespace byte, width x height
// samples of one (maxval < 256) or two bytes, three a pixel for P6.
size_t PnmEnd(const unsigned char* d, size_t n, const ImageHeader& header) {
  size_t i = 2;
  uint64_t maxval = 0;
  for (int field = 0; field < 3; ++field) {
    for (;;) {
      while (i < n && std::strchr(" \t\r\n\v\f", d[i]) && d[i]) ++i;
      if (i < n && d[i] == '#') {
        while (i < n && d[i] != '\n' && d[i] != '\r') ++i;
        continue;
      }
      break;
    }
    uint64_t v = 0;
    while (i < n && d[i] >= '0' && d[i] <= '9' && v < (uint64_t(1) << 40)) v = v * 10 + (d[i++] - '0');
    if (field == 2) maxval = v;
  }
  if (i >= n) return n;
  ++i;  // the one whitespace byte before the samples
  const uint64_t samples = static_cast<uint64_t>(header.width) * header.height * (d[1] == '6' ? 3 : 1);
  const uint64_t end = i + samples * (maxval > 255 ? 2 : 1);
  return end <= n ? static_cast<size_t>(end) : n;
}

}  // namespace

namespace {

// The header and walk of InspectEncodedImage. With `layout`, a JPEG's; with `png_kept`, a PNG's
// kept chunks (and its image data checked), for DecodeImage.
Status Walk(const char* data, size_t size, const DecodeLimits& limits, DecodedImage* out, JpegLayout* layout,
            std::vector<unsigned char>* png_kept) {
  out->encoded_size = 0;
  std::string why;
  if (!InspectImage(data, size, &out->header, &why)) return Refuse(why);
  const ImageHeader& h = out->header;
  // Each side first, so that the product cannot overflow.
  if (h.width > limits.max_pixels || h.height > limits.max_pixels || h.width * h.height > limits.max_pixels)
    return Refuse("an image of " + std::to_string(h.width) + "x" + std::to_string(h.height) +
                  " pixels; the limit is " + std::to_string(limits.max_pixels) + NameOf(limits.max_pixels_name));
  const auto* d = reinterpret_cast<const unsigned char*>(data);
  if (h.format == "jpeg") {
    JpegLayout own;
    if (!layout) layout = &own;
    if (Status s = WalkJpeg(d, size, limits, layout); !s.ok()) return s;
    out->encoded_size = layout->end;
  } else if (h.format == "png") {
    if (Status s = WalkPng(d, size, limits, &out->encoded_size, png_kept); !s.ok()) return s;
  } else if (h.format == "webp") {
    WebPBitstreamFeatures features;
    if (WebPGetFeatures(d, size, &features) != VP8_STATUS_OK) return Refuse("a WebP whose header cannot be read");
    if (features.has_animation) return Refuse("an animated WebP (send one frame)");
    const uint64_t end = uint64_t(Le32(d + 4)) + 8;
    out->encoded_size = end <= size ? static_cast<size_t>(end) : size;
  } else if (h.format == "bmp") {
    out->encoded_size = BmpEnd(d, size, h);
  } else {
    out->encoded_size = PnmEnd(d, size, h);
  }
  return Status::Ok();
}

}  // namespace

Status InspectEncodedImage(const char* data, size_t size, const DecodeLimits& limits, DecodedImage* out) {
  return Walk(data, size, limits, out, nullptr, nullptr);
}

Status DecodeImage(const char* data, size_t size, const DecodeOptions& options, DecodedImage* out) {
  JpegLayout layout;
  std::vector<unsigned char> png_kept;
  if (Status s = Walk(data, size, options.limits, out, &layout, &png_kept); !s.ok()) return s;
  out->bgr.release();
  if (out->header.format == "jpeg") {
    if (Status s = DecodeJpeg(reinterpret_cast<const unsigned char*>(data), size, options, layout, &out->bgr); !s.ok())
      return s;
  } else {
    try {
      out->bgr = out->header.format == "png"
                     ? cv::imdecode(png_kept, cv::IMREAD_COLOR)
                     : cv::imdecode(cv::Mat(1, static_cast<int>(out->encoded_size), CV_8U, const_cast<char*>(data)),
                                    cv::IMREAD_COLOR);
    } catch (const cv::Exception&) {
      out->bgr.release();
    }
    if (out->bgr.empty()) return Refuse("a " + out->header.format + " image that does not decode");
  }
  if (out->bgr.cols < options.min_side || out->bgr.rows < options.min_side)
    return Refuse("an image smaller than " + std::to_string(options.min_side) + "x" +
                  std::to_string(options.min_side) + " pixels");
  return Status::Ok();
}

Status DecodeImageFile(const std::string& path, const DecodeOptions& options, DecodedImage* out,
                       int64_t max_file_bytes) {
  std::ifstream in(path, std::ios::binary | std::ios::ate);
  if (!in) return Status::Error(StatusCode::kNotFound, path + ": cannot be opened");
  const std::streamoff size = in.tellg();
  if (size < 0) return Status::Error(StatusCode::kFailed, path + ": cannot be read");
  if (size > max_file_bytes)
    return Refuse(path + ": " + std::to_string(size) + " bytes, more than the " + std::to_string(max_file_bytes) +
                  " an image may have");
  std::string bytes(static_cast<size_t>(size), '\0');
  in.seekg(0);
  if (!in.read(bytes.data(), size)) return Status::Error(StatusCode::kFailed, path + ": cannot be read");
  Status s = DecodeImage(bytes.data(), bytes.size(), options, out);
  if (!s.ok()) s = Status::Error(s.code(), path + ": " + s.message());
  return s;
}

cv::Mat ReadImageFile(const std::string& path, std::string* why) {
  DecodedImage image;
  const Status s = DecodeImageFile(path, {}, &image);
  if (!s.ok()) {
    if (why) *why = s.message();
    return {};
  }
  return image.bgr;
}

}  // namespace revisit::inference
