// revisit-eval: every metric against hand-computed values on constructed rankings, the
// descriptor baselines, and whole runs on synthetic traversals written to a temp folder
// (the shipped model, the pixel baseline, a results file and a real server over loopback).
#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <set>
#include <sstream>
#include <thread>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>

#include "client/revisit_client.h"
#include "common/image_files.h"
#include "dataset/positions.h"
#include "eval/methods.h"
#include "eval/metrics.h"
#include "eval/report.h"
#include "server/server.h"
#include "tests/recordings.h"
#include "tests/synthetic_images.h"
#include "tests/test_server.h"
#include "tests/test_util.h"

namespace fs = std::filesystem;
using namespace revisit::eval;

namespace {

GroundTruth Positives(std::vector<std::vector<int>> positives, size_t num_references) {
  GroundTruth gt;
  gt.num_references = num_references;
  for (size_t q = 0; q < positives.size(); ++q) gt.diagonal.push_back(static_cast<int>(q));
  gt.positives = std::move(positives);
  return gt;
}

Ranking Rank(std::vector<std::pair<int, float>> v) {
  Ranking r;
  for (auto [ref, d] : v) r.push_back({ref, d});
  return r;
}

}  // namespace

TEST(EvalMetrics, aligned_ground_truth_includes_tolerance_edges_and_clips_at_ends) {
  auto gt = AlignedGroundTruth(10, 10, 2);
  EXPECT_EQ(gt.positives[0], (std::vector<int>{0, 1, 2}));
  EXPECT_EQ(gt.positives[5], (std::vector<int>{3, 4, 5, 6, 7}));
  EXPECT_EQ(gt.positives[9], (std::vector<int>{7, 8, 9}));
  EXPECT_EQ(gt.diagonal[9], 9);
  auto zero = AlignedGroundTruth(4, 4, 0);
  EXPECT_EQ(zero.positives[2], (std::vector<int>{2}));
}

TEST(EvalMetrics, recall_at_k_counts_edge_of_tolerance_as_correct_and_one_past_as_wrong) {
  auto gt = AlignedGroundTruth(10, 10, 2);
  std::vector<Ranking> r(10);
  r[5] = Rank({{7, 0.1f}});  // |7-5| = 2: correct
  r[6] = Rank({{9, 0.1f}});  // |9-6| = 3: wrong
  // The other eight queries have empty rankings: misses.
  EXPECT_DOUBLE_EQ(RecallAtK(r, gt, 1), 1.0 / 10);
}

TEST(EvalMetrics, recall_at_k_on_hand_made_rankings) {
  // q0: hit at rank 1; q1: hit at rank 3; q2: never; q3: empty ranking; q4: no ground truth
  // (excluded from the denominator even though its ranking is non-empty).
  auto gt = Positives({{0}, {1}, {2}, {3}, {}}, 6);
  std::vector<Ranking> r = {Rank({{0, .1f}, {4, .2f}, {5, .3f}}), Rank({{4, .1f}, {5, .2f}, {1, .3f}}),
                            Rank({{5, .1f}, {4, .2f}, {0, .3f}}), Rank({}), Rank({{4, .1f}})};
  EXPECT_DOUBLE_EQ(RecallAtK(r, gt, 1), 1.0 / 4);
  EXPECT_DOUBLE_EQ(RecallAtK(r, gt, 2), 1.0 / 4);
  EXPECT_DOUBLE_EQ(RecallAtK(r, gt, 3), 2.0 / 4);
  EXPECT_DOUBLE_EQ(RecallAtK(r, gt, 20), 2.0 / 4);  // k beyond the ranking's length
  EXPECT_TRUE(std::isnan(RecallAtK({Rank({})}, Positives({{}}, 1), 1)));
}

TEST(EvalMetrics, ranking_from_matrix_breaks_ties_by_smaller_reference) {
  // 3 references x 2 queries, row-major: distances[r * 2 + q].
  std::vector<float> d = {0.5f, 0.2f,  //
                          0.5f, 0.9f,  //
                          0.1f, 0.2f};
  auto r = RankFromMatrix(d, 3, 2, 3);
  ASSERT_EQ(r[0].size(), 3u);
  EXPECT_EQ(r[0][0].ref, 2);
  EXPECT_EQ(r[0][1].ref, 0);  // tie 0.5 with reference 1: the smaller index first
  EXPECT_EQ(r[0][2].ref, 1);
  EXPECT_EQ(r[1][0].ref, 0);  // tie 0.2 with reference 2
  EXPECT_EQ(r[1][1].ref, 2);
  EXPECT_FLOAT_EQ(r[1][2].distance, 0.9f);
  EXPECT_EQ(RankFromMatrix(d, 3, 2, 1)[1].size(), 1u);
  EXPECT_THROW(RankFromMatrix(d, 2, 2, 1), std::invalid_argument);
}

