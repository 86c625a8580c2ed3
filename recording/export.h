// A recording's kept frames written out as a folder of images with a metadata CSV: what
// `revisit export` and revisit-eval's --reference-bag / --query-bag make of a bag, and what the
// Python client, `revisit upload FOLDER --meta` and revisit-eval --gt-poses read.
#pragma once

#include <string>
#include <vector>

#include "common/status.h"
#include "recording/recording.h"

namespace revisit::recording {

struct ExportSummary {
  size_t written = 0;                 // images written
  std::vector<std::string> skipped;   // "NAME: why" for each frame that is no image
  std::string csv;                    // the metadata file's path
};

// Writes each kept frame of `recording` as FOLDER/NAME.jpg, .png or .webp (by its bytes), and
// FOLDER/meta.csv with the columns name and timestamp, then x, y, z, yaw where any frame has a
// pose and lat, lon, alt where any has a fix (cells left empty where a frame has none). FOLDER
// is created; images already there under the same names are replaced. kCorrupt when the
// recording fails to read, kStorageError when a file cannot be written.
Status ExportFrames(Recording& recording, const std::string& folder, ExportSummary* summary);

}  // namespace revisit::recording
