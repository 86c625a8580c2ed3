// The bounded image decoder (inference/image_decoder.h): every hostile image of issue 29 made
// here, in the test, and refused or decoded within its limits; ordinary images decode exactly
// as cv::imdecode decodes them.
#include <sys/resource.h>

#include <cstring>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <png.h>
#include <zlib.h>

#include "inference/image_decoder.h"
#include "synthetic_images.h"

namespace {

using revisit::StatusCode;
using revisit::inference::DecodedImage;
using revisit::inference::DecodeImage;
using revisit::inference::DecodeLimits;
using revisit::inference::DecodeOptions;
using revisit::inference::InspectEncodedImage;
using revisit::testing::PlaceImage;

std::string Encode(const std::string& ext, const cv::Mat& img, const std::vector<int>& params = {}) {
  std::vector<uchar> out;
  EXPECT_TRUE(cv::imencode(ext, img, out, params)) << ext;
  return std::string(out.begin(), out.end());
}

cv::Mat Reference(const std::string& bytes, int flags = cv::IMREAD_COLOR) {
  return cv::imdecode(cv::Mat(1, static_cast<int>(bytes.size()), CV_8U, const_cast<char*>(bytes.data())), flags);
}

bool SamePixels(const cv::Mat& a, const cv::Mat& b) {
  return a.size() == b.size() && a.type() == b.type() && cv::norm(a, b, cv::NORM_INF) == 0;
}

DecodedImage MustDecode(const std::string& bytes, const DecodeOptions& options = {}) {
  DecodedImage out;
  const revisit::Status s = DecodeImage(bytes.data(), bytes.size(), options, &out);
  EXPECT_TRUE(s.ok()) << s.message();
  return out;
}

std::string Refusal(const std::string& bytes, const DecodeOptions& options = {}) {
  DecodedImage out;
  const revisit::Status s = DecodeImage(bytes.data(), bytes.size(), options, &out);
  EXPECT_FALSE(s.ok()) << "decoded";
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  return s.message();
}

// The segments of a JPEG up to EOI: (marker, start offset, end offset) with scans' entropy data
// included in their SOS segment.
struct Segment {
  unsigned char marker;
  size_t begin, end;
};
std::vector<Segment> JpegSegments(const std::string& j) {
  std::vector<Segment> out;
  size_t i = 2;
  while (i + 4 <= j.size()) {
    const auto m = static_cast<unsigned char>(j[i + 1]);
    if (m == 0xD9) break;
    size_t end = i + 2 + (static_cast<unsigned char>(j[i + 2]) << 8 | static_cast<unsigned char>(j[i + 3]));
    if (m == 0xDA) {
      while (end + 1 < j.size() &&
             !(static_cast<unsigned char>(j[end]) == 0xFF && j[end + 1] != 0 &&
               !(static_cast<unsigned char>(j[end + 1]) >= 0xD0 && static_cast<unsigned char>(j[end + 1]) <= 0xD7)))
        ++end;
    }
    out.push_back({m, i, end});
    i = end;
  }
  return out;
}

std::string PngChunk(const std::string& type, const std::string& data) {
  std::string c;
  for (int s = 24; s >= 0; s -= 8) c += static_cast<char>((data.size() >> s) & 0xFF);
  c += type + data;
  uLong crc = crc32(0, reinterpret_cast<const Bytef*>(type.data()), 4);
  crc = crc32(crc, reinterpret_cast<const Bytef*>(data.data()), static_cast<uInt>(data.size()));
  for (int s = 24; s >= 0; s -= 8) c += static_cast<char>((crc >> s) & 0xFF);
  return c;
}

long PeakRssKb() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return u.ru_maxrss;
}

TEST(ImageDecoder, ordinary_images_decode_as_opencv_decodes_them) {
  const cv::Mat img = PlaceImage(3);
  cv::Mat grey;
  cv::cvtColor(img, grey, cv::COLOR_BGR2GRAY);
  for (const std::string& bytes :
       {Encode(".jpg", img), Encode(".jpg", grey), Encode(".jpg", img, {cv::IMWRITE_JPEG_PROGRESSIVE, 1}),
        Encode(".png", img), Encode(".png", grey), Encode(".bmp", img), Encode(".ppm", img), Encode(".pgm", grey),
        Encode(".webp", img)}) {
    const DecodedImage d = MustDecode(bytes);
    EXPECT_TRUE(SamePixels(d.bgr, Reference(bytes))) << d.header.format;
    EXPECT_EQ(d.encoded_size, bytes.size()) << d.header.format;
  }
}

