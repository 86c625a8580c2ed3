// ROS 2 bags in sqlite3 storage (rosbag2's default before Iron): the topics and messages tables
// read with SQLite, each message's CDR payload with Fast-CDR through the generated classes of
// ros2_msgs/. A bag folder's metadata.yaml names its storage and files (yaml-cpp).
#include <sqlite3.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <map>

#include <fastcdr/Cdr.h>
#include <fastcdr/FastBuffer.h>
#include <fastcdr/exceptions/Exception.h>
#include <yaml-cpp/yaml.h>

#include "builtin_interfaces/msg/Time.h"
#include "geometry_msgs/msg/PoseStamped.h"
#include "nav_msgs/msg/Odometry.h"
#include "recording/backends.h"
#include "recording/raw_image.h"
#include "sensor_msgs/msg/CompressedImage.h"
#include "sensor_msgs/msg/Image.h"
#include "sensor_msgs/msg/NavSatFix.h"

namespace revisit::recording {

namespace fs = std::filesystem;

namespace {

// Deserialises one CDR payload (4-byte encapsulation header, then the message) into `msg`.
// False, with `why`, when it is not one: Fast-CDR checks every length against the bytes left.
template <typename M>
bool FromCdr(const void* data, size_t size, M* msg, std::string* why) {
  if (size < 4) {
    *why = "a message of " + std::to_string(size) + " bytes, shorter than its CDR header";
    return false;
  }
  eprosima::fastcdr::FastBuffer buffer(static_cast<char*>(const_cast<void*>(data)), size);
  eprosima::fastcdr::Cdr cdr(buffer, eprosima::fastcdr::Cdr::DEFAULT_ENDIAN, eprosima::fastcdr::Cdr::DDS_CDR);
  try {
    cdr.read_encapsulation();
    msg->deserialize(cdr);
  } catch (const eprosima::fastcdr::exception::Exception& e) {
    *why = std::string("a damaged CDR message (") + e.what() + ")";
    return false;
  } catch (const std::bad_alloc&) {
    *why = "a damaged CDR message (a length larger than memory)";
    return false;
  }
  return true;
}

double Seconds(const builtin_interfaces::msg::Time& t) { return t.sec() + t.nanosec() * 1e-9; }

struct Topic {
  int64_t id = -1;
  std::string type;
  std::string serialization;
};

class Db {
 public:
  ~Db() {
    if (db_) sqlite3_close(db_);
  }
  Status Open(const std::string& path) {
    path_ = path;
    if (sqlite3_open_v2(path.c_str(), &db_, SQLITE_OPEN_READONLY, nullptr) != SQLITE_OK)
      return Status::Error(StatusCode::kCorrupt, path + ": SQLite cannot open it: " + sqlite3_errmsg(db_));
    return Status::Ok();
  }
  Status Error(const std::string& what) const {
    return Status::Error(StatusCode::kCorrupt,
                         path_ + ": " + what + ": " + sqlite3_errmsg(db_) + " (a damaged or truncated bag file?)");
  }
  // Every topic by name.
  Status Topics(std::map<std::string, Topic>* out) const {
    sqlite3_stmt* st = nullptr;
    if (sqlite3_prepare_v2(db_, "SELECT id, name, type, serialization_format FROM topics", -1, &st, nullptr) !=
        SQLITE_OK)
      return Error("no rosbag2 topics table");
    int rc;
    while ((rc = sqlite3_step(st)) == SQLITE_ROW) {
      auto text = [&](int i) {
        const unsigned char* t = sqlite3_column_text(st, i);
        return t ? std::string(reinterpret_cast<const char*>(t)) : std::string();
      };
      (*out)[text(1)] = Topic{sqlite3_column_int64(st, 0), text(2), text(3)};
    }
    sqlite3_finalize(st);
    if (rc != SQLITE_DONE) return Error("reading its topics");
    return Status::Ok();
  }
  // Calls `row(id, timestamp, data, size, full_size)` for each message of topic `id`, in timestamp order.
  // `prefix`: only the first that many bytes of each message (0: all).
  template <typename F>
  Status Messages(int64_t topic, int prefix, F&& row) const {
    const std::string sql = prefix > 0 ? "SELECT id, timestamp, substr(data, 1, " + std::to_string(prefix) +
                                             "), length(data) FROM messages WHERE topic_id = ? ORDER BY timestamp, id"
                                       : "SELECT id, timestamp, data, length(data) FROM messages WHERE topic_id = ? "
                                         "ORDER BY timestamp, id";
    sqlite3_stmt* st = nullptr;
    if (sqlite3_prepare_v2(db_, sql.c_str(), -1, &st, nullptr) != SQLITE_OK) return Error("no rosbag2 messages table");
    sqlite3_bind_int64(st, 1, topic);
    int rc;
    while ((rc = sqlite3_step(st)) == SQLITE_ROW) {
      const void* data = sqlite3_column_blob(st, 2);
      const int size = sqlite3_column_bytes(st, 2);
      row(sqlite3_column_int64(st, 0), sqlite3_column_int64(st, 1), data, static_cast<size_t>(size),
          sqlite3_column_int64(st, 3));
    }
    sqlite3_finalize(st);
    if (rc != SQLITE_DONE) return Error("reading its messages");
    return Status::Ok();
  }
  // One message's bytes; false when the row is gone.
  Status Message(int64_t id, std::string* data, bool* found) {
    if (!by_id_ &&
        sqlite3_prepare_v2(db_, "SELECT data FROM messages WHERE id = ?", -1, &by_id_, nullptr) != SQLITE_OK)
      return Error("no rosbag2 messages table");
    sqlite3_reset(by_id_);
    sqlite3_bind_int64(by_id_, 1, id);
    const int rc = sqlite3_step(by_id_);
    *found = rc == SQLITE_ROW;
    if (rc != SQLITE_ROW && rc != SQLITE_DONE) return Error("reading message " + std::to_string(id));
    if (*found) {
      const void* blob = sqlite3_column_blob(by_id_, 0);
      data->assign(static_cast<const char*>(blob), static_cast<size_t>(sqlite3_column_bytes(by_id_, 0)));
    }
    return Status::Ok();
  }
  void Finalize() {
    if (by_id_) sqlite3_finalize(by_id_);
    by_id_ = nullptr;
  }

