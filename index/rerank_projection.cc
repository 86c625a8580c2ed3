#include "index/rerank_projection.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <stdexcept>

#include <Eigen/Eigenvalues>

namespace revisit::index {

bool ChannelProjection::Valid() const {
  if (channels < 1 || keep < 1 || keep > channels) return false;
  if (matrix.size() != static_cast<size_t>(keep) * static_cast<size_t>(channels)) return false;
  for (float v : matrix)
    if (!std::isfinite(v)) return false;
  if (subspaces < 0 || (subspaces > 0 && keep % subspaces != 0)) return false;
  if (subspaces > 0 && codebooks.size() != static_cast<size_t>(kCentroids) * static_cast<size_t>(keep)) return false;
  for (float v : codebooks)
    if (!std::isfinite(v)) return false;
  return true;
}

size_t ChannelProjection::CodeBytes(int layer_dim) const {
  if (subspaces < 1 || channels < 1) return 0;
  return static_cast<size_t>(layer_dim / channels) * static_cast<size_t>(subspaces);
}

void ChannelProjection::Encode(const float* projected, int layer_dim, uint8_t* codes) const {
  const int positions = layer_dim / channels, width = keep / subspaces;
  std::vector<float> sub(static_cast<size_t>(width));
  for (int p = 0; p < positions; ++p)
    for (int m = 0; m < subspaces; ++m) {
      for (int j = 0; j < width; ++j) sub[j] = projected[static_cast<size_t>(m + j * subspaces) * positions + p];
      const float* book = codebooks.data() + static_cast<size_t>(m) * kCentroids * width;
      int best = 0;
      float best_d = INFINITY;
      for (int c = 0; c < kCentroids; ++c) {
        float d = 0;
        for (int j = 0; j < width; ++j) {
          const float e = sub[j] - book[static_cast<size_t>(c) * width + j];
          d += e * e;
        }
        if (d < best_d) best_d = d, best = c;
      }
      codes[static_cast<size_t>(p) * subspaces + m] = static_cast<uint8_t>(best);
    }
}

void ChannelProjection::Decode(const uint8_t* codes, int layer_dim, float* projected) const {
  const int positions = layer_dim / channels, width = keep / subspaces;
  for (int p = 0; p < positions; ++p)
    for (int m = 0; m < subspaces; ++m) {
      const float* centre = codebooks.data() +
                            (static_cast<size_t>(m) * kCentroids + codes[static_cast<size_t>(p) * subspaces + m]) * width;
      for (int j = 0; j < width; ++j) projected[static_cast<size_t>(m + j * subspaces) * positions + p] = centre[j];
    }
}

int ChannelProjection::OutputDim(int layer_dim) const {
  if (channels < 1 || layer_dim < channels || layer_dim % channels != 0) return 0;
  return keep * (layer_dim / channels);
}

void ChannelProjection::Apply(const float* in, int layer_dim, float* out) const {
  const int positions = layer_dim / channels;
  for (int k = 0; k < keep; ++k) {
    float* row = out + static_cast<size_t>(k) * positions;
    std::memset(row, 0, sizeof(float) * positions);
    const float* w = matrix.data() + static_cast<size_t>(k) * channels;
    for (int c = 0; c < channels; ++c) {
      const float wc = w[c];
      const float* plane = in + static_cast<size_t>(c) * positions;
      for (int p = 0; p < positions; ++p) row[p] += wc * plane[p];
    }
  }
}

std::string ChannelProjection::Fingerprint() const {
  uint64_t h = 1469598103934665603ull;  // FNV-1a, 64 bits: a label, not a defence
  auto mix = [&h](const void* data, size_t n) {
    const auto* b = static_cast<const unsigned char*>(data);
    for (size_t i = 0; i < n; ++i) {
      h ^= b[i];
      h *= 1099511628211ull;
    }
  };
  mix(&channels, sizeof channels);
  mix(&keep, sizeof keep);
  mix(matrix.data(), matrix.size() * sizeof(float));
  if (subspaces > 0) {
    mix(&subspaces, sizeof subspaces);
    mix(codebooks.data(), codebooks.size() * sizeof(float));
  }
  char text[24];
  std::snprintf(text, sizeof text, "%016llx", static_cast<unsigned long long>(h));
  return text;
}

ChannelCovariance::ChannelCovariance(int channels)
    : channels_(channels),
      sum_(static_cast<size_t>(std::max(channels, 0)), 0.0),
      products_(static_cast<size_t>(std::max(channels, 0)) * std::max(channels, 0), 0.0) {
  if (channels < 1) throw std::invalid_argument("ChannelCovariance: channels must be positive");
}

void ChannelCovariance::Add(const float* layer, int layer_dim) {
  if (layer_dim < channels_ || layer_dim % channels_ != 0)
    throw std::invalid_argument("ChannelCovariance: a layer of " + std::to_string(layer_dim) +
                                " floats is not a whole number of " + std::to_string(channels_) + "-channel positions");
  const int positions = layer_dim / channels_;
  std::vector<double> v(static_cast<size_t>(channels_));
  for (int p = 0; p < positions; ++p) {
    for (int c = 0; c < channels_; ++c) v[c] = layer[static_cast<size_t>(c) * positions + p];
    for (int a = 0; a < channels_; ++a) {
      sum_[a] += v[a];
      double* row = products_.data() + static_cast<size_t>(a) * channels_;
      for (int b = a; b < channels_; ++b) row[b] += v[a] * v[b];
    }
    ++count_;
  }
}

ChannelProjection ChannelCovariance::Fit(int keep, double* retained) const {
  if (keep < 1 || keep > channels_)
    throw std::invalid_argument("ChannelCovariance::Fit: keep must be 1.." + std::to_string(channels_));
  if (count_ < 2) throw std::invalid_argument("ChannelCovariance::Fit: needs at least 2 vectors");
  const int c = channels_;
  Eigen::MatrixXd cov(c, c);
  const double n = static_cast<double>(count_);
  for (int a = 0; a < c; ++a)
    for (int b = a; b < c; ++b) {
      const double v = (products_[static_cast<size_t>(a) * c + b] - sum_[a] * sum_[b] / n) / (n - 1);
      cov(a, b) = v;
      cov(b, a) = v;
    }
  Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> solver(cov);
  if (solver.info() != Eigen::Success) throw std::runtime_error("ChannelCovariance::Fit: eigen decomposition failed");
  const Eigen::VectorXd& values = solver.eigenvalues();  // ascending
  const Eigen::MatrixXd& vectors = solver.eigenvectors();
  ChannelProjection out;
  out.channels = c;
  out.keep = keep;
  out.matrix.resize(static_cast<size_t>(keep) * c);
  double total = 0, kept = 0;
  for (int i = 0; i < c; ++i) total += std::max(values(i), 0.0);
  for (int k = 0; k < keep; ++k) {
    const int col = c - 1 - k;
    kept += std::max(values(col), 0.0);
    Eigen::Index largest = 0;
    vectors.col(col).cwiseAbs().maxCoeff(&largest);
    const double sign = vectors(largest, col) < 0 ? -1.0 : 1.0;
    for (int j = 0; j < c; ++j) out.matrix[static_cast<size_t>(k) * c + j] = static_cast<float>(sign * vectors(j, col));
  }
  if (retained) *retained = total > 0 ? kept / total : 0;
  return out;
}

}  // namespace revisit::index