TEST(ImageDecoder, a_large_jpeg_is_decoded_at_the_scale_opencv_reduces_to) {
  cv::Mat big;
  cv::resize(PlaceImage(4), big, {1400, 1050});
  const std::string jpeg = Encode(".jpg", big);
  DecodeOptions o;
  o.reduce_to_width = 160, o.reduce_to_height = 120;
  const DecodedImage d = MustDecode(jpeg, o);  // 1400 / 4 = 350 >= 2 x 160; 1400 / 8 < 320
  EXPECT_EQ(d.bgr.cols, 350);
  EXPECT_TRUE(SamePixels(d.bgr, Reference(jpeg, cv::IMREAD_REDUCED_COLOR_4)));
}

TEST(ImageDecoder, exif_orientation_is_applied_as_opencv_applies_it) {
  cv::Mat wide;
  cv::resize(PlaceImage(5), wide, {96, 48});
  const std::string jpeg = Encode(".jpg", wide);
  // APP1 "Exif", big-endian TIFF, IFD0 with one entry: orientation (0x0112) SHORT 6 (rotate 90 cw).
  const std::string tiff("MM\0*\0\0\0\x08\0\x01\x01\x12\0\x03\0\0\0\x01\0\x06\0\0\0\0\0\0", 26);
  const std::string payload = std::string("Exif\0\0", 6) + tiff;
  std::string app1 = "\xFF\xE1";
  app1 += static_cast<char>((payload.size() + 2) >> 8);
  app1 += static_cast<char>((payload.size() + 2) & 0xFF);
  const std::string rotated = jpeg.substr(0, 2) + app1 + payload + jpeg.substr(2);
  const DecodedImage d = MustDecode(rotated);
  EXPECT_EQ(d.bgr.cols, 48);
  EXPECT_EQ(d.bgr.rows, 96);
  EXPECT_TRUE(SamePixels(d.bgr, Reference(rotated)));
}

TEST(ImageDecoder, rejects_a_progressive_jpeg_scan_bomb_by_its_scan_count) {
  // Issue 29: thousands of AC refinement scans over every block, each costing a pass over the
  // image. Made from a real progressive JPEG by repeating its last (refinement) scan.
  cv::Mat grey;
  cv::cvtColor(PlaceImage(6), grey, cv::COLOR_BGR2GRAY);
  cv::resize(grey, grey, {800, 600});
  const std::string jpeg = Encode(".jpg", grey, {cv::IMWRITE_JPEG_PROGRESSIVE, 1});
  const auto segments = JpegSegments(jpeg);
  ASSERT_FALSE(segments.empty());
  const Segment last = segments.back();
  ASSERT_EQ(last.marker, 0xDA);
  const std::string scan = jpeg.substr(last.begin, last.end - last.begin);
  std::string bomb = jpeg.substr(0, last.end);
  for (int i = 0; i < 3000; ++i) bomb += scan;
  bomb += "\xFF\xD9";
  const std::string message = Refusal(bomb);
  EXPECT_NE(message.find("more than 64 scans"), std::string::npos) << message;
  // The same limit, lowered, refuses the honest file too: the count is the file's own.
  DecodeOptions strict;
  strict.limits.max_jpeg_scans = 2;
  EXPECT_NE(Refusal(jpeg, strict).find("more than 2 scans"), std::string::npos);
  EXPECT_TRUE(MustDecode(jpeg).bgr.cols == 800);
}

TEST(ImageDecoder, jpeg_working_memory_is_capped) {
  cv::Mat big;
  cv::resize(PlaceImage(7), big, {1600, 1200});
  const std::string progressive = Encode(".jpg", big, {cv::IMWRITE_JPEG_PROGRESSIVE, 1});
  DecodeOptions small;
  small.limits.max_jpeg_memory_bytes = 1 << 20;  // a progressive image's coefficients need ~11 MB
  EXPECT_NE(Refusal(progressive, small).find("does not decode"), std::string::npos);
  EXPECT_EQ(MustDecode(progressive).bgr.cols, 1600);  // within the default
}