TEST(EvalMetrics, precision_recall_auc_and_recall_at_full_precision_by_hand) {
  // Best matches: q0 d=.1 correct, q1 d=.2 wrong, q2 d=.3 correct; three queries with ground
  // truth. Points (R, P): (1/3, 1), (1/3, 1/2), (2/3, 2/3).
  // AUC = 1/3 * (1 + 1)/2 + 0 + 1/3 * (1/2 + 2/3)/2 = 1/3 + 7/36 = 19/36.
  auto gt = Positives({{0}, {1}, {2}}, 3);
  std::vector<Ranking> r = {Rank({{0, .1f}}), Rank({{2, .2f}}), Rank({{2, .3f}})};
  auto curve = PrecisionRecallCurve(r, gt);
  ASSERT_EQ(curve.size(), 3u);
  EXPECT_DOUBLE_EQ(curve[0].precision, 1.0);
  EXPECT_DOUBLE_EQ(curve[0].recall, 1.0 / 3);
  EXPECT_DOUBLE_EQ(curve[1].precision, 0.5);
  EXPECT_DOUBLE_EQ(curve[2].precision, 2.0 / 3);
  EXPECT_DOUBLE_EQ(curve[2].recall, 2.0 / 3);
  EXPECT_NEAR(AucPr(curve), 19.0 / 36, 1e-12);
  EXPECT_DOUBLE_EQ(RecallAt100Precision(curve), 1.0 / 3);
}

TEST(EvalMetrics, tied_best_distances_enter_the_curve_together) {
  // q0 and q1 tie at d=.2 (one right, one wrong): a single point P = 1/2, R = 1/4. Then q2
  // correct at .4: P = 2/3, R = 2/4. q3 has an empty ranking: never accepted, still counted
  // in the recall denominator. AUC = 1/4 * (1/2 + 1/2)/2 + 1/4 * (1/2 + 2/3)/2 = 1/8 + 7/48 = 13/48.
  auto gt = Positives({{0}, {1}, {2}, {3}}, 4);
  std::vector<Ranking> r = {Rank({{0, .2f}}), Rank({{3, .2f}}), Rank({{2, .4f}}), Rank({})};
  auto curve = PrecisionRecallCurve(r, gt);
  ASSERT_EQ(curve.size(), 2u);
  EXPECT_DOUBLE_EQ(curve[0].precision, 0.5);
  EXPECT_DOUBLE_EQ(curve[0].recall, 0.25);
  EXPECT_DOUBLE_EQ(curve[1].precision, 2.0 / 3);
  EXPECT_DOUBLE_EQ(curve[1].recall, 0.5);
  EXPECT_NEAR(AucPr(curve), 13.0 / 48, 1e-12);
  EXPECT_DOUBLE_EQ(RecallAt100Precision(curve), 0.0);  // precision never reaches 1
}

TEST(EvalMetrics, a_query_without_ground_truth_is_a_false_positive_when_accepted) {
  // q1 has no true place; its best match at .1 is accepted first and is wrong.
  auto gt = Positives({{0}, {}}, 2);
  std::vector<Ranking> r = {Rank({{0, .3f}}), Rank({{0, .1f}})};
  auto curve = PrecisionRecallCurve(r, gt);
  ASSERT_EQ(curve.size(), 2u);
  EXPECT_DOUBLE_EQ(curve[0].precision, 0.0);
  EXPECT_DOUBLE_EQ(curve[0].recall, 0.0);
  EXPECT_DOUBLE_EQ(curve[1].precision, 0.5);
  EXPECT_DOUBLE_EQ(curve[1].recall, 1.0);
  EXPECT_NEAR(AucPr(curve), 0.25, 1e-12);  // (0 + 1/2)/2 * 1
  EXPECT_TRUE(PrecisionRecallCurve({Rank({{0, .1f}})}, Positives({{}}, 1)).empty());
  EXPECT_DOUBLE_EQ(AucPr({}), 0.0);
}

TEST(EvalMetrics, confidence_curve_accepts_by_descending_confidence_with_ties_together) {
  // q4 has no true place and the highest confidence: accepted first, a false positive (P 0, R 0).
  // q3's ranking is empty: never accepted, though its confidence is high; still in the recall
  // denominator (q0..q3 and q5: 5 queries with ground truth). q0 (right) at .9: P 1/2, R 1/5. q1
  // (wrong) and q2 (right) tie at .7 and enter together: P 2/4, R 2/5. q5 (right) has a NaN
  // confidence: never accepted. AUC = 0 + 1/5 * (0 + 1/2)/2 + 1/5 * (1/2 + 1/2)/2 = 3/20.
  auto gt = Positives({{0}, {1}, {2}, {3}, {}, {5}}, 6);
  std::vector<Ranking> r = {Rank({{0, .5f}}), Rank({{3, .1f}}), Rank({{2, .9f}}),
                            Rank({}),         Rank({{0, .2f}}), Rank({{5, .3f}})};
  // Distances rank differently (q1 first): the curve is ordered by confidence alone.
  std::vector<float> confidence = {.9f, .7f, .7f, .95f, .99f, std::nanf("")};
  auto curve = ConfidencePrCurve(r, confidence, gt);
  ASSERT_EQ(curve.size(), 3u);
  EXPECT_FLOAT_EQ(static_cast<float>(curve[0].threshold), .99f);
  EXPECT_DOUBLE_EQ(curve[0].precision, 0.0);
  EXPECT_DOUBLE_EQ(curve[0].recall, 0.0);
  EXPECT_FLOAT_EQ(static_cast<float>(curve[1].threshold), .9f);
  EXPECT_DOUBLE_EQ(curve[1].precision, 0.5);
  EXPECT_DOUBLE_EQ(curve[1].recall, 1.0 / 5);
  EXPECT_FLOAT_EQ(static_cast<float>(curve[2].threshold), .7f);
  EXPECT_DOUBLE_EQ(curve[2].precision, 0.5);
  EXPECT_DOUBLE_EQ(curve[2].recall, 2.0 / 5);
  EXPECT_NEAR(AucPr(curve), 3.0 / 20, 1e-12);
  EXPECT_DOUBLE_EQ(RecallAt100Precision(curve), 0.0);
  EXPECT_DOUBLE_EQ(RecallAtPrecision(curve, 0.5), 2.0 / 5);
  EXPECT_DOUBLE_EQ(RecallAtPrecision(curve, 0.51), 0.0);
  EXPECT_THROW(ConfidencePrCurve(r, {.5f}, gt), std::invalid_argument);
  // Every ranking empty: nothing is ever accepted, no point.
  EXPECT_TRUE(ConfidencePrCurve({Rank({}), Rank({})}, {.9f, .1f}, Positives({{0}, {1}}, 2)).empty());
  EXPECT_TRUE(ConfidencePrCurve({Rank({{0, .1f}})}, {.9f}, Positives({{}}, 1)).empty());  // no ground truth
}

