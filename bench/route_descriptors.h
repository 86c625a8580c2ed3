// Synthetic descriptors shaped like a map's: places along random-walk routes of 500 places each
// (neighbouring places of a route look alike, as along a drive), unit-norm 128-d like the
// model's, and queries that are stored places plus noise. Shared by revisit-bench and
// revisit-index-bench so that their figures describe the same data.
#pragma once

#include <cmath>
#include <cstdint>
#include <functional>
#include <random>
#include <stdexcept>
#include <string>
#include <vector>

#include "index/rerank.h"
#include "index/second_stage.h"
#include "storage/database.h"

namespace revisit::bench {

struct RouteDescriptors {
  static constexpr int kDim = 128;
  std::vector<float> rows;      // n x kDim
  std::vector<int64_t> ids;     // 0 .. n-1
  std::vector<float> queries;   // nq x kDim
  std::vector<size_t> sources;  // the stored place each query was made from
};

inline void NormaliseRow(float* v, int dim) {
  double s = 0;
  for (int j = 0; j < dim; ++j) s += double(v[j]) * v[j];
  const float inv = static_cast<float>(1.0 / std::sqrt(s));
  for (int j = 0; j < dim; ++j) v[j] *= inv;
}

// Deterministic for (n, nq): the same rows whatever nq is.
inline RouteDescriptors MakeRouteDescriptors(size_t n, int nq) {
  const int dim = RouteDescriptors::kDim;
  RouteDescriptors d;
  std::mt19937 rng(17);
  std::normal_distribution<float> g(0.0f, 1.0f);
  d.rows.resize(n * dim);
  std::vector<float> walk(dim);
  for (size_t i = 0; i < n; ++i) {
    for (int j = 0; j < dim; ++j) walk[j] = i % 500 == 0 ? g(rng) : walk[j] + 0.15f * g(rng);
    std::copy(walk.begin(), walk.end(), d.rows.begin() + static_cast<std::ptrdiff_t>(i * dim));
    NormaliseRow(&d.rows[i * dim], dim);
    d.ids.push_back(static_cast<int64_t>(i));
  }
  d.queries.resize(static_cast<size_t>(nq) * dim);
  for (int q = 0; q < nq; ++q) {
    const size_t src = std::uniform_int_distribution<size_t>(0, n - 1)(rng);
    float* v = &d.queries[static_cast<size_t>(q) * dim];
    for (int j = 0; j < dim; ++j) v[j] = d.rows[src * dim + j] + 0.03f * g(rng);
    NormaliseRow(v, dim);
    d.sources.push_back(src);
  }
  return d;
}

// A database file holding map "big" of the first n rows of `d` as traversals of 500 places
// ("route0", "route1", ...), made for the model whose identity is `model_identity`: written in
// bulk (one transaction per 50k places) instead of uploaded image by image. `second`, when set,
// gives each place's stored second stage (called once per place, in order).
inline void WriteRouteMapWith(const std::string& db_path, const std::string& model_identity, const RouteDescriptors& d,
                              size_t n, const std::function<std::string()>& second) {
  storage::Status st;
  auto db = storage::Database::Open(db_path, &st);
  if (!db) throw std::runtime_error(st.message());
  storage::MapRow map;
  st = db->CreateMap("big", model_identity, RouteDescriptors::kDim, &map);
  if (!st.ok()) throw std::runtime_error(st.message());
  constexpr size_t kChunk = 50000;
  for (size_t start = 0; start < n; start += kChunk) {
    std::vector<storage::PlaceRow> places(std::min(kChunk, n - start));
    std::vector<std::string> rerank(second ? places.size() : 0);
    for (auto& r : rerank) r = second();
    for (size_t k = 0; k < places.size(); ++k) {
      const size_t i = start + k;
      places[k].map_id = map.id;
      places[k].traversal = "route" + std::to_string(i / 500);
      places[k].seq = static_cast<int64_t>(i % 500);
      places[k].name = "p" + std::to_string(i) + ".jpg";
    }
    st = db->AddPlaces(&places, &d.rows[start * RouteDescriptors::kDim], RouteDescriptors::kDim,
                       second ? &rerank : nullptr);
    if (!st.ok()) throw std::runtime_error(st.message());
  }
}

// rerank_dim > 0: each place also gets a random second-stage vector of that many int8 values,
// tagged as the model's second stage `rerank_layer` (index/rerank.h's encoding), as a model
// without a projection stores; its values do not change its cost.
inline void WriteRouteMap(const std::string& db_path, const std::string& model_identity, const RouteDescriptors& d,
                          size_t n, int rerank_dim = 0, const std::string& rerank_layer = "") {
  std::mt19937 rng(23);
  std::normal_distribution<float> g(0.0f, 1.0f);
  std::vector<float> v(static_cast<size_t>(std::max(rerank_dim, 0)));
  const uint32_t tag = index::RerankTag(model_identity, rerank_layer, rerank_dim);
  std::function<std::string()> second;
  if (rerank_dim > 0)
    second = [&] {
      for (auto& x : v) x = g(rng);
      NormaliseRow(v.data(), rerank_dim);
      return index::Encode(index::Quantize(v.data(), v.size()), tag);
    };
  WriteRouteMapWith(db_path, model_identity, d, n, second);
}

// The same with each place's second stage in `codec`'s stored form, the bytes revisitd reads for
// the model the codec was made for (server/map_registry.cc builds its MapContext::codec the same
// way): without codes, codec.Place of a random unit vector (int8 values, as above); with a
// product-quantised projection, random code bytes in codec.Encode's form (tag, zero scale, one
// byte per position and group). Real codes would need codec.Place per place (about 1 ms each);
// their values do not change memory or start-up. Throws if the form is not one codec.Decode
// accepts, or differs in size or tag from codec.Encode(codec.Place(v)) of a real vector.
inline void WriteRouteMap(const std::string& db_path, const std::string& model_identity, const RouteDescriptors& d,
                          size_t n, const index::SecondStageCodec& codec) {
  std::mt19937 rng(23);
  std::normal_distribution<float> g(0.0f, 1.0f);
  std::uniform_int_distribution<int> byte(0, 255);
  std::vector<float> v(static_cast<size_t>(codec.dim()));
  auto real = [&] {
    for (auto& x : v) x = g(rng);
    NormaliseRow(v.data(), codec.dim());
    return codec.Encode(codec.Place(v.data()));
  };
  index::QuantizedVector codes;  // scale 0: codes carry none
  codes.code.resize(codec.has_codes() ? codec.payload_bytes() : 0);
  auto random_codes = [&] {
    for (auto& c : codes.code) c = static_cast<int8_t>(byte(rng));
    return codec.Encode(codes);
  };
  index::QuantizedVector check;
  const std::string a = real(), b = codec.has_codes() ? random_codes() : real();
  if (codec.dim() <= 0 || a.size() != codec.stored_bytes() || b.size() != a.size() || a.compare(0, 4, b, 0, 4) != 0 ||
      !codec.Decode(a, &check) || !codec.Decode(b, &check))
    throw std::runtime_error("WriteRouteMap: the second stage's stored form is not the codec's");
  WriteRouteMapWith(
      db_path, model_identity, d, n,
      codec.has_codes() ? std::function<std::string()>(random_codes) : std::function<std::string()>(real));
}

}  // namespace revisit::bench
