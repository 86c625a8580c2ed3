#include "recording/recording.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>

#include "recording/backends.h"

namespace revisit::recording {

namespace fs = std::filesystem;

namespace {

constexpr double kPi = 3.14159265358979323846;

// The first bytes of the file, to tell a bag's kind by its magic rather than its name.
std::string Head(const std::string& path, size_t n) {
  std::ifstream in(path, std::ios::binary);
  std::string head(n, '\0');
  in.read(head.data(), static_cast<std::streamsize>(n));
  head.resize(static_cast<size_t>(in.gcount()));
  return head;
}

double Lerp(double a, double b, double w) { return a + (b - a) * w; }

// Samples sorted by stamp (a topic's messages may arrive out of stamp order).
template <typename T>
void SortByStamp(std::vector<T>* v) {
  std::stable_sort(v->begin(), v->end(), [](const T& a, const T& b) { return a.stamp < b.stamp; });
}

// The two samples around `stamp`, or none (outside their span, or across a gap).
template <typename T>
std::optional<std::pair<const T*, const T*>> Bracket(const std::vector<T>& v, double stamp) {
  auto it = std::lower_bound(v.begin(), v.end(), stamp, [](const T& s, double t) { return s.stamp < t; });
  if (it == v.end()) return std::nullopt;
  if (it->stamp == stamp) return std::make_pair(&*it, &*it);
  if (it == v.begin()) return std::nullopt;
  const T* b = &*it;
  const T* a = &*(it - 1);
  if (b->stamp - a->stamp > kMaxPoseGapS) return std::nullopt;
  return std::make_pair(a, b);
}

std::string FrameName(int64_t index, double stamp) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "%06lld_%.6f", static_cast<long long>(index), stamp);
  return buf;
}

}  // namespace

std::optional<Pose> InterpolatePose(double stamp, double t0, const Pose& a, double t1, const Pose& b) {
  if (stamp < t0 || stamp > t1) return std::nullopt;
  const double w = t1 > t0 ? (stamp - t0) / (t1 - t0) : 0;
  Pose p;
  p.x = Lerp(a.x, b.x, w);
  p.y = Lerp(a.y, b.y, w);
  p.z = Lerp(a.z, b.z, w);
  // The shorter way round the circle, then back into (-pi, pi].
  double d = std::remainder(b.yaw - a.yaw, 2 * kPi);
  p.yaw = std::remainder(a.yaw + d * w, 2 * kPi);
  return p;
}

Status CheckTopic(const std::string& path, const std::map<std::string, std::string>& types, const std::string& name,
                  const std::vector<std::string>& want, const char* what) {
  auto it = types.find(name);
  if (it == types.end()) {
    std::string list;
    for (const auto& [n, t] : types) list += (list.empty() ? "" : ", ") + n + " (" + t + ")";
    return Status::Error(StatusCode::kNotFound,
                         path + " has no topic " + name + "; its topics: " + (list.empty() ? "none" : list));
  }
  if (std::find(want.begin(), want.end(), it->second) == want.end()) {
    std::string names;
    for (const auto& w : want) names += (names.empty() ? "" : " or ") + w;
    return Status::Error(StatusCode::kInvalidArgument,
                         std::string(what) + " topic " + name + " has type " + it->second + ", not " + names);
  }
  return Status::Ok();
}

StatusOr<std::unique_ptr<Recording>> Recording::Open(const std::string& path, bool video, const Options& options) {
  if (options.every_frames < 1)
    return Status::Error(StatusCode::kInvalidArgument, "every_frames must be at least 1");
  if (!(options.every_s >= 0) || !std::isfinite(options.every_s))
    return Status::Error(StatusCode::kInvalidArgument, "every_s must be a finite number of seconds, 0 or more");
  std::error_code ec;
  if (!fs::exists(path, ec)) return Status::Error(StatusCode::kNotFound, "no such file or folder: " + path);
  std::unique_ptr<Recording> r;
  if (video) {
    if (!options.pose_topic.empty() || !options.gps_topic.empty())
      return Status::Error(StatusCode::kInvalidArgument, "a video has no pose or GNSS topic");
    r = MakeVideo(path);
  } else {
    if (options.topic.empty()) return Status::Error(StatusCode::kInvalidArgument, "a bag needs its image topic");
    const std::string head = fs::is_directory(path, ec) ? std::string() : Head(path, 16);
    if (fs::is_directory(path, ec)) {
      r = MakeRos2Bag(path);
    } else if (head.rfind("#ROSBAG V2.0", 0) == 0) {
      r = MakeRos1Bag(path);
    } else if (head.rfind(std::string("SQLite format 3\0", 16), 0) == 0) {
      r = MakeRos2Bag(path);
    } else if (head.rfind("\x89MCAP", 0) == 0) {
      return Status::Error(StatusCode::kInvalidArgument, McapAdvice(path));
    } else if (head.rfind("#ROSBAG", 0) == 0) {
      return Status::Error(StatusCode::kInvalidArgument,
                           path + " is a ROS 1 bag of another version than 2.0 (" +
                               head.substr(0, head.find('\n')) + "): `rosbag fix` converts it");
    } else {
      return Status::Error(StatusCode::kInvalidArgument,
                           path + " is neither a ROS 1 bag (#ROSBAG V2.0), a ROS 2 bag's sqlite3 file (.db3) nor "
                                  "a ROS 2 bag folder; for a video give --video");
    }
  }
  Status s = r->Init(options);
  if (!s.ok()) return s;
  return r;
}

Status Recording::Init(const Options& options) {
  std::vector<Entry> all;
  Status s = Scan(options, &all, &poses_, &fixes_);
  if (!s.ok()) return s;
  SortByStamp(&poses_);
  SortByStamp(&fixes_);
  bool any = false;
  double last = 0;
  for (const Entry& e : all) {
    if (e.index % options.every_frames != 0) continue;
    if (any && options.every_s > 0 && std::fabs(e.stamp - last) < options.every_s) continue;
    kept_.push_back(e);
    any = true;
    last = e.stamp;
  }
  return Rewind();
}

Status Recording::Read(size_t k, Frame* out) {
  if (k >= kept_.size()) return Status::Error(StatusCode::kInvalidArgument, "no kept image " + std::to_string(k));
  if (static_cast<int64_t>(k) < next_) {
    Status s = Rewind();
    if (!s.ok()) return s;
  }
  next_ = static_cast<int64_t>(k) + 1;
  const Entry& e = kept_[k];
  *out = Frame();
  out->index = e.index;
  out->stamp = e.stamp;
  out->name = FrameName(e.index, e.stamp);
  Status s = ReadImage(e, &out->image, &out->problem);
  if (!s.ok()) return s;
  if (auto p = Bracket(poses_, e.stamp))
    out->pose = InterpolatePose(e.stamp, p->first->stamp, p->first->pose, p->second->stamp, p->second->pose);
  if (auto f = Bracket(fixes_, e.stamp)) {
    const FixSample& a = *f->first;
    const FixSample& b = *f->second;
    const double w = b.stamp > a.stamp ? (e.stamp - a.stamp) / (b.stamp - a.stamp) : 0;
    Fix fix;
    fix.lat = Lerp(a.fix.lat, b.fix.lat, w);
    fix.lon = Lerp(a.fix.lon, b.fix.lon, w);
    if (a.fix.alt && b.fix.alt) fix.alt = Lerp(*a.fix.alt, *b.fix.alt, w);
    out->fix = fix;
  }
  return Status::Ok();
}

}  // namespace revisit::recording