 private:
  std::string path_;
  sqlite3* db_ = nullptr;
  sqlite3_stmt* by_id_ = nullptr;
};

class Ros2Bag : public Recording {
 public:
  explicit Ros2Bag(std::string path) : path_(std::move(path)) {}
  ~Ros2Bag() override {
    for (auto& db : dbs_) db->Finalize();
  }
  std::string Kind() const override { return "ROS 2 bag"; }
  std::string MessageType() const override { return type_; }
  int64_t TotalImages() const override { return total_; }

 protected:
  Status Scan(const Options& options, std::vector<Entry>* all, std::vector<PoseSample>* poses,
              std::vector<FixSample>* fixes) override {
    std::vector<std::string> files;
    Status s = Files(&files);
    if (!s.ok()) return s;
    // The topics of every file (a split bag lists each in each file).
    std::vector<std::map<std::string, Topic>> topics(files.size());
    std::map<std::string, std::string> types;
    for (size_t f = 0; f < files.size(); ++f) {
      dbs_.push_back(std::make_unique<Db>());
      s = dbs_.back()->Open(files[f]);
      if (s.ok()) s = dbs_.back()->Topics(&topics[f]);
      if (!s.ok()) return s;
      for (const auto& [name, t] : topics[f]) types[name] = t.type;
    }
    auto check = [&](const std::string& name, const std::vector<std::string>& want, const char* what) {
      return CheckTopic(path_, types, name, want, what);
    };
    s = check(options.topic, {kRos2CompressedImage, kRos2Image}, "image");
    if (!s.ok()) return s;
    type_ = types[options.topic];
    compressed_ = type_ == kRos2CompressedImage;
    if (!options.pose_topic.empty() && !(s = check(options.pose_topic, {kRos2Odometry, kRos2PoseStamped}, "pose")).ok())
      return s;
    if (!options.gps_topic.empty() && !(s = check(options.gps_topic, {kRos2NavSatFix}, "GNSS")).ok()) return s;
    for (size_t f = 0; f < files.size(); ++f) {
      auto topic = [&](const std::string& name) -> const Topic* {
        auto it = topics[f].find(name);
        return it == topics[f].end() ? nullptr : &it->second;
      };
      for (const std::string& name : {options.topic, options.pose_topic, options.gps_topic}) {
        const Topic* t = name.empty() ? nullptr : topic(name);
        if (t && t->serialization != "cdr")
          return Status::Error(StatusCode::kInvalidArgument, "topic " + name + " is serialised as '" +
                                                                 t->serialization + "', not cdr");
      }
      // Images: the header stamp from each message's first bytes (the header comes first).
      if (const Topic* t = topic(options.topic)) {
        s = dbs_[f]->Messages(t->id, 64, [&](int64_t id, int64_t received_ns, const void* data, size_t size,
                                             int64_t) {
          builtin_interfaces::msg::Time header_stamp;  // a Header's first field, so the message's first
          std::string why;
          double stamp = received_ns * 1e-9;
          if (FromCdr(data, size, &header_stamp, &why) && (header_stamp.sec() != 0 || header_stamp.nanosec() != 0))
            stamp = Seconds(header_stamp);
          all->push_back({static_cast<int64_t>(all->size()), stamp, static_cast<int64_t>(rows_.size())});
          rows_.push_back({f, id});
        });
        if (!s.ok()) return s;
      }
      if (const Topic* t = options.pose_topic.empty() ? nullptr : topic(options.pose_topic)) {
        const bool odometry = t->type == kRos2Odometry;
        s = dbs_[f]->Messages(t->id, 0, [&](int64_t, int64_t, const void* data, size_t size, int64_t) {
          std::string why;
          const geometry_msgs::msg::Pose* pose = nullptr;
          const std_msgs::msg::Header* header = nullptr;
          nav_msgs::msg::Odometry odom;
          geometry_msgs::msg::PoseStamped stamped;
          if (odometry ? FromCdr(data, size, &odom, &why) : FromCdr(data, size, &stamped, &why)) {
            pose = odometry ? &odom.pose().pose() : &stamped.pose();
            header = odometry ? &odom.header() : &stamped.header();
            const auto& q = pose->orientation();
            poses->push_back({Seconds(header->stamp()),
                              {pose->position().x(), pose->position().y(), pose->position().z(),
                               YawOf(q.x(), q.y(), q.z(), q.w())}});
          }
        });
        if (!s.ok()) return s;
      }
      if (const Topic* t = options.gps_topic.empty() ? nullptr : topic(options.gps_topic)) {
        s = dbs_[f]->Messages(t->id, 0, [&](int64_t, int64_t, const void* data, size_t size, int64_t) {
          sensor_msgs::msg::NavSatFix fix;
          std::string why;
          if (!FromCdr(data, size, &fix, &why) || fix.status().status() < 0 || !std::isfinite(fix.latitude()) ||
              !std::isfinite(fix.longitude()))
            return;  // no fix
          Fix v{fix.latitude(), fix.longitude(), std::nullopt};
          if (std::isfinite(fix.altitude())) v.alt = fix.altitude();
          fixes->push_back({Seconds(fix.header().stamp()), v});
        });
        if (!s.ok()) return s;
      }
    }
    total_ = static_cast<int64_t>(all->size());
    if (all->empty()) return Status::Error(StatusCode::kNotFound, "topic " + options.topic + " has no messages");
    return Status::Ok();
  }

