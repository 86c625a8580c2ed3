// Robot recordings read as traversals: the images of one camera topic of a ROS 1 bag or a
// ROS 2 bag (sqlite3 storage), or the frames of a video, in order, subsampled, each with its
// stamp and, where the recording has a pose or GNSS topic, the position interpolated to it.
// The CLI's `upload --bag/--video` and revisit-eval's --reference-bag read through this.
#pragma once

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "common/status.h"

namespace revisit::recording {

struct Options {
  std::string topic;      // image topic (bags; not videos): sensor_msgs CompressedImage or Image
  std::string pose_topic;  // optional: nav_msgs/Odometry or geometry_msgs/PoseStamped (bags)
  std::string gps_topic;   // optional: sensor_msgs/NavSatFix (bags)
  int64_t every_frames = 1;  // keep every N-th image (1 = all)
  double every_s = 0;        // keep an image only when at least this many seconds (of stamps) after the last kept
};

// A position at an image's stamp, interpolated linearly between the two samples of the pose or
// fix topic around it (none outside their span, or across a gap of more than kMaxPoseGapS).
struct Pose {
  double x = 0, y = 0, z = 0;  // metres, in the pose messages' frame
  double yaw = 0;              // radians, about z, from the orientation quaternion
};
struct Fix {
  double lat = 0, lon = 0;  // degrees
  std::optional<double> alt;  // metres, where the fixes have one (NaN altitudes are left out)
};
inline constexpr double kMaxPoseGapS = 2.0;

// One kept image.
struct Frame {
  int64_t index = 0;  // among the topic's messages (or the video's frames), from 0, before subsampling
  double stamp = 0;   // seconds: the header stamp (the bag's receive time where that is 0); a video's position
  std::string name;   // "000123_1700000000.123456": index and stamp
  std::string image;  // encoded bytes, as recorded (CompressedImage, video frames as PNG) or raw pixels as PNG
  std::optional<Pose> pose;
  std::optional<Fix> fix;
  std::string problem;  // non-empty: this message is no image revisitd takes (why); image is empty
};

class Recording {
 public:
  virtual ~Recording() = default;

  // Opens `path` (a ROS 1 .bag; a ROS 2 bag folder with metadata.yaml or its .db3 file; or,
  // with `video`, a video file OpenCV reads) and reads it once: every image's stamp, and the
  // poses and fixes. kNotFound for a missing file or topic (naming the topics there are),
  // kInvalidArgument for a topic of another type or an unreadable storage (MCAP), kCorrupt for
  // a damaged or truncated file.
  static StatusOr<std::unique_ptr<Recording>> Open(const std::string& path, bool video, const Options& options);

  // What Open read: the kind ("ROS 1 bag", "ROS 2 bag", "video"), the topic's message type,
  // its image count before subsampling, and how many images are kept.
  virtual std::string Kind() const = 0;
  virtual std::string MessageType() const = 0;
  virtual int64_t TotalImages() const = 0;
  size_t size() const { return kept_.size(); }

  // The k-th kept image, k = 0, 1, ... in order (each once; a smaller k than the last one read
  // reads the file again). A message that is no image gives a Frame with `problem`; a file that
  // fails to read gives kCorrupt.
  Status Read(size_t k, Frame* out);

 protected:
  struct Entry {
    int64_t index;   // the message's place in the topic
    double stamp;    // seconds
    int64_t handle;  // the backend's own (a row id)
  };
  // Backends: fill `all` with every image message's entry in order, and `poses` / `fixes`.
  struct PoseSample {
    double stamp;
    Pose pose;
  };
  struct FixSample {
    double stamp;
    Fix fix;
  };
  virtual Status Scan(const Options& options, std::vector<Entry>* all, std::vector<PoseSample>* poses,
                      std::vector<FixSample>* fixes) = 0;
  // The image of `entry` (entries come in increasing order from one Rewind to the next).
  virtual Status ReadImage(const Entry& entry, std::string* image, std::string* problem) = 0;
  virtual Status Rewind() = 0;

 private:
  Status Init(const Options& options);
  std::vector<Entry> kept_;
  std::vector<PoseSample> poses_;
  std::vector<FixSample> fixes_;
  int64_t next_ = 0;  // the kept index Read expects next
};

// Where positions are read between samples; exposed for tests.
std::optional<Pose> InterpolatePose(double stamp, double t0, const Pose& a, double t1, const Pose& b);

}  // namespace revisit::recording
