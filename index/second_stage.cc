#include "index/second_stage.h"

#include <cmath>
#include <stdexcept>
#include <vector>

namespace revisit::index {

SecondStageCodec::SecondStageCodec(int dim, uint32_t tag, std::shared_ptr<const ChannelProjection> projection,
                                   int layer_dim, uint32_t layer_tag)
    : dim_(dim), place_tag_(tag), layer_tag_(layer_tag), layer_dim_(layer_dim),
      projection_(std::move(projection)) {
  // Codes are tagged apart from int8 vectors of the same projection (a frame's form), so that the
  // one is never read as the other.
  if (projection_ && (!projection_->Valid() || projection_->OutputDim(layer_dim_) != dim_))
    throw std::invalid_argument("SecondStageCodec: a projection of " + std::to_string(layer_dim_) +
                                " floats does not give " + std::to_string(dim_));
  layer_prefix_ = index::Encode(QuantizedVector{}, layer_tag_).substr(0, 4);
  if (has_codes()) {
    place_tag_ = tag ^ 0x50510001u;
    codes_header_ = index::Encode(QuantizedVector{}, place_tag_);  // the tag, then a zero scale
  }
}

bool SecondStageCodec::IsLayerVector(const std::string& bytes) const {
  return projection_ && bytes.size() == layer_bytes() && bytes.compare(0, layer_prefix_.size(), layer_prefix_) == 0;
}

size_t SecondStageCodec::stored_bytes() const {
  return kEncodedOverhead + (has_codes() ? projection_->CodeBytes(layer_dim_) : static_cast<size_t>(dim_));
}

QuantizedVector SecondStageCodec::Place(const float* v) const {
  if (!has_codes()) return Quantize(v, static_cast<size_t>(dim_));
  QuantizedVector q;  // scale 0 and squares 0: codes carry no scale
  q.code.resize(projection_->CodeBytes(layer_dim_));
  projection_->Encode(v, layer_dim_, reinterpret_cast<uint8_t*>(q.code.data()));
  return q;
}

std::string SecondStageCodec::Encode(const QuantizedVector& place) const { return index::Encode(place, place_tag_); }

bool SecondStageCodec::Decode(const std::string& bytes, QuantizedVector* place) const {
  if (dim_ <= 0) return false;
  if (!has_codes()) return index::Decode(bytes, payload_bytes(), place_tag_, place);
  // Codes: the tag and a zero scale, then the codes, copied as they are (no sum of squares: codes
  // have none, and a million places' would cost a start about a second).
  if (bytes.size() != stored_bytes() || bytes.compare(0, kEncodedOverhead, codes_header_) != 0) return false;
  place->scale = 0;
  place->squares = 0;
  place->code.assign(bytes.begin() + static_cast<std::ptrdiff_t>(kEncodedOverhead), bytes.end());
  return true;
}

bool SecondStageCodec::Convert(const std::string& layer_bytes, QuantizedVector* place) const {
  if (!projection_ || layer_dim_ <= 0) return false;
  QuantizedVector layer;
  if (!index::Decode(layer_bytes, static_cast<size_t>(layer_dim_), layer_tag_, &layer)) return false;
  std::vector<float> values(static_cast<size_t>(layer_dim_)), projected(static_cast<size_t>(dim_));
  for (int i = 0; i < layer_dim_; ++i) values[i] = static_cast<float>(layer.code[i]) * layer.scale;
  projection_->Apply(values.data(), layer_dim_, projected.data());
  *place = Place(projected.data());
  return true;
}

namespace {
// values(i) of a dim-float vector in the codes' order: position-major, then group, then the
// group's values (what the codebooks' rows hold).
template <class Value>
std::vector<float> InCodeOrder(const ChannelProjection& p, int layer_dim, Value value) {
  const int positions = layer_dim / p.channels, m_count = p.subspaces, width = p.keep / p.subspaces;
  std::vector<float> out(static_cast<size_t>(positions) * m_count * width);
  size_t k = 0;
  for (int pos = 0; pos < positions; ++pos)
    for (int m = 0; m < m_count; ++m)
      for (int j = 0; j < width; ++j) out[k++] = value(static_cast<size_t>(m + j * m_count) * positions + pos);
  return out;
}
}  // namespace

SecondStageCodec::Probe SecondStageCodec::ProbeOf(const float* query) const {
  Probe p;
  if (has_codes())
    p.ordered = InCodeOrder(*projection_, layer_dim_, [query](size_t i) { return query[i]; });
  else
    p.query = query;
  return p;
}

SecondStageCodec::Probe SecondStageCodec::ProbeOf(const QuantizedView& frame) const {
  Probe p;
  if (has_codes()) {
    const int8_t* code = frame.code;
    const float scale = frame.scale;
    p.ordered = InCodeOrder(*projection_, layer_dim_,
                            [code, scale](size_t i) { return static_cast<float>(code[i]) * scale; });
  } else {
    p.frame = frame;
  }
  return p;
}

float SecondStageCodec::Distance(const Probe& probe, const QuantizedView& place) const {
  if (!has_codes()) return probe.query ? index::Distance(probe.query, place) : index::Distance(probe.frame, place);
  const ChannelProjection& p = *projection_;
  const int width = p.keep / p.subspaces, m_count = p.subspaces;
  const size_t groups = probe.ordered.size() / static_cast<size_t>(width);
  const auto* codes = reinterpret_cast<const uint8_t*>(place.code);
  const float* q = probe.ordered.data();
  float sum = 0;
  for (size_t g = 0; g < groups; ++g) {
    const int m = static_cast<int>(g % static_cast<size_t>(m_count));
    const float* centre =
        p.codebooks.data() + (static_cast<size_t>(m) * ChannelProjection::kCentroids + codes[g]) * width;
    const float* x = q + g * width;
    float s = 0;
    for (int j = 0; j < width; ++j) {
      const float d = x[j] - centre[j];
      s += d * d;
    }
    sum += s;
  }
  return std::sqrt(sum);
}

float SecondStageCodec::Distance(const float* query, const QuantizedView& place) const {
  return Distance(ProbeOf(query), place);
}

float SecondStageCodec::Distance(const QuantizedView& frame, const QuantizedView& place) const {
  return Distance(ProbeOf(frame), place);
}

}  // namespace revisit::index
