#include "recording/export.h"

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <optional>

namespace revisit::recording {

namespace fs = std::filesystem;

namespace {

const char* Extension(const std::string& image) {
  if (image.rfind("\x89PNG", 0) == 0) return ".png";
  if (image.size() >= 12 && image.compare(0, 4, "RIFF") == 0 && image.compare(8, 4, "WEBP") == 0) return ".webp";
  return ".jpg";
}

std::string Number(double v) {
  char buf[40];
  std::snprintf(buf, sizeof buf, "%.12g", v);  // 1e-10 degrees; 1e-12 of the metres
  return buf;
}

std::string Stamp(double v) {
  char buf[40];
  std::snprintf(buf, sizeof buf, "%.6f", v);
  return buf;
}

std::string Number(const std::optional<double>& v) { return v ? Number(*v) : std::string(); }

}  // namespace

Status ExportFrames(Recording& recording, const std::string& folder, ExportSummary* summary) {
  std::error_code ec;
  fs::create_directories(folder, ec);
  if (ec) return Status::Error(StatusCode::kStorageError, "cannot create " + folder + ": " + ec.message());
  struct Row {
    std::string name;
    double stamp;
    std::optional<Pose> pose;
    std::optional<Fix> fix;
  };
  std::vector<Row> rows;
  bool any_pose = false, any_fix = false;
  for (size_t k = 0; k < recording.size(); ++k) {
    Frame f;
    Status s = recording.Read(k, &f);
    if (!s.ok()) return s;
    if (!f.problem.empty()) {
      summary->skipped.push_back(f.name + ": " + f.problem);
      continue;
    }
    const std::string name = f.name + Extension(f.image);
    std::ofstream out(fs::path(folder) / name, std::ios::binary | std::ios::trunc);
    out.write(f.image.data(), static_cast<std::streamsize>(f.image.size()));
    if (!out) return Status::Error(StatusCode::kStorageError, "cannot write " + (fs::path(folder) / name).string());
    any_pose |= f.pose.has_value();
    any_fix |= f.fix.has_value();
    rows.push_back({name, f.stamp, f.pose, f.fix});
    ++summary->written;
  }
  summary->csv = (fs::path(folder) / "meta.csv").string();
  std::ofstream csv(summary->csv, std::ios::trunc);
  csv << "name,timestamp" << (any_pose ? ",x,y,z,yaw" : "") << (any_fix ? ",lat,lon,alt" : "") << "\n";
  for (const Row& r : rows) {
    csv << r.name << "," << Stamp(r.stamp);
    if (any_pose)
      csv << "," << (r.pose ? Number(r.pose->x) + "," + Number(r.pose->y) + "," + Number(r.pose->z) + "," +
                                  Number(r.pose->yaw)
                            : std::string(",,,"));
    if (any_fix)
      csv << "," << (r.fix ? Number(r.fix->lat) + "," + Number(r.fix->lon) + "," + Number(r.fix->alt)
                           : std::string(",,"));
    csv << "\n";
  }
  if (!csv) return Status::Error(StatusCode::kStorageError, "cannot write " + summary->csv);
  return Status::Ok();
}

}  // namespace revisit::recording
