// ROS 1 bags through librosbag (rosbag_storage): the bag's index, chunks and compression are
// the library's; each message's bytes are checked to hold the lengths they claim, then
// deserialised with roscpp's serialisation into the sensor_msgs / nav_msgs / geometry_msgs types.
#include <cmath>
#include <initializer_list>
#include <memory>
#include <vector>

#include <geometry_msgs/PoseStamped.h>
#include <nav_msgs/Odometry.h>
#include <rosbag/bag.h>
#include <rosbag/view.h>
#include <sensor_msgs/CompressedImage.h>
#include <sensor_msgs/Image.h>
#include <sensor_msgs/NavSatFix.h>

#include "recording/backends.h"
#include "recording/raw_image.h"

namespace revisit::recording {

namespace {

// A message's layout, field by field: n > 0 is n bytes, kSized a uint32 length and that many
// bytes (a string or a uint8[]). roscpp's deserialiser sizes a string or vector from its length
// before it checks the bytes are there, so a damaged length would ask for up to 4 GiB: lengths
// are checked here first.
constexpr int kSized = -1;
constexpr int kHeader[] = {12, kSized};  // seq, stamp; frame_id

bool Fits(const std::vector<uint8_t>& bytes, std::initializer_list<int> layout) {
  size_t at = 0;
  auto take = [&](int field) {
    if (field > 0) {
      if (bytes.size() - at < static_cast<size_t>(field)) return false;
      at += static_cast<size_t>(field);
      return true;
    }
    if (bytes.size() - at < 4) return false;
    const uint32_t n = uint32_t{bytes[at]} | uint32_t{bytes[at + 1]} << 8 | uint32_t{bytes[at + 2]} << 16 |
                       uint32_t{bytes[at + 3]} << 24;
    at += 4;
    if (bytes.size() - at < n) return false;
    at += n;
    return true;
  };
  for (int f : kHeader)
    if (!take(f)) return false;
  for (int f : layout)
    if (!take(f)) return false;
  return true;
}

// The layouts after the header.
const std::initializer_list<int> kCompressedImage = {kSized, kSized};                // format, data
const std::initializer_list<int> kImage = {4, 4, kSized, 1, 4, kSized};              // h, w, encoding, be, step, data
const std::initializer_list<int> kOdometry = {kSized, (7 + 36 + 6 + 36) * 8};        // child_frame_id, pose, twist
const std::initializer_list<int> kPoseStamped = {7 * 8};                              // pose
const std::initializer_list<int> kNavSatFix = {1, 2, 3 * 8, 9 * 8, 1};                // status, lat/lon/alt, cov

// The message's bytes, checked against `layout`, deserialised into `msg`; false with `why`.
template <typename M>
bool Decode(const rosbag::MessageInstance& m, std::initializer_list<int> layout, M* msg, std::string* why) {
  const uint32_t size = m.size();
  if (size > kMaxMessageBytes) {
    *why = "a message of " + std::to_string(size) + " bytes, more than an image is taken";
    return false;
  }
  try {
    std::vector<uint8_t> bytes(size);
    ros::serialization::OStream out(bytes.data(), size);
    m.write(out);
    if (!Fits(bytes, layout)) {
      *why = "a damaged message (its lengths run past its " + std::to_string(size) + " bytes)";
      return false;
    }
    ros::serialization::IStream in(bytes.data(), size);
    ros::serialization::deserialize(in, *msg);
  } catch (const rosbag::BagException& e) {
    *why = std::string("a damaged message (") + e.what() + ")";
    return false;
  } catch (const ros::Exception& e) {
    *why = std::string("a damaged message (") + e.what() + ")";
    return false;
  }
  return true;
}

class Ros1Bag : public Recording {
 public:
  explicit Ros1Bag(std::string path) : path_(std::move(path)) {}
  std::string Kind() const override { return "ROS 1 bag"; }
  std::string MessageType() const override { return type_; }
  int64_t TotalImages() const override { return total_; }

 protected:
  Status Scan(const Options& options, std::vector<Entry>* all, std::vector<PoseSample>* poses,
              std::vector<FixSample>* fixes) override {
    try {
      bag_.open(path_, rosbag::bagmode::Read);
    } catch (const rosbag::BagUnindexedException&) {
      return Status::Error(StatusCode::kCorrupt, path_ + " has no index (a recording that was cut short): "
                                                         "`rosbag reindex " + path_ + "` rebuilds it");
    } catch (const rosbag::BagException& e) {
      return Status::Error(StatusCode::kCorrupt, path_ + ": librosbag cannot open it: " + e.what() +
                                                     " (a recording cut short? `rosbag reindex " + path_ +
                                                     "` rebuilds a bag's index)");
    }
    try {
      return ScanOpen(options, all, poses, fixes);
    } catch (const rosbag::BagException& e) {
      return Status::Error(StatusCode::kCorrupt, path_ + " is damaged: " + e.what());
    } catch (const ros::Exception& e) {
      return Status::Error(StatusCode::kCorrupt, path_ + " is damaged: " + e.what());
    }
  }

