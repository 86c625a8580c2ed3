// Re-ranking: the second stage of a search. The 128-d index gives a shortlist; each candidate
// also has a second-stage vector (the model's richer features of the same forward pass, e.g. the
// pooled trunk features, see the sidecar's "rerank" block), stored compactly as int8 with one
// scale per vector. The shortlist is re-ordered by a score that fuses both distances, each
// z-scored over the shortlist so that neither's scale matters:
//
//   score = (1 - weight) * z(first-stage distance) + weight * z(second-stage distance)
//
// weight 0 keeps the first stage's order, 1 orders by the second stage alone. Lower is better.
// Pure functions, no I/O; the server (MapRegistry::Query) and revisit-eval share them.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

namespace revisit::index {

// One vector quantised to int8: value i is approximately code[i] * scale.
struct QuantizedVector {
  float scale = 0;
  std::vector<int8_t> code;
  int64_t squares = 0;  // the sum of code[i]^2, set by Quantize and Decode (see Distance below)
};

// A quantised vector held elsewhere (index/second_stage_table.h's arena): what Distance reads.
struct QuantizedView {
  const int8_t* code = nullptr;
  size_t size = 0;
  float scale = 0;
  int64_t squares = 0;
  explicit operator bool() const { return code != nullptr; }
};
inline QuantizedView View(const QuantizedVector& q) { return {q.code.data(), q.code.size(), q.scale, q.squares}; }

// Symmetric int8: scale = max |v| / 127 (0 for an all-zero vector, whose codes are all 0).
QuantizedVector Quantize(const float* v, size_t n);

// The stored form: a 4-byte tag naming what the vector is (RerankTag: the model and its second
// stage, so that vectors of another layer of the same size are never compared), 4 bytes of scale
// (little-endian float), then n codes. Bytes per place: n + 8.
constexpr size_t kEncodedOverhead = 8;
std::string Encode(const QuantizedVector& q, uint32_t tag);
// False when `bytes` is not kEncodedOverhead + dim long, carries another tag, or has a scale that
// no L2-normalised vector gives (negative, above 1/127 or not finite).
bool Decode(const std::string& bytes, size_t dim, uint32_t tag, QuantizedVector* out);
// The tag of a second stage: the model identity, its layer and size.
uint32_t RerankTag(const std::string& model_identity, const std::string& layer, int dim);

// Euclidean distance between a float query and a quantised vector of the same length.
float Distance(const float* query, const QuantizedView& q);
inline float Distance(const float* query, const QuantizedVector& q) { return Distance(query, View(q)); }
// Between two quantised vectors of the same length (as Quantize or Decode made them: it reads
// their `squares`): from the integer dot product of the codes, about 2x faster than dequantising
// one of them. Equal to Distance(dequantised a, b) to float rounding.
float Distance(const QuantizedView& a, const QuantizedView& b);
inline float Distance(const QuantizedVector& a, const QuantizedVector& b) { return Distance(View(a), View(b)); }

// The fused score's normalisation, fixed by one list of candidates' two distances (each stage's
// mean and deviation over it, index/sequence.h's MeanDeviation) and applied to any pair of
// distances: a re-ranked shortlist scores its own candidates with it, a sequence frame every
// place its alignment visits.
struct FusedScale {
  float mean1 = 0, deviation1 = 1, mean2 = 0, deviation2 = 1, weight = 0;
  static FusedScale Over(const std::vector<float>& first, const std::vector<float>& second, float weight);
  float operator()(float first, float second) const {
    return (1 - weight) * (first - mean1) / deviation1 + weight * (second - mean2) / deviation2;
  }
};

// Scores of a shortlist: first[i] and second[i] are candidate i's two distances. Returns one
// score per candidate (see above). A list with fewer than 2 candidates scores 0.
std::vector<float> FuseScores(const std::vector<float>& first, const std::vector<float>& second, float weight);

// One shortlist re-ranked as revisitd re-ranks it (the server and revisit-eval both call this).
// `first` holds the candidates' first-stage distances in ascending order, `second` their
// second-stage distances. order: candidate indices, best first; scores[i]: what ranked candidate
// i. With fewer than 2 candidates, or a fused score that is not finite, nothing is re-ranked:
// the first-stage order and distances are kept and `reranked` is false.
struct Reranking {
  std::vector<size_t> order;
  std::vector<float> scores;
  bool reranked = false;
};
Reranking Rerank(const std::vector<float>& first, const std::vector<float>& second, float weight);

}  // namespace revisit::index
