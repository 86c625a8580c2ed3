// Videos through OpenCV's videoio (FFmpeg on Debian): every frame's position, then frames by index.
#include <cmath>
#include <vector>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/videoio.hpp>

#include "recording/backends.h"

namespace revisit::recording {

namespace {

class Video : public Recording {
 public:
  explicit Video(std::string path) : path_(std::move(path)) {}
  std::string Kind() const override { return "video"; }
  std::string MessageType() const override { return codec_; }
  int64_t TotalImages() const override { return total_; }

 protected:
  Status Scan(const Options& options, std::vector<Entry>* all, std::vector<PoseSample>*,
              std::vector<FixSample>*) override {
    Status s = Rewind();
    if (!s.ok()) return s;
    const int fourcc = static_cast<int>(capture_.get(cv::CAP_PROP_FOURCC));
    for (int i = 0; i < 4; ++i) {
      const char c = static_cast<char>((fourcc >> (8 * i)) & 0xff);
      if (c > ' ' && c < 127) codec_ += c;
    }
    const double fps = capture_.get(cv::CAP_PROP_FPS);
    // Positions are read after each grab (decoding without the colour conversion); a
    // container without them gets index / fps.
    for (int64_t i = 0; capture_.grab(); ++i) {
      double t = capture_.get(cv::CAP_PROP_POS_MSEC) / 1000.0;
      if (!std::isfinite(t) || (t <= 0 && i > 0)) t = fps > 0 ? static_cast<double>(i) / fps : static_cast<double>(i);
      all->push_back({i, t, i});
    }
    total_ = static_cast<int64_t>(all->size());
    if (all->empty())
      return Status::Error(StatusCode::kCorrupt, path_ + ": OpenCV opened the video but read no frame from it");
    return Status::Ok();
  }

  Status ReadImage(const Entry& e, std::string* image, std::string* problem) override {
    while (at_ <= e.index) {
      if (!capture_.grab())
        return Status::Error(StatusCode::kCorrupt, path_ + ": the video ended at frame " + std::to_string(at_) +
                                                       " on the second read, though the first read " +
                                                       std::to_string(total_));
      ++at_;
    }
    cv::Mat frame;
    if (!capture_.retrieve(frame) || frame.empty()) {
      *problem = "frame " + std::to_string(e.index) + " could not be decoded";
      return Status::Ok();
    }
    // JPEG at quality 95: the frames were lossy already, and a rerun encodes the same bytes.
    std::vector<uint8_t> buf;
    if (!cv::imencode(".jpg", frame, buf, {cv::IMWRITE_JPEG_QUALITY, 95})) {
      *problem = "frame " + std::to_string(e.index) + " could not be encoded";
      return Status::Ok();
    }
    image->assign(buf.begin(), buf.end());
    return Status::Ok();
  }

  Status Rewind() override {
    capture_.release();
    if (!capture_.open(path_, cv::CAP_ANY))
      return Status::Error(StatusCode::kInvalidArgument,
                           path_ + ": OpenCV cannot read this video (it reads what its FFmpeg backend reads)");
    at_ = 0;
    return Status::Ok();
  }

 private:
  const std::string path_;
  cv::VideoCapture capture_;
  std::string codec_;
  int64_t total_ = 0;
  int64_t at_ = 0;  // frames grabbed since the last Rewind
};

}  // namespace

std::unique_ptr<Recording> MakeVideo(const std::string& path) { return std::make_unique<Video>(path); }

}  // namespace revisit::recording