  Status ReadImage(const Entry& e, std::string* image, std::string* problem) override {
    try {
      while (at_ != view_->end() && position_ < e.index) {
        ++at_;
        ++position_;
      }
      if (at_ == view_->end())
        return Status::Error(StatusCode::kCorrupt, path_ + ": message " + std::to_string(e.index) + " of " +
                                                       topic_ + " is gone on the second read");
      if (compressed_) {
        sensor_msgs::CompressedImage msg;
        if (!Decode(*at_, kCompressedImage, &msg, problem)) return Status::Ok();
        Status f = CheckCompressedFormat(msg.format);
        if (!f.ok()) *problem = f.message();
        else image->assign(msg.data.begin(), msg.data.end());
        return Status::Ok();
      }
      sensor_msgs::Image msg;
      if (!Decode(*at_, kImage, &msg, problem)) return Status::Ok();
      RawImage raw;
      raw.width = msg.width;
      raw.height = msg.height;
      raw.encoding = msg.encoding;
      raw.big_endian = msg.is_bigendian != 0;
      raw.step = msg.step;
      raw.data = msg.data.data();
      raw.size = msg.data.size();
      Status r = EncodeRawImage(raw, ImageCodec::kPng, image);
      if (!r.ok()) *problem = r.message();
      return Status::Ok();
    } catch (const rosbag::BagException& ex) {
      return Status::Error(StatusCode::kCorrupt, path_ + " is damaged: " + ex.what());
    }
  }

  Status Rewind() override {
    try {
      view_ = std::make_unique<rosbag::View>(bag_, rosbag::TopicQuery(topic_));
      at_ = view_->begin();
      position_ = 0;
    } catch (const rosbag::BagException& e) {
      return Status::Error(StatusCode::kCorrupt, path_ + " is damaged: " + e.what());
    }
    return Status::Ok();
  }

 private:
  Status ScanOpen(const Options& options, std::vector<Entry>* all, std::vector<PoseSample>* poses,
                  std::vector<FixSample>* fixes) {
    std::map<std::string, std::string> types;
    {
      rosbag::View everything(bag_);
      for (const rosbag::ConnectionInfo* c : everything.getConnections()) types[c->topic] = c->datatype;
    }
    auto check = [&](const std::string& name, const std::vector<std::string>& want, const char* what) {
      return CheckTopic(path_, types, name, want, what);
    };
    Status s = check(options.topic, {"sensor_msgs/CompressedImage", "sensor_msgs/Image"}, "image");
    if (!s.ok()) return s;
    topic_ = options.topic;
    type_ = types[topic_];
    compressed_ = type_ == "sensor_msgs/CompressedImage";
    if (!options.pose_topic.empty() &&
        !(s = check(options.pose_topic, {"nav_msgs/Odometry", "geometry_msgs/PoseStamped"}, "pose")).ok())
      return s;
    if (!options.gps_topic.empty() && !(s = check(options.gps_topic, {"sensor_msgs/NavSatFix"}, "GNSS")).ok()) return s;

    // Images: each message's header stamp (its receive time where that is 0). Only the header
    // is wanted, but a message is read whole.
    rosbag::View images(bag_, rosbag::TopicQuery(topic_));
    for (const rosbag::MessageInstance& m : images) {
      double stamp = m.getTime().toSec();
      std::string why;
      std_msgs::Header header;
      // The header alone: the layout check covers it, the rest of the message is not decoded.
      if (Decode(m, {}, &header, &why) && !header.stamp.isZero()) stamp = header.stamp.toSec();
      all->push_back({static_cast<int64_t>(all->size()), stamp, 0});
    }
    if (!options.pose_topic.empty()) {
      const bool odometry = types[options.pose_topic] == "nav_msgs/Odometry";
      for (const rosbag::MessageInstance& m : rosbag::View(bag_, rosbag::TopicQuery(options.pose_topic))) {
        std::string why;
        nav_msgs::Odometry odom;
        geometry_msgs::PoseStamped stamped;
        if (odometry ? !Decode(m, kOdometry, &odom, &why) : !Decode(m, kPoseStamped, &stamped, &why)) continue;
        const geometry_msgs::Pose& p = odometry ? odom.pose.pose : stamped.pose;
        const ros::Time& t = odometry ? odom.header.stamp : stamped.header.stamp;
        poses->push_back({t.isZero() ? m.getTime().toSec() : t.toSec(),
                          {p.position.x, p.position.y, p.position.z,
                           YawOf(p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w)}});
      }
    }
    if (!options.gps_topic.empty()) {
      for (const rosbag::MessageInstance& m : rosbag::View(bag_, rosbag::TopicQuery(options.gps_topic))) {
        std::string why;
        sensor_msgs::NavSatFix fix;
        if (!Decode(m, kNavSatFix, &fix, &why) || fix.status.status < 0 || !std::isfinite(fix.latitude) ||
            !std::isfinite(fix.longitude))
          continue;  // no fix
        Fix v{fix.latitude, fix.longitude, std::nullopt};
        if (std::isfinite(fix.altitude)) v.alt = fix.altitude;
        fixes->push_back({fix.header.stamp.isZero() ? m.getTime().toSec() : fix.header.stamp.toSec(), v});
      }
    }
    total_ = static_cast<int64_t>(all->size());
    if (all->empty()) return Status::Error(StatusCode::kNotFound, "topic " + topic_ + " has no messages");
    return Status::Ok();
  }

  const std::string path_;
  rosbag::Bag bag_;
  std::unique_ptr<rosbag::View> view_;
  rosbag::View::iterator at_;
  int64_t position_ = 0;
  std::string topic_, type_;
  bool compressed_ = false;
  int64_t total_ = 0;
};

}  // namespace

std::unique_ptr<Recording> MakeRos1Bag(const std::string& path) { return std::make_unique<Ros1Bag>(path); }

}  // namespace revisit::recording
