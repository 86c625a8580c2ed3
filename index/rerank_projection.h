// The compact second stage: a per-position projection of the second-stage tensor's channels.
//
// A second-stage layer is a C x H x W feature map, flattened channel-major (index c * P + p, with
// P = H * W positions) and L2-normalised. Its channels are strongly correlated, so the principal
// directions of the C-vector at a position (fitted over many images and every position) hold
// most of its energy in a few of them. Keeping K of them at every position gives K x P floats
// (same layout, index k * P + p) whose Euclidean distances approximate the layer's, at K / C of
// its size: block 10 of MobileNet v2 (96 x 8 x 10 = 7,680 floats) kept at 12 channels is 960
// int8 codes. The projected vector is not normalised again: the projection of a unit vector has
// no component above 1, so its int8 scale fits index::Decode's bound.
//
// Pure functions, no I/O. The trainer fits it (revisit-train --rerank-keep), the model's sidecar
// carries it (inference/model_spec.h), the describer applies it to every image, and the server
// applies it to a map's stored int8 vectors of the uncompressed layer (index::SecondStageCodec's
// Convert, with revisitd --convert-rerank).
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

namespace revisit::index {

struct ChannelProjection {
  int channels = 0;           // C: channels of the layer at each position
  int keep = 0;               // K: principal directions kept, 1..C
  std::vector<float> matrix;  // K x C, row-major: row k is the k-th direction (unit length)

  // False unless 1 <= keep <= channels and matrix holds keep * channels finite floats.
  bool Valid() const;
  // Floats out for a layer of `layer_dim` floats (keep * layer_dim / channels); 0 when
  // layer_dim is not a multiple of channels.
  int OutputDim(int layer_dim) const;
  // out[k * P + p] = sum_c matrix[k * C + c] * in[c * P + p], P = layer_dim / channels.
  // `out` has OutputDim(layer_dim) floats and does not overlap `in`.
  void Apply(const float* in, int layer_dim, float* out) const;
  // Product quantisation of the projected vector (optional, subspaces > 0): at each position the
  // K projected values are split into `subspaces` groups (value j into group j % subspaces), each
  // stored as the index of its nearest of kCentroids centroids (one byte). Codes are position-major
  // (code[p * subspaces + m]). keep must be a multiple of subspaces.
  static constexpr int kCentroids = 256;
  int subspaces = 0;
  std::vector<float> codebooks;  // subspaces x kCentroids x (keep / subspaces), row-major
  bool Quantised() const { return subspaces > 0; }
  // Bytes of codes for a layer of `layer_dim` floats: positions x subspaces.
  size_t CodeBytes(int layer_dim) const;
  // Projected floats (OutputDim) -> codes (CodeBytes), and back to the centroids' floats.
  void Encode(const float* projected, int layer_dim, uint8_t* codes) const;
  void Decode(const uint8_t* codes, int layer_dim, float* projected) const;

  // A short text that changes with any bit of the matrix (hex FNV-1a over it, with C and K):
  // part of the second stage's tag, so that vectors of two projections are never compared.
  std::string Fingerprint() const;
};

// The covariance of C-vectors, gathered from whole layers (every position of every image) and
// turned into a projection onto its top principal directions.
class ChannelCovariance {
 public:
  explicit ChannelCovariance(int channels);
  // Adds the P = layer_dim / channels position vectors of one layer (channel-major, as above).
  void Add(const float* layer, int layer_dim);
  int64_t vectors() const { return count_; }
  // The `keep` directions of largest variance (centred covariance: what the distance between two
  // layers depends on), largest first, each row of unit length with its largest component
  // positive (so that a refit on the same data gives the same matrix). `retained`, when given:
  // the share of the total variance they hold, 0..1. Throws std::invalid_argument for keep
  // outside 1..channels or with fewer than 2 vectors added.
  ChannelProjection Fit(int keep, double* retained = nullptr) const;

 private:
  int channels_;
  int64_t count_ = 0;
  std::vector<double> sum_, products_;  // C sums, C x C sums of products
};

}  // namespace revisit::index