TEST(ImageDecoder, png_text_chunks_are_skipped_not_inflated) {
  // Issue 29: zTXt and iTXt chunks that each inflate to 7.9 MB, just under libpng's per-chunk
  // default of 8,000,000 bytes (above it libpng stops inflating, "truncated"). The issue measured
  // them held in memory (+464 MB for 462 KB); through cv::imdecode on this machine's libpng the
  // peak grew 8 MB, but all 60 are inflated: 2.8 s of CPU for this file (measured once, with a
  // build running beside it). Skipped here, so the bound below holds either way.
  const cv::Mat img = PlaceImage(8)(cv::Rect(0, 0, 8, 8)).clone();
  const std::string png = Encode(".png", img);
  const std::string zeros(7'900'000, '\0');
  uLongf packed_size = compressBound(zeros.size());
  std::string packed(packed_size, '\0');
  ASSERT_EQ(compress2(reinterpret_cast<Bytef*>(packed.data()), &packed_size,
                      reinterpret_cast<const Bytef*>(zeros.data()), zeros.size(), 9),
            Z_OK);
  packed.resize(packed_size);
  std::string bomb = png.substr(0, 33);  // signature + IHDR
  for (int i = 0; i < 30; ++i) {
    bomb += PngChunk("zTXt", std::string("Comment\0\0", 9) + packed);
    // keyword, NUL, compressed, method 0, empty language tag and translated keyword
    bomb += PngChunk("iTXt", std::string("Comment\0\x01\0\0\0", 12) + packed);
  }
  bomb += png.substr(33);
  ASSERT_LT(bomb.size(), 1u << 20);
  const long before = PeakRssKb();
  const DecodedImage d = MustDecode(bomb);
  EXPECT_LT(PeakRssKb() - before, 50 * 1024) << "kB of peak memory for a " << bomb.size() << "-byte PNG";
  EXPECT_TRUE(SamePixels(d.bgr, img));
  EXPECT_EQ(d.encoded_size, bomb.size());
}

TEST(ImageDecoder, png_chunk_count_and_structure_are_checked) {
  const std::string png = Encode(".png", PlaceImage(9));
  std::string many = png.substr(0, 33);
  for (int i = 0; i < 200; ++i) many += PngChunk("tEXt", "k\0v");
  many += png.substr(33);
  DecodeOptions o;
  o.limits.max_png_chunks = 100;
  EXPECT_NE(Refusal(many, o).find("more than 100 chunks"), std::string::npos);
  EXPECT_TRUE(MustDecode(many).bgr.cols > 0);
  EXPECT_NE(Refusal(png.substr(0, png.size() - 12)).find("IEND"), std::string::npos);  // IEND cut off
  EXPECT_NE(Refusal(png.substr(0, 60)).find("ends inside a chunk"), std::string::npos);
  // Cut inside IHDR (the fuzzer's find: the walk read IHDR's fields past the end), or with another
  // chunk first.
  for (size_t cut : {28, 32})
    EXPECT_NE(Refusal(png.substr(0, cut)).find("IHDR"), std::string::npos) << cut;
  std::string text_first = png.substr(0, 8) + PngChunk("tEXt", "k\0v") + png.substr(8);
  Refusal(text_first);  // refused (IHDR must come first)
}

TEST(ImageDecoder, an_animated_webp_is_refused) {
  // RIFF/WEBP with a VP8X header whose animation flag is set, and an ANIM chunk.
  std::string vp8x("VP8X\x0a\0\0\0\x02\0\0\0\x0f\0\0\x0f\0\0", 18);  // 16 x 16 canvas
  std::string anim("ANIM\x06\0\0\0\0\0\0\0\0\0", 14);
  std::string body = "WEBP" + vp8x + anim;
  std::string riff = "RIFF";
  for (int s = 0; s < 32; s += 8) riff += static_cast<char>((body.size() >> s) & 0xFF);
  const std::string message = Refusal(riff + body);
  EXPECT_NE(message.find("animated"), std::string::npos) << message;
}