  Status ReadImage(const Entry& e, std::string* image, std::string* problem) override {
    const auto [f, id] = rows_.at(static_cast<size_t>(e.handle));
    std::string data;
    bool found = false;
    Status s = dbs_[f]->Message(id, &data, &found);
    if (!s.ok()) return s;
    if (!found) return Status::Error(StatusCode::kCorrupt, path_ + ": message " + std::to_string(id) + " is gone");
    if (data.size() > kMaxMessageBytes) {
      *problem = "a message of " + std::to_string(data.size()) + " bytes, more than an image is taken";
      return Status::Ok();
    }
    if (compressed_) {
      sensor_msgs::msg::CompressedImage msg;
      if (!FromCdr(data.data(), data.size(), &msg, problem)) return Status::Ok();
      Status f = CheckCompressedFormat(msg.format());
      if (!f.ok()) {
        *problem = f.message();
        return Status::Ok();
      }
      image->assign(msg.data().begin(), msg.data().end());
      return Status::Ok();
    }
    sensor_msgs::msg::Image msg;
    if (!FromCdr(data.data(), data.size(), &msg, problem)) return Status::Ok();
    RawImage raw;
    raw.width = msg.width();
    raw.height = msg.height();
    raw.encoding = msg.encoding();
    raw.big_endian = msg.is_bigendian() != 0;
    raw.step = msg.step();
    raw.data = msg.data().data();
    raw.size = msg.data().size();
    Status r = EncodeRawImage(raw, ImageCodec::kPng, image);
    if (!r.ok()) *problem = r.message();
    return Status::Ok();
  }

