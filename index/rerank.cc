#include "index/rerank.h"

#include <algorithm>
#include <cmath>
#include <cstring>

#include "index/sequence.h"

namespace revisit::index {

QuantizedVector Quantize(const float* v, size_t n) {
  QuantizedVector q;
  q.code.resize(n);
  float largest = 0;
  for (size_t i = 0; i < n; ++i) largest = std::max(largest, std::fabs(v[i]));
  if (largest == 0) return q;
  q.scale = largest / 127.0f;
  const float inverse = 1.0f / q.scale;
  for (size_t i = 0; i < n; ++i)
    q.code[i] = static_cast<int8_t>(std::clamp(std::lround(v[i] * inverse), -127L, 127L));
  return q;
}

std::string Encode(const QuantizedVector& q) {
  std::string out(4 + q.code.size(), '\0');
  uint32_t bits;
  std::memcpy(&bits, &q.scale, 4);
  for (int b = 0; b < 4; ++b) out[static_cast<size_t>(b)] = static_cast<char>((bits >> (8 * b)) & 0xff);
  std::memcpy(out.data() + 4, q.code.data(), q.code.size());
  return out;
}

bool Decode(const std::string& bytes, size_t dim, QuantizedVector* out) {
  if (bytes.size() != 4 + dim) return false;
  uint32_t bits = 0;
  for (int b = 0; b < 4; ++b) bits |= static_cast<uint32_t>(static_cast<uint8_t>(bytes[static_cast<size_t>(b)])) << (8 * b);
  std::memcpy(&out->scale, &bits, 4);
  if (!std::isfinite(out->scale) || out->scale < 0) return false;
  out->code.resize(dim);
  std::memcpy(out->code.data(), bytes.data() + 4, dim);
  return true;
}

float Distance(const float* query, const QuantizedVector& q) {
  // Independent lanes, so that the compiler vectorises the loop without reordering one sum (a
  // single float accumulator must be added to in order): about 4x faster at 7680 values.
  constexpr size_t kLanes = 16;
  float lanes[kLanes] = {};
  const size_t n = q.code.size(), whole = n - n % kLanes;
  const int8_t* code = q.code.data();
  const float scale = q.scale;
  for (size_t i = 0; i < whole; i += kLanes)
    for (size_t j = 0; j < kLanes; ++j) {
      const float d = query[i + j] - static_cast<float>(code[i + j]) * scale;
      lanes[j] += d * d;
    }
  float sum = 0;
  for (size_t i = whole; i < n; ++i) {
    const float d = query[i] - static_cast<float>(code[i]) * scale;
    sum += d * d;
  }
  for (float l : lanes) sum += l;
  return std::sqrt(sum);
}

std::vector<float> FuseScores(const std::vector<float>& first, const std::vector<float>& second, float weight) {
  std::vector<float> scores(first.size(), 0.0f);
  if (first.size() < 2 || second.size() != first.size()) return scores;
  float m1, s1, m2, s2;
  MeanDeviation(first, &m1, &s1);
  MeanDeviation(second, &m2, &s2);
  for (size_t i = 0; i < first.size(); ++i)
    scores[i] = (1 - weight) * (first[i] - m1) / s1 + weight * (second[i] - m2) / s2;
  return scores;
}

}  // namespace revisit::index