TEST(EvalMetrics, recall_at_99_precision_counts_precision_of_exactly_99_percent) {
  // 100 queries accepted one by one (confidences 1.00, 0.99, ...); the 50th is wrong. Precision
  // is 1 up to recall 49/100, then 49/50, rising back to 99/100 at the last point.
  const size_t n = 100;
  std::vector<std::vector<int>> positives;
  std::vector<Ranking> r;
  std::vector<float> confidence;
  for (size_t q = 0; q < n; ++q) {
    positives.push_back({static_cast<int>(q)});
    r.push_back(Rank({{q == 49 ? static_cast<int>(n) : static_cast<int>(q), .1f}}));
    confidence.push_back(1.0f - static_cast<float>(q) / 100);
  }
  auto curve = ConfidencePrCurve(r, confidence, Positives(positives, n + 1));
  ASSERT_EQ(curve.size(), n);
  EXPECT_DOUBLE_EQ(curve[49].precision, 49.0 / 50);
  EXPECT_DOUBLE_EQ(RecallAt100Precision(curve), 49.0 / 100);
  EXPECT_DOUBLE_EQ(RecallAtPrecision(curve, 0.99), 99.0 / 100);  // 99/100 precision counts
  EXPECT_DOUBLE_EQ(RecallAtPrecision({{.5, 0.989, .7}, {.9, 1.0, .2}}, 0.99), 0.2);
  EXPECT_DOUBLE_EQ(RecallAtPrecision({}, 0.99), 0.0);
}

TEST(EvalMetrics, inlier_ratio_counts_candidates_within_d_of_the_diagonal) {
  // Two queries (diagonals 0 and 1), k = 2, so 4 slots.
  // q0: refs 0 (off 0) and 3 (off 3). q1: ref 1 (off 0) and nothing else (a missing slot).
  auto gt = Positives({{0}, {1}}, 4);
  std::vector<Ranking> r = {Rank({{0, .1f}, {3, .2f}, {1, .3f}}), Rank({{1, .1f}})};
  auto ratio = InlierRatio(r, gt, 2, 4);
  ASSERT_EQ(ratio.size(), 5u);
  EXPECT_DOUBLE_EQ(ratio[0], 2.0 / 4);
  EXPECT_DOUBLE_EQ(ratio[2], 2.0 / 4);
  EXPECT_DOUBLE_EQ(ratio[3], 3.0 / 4);
  EXPECT_DOUBLE_EQ(ratio[4], 3.0 / 4);  // the missing slot never becomes an inlier
  // A candidate outside the reference set (ref -1) is an outlier at every d, and never correct.
  auto outside = InlierRatio({Rank({{-1, .1f}}), Rank({{1, .1f}})}, gt, 1, 3);
  EXPECT_DOUBLE_EQ(outside[3], 0.5);
  EXPECT_DOUBLE_EQ(RecallAtK({Rank({{-1, .1f}}), Rank({{1, .1f}})}, gt, 1), 0.5);
}

TEST(EvalMetrics, position_ground_truth_uses_radius_inclusively_and_nearest_as_diagonal) {
  std::vector<Position> refs = {{0, 0}, {10, 0}, {20, 0}, {30, 0}};
  std::vector<Position> queries = {{12, 0}, {100, 0}};
  auto gt = PositionGroundTruth(refs, queries, 10.0);
  EXPECT_EQ(gt.positives[0], (std::vector<int>{1, 2}));  // 2 m and 8 m; 12 m is out
  EXPECT_EQ(gt.diagonal[0], 1);
  EXPECT_TRUE(gt.positives[1].empty());
  EXPECT_EQ(gt.diagonal[1], 3);
  EXPECT_EQ(PositionGroundTruth(refs, {{20, 0}}, 10.0).positives[0], (std::vector<int>{1, 2, 3}));
}