  Status Rewind() override { return Status::Ok(); }  // rows are read by id

 private:
  // The .db3 files of the bag, in order.
  Status Files(std::vector<std::string>* files) const {
    std::error_code ec;
    if (!fs::is_directory(path_, ec)) {
      files->push_back(path_);
      return Status::Ok();
    }
    const fs::path meta = fs::path(path_) / "metadata.yaml";
    if (fs::exists(meta, ec)) {
      try {
        const YAML::Node root = YAML::LoadFile(meta.string())["rosbag2_bagfile_information"];
        if (!root) return Status::Error(StatusCode::kCorrupt, meta.string() + " has no rosbag2_bagfile_information");
        const std::string storage = root["storage_identifier"] ? root["storage_identifier"].as<std::string>() : "";
        if (storage == "mcap") return Status::Error(StatusCode::kInvalidArgument, McapAdvice(path_));
        if (storage != "sqlite3")
          return Status::Error(StatusCode::kInvalidArgument,
                               path_ + " is stored as '" + storage + "'; sqlite3 storage is read");
        const std::string compression = root["compression_format"] ? root["compression_format"].as<std::string>() : "";
        if (!compression.empty())
          return Status::Error(StatusCode::kInvalidArgument,
                               path_ + " is compressed (" + compression +
                                   "), which is not read: `ros2 bag convert` with an output bag without "
                                   "compression_format writes one that is");
        for (const auto& f : root["relative_file_paths"]) {
          fs::path p = fs::path(path_) / f.as<std::string>();
          if (!fs::exists(p, ec) && fs::exists(p.string() + ".db3", ec)) p += ".db3";
          if (!fs::exists(p, ec))
            return Status::Error(StatusCode::kNotFound, path_ + ": metadata.yaml lists " + f.as<std::string>() +
                                                            ", which is not there");
          files->push_back(p.string());
        }
      } catch (const YAML::Exception& e) {
        return Status::Error(StatusCode::kCorrupt, meta.string() + " is not valid YAML: " + e.what());
      }
    } else {
      for (const auto& entry : fs::directory_iterator(path_, ec))
        if (entry.path().extension() == ".db3") files->push_back(entry.path().string());
      std::sort(files->begin(), files->end());
      if (files->empty()) {
        for (const auto& entry : fs::directory_iterator(path_, ec))
          if (entry.path().extension() == ".mcap")
            return Status::Error(StatusCode::kInvalidArgument, McapAdvice(path_));
      }
    }
    if (files->empty())
      return Status::Error(StatusCode::kNotFound, path_ + " holds no ROS 2 bag (no metadata.yaml, no .db3 file)");
    return Status::Ok();
  }

  const std::string path_;
  std::vector<std::unique_ptr<Db>> dbs_;
  std::vector<std::pair<size_t, int64_t>> rows_;  // each image message's file and row id (any int64)
  std::string type_;
  bool compressed_ = false;
  int64_t total_ = 0;
};

}  // namespace

std::unique_ptr<Recording> MakeRos2Bag(const std::string& path) { return std::make_unique<Ros2Bag>(path); }

std::string McapAdvice(const std::string& path) {
  return path +
         " is a ROS 2 bag in MCAP storage, which is not read (Debian 12 packages no MCAP reader): convert it to "
         "sqlite3 with `ros2 bag convert -i " +
         path +
         " -o out.yaml`, out.yaml holding `output_bags: [{uri: converted, storage_id: sqlite3, all: true}]`, "
         "and upload the converted folder";
}

double YawOf(double x, double y, double z, double w) {
  return std::atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z));
}

}  // namespace revisit::recording
