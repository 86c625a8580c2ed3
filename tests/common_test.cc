// The small shared helpers: CSV lines, image folders, hashing.
#include <fstream>
#include <memory>

#include <gtest/gtest.h>

#include "common/csv.h"
#include "common/image_files.h"
#include "common/sha256.h"
#include "common/status.h"
#include "tests/test_util.h"

namespace revisit {
namespace {

TEST(Csv, fields_are_split_at_commas_and_trimmed) {
  EXPECT_EQ(SplitCsvLine("name, x ,y\r"), (std::vector<std::string>{"name", "x", "y"}));
  EXPECT_EQ(SplitCsvLine("a,,b"), (std::vector<std::string>{"a", "", "b"}));
  EXPECT_EQ(SplitCsvLine("a,b,\r"), (std::vector<std::string>{"a", "b"}));  // a row ending in a comma
  EXPECT_EQ(SplitCsvLine(""), (std::vector<std::string>{""}));
  EXPECT_EQ(SplitCsvLine("\tImage001.jpg\t,1.5"), (std::vector<std::string>{"Image001.jpg", "1.5"}));
}

TEST(ImageFiles, folder_lists_the_formats_revisitd_decodes_in_name_order) {
  const auto dir = revisit::testing::FreshTempDir("revisit_common");
  for (const char* f : {"b.JPG", "a.png", "c.webp", "d.tif", "e.txt", "f.pgm"}) std::ofstream(dir / f) << "x";
  std::filesystem::create_directories(dir / "sub.jpg");  // a folder, not a file
  const auto files = ListImages(dir.string());
  ASSERT_EQ(files.size(), 4u);
  EXPECT_EQ(std::filesystem::path(files[0]).filename(), "a.png");
  EXPECT_EQ(std::filesystem::path(files[1]).filename(), "b.JPG");
  EXPECT_EQ(std::filesystem::path(files[2]).filename(), "c.webp");
  EXPECT_EQ(std::filesystem::path(files[3]).filename(), "f.pgm");
  EXPECT_FALSE(IsImageFile("scan.tiff"));  // revisitd refuses TIFF
  EXPECT_THROW(ListImages((dir / "missing").string()), std::runtime_error);
  std::filesystem::remove_all(dir);
}

TEST(Sha256, known_digest) {
  Sha256 h;
  h.Update("abc", 3);
  EXPECT_EQ(Hex(h.Final()), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
}

}  // namespace
}  // namespace revisit

TEST(Status, ok_is_derived_from_the_code_and_to_string_names_both) {
  const revisit::Status ok;
  EXPECT_TRUE(ok.ok());
  EXPECT_EQ(ok.code(), revisit::StatusCode::kOk);
  EXPECT_EQ(ok.ToString(), "ok");
  const revisit::Status e = revisit::Status::Error(revisit::StatusCode::kCorrupt, "blob checksum");
  EXPECT_FALSE(e.ok());
  EXPECT_EQ(e.code(), revisit::StatusCode::kCorrupt);
  EXPECT_EQ(e.message(), "blob checksum");
  EXPECT_EQ(e.ToString(), "corrupt: blob checksum");
}

TEST(StatusOr, holds_a_value_or_the_error_and_never_both) {
  revisit::StatusOr<std::unique_ptr<int>> v = std::make_unique<int>(7);
  ASSERT_TRUE(v.ok());
  EXPECT_TRUE(v.status().ok());
  EXPECT_EQ(**v, 7);
  std::unique_ptr<int> taken = std::move(v).value();  // move-only values move out
  EXPECT_EQ(*taken, 7);
  revisit::StatusOr<int> e = revisit::Status::Error(revisit::StatusCode::kNotFound, "no map");
  EXPECT_FALSE(e.ok());
  EXPECT_EQ(e.status().code(), revisit::StatusCode::kNotFound);
  EXPECT_THROW(e.value(), std::logic_error);
  // An OK Status without a value is a caller's bug: it reads as a failure, not as a value.
  revisit::StatusOr<int> bug = revisit::Status::Ok();
  EXPECT_FALSE(bug.ok());
  EXPECT_EQ(bug.status().code(), revisit::StatusCode::kFailed);
}