TEST(EvalBaselines, pixel_descriptor_is_patch_normalised) {
  cv::Mat flat(90, 160, CV_8UC3, cv::Scalar(80, 80, 80));
  auto d = PixelDescriptor(flat);
  ASSERT_EQ(d.size(), 2048u);
  for (float v : d) ASSERT_EQ(v, 0.0f);
  cv::Mat img = revisit::testing::PlaceImage(3);
  auto p = PixelDescriptor(img);
  // Patch (0,0): 8x8 values with mean 0 and unit deviation (unless the patch is flat).
  double sum = 0, sq = 0;
  for (int y = 0; y < 8; ++y)
    for (int x = 0; x < 8; ++x) {
      sum += p[y * 64 + x];
      sq += p[y * 64 + x] * p[y * 64 + x];
    }
  EXPECT_NEAR(sum / 64, 0.0, 1e-4);
  EXPECT_TRUE(std::abs(sq / 64 - 1.0) < 1e-3 || sq == 0);
  // Patch normalisation makes the descriptor indifferent to a global gain and offset.
  cv::Mat brighter;
  img.convertTo(brighter, -1, 0.5, 40);
  auto b = PixelDescriptor(brighter);
  double sad = 0;
  for (size_t i = 0; i < p.size(); ++i) sad += std::abs(p[i] - b[i]);
  EXPECT_LT(sad / p.size(), 0.1);
}

TEST(EvalBaselines, distance_matrices_match_a_direct_computation) {
  std::vector<float> refs = {0, 0, 3, 4, 1, 1}, queries = {0, 0, 1, 2};  // dim 2: 3 refs, 2 queries
  auto e = EuclideanMatrix(refs, queries, 2);
  ASSERT_EQ(e.size(), 6u);
  EXPECT_NEAR(e[0 * 2 + 0], 0.0, 1e-6);
  EXPECT_NEAR(e[1 * 2 + 0], 5.0, 1e-5);
  EXPECT_NEAR(e[1 * 2 + 1], std::sqrt(8.0), 1e-5);
  EXPECT_NEAR(e[2 * 2 + 1], 1.0, 1e-5);
  auto s = SadMatrix(refs, queries, 2);
  EXPECT_FLOAT_EQ(s[1 * 2 + 0], 3.5f);  // (3 + 4) / 2
  EXPECT_FLOAT_EQ(s[2 * 2 + 1], 0.5f);  // (0 + 1) / 2
}

