// The compact second stage's projection (index/rerank_projection.h): its layout, its fit and its
// product-quantisation codes.
#include <cmath>
#include <memory>
#include <random>

#include <gtest/gtest.h>

#include "index/rerank_projection.h"
#include "index/second_stage.h"
#include "index/second_stage_table.h"

namespace revisit::index {
namespace {

TEST(ChannelProjection, projects_each_position_channel_major) {
  ChannelProjection p;
  p.channels = 3;
  p.keep = 2;
  p.matrix = {1, 0, 0,    // keeps channel 0
              0, 0.5f, 0.5f};  // averages channels 1 and 2
  ASSERT_TRUE(p.Valid());
  // 3 channels x 2 positions, channel-major: c0 = {1, 2}, c1 = {3, 4}, c2 = {5, 6}.
  const float in[6] = {1, 2, 3, 4, 5, 6};
  ASSERT_EQ(p.OutputDim(6), 4);
  float out[4];
  p.Apply(in, 6, out);
  EXPECT_FLOAT_EQ(out[0], 1);  // k0, p0
  EXPECT_FLOAT_EQ(out[1], 2);  // k0, p1
  EXPECT_FLOAT_EQ(out[2], 4);  // k1, p0: (3 + 5) / 2
  EXPECT_FLOAT_EQ(out[3], 5);  // k1, p1
  EXPECT_EQ(p.OutputDim(7), 0);  // not a whole number of positions
}

TEST(ChannelProjection, rejects_a_matrix_of_the_wrong_size_or_not_finite) {
  ChannelProjection p;
  p.channels = 4;
  p.keep = 2;
  p.matrix.assign(7, 0.1f);
  EXPECT_FALSE(p.Valid());
  p.matrix.assign(8, 0.1f);
  EXPECT_TRUE(p.Valid());
  p.matrix[3] = NAN;
  EXPECT_FALSE(p.Valid());
  p.matrix[3] = 0;
  p.keep = 5;
  EXPECT_FALSE(p.Valid());
  p.keep = 2;
  p.subspaces = 2;  // codebooks missing
  EXPECT_FALSE(p.Valid());
  p.codebooks.assign(ChannelProjection::kCentroids * 2, 0.0f);
  EXPECT_TRUE(p.Valid());
  p.subspaces = 3;  // does not divide keep
  EXPECT_FALSE(p.Valid());
}

// Channels that vary along two directions only, plus a little noise: the fit finds that plane,
// keeps almost all the variance in two directions, and the projection keeps distances.
TEST(ChannelCovariance, finds_the_directions_that_carry_the_variance) {
  const int channels = 6, positions = 5, dim = channels * positions;
  const std::vector<float> u = {0.5f, 0.5f, 0.5f, 0.5f, 0, 0}, v = {0, 0, 0, 0, 0.6f, 0.8f};
  std::mt19937 rng(7);
  std::normal_distribution<float> big(0, 1), small(0, 0.01f);
  std::vector<std::vector<float>> layers;
  ChannelCovariance cov(channels);
  for (int n = 0; n < 200; ++n) {
    std::vector<float> layer(dim);
    for (int p = 0; p < positions; ++p) {
      const float a = 3 * big(rng), b = big(rng);
      for (int c = 0; c < channels; ++c) layer[c * positions + p] = a * u[c] + b * v[c] + small(rng);
    }
    cov.Add(layer.data(), dim);
    layers.push_back(layer);
  }
  EXPECT_EQ(cov.vectors(), 200 * positions);
  double retained = 0;
  const ChannelProjection p = cov.Fit(2, &retained);
  ASSERT_TRUE(p.Valid());
  EXPECT_GT(retained, 0.999);
  // The first direction is u (the larger variance), sign fixed by its largest component.
  for (int c = 0; c < channels; ++c) EXPECT_NEAR(p.matrix[c], u[c], 1e-2) << c;
  for (int c = 0; c < channels; ++c) EXPECT_NEAR(std::fabs(p.matrix[channels + c]), v[c], 1e-2) << c;
  // Distances between layers survive the projection.
  std::vector<float> a(p.OutputDim(dim)), b(p.OutputDim(dim));
  p.Apply(layers[0].data(), dim, a.data());
  p.Apply(layers[1].data(), dim, b.data());
  double before = 0, after = 0;
  for (int i = 0; i < dim; ++i) before += std::pow(layers[0][i] - layers[1][i], 2);
  for (size_t i = 0; i < a.size(); ++i) after += std::pow(a[i] - b[i], 2);
  EXPECT_NEAR(std::sqrt(after), std::sqrt(before), 0.01 * std::sqrt(before));
  // The same data gives the same matrix; keep outside 1..C is refused.
  EXPECT_EQ(cov.Fit(2).matrix, p.matrix);
  EXPECT_THROW(cov.Fit(0), std::invalid_argument);
  EXPECT_THROW(cov.Fit(channels + 1), std::invalid_argument);
  EXPECT_THROW(ChannelCovariance(channels).Fit(1), std::invalid_argument);  // no vectors
  EXPECT_THROW(cov.Add(layers[0].data(), dim - 1), std::invalid_argument);
}

TEST(ChannelProjection, codes_decode_to_the_nearest_centroid_of_each_group) {
  ChannelProjection p;
  p.channels = 4;
  p.keep = 4;
  p.matrix = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  p.subspaces = 2;  // group 0: values 0 and 2, group 1: values 1 and 3
  p.codebooks.assign(ChannelProjection::kCentroids * 4, 100.0f);
  // Group 0's centroid 5 is (1, 2), group 1's centroid 9 is (-1, 0.5).
  p.codebooks[(0 * ChannelProjection::kCentroids + 5) * 2 + 0] = 1;
  p.codebooks[(0 * ChannelProjection::kCentroids + 5) * 2 + 1] = 2;
  p.codebooks[(1 * ChannelProjection::kCentroids + 9) * 2 + 0] = -1;
  p.codebooks[(1 * ChannelProjection::kCentroids + 9) * 2 + 1] = 0.5f;
  ASSERT_TRUE(p.Valid());
  const int layer_dim = 4;  // one position
  ASSERT_EQ(p.CodeBytes(layer_dim), 2u);
  const float projected[4] = {1.1f, -0.9f, 2.1f, 0.4f};
  uint8_t codes[2];
  p.Encode(projected, layer_dim, codes);
  EXPECT_EQ(codes[0], 5);
  EXPECT_EQ(codes[1], 9);
  float back[4];
  p.Decode(codes, layer_dim, back);
  EXPECT_FLOAT_EQ(back[0], 1);
  EXPECT_FLOAT_EQ(back[1], -1);
  EXPECT_FLOAT_EQ(back[2], 2);
  EXPECT_FLOAT_EQ(back[3], 0.5f);
}

TEST(ChannelProjection, fingerprint_changes_with_any_value) {
  ChannelProjection p;
  p.channels = 2;
  p.keep = 1;
  p.matrix = {0.6f, 0.8f};
  const std::string f = p.Fingerprint();
  EXPECT_EQ(f.size(), 16u);
  ChannelProjection q = p;
  EXPECT_EQ(q.Fingerprint(), f);
  q.matrix[1] = std::nextafter(0.8f, 1.0f);
  EXPECT_NE(q.Fingerprint(), f);
  q = p;
  q.subspaces = 1;
  q.codebooks.assign(ChannelProjection::kCentroids, 0.0f);
  EXPECT_NE(q.Fingerprint(), f);
}

}  // namespace
}  // namespace revisit::index

