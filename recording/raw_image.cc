#include "recording/raw_image.h"

#include <algorithm>
#include <cctype>
#include <vector>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

namespace revisit::recording {

namespace {

struct EncodingInfo {
  const char* name;
  int type;        // OpenCV type of the message's pixels
  int conversion;  // cv::cvtColor code to BGR or grey; -1 none
};

// ROS's Bayer names give the colours of the first row's first two pixels; OpenCV's name the
// second row's second and third, so each maps to the OpenCV pattern one step down and right
// (as cv_bridge maps them).
constexpr EncodingInfo kEncodings[] = {
    {"bgr8", CV_8UC3, -1},
    {"rgb8", CV_8UC3, cv::COLOR_RGB2BGR},
    {"bgra8", CV_8UC4, cv::COLOR_BGRA2BGR},
    {"rgba8", CV_8UC4, cv::COLOR_RGBA2BGR},
    {"mono8", CV_8UC1, -1},
    {"8UC1", CV_8UC1, -1},
    {"mono16", CV_16UC1, -1},
    {"bayer_rggb8", CV_8UC1, cv::COLOR_BayerBG2BGR},
    {"bayer_bggr8", CV_8UC1, cv::COLOR_BayerRG2BGR},
    {"bayer_gbrg8", CV_8UC1, cv::COLOR_BayerGR2BGR},
    {"bayer_grbg8", CV_8UC1, cv::COLOR_BayerGB2BGR},
};

std::string Lower(std::string s) {
  std::transform(s.begin(), s.end(), s.begin(), [](unsigned char c) { return std::tolower(c); });
  return s;
}

}  // namespace

const char* SupportedRawEncodings() {
  return "bgr8, rgb8, bgra8, rgba8, mono8, 8UC1, mono16, bayer_rggb8, bayer_bggr8, bayer_gbrg8, bayer_grbg8";
}

Status EncodeRawImage(const RawImage& image, ImageCodec codec, std::string* out) {
  const EncodingInfo* info = nullptr;
  for (const auto& e : kEncodings)
    if (image.encoding == e.name) info = &e;
  if (!info)
    return Status::Error(StatusCode::kInvalidArgument, "raw image encoding '" + image.encoding +
                                                           "' is not read (these are: " + SupportedRawEncodings() +
                                                           ")");
  if (image.width == 0 || image.height == 0 || image.width > kMaxRawSide || image.height > kMaxRawSide ||
      uint64_t{image.width} * image.height > kMaxRawPixels)
    return Status::Error(StatusCode::kInvalidArgument,
                         "raw image of " + std::to_string(image.width) + "x" + std::to_string(image.height) +
                             " pixels: each side must be 1 to " + std::to_string(kMaxRawSide) + ", and at most " +
                             std::to_string(kMaxRawPixels) + " pixels in all");
  const size_t row = size_t{image.width} * CV_ELEM_SIZE(info->type);
  if (image.step < row)
    return Status::Error(StatusCode::kInvalidArgument, "raw image step " + std::to_string(image.step) +
                                                           " is shorter than a row of " + std::to_string(image.width) +
                                                           " " + image.encoding + " pixels (" +
                                                           std::to_string(row) + " bytes)");
  if (!image.data || image.size / image.step < image.height)
    return Status::Error(StatusCode::kInvalidArgument,
                         "raw image holds " + std::to_string(image.size) + " bytes, fewer than its " +
                             std::to_string(image.height) + " rows of " + std::to_string(image.step));
  if (image.step % CV_ELEM_SIZE(info->type) != 0)
    return Status::Error(StatusCode::kInvalidArgument, "raw image step " + std::to_string(image.step) +
                                                           " is not a whole number of " + image.encoding + " pixels");
  std::vector<uint8_t> buf;
  // OpenCV refuses what it cannot convert (a Bayer mosaic too small to demosaic) by throwing.
  try {
    // A view of the message's bytes; nothing is written through it.
    const cv::Mat pixels(static_cast<int>(image.height), static_cast<int>(image.width), info->type,
                         const_cast<uint8_t*>(image.data), image.step);
    cv::Mat picture;
    if (info->type == CV_16UC1) {
      cv::Mat native = pixels.clone();
      const bool host_big = [] {
        const uint16_t one = 1;
        return *reinterpret_cast<const uint8_t*>(&one) == 0;
      }();
      if (image.big_endian != host_big)
        native.forEach<uint16_t>([](uint16_t& v, const int*) { v = static_cast<uint16_t>((v << 8) | (v >> 8)); });
      native.convertTo(picture, CV_8U, 1.0 / 256);
    } else if (info->conversion >= 0) {
      cv::cvtColor(pixels, picture, info->conversion);
    } else {
      picture = pixels;
    }
    const bool ok = codec == ImageCodec::kPng
                        ? cv::imencode(".png", picture, buf, {cv::IMWRITE_PNG_COMPRESSION, 1})
                        : cv::imencode(".jpg", picture, buf, {cv::IMWRITE_JPEG_QUALITY, 95});
    if (!ok) return Status::Error(StatusCode::kFailed, "OpenCV could not encode the raw image");
  } catch (const cv::Exception& e) {
    return Status::Error(StatusCode::kInvalidArgument, "raw " + image.encoding + " image OpenCV cannot convert: " + e.what());
  }
  out->assign(buf.begin(), buf.end());
  return Status::Ok();
}

Status CheckCompressedFormat(const std::string& format) {
  const std::string f = Lower(format);
  if (f.find("compresseddepth") != std::string::npos)
    return Status::Error(StatusCode::kInvalidArgument,
                         "compressed image format '" + format + "' is a depth image, not a camera picture");
  // image_transport writes "ENCODING; CODEC compressed ENCODING"; bare "jpeg" / "png" from
  // other drivers. An empty format is taken: the bytes say what they are.
  if (f.empty() || f.find("jpeg") != std::string::npos || f.find("jpg") != std::string::npos ||
      f.find("png") != std::string::npos || f.find("webp") != std::string::npos)
    return Status::Ok();
  return Status::Error(StatusCode::kInvalidArgument,
                       "compressed image format '" + format + "' is not read (JPEG, PNG and WebP are)");
}

}  // namespace revisit::recording