TEST(EvalMethods, bad_specs_fail_before_any_work_with_a_clear_message) {
  RunOptions o;
  auto message = [&](const std::string& spec) {
    try {
      MakeMethod(spec, o);
    } catch (const std::runtime_error& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  EXPECT_NE(message("sift").find("unknown method 'sift'"), std::string::npos);
  EXPECT_NE(message("imagenet:models/default.onnx").find("imagenet:PATH:LAYER"), std::string::npos);
  EXPECT_NE(message("imagenet:models/default.onnx:no_such_layer").find("its layers:"), std::string::npos);
  EXPECT_NE(message("model:/nonexistent.onnx").find("/nonexistent"), std::string::npos);
  EXPECT_NE(message("results:/nonexistent.jsonl").find("cannot open"), std::string::npos);
}

class EvalRun : public ::testing::Test {
 protected:
  static constexpr int kPlaces = 12;
  void SetUp() override {
    dir_ = revisit::testing::FreshTempDir("revisit_eval");
    fs::create_directories(dir_ / "ref");
    fs::create_directories(dir_ / "qry");
    // Places 0..11; the query traversal sees each again with another exposure and noise.
    for (int i = 0; i < kPlaces; ++i) {
      char name[32];
      std::snprintf(name, sizeof name, "frame%03d.png", i);
      cv::Mat place = revisit::testing::PlaceImage(100 + i);
      cv::imwrite((dir_ / "ref" / name).string(), place);
      cv::imwrite((dir_ / "qry" / name).string(), revisit::testing::Revisit(place, i));
    }
    ctx_.reference = {(dir_ / "ref").string(), revisit::ListImages((dir_ / "ref").string())};
    ctx_.query = {(dir_ / "qry").string(), revisit::ListImages((dir_ / "qry").string())};
    ctx_.gt = AlignedGroundTruth(kPlaces, kPlaces, 0);
    ctx_.description = {
        {"reference", ctx_.reference.dir}, {"query", ctx_.query.dir}, {"tolerance", 0}, {"ground_truth", "alignment"}};
    options_.timing_images = 4;
  }
  void TearDown() override { fs::remove_all(dir_); }

  MethodResult RunSpec(const std::string& spec) {
    return MakeMethod(spec, options_)->Run(ctx_.reference, ctx_.query, options_);
  }

  fs::path dir_;
  EvalContext ctx_;
  RunOptions options_;
};

TEST_F(EvalRun, shipped_model_and_pixels_find_synthetic_revisits_and_report_is_self_contained) {
  std::vector<MethodResult> results = {RunSpec("shipped"), RunSpec("raw=pixels")};
  EXPECT_EQ(results[0].descriptor_dim, 128);
  EXPECT_EQ(results[1].label, "raw");
  EXPECT_EQ(results[1].descriptor_dim, 2048);
  for (const auto& r : results) {
    ASSERT_EQ(r.distances.size(), static_cast<size_t>(kPlaces * kPlaces));
    EXPECT_GE(RecallAtK(r.rankings, ctx_.gt, 1), 0.9) << r.label;
    EXPECT_GT(r.ms_per_image, 0) << r.label;
    EXPECT_GT(r.ms_per_image_1_thread, 0) << r.label;
    EXPECT_GT(r.ms_per_query, 0) << r.label;
  }
  auto written = WriteReport((dir_ / "out").string(), results, ctx_, MetricsJson(results, ctx_), {});
  auto metrics = nlohmann::json::parse(std::ifstream(dir_ / "out" / "metrics.json"));
  for (const char* key : {"R@1", "R@5", "R@10", "R@20", "AUC-PR", "R@100P", "descriptor_dim", "ms_per_image"})
    EXPECT_TRUE(metrics["methods"]["shipped"].contains(key)) << key;
  EXPECT_EQ(metrics["methods"]["raw"]["inlier_ratio"]["k5"].size(), 21u);
  EXPECT_EQ(metrics["methods"]["raw"]["inlier_ratio"]["k10"].size(), 21u);
  EXPECT_EQ(metrics["tolerance"], 0);
  ASSERT_TRUE(metrics.contains("range"));  // docs/evaluation.md lists it: null = every frame (no --range)
  EXPECT_TRUE(metrics["range"].is_null());
  EXPECT_DOUBLE_EQ(metrics["methods"]["shipped"]["R@1"].get<double>(), RecallAtK(results[0].rankings, ctx_.gt, 1));
  for (const char* png : {"precision_recall.png", "inlier_k5.png", "inlier_k10.png", "confusion_shipped.png",
                          "top10_raw.png", "examples_shipped.png"})
    EXPECT_FALSE(cv::imread((dir_ / "out" / png).string()).empty()) << png;
  std::ifstream in(dir_ / "out" / "report.html");
  std::string html((std::istreambuf_iterator<char>(in)), {});
  EXPECT_NE(html.find("data:image/png;base64,"), std::string::npos);
  EXPECT_EQ(html.find("src=\"http"), std::string::npos);
  EXPECT_EQ(html.find("href=\"http"), std::string::npos);
  EXPECT_EQ(html.find("Plots missing"), std::string::npos);
  EXPECT_NE(html.find("grid-template-columns:repeat(2,"), std::string::npos);  // two plots a row
  // The legend of the curves sits below the plot, not on the data.
  std::ifstream gp(dir_ / "out" / "data" / "precision_recall.gp");
  std::string script((std::istreambuf_iterator<char>(gp)), {});
  EXPECT_NE(script.find("set key outside below"), std::string::npos) << script;
}

TEST(EvalReport, metrics_json_adds_r99p_everywhere_and_a_confidence_block_only_where_there_is_one) {
  // q0 right at confidence .8, q1 wrong at .6, q2 (no true place) at .3, q3 an empty ranking.
  auto gt = Positives({{0}, {1}, {}, {3}}, 4);
  MethodResult plain;
  plain.label = "plain";
  plain.rankings = {Rank({{0, .1f}}), Rank({{0, .2f}}), Rank({{1, .3f}}), Rank({})};
  MethodResult calibrated = plain;
  calibrated.label = "calibrated";
  calibrated.confidence = {.8f, .6f, .3f, .9f};
  const auto m = MethodMetrics(plain, gt);
  std::set<std::string> keys;
  for (const auto& [k, v] : m.items()) keys.insert(k);
  // What metrics.json had before, plus R@99P, and nothing else.
  EXPECT_EQ(keys, (std::set<std::string>{"R@1", "R@5", "R@10", "R@20", "R@50", "AUC-PR", "R@100P", "R@99P",
                                         "descriptor_dim", "ms_per_image", "ms_per_image_1_thread", "threads",
                                         "ms_per_query", "inlier_ratio", "spec", "note"}));
  EXPECT_DOUBLE_EQ(m["R@99P"].get<double>(), 1.0 / 3);  // q0 alone at precision 1, then 1/2 and 1/3
  const auto c = MethodMetrics(calibrated, gt)["confidence"];
  EXPECT_DOUBLE_EQ(c["R@100P"].get<double>(), 1.0 / 3);
  EXPECT_DOUBLE_EQ(c["R@99P"].get<double>(), 1.0 / 3);
  EXPECT_NEAR(c["AUC-PR"].get<double>(), 1.0 / 3, 1e-12);  // (0,1)-(1/3,1), then no more recall
  // Brier over q0..q2: (.8 - 1)^2 + .6^2 + .3^2 = .04 + .36 + .09 = .49, / 3.
  EXPECT_NEAR(c["Brier"].get<double>(), 0.49 / 3, 1e-6);
  // At .5: q0 and q1 accepted (q3's .9 has no answer): 2 of 4 queries, precision 1/2, recall 1/3.
  EXPECT_DOUBLE_EQ(c["accepted_at_0.5"]["share"].get<double>(), 0.5);
  EXPECT_DOUBLE_EQ(c["accepted_at_0.5"]["precision"].get<double>(), 0.5);
  EXPECT_DOUBLE_EQ(c["accepted_at_0.5"]["recall"].get<double>(), 1.0 / 3);
  calibrated.confidence = {.4f, .3f, .2f, .9f};  // nothing accepted at .5: no precision
  EXPECT_TRUE(MethodMetrics(calibrated, gt)["confidence"]["accepted_at_0.5"]["precision"].is_null());
  calibrated.confidence.pop_back();
  EXPECT_THROW(MethodMetrics(calibrated, gt), std::invalid_argument);
}

TEST(EvalReport, confidence_samples_have_one_row_per_query_and_null_features_without_an_answer) {
  auto gt = Positives({{0}, {1}, {}, {3}}, 4);
  MethodResult r;
  r.label = "re\"ranked";
  r.rankings = {Rank({{0, .1f}}), Rank({{0, .2f}}), Rank({{1, .3f}}), Rank({})};
  MethodResult without = r;
  without.label = "pixels";
  EXPECT_EQ(ConfidenceSamplesJson({without}, gt), "");
  r.confidence_features = {{-5.5f, 1.25f}, {-3.0f, 0.0f}, {-2.0f, 0.5f}, {0, 0}};
  const auto j = nlohmann::json::parse(ConfidenceSamplesJson({without, r}, gt));
  ASSERT_EQ(j.size(), 1u);
  EXPECT_EQ(j["re\"ranked"], nlohmann::json::parse("[[-5.5, 1.25, 1, 1], [-3, 0, 0, 1], [-2, 0.5, 0, 0], "
                                                   "[null, null, 0, 1]]"));
  r.confidence_features.pop_back();
  EXPECT_THROW(ConfidenceSamplesJson({r}, gt), std::runtime_error);
}

TEST_F(EvalRun, report_has_the_confidence_column_group_plot_and_samples_file) {
  // A hand-made method on the fixture's images: even queries right (confidence .9), odd wrong (.2).
  MethodResult r;
  r.label = "calibrated";
  r.spec = "hand-made";
  for (int q = 0; q < kPlaces; ++q) {
    r.rankings.push_back(Rank({{q % 2 ? (q + 5) % kPlaces : q, .1f * static_cast<float>(q)}}));
    r.confidence.push_back(q % 2 ? .2f : .9f);
    r.confidence_features.push_back({-static_cast<float>(q), .5f});
  }
  MethodResult plain = r;
  plain.label = "plain";
  plain.confidence.clear();
  plain.confidence_features.clear();
  std::vector<MethodResult> results = {plain, r};
  const auto out = dir_ / "out";
  WriteReport(out.string(), results, ctx_, MetricsJson(results, ctx_), {});
  EXPECT_FALSE(cv::imread((out / "confidence_precision_recall.png").string()).empty());
  std::ifstream in(out / "report.html");
  std::string html((std::istreambuf_iterator<char>(in)), {});
  EXPECT_NE(html.find("<th colspan=\"3\">confidence</th>"), std::string::npos);
  EXPECT_NE(html.find("precision-recall by confidence"), std::string::npos);
  EXPECT_NE(html.find("<th rowspan=\"2\">R@99P</th>"), std::string::npos);
  auto samples = nlohmann::json::parse(std::ifstream(out / "confidence_samples.json"));
  ASSERT_EQ(samples.size(), 1u);
  ASSERT_EQ(samples["calibrated"].size(), static_cast<size_t>(kPlaces));
  EXPECT_EQ(samples["calibrated"][3], nlohmann::json::parse("[-3, 0.5, 0, 1]"));
  EXPECT_EQ(samples["calibrated"][4], nlohmann::json::parse("[-4, 0.5, 1, 1]"));
  // Without a confidence anywhere: no column group, no plot, no samples; --no-plots keeps the samples.
  WriteReport((dir_ / "plain").string(), {plain}, ctx_, MetricsJson({plain}, ctx_), {});
  std::ifstream in2(dir_ / "plain" / "report.html");
  std::string html2((std::istreambuf_iterator<char>(in2)), {});
  EXPECT_EQ(html2.find("colspan"), std::string::npos);
  EXPECT_EQ(html2.find("by confidence"), std::string::npos);
  EXPECT_NE(html2.find("<th>R@99P</th>"), std::string::npos);
  EXPECT_FALSE(fs::exists(dir_ / "plain" / "confidence_samples.json"));
  EXPECT_FALSE(fs::exists(dir_ / "plain" / "confidence_precision_recall.png"));
  ReportOptions no_plots;
  no_plots.plots = false;
  WriteReport((dir_ / "np").string(), results, ctx_, MetricsJson(results, ctx_), no_plots);
  EXPECT_TRUE(fs::exists(dir_ / "np" / "confidence_samples.json"));
  EXPECT_FALSE(fs::exists(dir_ / "np" / "confidence_precision_recall.png"));
}

TEST_F(EvalRun, results_file_scores_the_same_as_the_method_that_produced_it) {
  MethodResult pixels = RunSpec("pixels");
  // Write the pixel method's rankings as `revisit query --json` lines, with one query's line
  // missing and one candidate that is not a reference image.
  std::ofstream out(dir_ / "results.jsonl");
  for (size_t q = 0; q < ctx_.query.files.size(); ++q) {
    if (q == 3) continue;
    nlohmann::json cands = nlohmann::json::array();
    if (q == 5) cands.push_back({{"name", "elsewhere.jpg"}, {"distance", 0.0}});
    for (const auto& c : pixels.rankings[q])
      cands.push_back({{"name", fs::path(ctx_.reference.files[static_cast<size_t>(c.ref)]).filename().string()},
                       {"distance", c.distance}});
    out << nlohmann::json{{"query", fs::path(ctx_.query.files[q]).filename().string()}, {"candidates", cands}}.dump()
        << "\n";
  }
  out.close();
  MethodResult file = RunSpec("ext=results:" + (dir_ / "results.jsonl").string());
  double expected_hits = 0;
  for (size_t q = 0; q < ctx_.query.files.size(); ++q)
    if (q != 3 && q != 5 && pixels.rankings[q][0].ref == static_cast<int>(q)) ++expected_hits;
  EXPECT_DOUBLE_EQ(RecallAtK(file.rankings, ctx_.gt, 1), expected_hits / kPlaces);
  EXPECT_TRUE(file.rankings[3].empty());
  EXPECT_EQ(file.rankings[5][0].ref, -1);
  EXPECT_NE(file.note.find("1 queries had no line"), std::string::npos);

  std::ofstream bad(dir_ / "bad.jsonl");
  bad << "{\"query\": \"frame000.png\", \"candidates\": [{\"name\": 3}]}\n";
  bad.close();
  EXPECT_THROW(RunSpec("results:" + (dir_ / "bad.jsonl").string()), std::runtime_error);
}

TEST_F(EvalRun, descriptor_files_are_compared_by_euclidean_distance) {
  std::ofstream r(dir_ / "r.jsonl"), q(dir_ / "q.jsonl");
  for (int i = 0; i < kPlaces; ++i) {
    char name[32];
    std::snprintf(name, sizeof name, "frame%03d.png", i);
    r << nlohmann::json{{"name", name}, {"descriptor", {double(i), 0.0}}}.dump() << "\n";
    q << nlohmann::json{{"name", name}, {"descriptor", {double(i) + 0.4, 0.0}}}.dump() << "\n";
  }
  r.close();
  q.close();
  MethodResult m = RunSpec("descriptors:" + (dir_ / "r.jsonl").string() + ":" + (dir_ / "q.jsonl").string());
  EXPECT_EQ(m.descriptor_dim, 2);
  EXPECT_DOUBLE_EQ(RecallAtK(m.rankings, ctx_.gt, 1), 1.0);
  EXPECT_NEAR(m.rankings[4][0].distance, 0.4, 1e-6);
  EXPECT_EQ(m.rankings[4][1].ref, 5);  // 0.6 away, before reference 3 at 1.4
}

TEST_F(EvalRun, a_running_server_map_scores_like_the_same_model_locally) {
  revisit::server::Server server(revisit::testing::LoopbackServerOptions(dir_));
  server.Start();
  std::thread waiter([&] { server.Wait(false); });
  {
    revisit::client::Client c("127.0.0.1", server.port());
    c.CreateMap("synthetic");
    for (size_t i = 0; i < ctx_.reference.files.size(); ++i) {
      revisit::client::PlaceUpload p;
      p.traversal = "ref";
      p.name = fs::path(ctx_.reference.files[i]).filename().string();
      std::ifstream in(ctx_.reference.files[i], std::ios::binary);
      p.image.assign(std::istreambuf_iterator<char>(in), {});
      ASSERT_NO_THROW(c.Upload("synthetic", p));
    }
  }
  const std::string address = "127.0.0.1:" + std::to_string(server.port());
  EXPECT_THROW(MakeServerMethod(address, "no_such_map", ""), revisit::client::ClientError);
  // The server re-ranks as the evaluator's "reranked" method does: the same best places and scores.
  MethodResult remote = MakeServerMethod(address, "synthetic", "ref")->Run(ctx_.reference, ctx_.query, options_);
  MethodResult local = RunSpec("reranked");
  EXPECT_EQ(remote.label, "server:synthetic");
  EXPECT_EQ(remote.descriptor_dim, 128);
  EXPECT_GT(remote.ms_per_query, 0);
  ASSERT_EQ(remote.rankings.size(), local.rankings.size());
  for (size_t q = 0; q < local.rankings.size(); ++q) {
    ASSERT_FALSE(remote.rankings[q].empty());
    EXPECT_EQ(remote.rankings[q][0].ref, local.rankings[q][0].ref) << "query " << q;
    EXPECT_NEAR(remote.rankings[q][0].distance, local.rankings[q][0].distance, 1e-3) << "query " << q;
  }
  // Candidates of another traversal are left out when --map-traversal names one.
  MethodResult other = MakeServerMethod(address, "synthetic", "other")->Run(ctx_.reference, ctx_.query, options_);
  EXPECT_DOUBLE_EQ(RecallAtK(other.rankings, ctx_.gt, 1), 0.0);
  // Sequences through the server's query_sequence score as the evaluator scores the re-ranked
  // method's: every frame over both stages (the window sends its earlier frames back with their
  // second stages), z-scored over the frame's shortlist (on a map this small, every place), so
  // the same ends and the same sequence scores.
  const SequenceSettings seq{4, 0.5, 2.0};
  MethodResult remote_seq =
      MakeServerMethod(address, "synthetic", "ref", seq)->Run(ctx_.reference, ctx_.query, options_);
  MethodResult local_seq = SequenceResult(RunSpec("reranked"), kPlaces, kPlaces, seq, options_.keep);
  EXPECT_EQ(remote_seq.label, "server:synthetic+seq4");
  EXPECT_EQ(local_seq.label, "reranked+seq4");
  ASSERT_EQ(remote_seq.rankings.size(), local_seq.rankings.size());
  for (size_t q = 0; q < local_seq.rankings.size(); ++q) {
    ASSERT_FALSE(remote_seq.rankings[q].empty());
    EXPECT_EQ(remote_seq.rankings[q][0].ref, local_seq.rankings[q][0].ref) << "query " << q;
    EXPECT_NEAR(remote_seq.rankings[q][0].distance, local_seq.rankings[q][0].distance, 1e-3) << "query " << q;
  }
  server.Stop();
  waiter.join();
}

TEST(EvalSequence, a_matrix_method_scored_as_sequences_recovers_a_confused_query) {
  // 20 references and 20 queries along one route: query i is 0.2 from reference i and 1 + |i-j|/10
  // from the others, except query 12, whose nearest reference is 3.
  const size_t n = 20;
  MethodResult single;
  single.label = "x";
  single.spec = "hand-made";
  single.ms_per_query = 0.5;
  single.distances.resize(n * n);
  for (size_t r = 0; r < n; ++r)
    for (size_t q = 0; q < n; ++q)
      single.distances[r * n + q] = r == q ? 0.2f : 1.0f + std::abs(static_cast<float>(r) - q) / 10;
  single.distances[12 * n + 12] = 1.5f;
  single.distances[3 * n + 12] = 0.1f;
  single.rankings = RankFromMatrix(single.distances, n, n, 5);
  ASSERT_EQ(single.rankings[12][0].ref, 3);
  const MethodResult seq = SequenceResult(single, n, n, {4, 0.5, 2.0}, 5);
  EXPECT_EQ(seq.label, "x+seq4");
  EXPECT_TRUE(seq.distances.empty());
  EXPECT_GE(seq.ms_per_query, 0.5);
  ASSERT_EQ(seq.rankings.size(), n);
  EXPECT_EQ(seq.rankings[12][0].ref, 12);
  for (size_t q = 0; q < n; ++q) {
    ASSERT_EQ(seq.rankings[q].size(), 5u);
    EXPECT_EQ(seq.rankings[q][0].ref, static_cast<int>(q)) << "query " << q;
    for (size_t i = 1; i < 5; ++i) EXPECT_LE(seq.rankings[q][i - 1].distance, seq.rankings[q][i].distance);
  }
  MethodResult ranked_only = single;
  ranked_only.distances.clear();
  EXPECT_THROW(SequenceResult(ranked_only, n, n, {4, 0.5, 2.0}, 5), std::runtime_error);
}

// revisit-eval on a user's own recordings: a ROS 2 bag as the reference, a ROS 1 bag of the same
// drive seen again as the query, the ground truth from their odometry (no --gt-poses given).
TEST(EvalBags, reference_and_query_bags_are_scored_by_their_poses) {
  const fs::path dir = revisit::testing::FreshTempDir("eval_bags");
  std::vector<revisit::testing::RecordedFrame> reference, query;
  for (int i = 0; i < 12; ++i) {
    revisit::testing::RecordedFrame f;
    f.stamp = 1700000000.0 + 0.1 * i;
    f.image = revisit::testing::PlaceImage(300 + i);
    f.x = 5.0 * i;  // 5 m apart: a 2 m radius holds one place
    f.y = 0;
    reference.push_back(f);
    f.stamp += 3600;
    f.image = revisit::testing::Revisit(f.image, i);
    f.x += 0.5;  // driven half a metre beside
    query.push_back(f);
  }
  std::reverse(query.begin(), query.end());  // driven the other way: only positions can match them
  for (size_t i = 0; i < query.size(); ++i) query[i].stamp = 1700003600.0 + 0.1 * i;
  revisit::testing::WriteRos2Bag((dir / "ref").string(), "/cam", reference, revisit::testing::Carriage::kJpeg);
  revisit::testing::WriteRos1Bag((dir / "query.bag").string(), "/camera", query, revisit::testing::Carriage::kRawBgr8);
  const fs::path out = dir / "out";
  const std::string cmd = std::string(REVISIT_EVAL) + " --reference-bag " + (dir / "ref").string() +
                          " --query-bag " + (dir / "query.bag").string() +
                          " --topic /cam --query-topic /camera --pose-topic /odom --radius 2 --method pixels "
                          "--no-plots --out " + out.string() + " > " + (dir / "log.txt").string() + " 2>&1";
  ASSERT_EQ(std::system(cmd.c_str()), 0) << std::ifstream(dir / "log.txt").rdbuf();
  auto metrics = nlohmann::json::parse(std::ifstream(out / "metrics.json"));
  EXPECT_EQ(revisit::ListImages((out / "frames" / "reference").string()).size(), 12u);
  EXPECT_EQ(revisit::ListImages((out / "frames" / "query").string()).size(), 12u);
  EXPECT_GE(metrics["methods"]["pixels"]["R@1"].get<double>(), 0.9) << metrics.dump();
  // The ground truth came from the poses (a wrong pose would hold every place, or none, within 2 m):
  // the query's first image is the drive's last place, 55.5 m along.
  std::ifstream csv(out / "frames" / "query" / "meta.csv");
  std::string header, first;
  std::getline(csv, header);
  std::getline(csv, first);
  EXPECT_EQ(header, "name,timestamp,x,y,z,yaw");
  EXPECT_NE(first.find(",55.5,0,0,0"), std::string::npos) << first;
  // A missing topic stops the run with the bag's topics named.
  const std::string bad = std::string(REVISIT_EVAL) + " --reference-bag " + (dir / "ref").string() +
                          " --query-bag " + (dir / "query.bag").string() + " --topic /nope --method pixels --out " +
                          (dir / "out2").string() + " > " + (dir / "log2.txt").string() + " 2>&1";
  EXPECT_NE(std::system(bad.c_str()), 0);
  std::stringstream log;
  log << std::ifstream(dir / "log2.txt").rdbuf();
  EXPECT_NE(log.str().find("/cam (sensor_msgs/msg/CompressedImage)"), std::string::npos) << log.str();
}