TEST(ImageDecoder, the_encoded_size_leaves_out_what_follows_the_image) {
  // Issue 29: a kept image must be the image, not 30 MiB appended to it.
  const cv::Mat img = PlaceImage(10);
  cv::Mat grey;
  cv::cvtColor(img, grey, cv::COLOR_BGR2GRAY);
  const std::string junk(4096, 'J');
  for (const std::string& bytes : {Encode(".jpg", img), Encode(".png", img), Encode(".bmp", img), Encode(".ppm", img),
                                   Encode(".pgm", grey), Encode(".webp", img)}) {
    DecodedImage d;
    const std::string padded = bytes + junk;
    ASSERT_TRUE(InspectEncodedImage(padded.data(), padded.size(), {}, &d).ok()) << bytes.substr(0, 2);
    EXPECT_EQ(d.encoded_size, bytes.size()) << d.header.format;
    EXPECT_TRUE(SamePixels(MustDecode(padded).bgr, Reference(bytes))) << d.header.format;
  }
}

TEST(ImageDecoder, the_pixel_limit_is_read_from_the_header_before_decoding) {
  std::string pgm = "P5\n30000 30000\n255\n" + std::string(64, 'x');
  const std::string message = Refusal(pgm);
  EXPECT_NE(message.find("30000x30000"), std::string::npos) << message;
  EXPECT_NE(message.find("the limit is 16000000"), std::string::npos) << message;
  EXPECT_NE(Refusal("not an image").find("not an accepted image format"), std::string::npos);
  const std::string tiny = Encode(".png", PlaceImage(1)(cv::Rect(0, 0, 4, 4)).clone());
  EXPECT_NE(Refusal(tiny).find("smaller than 8x8"), std::string::npos);
}

TEST(ImageDecoder, a_truncated_jpeg_decodes_what_it_has_or_is_refused) {
  const std::string jpeg = Encode(".jpg", PlaceImage(11));
  EXPECT_NE(Refusal(jpeg.substr(0, 200)).find("header cannot be read"), std::string::npos);
  // Cut in the middle of its scan: the rows it holds decode as OpenCV decodes them; libjpeg
  // fills the rest (OpenCV fills it otherwise).
  const std::string half = jpeg.substr(0, jpeg.size() / 2);
  const DecodedImage d = MustDecode(half);
  const cv::Mat ref = Reference(half);
  ASSERT_EQ(d.bgr.size(), ref.size());
  const cv::Rect top(0, 0, ref.cols, ref.rows / 4);
  EXPECT_TRUE(SamePixels(d.bgr(top), ref(top)));
}

TEST(ImageDecoder, an_arithmetic_coded_jpeg_is_refused) {
  // Its work is not bounded by its size: 1.7 KB of near-certain decisions cost 6 s (issue 29 review).
  std::string jpeg = Encode(".jpg", PlaceImage(12));
  const size_t sof = jpeg.find("\xFF\xC0");
  ASSERT_NE(sof, std::string::npos);
  jpeg[sof + 1] = static_cast<char>(0xC9);  // SOF9: sequential, arithmetic coding
  EXPECT_NE(Refusal(jpeg).find("arithmetic-coded"), std::string::npos);
}

TEST(ImageDecoder, a_stuffed_zero_between_segments_hides_nothing_from_the_walk) {
  // libjpeg skips FF 00 outside a scan as garbage; read as a marker with a length, it would hide
  // what follows (here: every segment, so that the image seemed to end at the junk's FF D9).
  const std::string jpeg = Encode(".jpg", PlaceImage(13));
  ASSERT_LT(jpeg.size(), 0x7FFFu);
  const std::string tricked = jpeg.substr(0, 2) + std::string("\xFF\x00\x7F\xFF", 4) + jpeg.substr(2);
  const std::string padded = tricked + std::string(40000, 'J') + "\xFF\xD9";
  DecodedImage d;
  ASSERT_TRUE(InspectEncodedImage(padded.data(), padded.size(), {}, &d).ok());
  EXPECT_EQ(d.encoded_size, tricked.size());
  EXPECT_TRUE(SamePixels(MustDecode(padded).bgr, Reference(jpeg)));
}

std::string PngFromRaw(int width, int height, const std::string& raw) {
  std::string ihdr(13, '\0');
  for (int s = 0; s < 4; ++s) ihdr[s] = static_cast<char>((width >> (24 - 8 * s)) & 0xFF);
  for (int s = 0; s < 4; ++s) ihdr[4 + s] = static_cast<char>((height >> (24 - 8 * s)) & 0xFF);
  ihdr[8] = 8, ihdr[9] = 2;  // 8-bit RGB, not interlaced
  uLongf size = compressBound(raw.size());
  std::string packed(size, '\0');
  EXPECT_EQ(compress2(reinterpret_cast<Bytef*>(packed.data()), &size, reinterpret_cast<const Bytef*>(raw.data()),
                      raw.size(), 9),
            Z_OK);
  packed.resize(size);
  return std::string("\x89PNG\r\n\x1a\n", 8) + PngChunk("IHDR", ihdr) + PngChunk("IDAT", packed) + PngChunk("IEND", "");
}