namespace revisit::index {
namespace {

// A projection of 4 channels x 2 positions, kept whole and coded in 2 groups, whose centroids are
// a grid, so that every code is checkable by hand.
std::shared_ptr<ChannelProjection> GridCodes() {
  auto p = std::make_shared<ChannelProjection>();
  p->channels = 4;
  p->keep = 4;
  p->matrix = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  p->subspaces = 2;
  for (int m = 0; m < 2; ++m)
    for (int c = 0; c < ChannelProjection::kCentroids; ++c) {
      p->codebooks.push_back(-0.6f + 0.08f * static_cast<float>(c % 16));
      p->codebooks.push_back(-0.6f + 0.08f * static_cast<float>(c / 16));
    }
  return p;
}

TEST(SecondStageCodec, int8_without_codes_is_index_rerank_unchanged) {
  const float v[8] = {0.1f, -0.2f, 0.3f, 0.4f, -0.5f, 0.1f, 0.2f, 0.3f};
  SecondStageCodec codec(8, 77);
  EXPECT_FALSE(codec.has_codes());
  EXPECT_EQ(codec.stored_bytes(), 16u);
  const QuantizedVector q = codec.Place(v);
  EXPECT_EQ(codec.Encode(q), Encode(Quantize(v, 8), 77));
  QuantizedVector back;
  ASSERT_TRUE(codec.Decode(codec.Encode(q), &back));
  EXPECT_FLOAT_EQ(codec.Distance(v, back), Distance(v, q));
  EXPECT_FALSE(codec.Convert(codec.Encode(q), &back));  // no projection: nothing to convert from
  EXPECT_FALSE(SecondStageCodec().Decode(codec.Encode(q), &back));
}

TEST(SecondStageCodec, codes_give_the_distance_to_their_centroids_and_are_tagged_apart) {
  const auto grid = GridCodes();
  const int layer_dim = 8;  // 4 channels x 2 positions
  SecondStageCodec codec(8, 77, grid, layer_dim, 55);
  ASSERT_TRUE(codec.has_codes());
  EXPECT_EQ(codec.stored_bytes(), 8u + 4u);  // 2 positions x 2 groups
  const float v[8] = {0.1f, -0.2f, 0.3f, 0.4f, -0.5f, 0.1f, 0.2f, 0.3f};
  const QuantizedVector place = codec.Place(v);
  std::vector<float> centres(8);
  grid->Decode(reinterpret_cast<const uint8_t*>(place.code.data()), layer_dim, centres.data());
  for (int i = 0; i < 8; ++i) EXPECT_NEAR(centres[i], v[i], 0.04f + 1e-6f) << i;  // the grid's half step
  const float q[8] = {0.3f, 0.1f, -0.2f, 0.0f, 0.5f, -0.4f, 0.2f, 0.1f};
  double want = 0;
  for (int i = 0; i < 8; ++i) want += (q[i] - centres[i]) * (q[i] - centres[i]);
  EXPECT_NEAR(codec.Distance(q, place), std::sqrt(want), 1e-5);
  // A frame (int8) against the place: its own values against the centroids.
  const QuantizedVector frame = Quantize(q, 8);
  double want_frame = 0;
  for (int i = 0; i < 8; ++i) {
    const double f = frame.code[i] * frame.scale;
    want_frame += (f - centres[i]) * (f - centres[i]);
  }
  EXPECT_NEAR(codec.Distance(frame, place), std::sqrt(want_frame), 1e-5);
  // Stored and read back; int8 vectors of the same projection (a frame's form) are not codes.
  QuantizedVector back;
  ASSERT_TRUE(codec.Decode(codec.Encode(place), &back));
  EXPECT_EQ(back.code, place.code);
  EXPECT_FALSE(codec.Decode(Encode(Quantize(q, 4), 77), &back));  // the int8 tag, the codes' size
  EXPECT_FALSE(codec.Decode(Encode(place, 77), &back));
  // The layer's own vector (tag 55, 8 int8 values) converts to the codes of its projection.
  QuantizedVector converted;
  ASSERT_TRUE(codec.Convert(Encode(Quantize(v, 8), 55), &converted));
  EXPECT_EQ(converted.code, place.code);
  EXPECT_FALSE(codec.Convert(Encode(Quantize(v, 8), 56), &converted));  // another layer's
  // A probe laid out once gives the same distances.
  EXPECT_NEAR(codec.Distance(codec.ProbeOf(q), View(place)), codec.Distance(q, place), 1e-6);
  EXPECT_NEAR(codec.Distance(codec.ProbeOf(View(frame)), View(place)), codec.Distance(frame, place), 1e-6);
  SecondStageCodec plain(8, 77);
  const QuantizedVector p8 = plain.Place(v);
  EXPECT_FLOAT_EQ(plain.Distance(plain.ProbeOf(q), View(p8)), Distance(q, p8));
  EXPECT_FLOAT_EQ(plain.Distance(plain.ProbeOf(View(frame)), View(p8)), Distance(frame, p8));
}

}  // namespace
}  // namespace revisit::index

namespace revisit::index {
namespace {

TEST(SecondStageTable, keeps_replaces_and_reuses_slots_across_blocks) {
  SecondStageTable table(500);  // 2,097 slots per 1 MiB block: 9,000 places span five
  auto vec = [](int8_t base, float scale) {
    QuantizedVector q;
    q.scale = scale;
    for (int i = 0; i < 500; ++i) q.code.push_back(static_cast<int8_t>(base + i % 5));
    for (int8_t c : q.code) q.squares += c * c;
    return q;
  };
  EXPECT_FALSE(table.Put(1, QuantizedVector{0.1f, std::vector<int8_t>(499), 0}));  // another width
  EXPECT_TRUE(table.empty());
  for (int64_t id = 0; id < 9000; ++id) ASSERT_TRUE(table.Put(id, vec(static_cast<int8_t>(id % 100), id * 1e-6f)));
  EXPECT_EQ(table.size(), 9000u);
  for (int64_t id : {0, 2096, 2097, 4096, 8999}) {
    const QuantizedView v = table.Find(id);
    ASSERT_TRUE(v) << id;
    EXPECT_EQ(v.size, 500u);
    EXPECT_EQ(v.code[0], static_cast<int8_t>(id % 100));
    EXPECT_EQ(v.code[4], static_cast<int8_t>(id % 100 + 4));
    EXPECT_EQ(v.code[499], static_cast<int8_t>(id % 100 + 4));
    EXPECT_FLOAT_EQ(v.scale, id * 1e-6f);
    EXPECT_EQ(v.squares, vec(static_cast<int8_t>(id % 100), 0).squares);
  }
  EXPECT_FALSE(table.Find(9000));
  // Replacing keeps one entry; erasing frees the slot, which the next new id reuses.
  ASSERT_TRUE(table.Put(7, vec(50, 0.5f)));
  EXPECT_EQ(table.size(), 9000u);
  EXPECT_EQ(table.Find(7).code[0], 50);
  const int8_t* slot = table.Find(4096).code;
  table.Erase(4096);
  table.Erase(123456);  // not there: nothing happens
  EXPECT_FALSE(table.Find(4096));
  EXPECT_EQ(table.size(), 8999u);
  ASSERT_TRUE(table.Put(20000, vec(-3, 0.25f)));
  EXPECT_EQ(table.Find(20000).code, slot);
  EXPECT_EQ(table.Find(20000).code[0], -3);
  EXPECT_EQ(table.Find(4095).code[0], static_cast<int8_t>(4095 % 100));  // neighbours untouched
}

}  // namespace
}  // namespace revisit::index