TEST(ImageDecoder, png_image_data_that_inflates_past_the_image_is_refused) {
  // libpng inflates whatever follows the rows to the stream's end: 4 GB of zeros in a 4 MB file
  // cost 13 s (issue 29 review). The rows of a 64 x 64 RGB image, then 64 MB of zeros.
  std::string rows;
  for (int y = 0; y < 64; ++y) {
    rows += '\0';  // filter: none
    for (int x = 0; x < 64 * 3; ++x) rows += static_cast<char>((x * 7 + y * 3) & 0xFF);
  }
  const std::string honest = PngFromRaw(64, 64, rows);
  EXPECT_TRUE(SamePixels(MustDecode(honest).bgr, Reference(honest)));
  const std::string bomb = PngFromRaw(64, 64, rows + std::string(64 << 20, '\0'));
  ASSERT_LT(bomb.size(), 1u << 20);
  EXPECT_NE(Refusal(bomb).find("inflates to more than"), std::string::npos);
}

// An Adam7-interlaced PNG written by libpng itself (OpenCV writes none).
std::string InterlacedPng(const cv::Mat& bgr, int bit_depth) {
  std::string out;
  png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
  png_infop info = png_create_info_struct(png);
  png_set_write_fn(
      png, &out, [](png_structp p, png_bytep data, png_size_t n) {
        static_cast<std::string*>(png_get_io_ptr(p))->append(reinterpret_cast<const char*>(data), n);
      },
      nullptr);
  png_set_IHDR(png, info, bgr.cols, bgr.rows, bit_depth, PNG_COLOR_TYPE_RGB, PNG_INTERLACE_ADAM7,
               PNG_COMPRESSION_TYPE_DEFAULT, PNG_FILTER_TYPE_DEFAULT);
  png_write_info(png, info);
  png_set_bgr(png);
  if (bit_depth == 16) png_set_swap(png);
  cv::Mat pixels;
  bgr.convertTo(pixels, bit_depth == 16 ? CV_16UC3 : CV_8UC3, bit_depth == 16 ? 257.0 : 1.0);
  std::vector<png_bytep> rows(pixels.rows);
  for (int y = 0; y < pixels.rows; ++y) rows[y] = pixels.ptr(y);
  png_write_image(png, rows.data());
  png_write_end(png, nullptr);
  png_destroy_write_struct(&png, &info);
  return out;
}

TEST(ImageDecoder, interlaced_pngs_of_any_size_decode) {
  for (const cv::Size size : {cv::Size(333, 111), cv::Size(9, 8), cv::Size(8, 17)}) {
    cv::Mat img;
    cv::resize(PlaceImage(14), img, size);
    for (int depth : {8, 16}) {
      const std::string png = InterlacedPng(img, depth);
      ASSERT_EQ(static_cast<unsigned char>(png[28]), 1) << "not interlaced";
      const DecodedImage d = MustDecode(png);
      EXPECT_TRUE(SamePixels(d.bgr, Reference(png))) << size << " depth " << depth;
    }
  }
}

TEST(ImageDecoder, png_exif_orientation_is_applied_as_opencv_applies_it) {
  cv::Mat wide;
  cv::resize(PlaceImage(15), wide, {64, 32});
  const std::string png = Encode(".png", wide);
  const std::string tiff("MM\0*\0\0\0\x08\0\x01\x01\x12\0\x03\0\0\0\x01\0\x06\0\0\0\0\0\0", 26);
  const std::string rotated = png.substr(0, 33) + PngChunk("eXIf", tiff) + png.substr(33);
  const DecodedImage d = MustDecode(rotated);
  EXPECT_TRUE(SamePixels(d.bgr, Reference(rotated)));
  EXPECT_EQ(d.bgr.cols, 32);  // rotated a quarter turn, as OpenCV 4.6 reads eXIf
}

}  // namespace
