#include "eval/methods.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <sstream>
#include <stdexcept>

#include <fmt/format.h>
#include <Eigen/Core>
#include <nlohmann/json.hpp>
#include <opencv2/core/utility.hpp>
#include <opencv2/dnn.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "client/revisit_client.h"
#include "index/confidence.h"
#include "index/rerank.h"
#include "index/second_stage.h"
#include "index/sequence.h"
#include "inference/describer.h"
#include "inference/image_decoder.h"
#include "inference/model_spec.h"

namespace revisit::eval {

namespace fs = std::filesystem;

namespace {

inference::DescriberOptions DescriberOptionsOf(const RunOptions& options) {
  inference::DescriberOptions d{options.engine, options.threads};
  d.int8_calibration = options.int8_calibration;
  return d;
}

using Clock = std::chrono::steady_clock;

double MsSince(Clock::time_point t0) { return std::chrono::duration<double, std::milli>(Clock::now() - t0).count(); }

std::string BaseName(const std::string& path) { return fs::path(path).filename().string(); }

int Threads(const RunOptions& o) { return o.threads > 0 ? o.threads : cv::getNumberOfCPUs(); }

// index/confidence.h's features of a ranking of one traversal's references (seq = index).
index::ConfidenceFeatures FeaturesOf(const std::vector<float>& scores, const std::vector<int>& refs) {
  return index::ConfidenceOf(scores, std::vector<int64_t>(refs.begin(), refs.end()),
                             std::vector<bool>(refs.size(), true));
}

// One query's column of a num_references x num_queries matrix.
std::vector<float> Column(const std::vector<float>& m, size_t num_references, size_t num_queries, size_t q) {
  std::vector<float> col(num_references);
  for (size_t ref = 0; ref < num_references; ++ref) col[ref] = m[ref * num_queries + q];
  return col;
}

// A frame's z-scores over every reference as revisitd aligns them (Map::QuerySequence): single
// stage, z-scored over all; two stages, both z-scored over the frame's `shortlist` nearest by
// the first (ties: smaller index) and fused.
std::vector<float> FrameZ(const std::vector<float>& first, const std::vector<float>* second, float weight,
                          int shortlist) {
  std::vector<float> z(first.size());
  if (!second || first.size() < 2) {
    float mean = 0, deviation = 1;
    index::MeanDeviation(first, &mean, &deviation);
    for (size_t i = 0; i < first.size(); ++i) z[i] = (first[i] - mean) / deviation;
    return z;
  }
  std::vector<size_t> order(first.size());
  for (size_t i = 0; i < order.size(); ++i) order[i] = i;
  const size_t n = std::min(order.size(), static_cast<size_t>(std::max(shortlist, 1)));
  std::partial_sort(order.begin(), order.begin() + static_cast<std::ptrdiff_t>(n), order.end(),
                    [&](size_t a, size_t b) { return first[a] < first[b] || (first[a] == first[b] && a < b); });
  std::vector<float> d1, d2;
  for (size_t i = 0; i < n; ++i) {
    d1.push_back(first[order[i]]);
    d2.push_back((*second)[order[i]]);
  }
  const index::FusedScale fused = index::FusedScale::Over(d1, d2, weight);
  for (size_t i = 0; i < first.size(); ++i) z[i] = fused(first[i], (*second)[i]);
  return z;
}

// Calls `each` with every non-blank line of a JSON-lines file, parsed; an error names the file
// and line.
void ForEachJsonLine(const std::string& file, const std::string& what,
                     const std::function<void(const nlohmann::json&)>& each) {
  std::ifstream in(file);
  if (!in) throw std::runtime_error("cannot open " + what + " file " + file);
  std::string line;
  int lineno = 0;
  while (std::getline(in, line)) {
    ++lineno;
    if (line.find_first_not_of(" \t\r") == std::string::npos) continue;
    try {
      each(nlohmann::json::parse(line));
    } catch (const std::exception& e) {
      throw std::runtime_error(file + ":" + std::to_string(lineno) + ": " + e.what());
    }
  }
}

// A method that turns every image into a fixed-length vector and compares them exhaustively.
class DescriptorMethod : public Method {
 public:
  MethodResult Run(const TraversalSet& reference, const TraversalSet& query, const RunOptions& options) override {
    MethodResult r;
    r.label = label_;
    r.spec = spec_;
    r.descriptor_dim = Dim();
    r.threads = Threads(options);
    cv::setNumThreads(r.threads);
    double ms = 0;
    // One untimed pass first: the first forward pass allocates and would count as slow.
    EmbedAll({query.files.front()}, 1, &ms);
    ms = 0;
    std::vector<float> refs = EmbedAll(reference.files, options.batch, &ms);
    std::vector<float> queries = EmbedAll(query.files, options.batch, &ms);
    r.ms_per_image = ms / static_cast<double>(reference.files.size() + query.files.size());

    const size_t timed = std::min<size_t>(static_cast<size_t>(std::max(options.timing_images, 1)), query.files.size());
    cv::setNumThreads(1);
    double ms1 = 0;
    EmbedAll({query.files.begin(), query.files.begin() + static_cast<long>(timed)}, options.batch, &ms1);
    cv::setNumThreads(r.threads);
    r.ms_per_image_1_thread = ms1 / static_cast<double>(timed);

    auto t0 = Clock::now();
    r.distances = Sad() ? SadMatrix(refs, queries, r.descriptor_dim) : EuclideanMatrix(refs, queries, r.descriptor_dim);
    r.rankings = RankFromMatrix(r.distances, reference.files.size(), query.files.size(), options.keep);
    r.ms_per_query = MsSince(t0) / static_cast<double>(query.files.size());
    r.note = "describe: " + Describes(options) + " (decoding excluded); 1-thread time over " + std::to_string(timed) +
             " query images; search: exhaustive " + (Sad() ? "SAD" : "Euclidean") + " distances to every reference";
    return r;
  }

 protected:
  virtual int Dim() const = 0;
  virtual bool Sad() const { return false; }
  virtual std::string Describes(const RunOptions& o) const = 0;  // for the report's note
  // Writes images.size() x Dim() floats.
  virtual void Embed(const std::vector<cv::Mat>& images, float* out) = 0;

 private:
  std::vector<float> EmbedAll(const std::vector<std::string>& files, int batch, double* ms) {
    std::vector<float> out(files.size() * static_cast<size_t>(Dim()));
    for (size_t i = 0; i < files.size(); i += static_cast<size_t>(batch)) {
      std::vector<cv::Mat> images;
      for (size_t j = i; j < std::min(files.size(), i + static_cast<size_t>(batch)); ++j)
        images.push_back(ReadImage(files[j]));
      auto t0 = Clock::now();
      Embed(images, out.data() + i * static_cast<size_t>(Dim()));
      *ms += MsSince(t0);
    }
    return out;
  }
};

class NetworkMethod : public DescriptorMethod {
 public:
  NetworkMethod(std::string label, std::string spec, std::unique_ptr<inference::Describer> d) : d_(std::move(d)) {
    label_ = std::move(label);
    spec_ = std::move(spec);
  }

 protected:
  int Dim() const override { return d_->spec().descriptor_dim; }
  std::string Describes(const RunOptions& o) const override {
    return "preprocessing + forward pass in batches of " + std::to_string(o.batch);
  }
  void Embed(const std::vector<cv::Mat>& images, float* out) override {
    const size_t per = d_->spec().InputFloats();
    std::vector<float> inputs(per * images.size());
    std::vector<const float*> ptrs;
    for (size_t i = 0; i < images.size(); ++i) {
      inference::Preprocess(images[i], d_->spec(), inputs.data() + i * per);
      ptrs.push_back(inputs.data() + i * per);
    }
    cv::Mat d = d_->Describe(ptrs);
    std::copy(d.ptr<float>(), d.ptr<float>() + d.total(), out);
  }

 private:
  std::unique_ptr<inference::Describer> d_;
};

class PixelsMethod : public DescriptorMethod {
 public:
  PixelsMethod(std::string label, std::string spec) {
    label_ = std::move(label);
    spec_ = std::move(spec);
  }

 protected:
  int Dim() const override { return 64 * 32; }
  bool Sad() const override { return true; }
  std::string Describes(const RunOptions&) const override { return "grayscale, 64x32, 8x8 patch normalisation"; }
  void Embed(const std::vector<cv::Mat>& images, float* out) override {
    for (size_t i = 0; i < images.size(); ++i) {
      std::vector<float> d = PixelDescriptor(images[i]);
      std::copy(d.begin(), d.end(), out + i * d.size());
    }
  }
};

// Descriptors computed elsewhere: name -> vector, per traversal.
class DescriptorFilesMethod : public Method {
 public:
  DescriptorFilesMethod(std::string label, std::string spec, const std::string& ref_file, const std::string& query_file)
      : refs_(Read(ref_file)), queries_(Read(query_file)) {
    label_ = std::move(label);
    spec_ = std::move(spec);
  }
  MethodResult Run(const TraversalSet& reference, const TraversalSet& query, const RunOptions& options) override {
    MethodResult r;
    r.label = label_;
    r.spec = spec_;
    r.descriptor_dim = dim_;
    std::vector<float> R = Gather(refs_, reference.files, "reference"), Q = Gather(queries_, query.files, "query");
    auto t0 = Clock::now();
    r.distances = EuclideanMatrix(R, Q, dim_);
    r.rankings = RankFromMatrix(r.distances, reference.files.size(), query.files.size(), options.keep);
    r.ms_per_query = MsSince(t0) / static_cast<double>(query.files.size());
    r.note = "descriptors read from files; search: exhaustive Euclidean distances";
    return r;
  }

 private:
  std::map<std::string, std::vector<float>> Read(const std::string& file) {
    std::map<std::string, std::vector<float>> out;
    ForEachJsonLine(file, "descriptor", [&](const nlohmann::json& j) {
      auto v = j.at("descriptor").get<std::vector<float>>();
      if (dim_ == 0) dim_ = static_cast<int>(v.size());
      if (static_cast<int>(v.size()) != dim_ || v.empty())
        throw std::runtime_error("descriptor has " + std::to_string(v.size()) + " floats, expected " +
                                 std::to_string(dim_));
      out[j.at("name").get<std::string>()] = std::move(v);
    });
    return out;
  }
  std::vector<float> Gather(const std::map<std::string, std::vector<float>>& m, const std::vector<std::string>& files,
                            const char* what) {
    std::vector<float> out;
    for (const auto& f : files) {
      auto it = m.find(BaseName(f));
      if (it == m.end()) throw std::runtime_error(spec_ + ": no descriptor for " + what + " image " + BaseName(f));
      out.insert(out.end(), it->second.begin(), it->second.end());
    }
    return out;
  }
  int dim_ = 0;
  std::map<std::string, std::vector<float>> refs_, queries_;
};

// Maps candidate names onto reference indices; -1 for a name not among the references.
std::vector<Ranking> RankingsFromNames(const std::vector<std::vector<std::pair<std::string, float>>>& named,
                                       const TraversalSet& reference, size_t keep) {
  std::map<std::string, int> index;
  for (size_t i = 0; i < reference.files.size(); ++i) index[BaseName(reference.files[i])] = static_cast<int>(i);
  std::vector<Ranking> out(named.size());
  for (size_t q = 0; q < named.size(); ++q)
    for (size_t i = 0; i < std::min(keep, named[q].size()); ++i) {
      auto it = index.find(named[q][i].first);
      out[q].push_back({it == index.end() ? -1 : it->second, named[q][i].second});
    }
  return out;
}

class ResultsFileMethod : public Method {
 public:
  ResultsFileMethod(std::string label, std::string spec, const std::string& file) {
    label_ = std::move(label);
    spec_ = std::move(spec);
    ForEachJsonLine(file, "results", [&](const nlohmann::json& j) {
      std::vector<std::pair<std::string, float>> cands;
      if (j.contains("candidates"))
        for (const auto& cand : j.at("candidates"))
          cands.push_back({cand.at("name").get<std::string>(), cand.at("distance").get<float>()});
      // A line with "error" (as `revisit query --json` prints for a failed query) leaves that
      // query with no candidates: a miss.
      by_query_[j.at("query").get<std::string>()] = std::move(cands);
    });
  }
  MethodResult Run(const TraversalSet& reference, const TraversalSet& query, const RunOptions& options) override {
    MethodResult r;
    r.label = label_;
    r.spec = spec_;
    std::vector<std::vector<std::pair<std::string, float>>> named(query.files.size());
    size_t missing = 0;
    for (size_t q = 0; q < query.files.size(); ++q) {
      auto it = by_query_.find(BaseName(query.files[q]));
      if (it == by_query_.end()) {
        ++missing;
      } else {
        named[q] = it->second;
      }
    }
    r.rankings = RankingsFromNames(named, reference, options.keep);
    r.note = "ranked results read from a file";
    if (missing) r.note += "; " + std::to_string(missing) + " queries had no line (counted as misses)";
    return r;
  }

 private:
  std::map<std::string, std::vector<std::pair<std::string, float>>> by_query_;
};

class ServerMethod : public Method {
 public:
  ServerMethod(const std::string& address, const std::string& map, const std::string& traversal,
               const SequenceSettings& sequence)
      : map_(map), traversal_(traversal), sequence_(sequence) {
    label_ = "server:" + map + (sequence.frames > 0 ? "+seq" + std::to_string(sequence.frames) : "");
    spec_ = "server " + address + " map " + map +
            (sequence.frames > 0 ? " sequence " + std::to_string(sequence.frames) : "");
    auto [host, port] = client::ParseServerAddress(address);
    client_ = std::make_unique<client::Client>(host, port);
    dim_ = client_->MapInfo(map).model.dim;  // throws unknown_map before any work
  }
  MethodResult Run(const TraversalSet& reference, const TraversalSet& query, const RunOptions& options) override {
    MethodResult r;
    r.label = label_;
    r.spec = spec_;
    r.descriptor_dim = dim_;
    client::QueryOptions qo;
    qo.k = static_cast<int>(options.keep);
    auto read = [&](size_t i) {
      std::ifstream in(query.files[i], std::ios::binary);
      return std::string(std::istreambuf_iterator<char>(in), {});
    };
    auto t0 = Clock::now();
    std::vector<client::QueryResult> results;
    if (sequence_.frames > 0) {
      client::SequenceOptions so;
      so.k = qo.k;
      so.min_velocity = sequence_.min_velocity;
      so.max_velocity = sequence_.max_velocity;
      client::SequenceWindow window(*client_, map_, sequence_.frames, so);
      for (size_t i = 0; i < query.files.size(); ++i) {
        client::QueryResult q;
        try {
          q.candidates = window.Push(read(i));
          q.ok = true;
        } catch (const client::ClientError& e) {
          if (e.code() == "connection_lost") throw;
          q.error_code = e.code();
        }
        results.push_back(std::move(q));
      }
    } else {
      results = client_->QueryMany(map_, query.files.size(), read, qo, 1);
    }
    r.ms_per_query = MsSince(t0) / static_cast<double>(query.files.size());
    std::vector<std::vector<std::pair<std::string, float>>> named(results.size());
    size_t failed = 0;
    for (size_t q = 0; q < results.size(); ++q) {
      if (!results[q].ok) {
        ++failed;
        continue;
      }
      for (const auto& c : results[q].candidates)
        if (traversal_.empty() || c.traversal == traversal_)
          named[q].push_back({c.name, c.sequence_score ? *c.sequence_score : c.score});
    }
    r.rankings = RankingsFromNames(named, reference, options.keep);
    // The server's confidence in each answer's best candidate, where it gave one.
    bool any = false;
    for (const auto& q : results) any |= q.ok && !q.candidates.empty() && q.candidates[0].confidence.has_value();
    for (size_t q = 0; any && q < results.size(); ++q)
      r.confidence.push_back(results[q].ok && !results[q].candidates.empty() && results[q].candidates[0].confidence
                                 ? *results[q].candidates[0].confidence
                                 : NAN);
    r.note = "queried one at a time through the protocol; ms per query is the round trip (decode, describe, search); "
             "distances are the candidates' scores (what ranked them: re-ranked, the fused score)";
    if (sequence_.frames > 0)
      r.note += "; sequence queries of " + std::to_string(sequence_.frames) + " frames (velocity " +
                fmt::format("{}-{}", sequence_.min_velocity, sequence_.max_velocity) +
                "), distances are the server's sequence scores";
    if (failed) r.note += "; " + std::to_string(failed) + " queries failed (counted as misses)";
    return r;
  }

 private:
  std::string map_, traversal_;
  SequenceSettings sequence_;
  int dim_ = 0;
  std::unique_ptr<client::Client> client_;
};

std::string LayerList(const std::string& model_path, const std::string& prototxt) {
  try {
    cv::dnn::Net net =
        prototxt.empty() ? cv::dnn::readNet(model_path) : cv::dnn::readNetFromCaffe(prototxt, model_path);
    std::string s;
    for (const auto& n : net.getLayerNames()) s += (s.empty() ? "" : ", ") + n;
    return s;
  } catch (const cv::Exception&) {
    return "(cannot list)";
  }
}

// A model with a second stage, searched as revisitd searches: exhaustive descriptor distances
// give each query's shortlist (the sidecar's, or RerankOptions), which is re-ordered by the fused
// score with the references' second-stage vectors kept as the server keeps them (int8, or codes)
// (index/rerank.h). Ranked-only: sequences are scored on the single-stage method instead.
class ReRankedMethod : public Method {
 public:
  ReRankedMethod(std::string label, std::string spec, std::unique_ptr<inference::Describer> d) : d_(std::move(d)) {
    label_ = std::move(label);
    spec_ = std::move(spec);
    if (!d_->spec().rerank) throw std::runtime_error("method '" + spec_ + "': the model's sidecar has no rerank block");
  }
  MethodResult Run(const TraversalSet& reference, const TraversalSet& query, const RunOptions& options) override {
    const inference::RerankSpec& rr = *d_->spec().rerank;
    MethodResult r;
    r.label = label_;
    r.spec = spec_;
    r.descriptor_dim = d_->spec().descriptor_dim;
    r.threads = Threads(options);
    cv::setNumThreads(r.threads);
    auto t0 = Clock::now();
    std::vector<float> refs, queries, ref_second, query_second;
    Describe(reference.files, options.batch, &refs, &ref_second);
    Describe(query.files, options.batch, &queries, &query_second);
    r.ms_per_image = MsSince(t0) / static_cast<double>(reference.files.size() + query.files.size());
    // The references' second stages kept as revisitd keeps places' (index/second_stage.h): int8
    // values, or a product-quantised projection's codes, compared with the query's floats (and a
    // sequence frame's int8 values) as the server compares them.
    const index::SecondStageCodec codec(
        rr.dim, 0, rr.projection ? std::make_shared<const index::ChannelProjection>(*rr.projection) : nullptr,
        rr.layer_dim);
    std::vector<index::QuantizedVector> stored;
    for (size_t i = 0; i < reference.files.size(); ++i)
      stored.push_back(codec.Place(&ref_second[i * static_cast<size_t>(rr.dim)]));
    t0 = Clock::now();
    const size_t nr = reference.files.size(), nq = query.files.size();
    const std::vector<float> distances = EuclideanMatrix(refs, queries, r.descriptor_dim);
    const size_t shortlist = static_cast<size_t>(std::max(rr.shortlist, 1));
    const auto first = RankFromMatrix(distances, nr, nq, std::max(options.keep, shortlist));
    r.rankings.assign(nq, {});
    const auto calibration = Calibration(rr.confidence_single, rr.shortlist, rr.weight);
    for (size_t q = 0; q < nq; ++q) {
      const size_t n = std::min(first[q].size(), shortlist);
      std::vector<float> d1(n), d2(n);
      const index::SecondStageCodec::Probe probe = codec.ProbeOf(&query_second[q * static_cast<size_t>(rr.dim)]);
      for (size_t i = 0; i < n; ++i) {
        d1[i] = first[q][i].distance;
        d2[i] = codec.Distance(probe, index::View(stored[static_cast<size_t>(first[q][i].ref)]));
      }
      const index::Reranking ranked = index::Rerank(d1, d2, rr.weight);
      for (size_t i = 0; i < n && r.rankings[q].size() < options.keep; ++i)
        r.rankings[q].push_back({first[q][ranked.order[i]].ref, ranked.scores[ranked.order[i]]});
      for (size_t i = n; i < first[q].size() && r.rankings[q].size() < options.keep; ++i)
        r.rankings[q].push_back(first[q][i]);
      if (ranked.reranked) {
        // As revisitd: from the whole re-ranked shortlist.
        std::vector<float> scores;
        std::vector<int> refs;
        for (size_t i : ranked.order) {
          scores.push_back(ranked.scores[i]);
          refs.push_back(first[q][i].ref);
        }
        r.confidence_features.push_back(FeaturesOf(scores, refs));
      } else {
        r.confidence_features.push_back({NAN, NAN});
      }
      if (calibration) r.confidence.push_back(calibration->Probability(r.confidence_features.back()));
    }
    r.ms_per_query = MsSince(t0) / static_cast<double>(nq);
    r.note = fmt::format(
        "re-ranked as revisitd does: exhaustive {}-d shortlist of {}, second stage {} ({} values, {}), "
        "weight {}; times include the second stage",
        r.descriptor_dim, shortlist, rr.layer, rr.dim,
        codec.has_codes() ? fmt::format("{} codes", codec.payload_bytes()) : std::string("int8"), rr.weight);
    // For sequences: both stages over every reference, each query's vector quantised as a frame's.
    MethodResult::TwoStages two;
    two.first = distances;
    two.second.resize(nr * nq);
    for (size_t q = 0; q < nq; ++q) {
      const index::QuantizedVector frame =
          index::Quantize(&query_second[q * static_cast<size_t>(rr.dim)], static_cast<size_t>(rr.dim));
      const index::SecondStageCodec::Probe probe = codec.ProbeOf(index::View(frame));
      for (size_t ref = 0; ref < nr; ++ref) two.second[ref * nq + q] = codec.Distance(probe, index::View(stored[ref]));
    }
    two.weight = rr.weight;
    two.sequence_confidence = Calibration(rr.confidence_sequence, 0, rr.weight);
    r.two_stages = std::move(two);
    return r;
  }

 private:
  // The sidecar's calibration where it was fitted with these settings (shortlist 0: any).
  static std::optional<index::ConfidenceModel> Calibration(const std::optional<inference::ConfidenceSpec>& c,
                                                           int shortlist, float weight) {
    if (!c || (shortlist > 0 && c->shortlist != shortlist) || std::abs(c->weight - weight) > 1e-6f)
      return std::nullopt;
    return index::ConfidenceModel{c->bias, c->w_best, c->w_margin, c->accept};
  }

  void Describe(const std::vector<std::string>& files, int batch, std::vector<float>* out, std::vector<float>* second) {
    const size_t per = d_->spec().InputFloats();
    for (size_t i = 0; i < files.size(); i += static_cast<size_t>(batch)) {
      std::vector<float> inputs;
      std::vector<const float*> ptrs;
      const size_t end = std::min(files.size(), i + static_cast<size_t>(batch));
      inputs.resize(per * (end - i));
      for (size_t j = i; j < end; ++j) {
        inference::Preprocess(ReadImage(files[j]), d_->spec(), inputs.data() + (j - i) * per);
        ptrs.push_back(inputs.data() + (j - i) * per);
      }
      cv::Mat rerank;
      const cv::Mat d = d_->Describe(ptrs, &rerank);
      out->insert(out->end(), d.ptr<float>(), d.ptr<float>() + d.total());
      second->insert(second->end(), rerank.ptr<float>(), rerank.ptr<float>() + rerank.total());
    }
  }

  std::unique_ptr<inference::Describer> d_;
};

// Names a Method class for MakeMethod's network lambda.
template <class T>
struct Kind {
  using type = T;
};

std::unique_ptr<Method> MakeImageNet(const std::string& label, const std::string& spec, const std::string& args,
                                     const RunOptions& options) {
  const auto colon = args.rfind(':');
  if (colon == std::string::npos || colon + 1 == args.size())
    throw std::runtime_error("method '" + spec + "': write imagenet:PATH:LAYER (which layer's output to use)");
  const std::string path = args.substr(0, colon), layer = args.substr(colon + 1);
  if (!fs::exists(path)) throw std::runtime_error("method '" + spec + "': no model file " + path);
  inference::ModelSpec ms;
  const bool caffe = fs::path(path).extension() == ".caffemodel";
  std::string prototxt;
  if (caffe) {
    for (const auto& p :
         {fs::path(path).replace_extension(".prototxt"), fs::path(path).parent_path() / "deploy.prototxt"})
      if (fs::exists(p)) prototxt = fs::absolute(p).string();
    if (prototxt.empty())
      throw std::runtime_error("method '" + spec + "': no deploy.prototxt or " +
                               fs::path(path).replace_extension(".prototxt").string() + " beside the caffemodel");
  }
  const std::string sidecar = inference::SidecarPathFor(path);
  if (fs::exists(sidecar)) {
    ms = inference::ModelSpec::Load(sidecar);
  } else if (caffe) {  // the CaffeNet / SqueezeNet convention
    ms.channel_order = "BGR";
    ms.mean = {104, 117, 123};
    ms.scale = 1.0f;
  } else {  // the MobileNet (TensorFlow) convention
    ms.channel_order = "RGB";
    ms.mean = {128, 128, 128};
    ms.scale = 1.0f / 128;
  }
  ms.architecture = "imagenet:" + layer;
  ms.input_width = options.imagenet_width;
  ms.input_height = options.imagenet_height;
  ms.output_layer = layer;
  ms.descriptor_dim = 0;
  ms.l2_normalize = true;
  ms.prototxt = prototxt;
  try {
    return std::make_unique<NetworkMethod>(
        label, spec, std::make_unique<inference::Describer>(path, ms, DescriberOptionsOf(options)));
  } catch (const std::runtime_error& e) {
    std::string msg = std::string("method '") + spec + "': " + e.what();
    if (msg.find("has no layer") != std::string::npos) msg += "; its layers: " + LayerList(path, prototxt);
    throw std::runtime_error(msg);
  }
}

}  // namespace

cv::Mat ReadImage(const std::string& path) {
  std::string why;
  cv::Mat m = inference::ReadImageFile(path, &why);
  if (m.empty()) throw std::runtime_error("cannot decode image " + why);
  return m;
}

std::vector<float> PixelDescriptor(const cv::Mat& image) {
  constexpr int kW = 64, kH = 32, kPatch = 8;
  cv::Mat gray, small;
  if (image.channels() == 3)
    cv::cvtColor(image, gray, cv::COLOR_BGR2GRAY);
  else if (image.channels() == 4)
    cv::cvtColor(image, gray, cv::COLOR_BGRA2GRAY);
  else
    gray = image;
  gray.convertTo(gray, CV_32F);  // resize in float: no rounding before normalisation
  cv::resize(gray, small, cv::Size(kW, kH), 0, 0, cv::INTER_AREA);
  std::vector<float> out(kW * kH);
  for (int py = 0; py < kH; py += kPatch)
    for (int px = 0; px < kW; px += kPatch) {
      cv::Mat patch = small(cv::Rect(px, py, kPatch, kPatch));
      cv::Scalar mean, dev;
      cv::meanStdDev(patch, mean, dev);
      for (int y = 0; y < kPatch; ++y)
        for (int x = 0; x < kPatch; ++x) {
          const float v = patch.at<float>(y, x);
          out[(py + y) * kW + px + x] = dev[0] > 1e-6 ? static_cast<float>((v - mean[0]) / dev[0]) : 0.0f;
        }
    }
  return out;
}

std::vector<float> EuclideanMatrix(const std::vector<float>& refs, const std::vector<float>& queries, int dim) {
  using RowMat = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  const long nr = static_cast<long>(refs.size() / dim), nq = static_cast<long>(queries.size() / dim);
  Eigen::Map<const RowMat> R(refs.data(), nr, dim), Q(queries.data(), nq, dim);
  RowMat D = -2.0f * R * Q.transpose();
  D.colwise() += R.rowwise().squaredNorm();
  D.rowwise() += Q.rowwise().squaredNorm().transpose();
  std::vector<float> out(static_cast<size_t>(nr * nq));
  for (long i = 0; i < nr * nq; ++i) out[static_cast<size_t>(i)] = std::sqrt(std::max(0.0f, D.data()[i]));
  return out;
}

std::vector<float> SadMatrix(const std::vector<float>& refs, const std::vector<float>& queries, int dim) {
  const size_t nr = refs.size() / dim, nq = queries.size() / dim;
  std::vector<float> out(nr * nq);
  cv::parallel_for_(cv::Range(0, static_cast<int>(nr)), [&](const cv::Range& range) {
    for (int r = range.start; r < range.end; ++r) {
      const float* a = refs.data() + static_cast<size_t>(r) * dim;
      for (size_t q = 0; q < nq; ++q) {
        const float* b = queries.data() + q * dim;
        float s = 0;
        for (int i = 0; i < dim; ++i) s += std::fabs(a[i] - b[i]);
        out[static_cast<size_t>(r) * nq + q] = s / static_cast<float>(dim);
      }
    }
  });
  return out;
}

std::unique_ptr<Method> MakeMethod(const std::string& spec_in, const RunOptions& options) {
  std::string label = spec_in, spec = spec_in;
  const auto eq = spec_in.find('=');
  if (eq != std::string::npos && eq > 0 && spec_in.find(':') > eq) {
    label = spec_in.substr(0, eq);
    spec = spec_in.substr(eq + 1);
  }
  const auto colon = spec.find(':');
  const std::string kind = spec.substr(0, colon), args = colon == std::string::npos ? "" : spec.substr(colon + 1);
  // A network method on the model at `path` (Method: NetworkMethod or ReRankedMethod).
  auto network = [&](const std::string& path, auto tag) -> std::unique_ptr<Method> {
    using M = typename decltype(tag)::type;
    try {
      return std::make_unique<M>(
          label, spec,
          std::make_unique<inference::Describer>(inference::ModelFiles{path, ""}, DescriberOptionsOf(options)));
    } catch (const std::runtime_error& e) {
      throw std::runtime_error("method '" + spec + "': " + e.what());
    }
  };
  auto model = [&](const std::string& path) { return network(path, Kind<NetworkMethod>{}); };
  auto reranked = [&](const std::string& path) { return network(path, Kind<ReRankedMethod>{}); };
  if (kind == "shipped" && args.empty()) return model(inference::DefaultModelPath());
  if (kind == "reranked") return reranked(args.empty() ? inference::DefaultModelPath() : args);
  if (kind == "model" && !args.empty()) return model(args);
  if (kind == "pixels" && args.empty()) return std::make_unique<PixelsMethod>(label, spec);
  if (kind == "imagenet") return MakeImageNet(label, spec, args, options);
  if (kind == "results" && !args.empty()) return std::make_unique<ResultsFileMethod>(label, spec, args);
  if (kind == "descriptors") {
    const auto c = args.find(':');
    if (c == std::string::npos)
      throw std::runtime_error("method '" + spec + "': write descriptors:REF.jsonl:QUERY.jsonl");
    return std::make_unique<DescriptorFilesMethod>(label, spec, args.substr(0, c), args.substr(c + 1));
  }
  throw std::runtime_error("unknown method '" + spec_in +
                           "': use shipped, model:PATH, reranked[:PATH], pixels, imagenet:PATH:LAYER, results:FILE or "
                           "descriptors:REF:QUERY (optionally LABEL=...)");
}

std::unique_ptr<Method> MakeServerMethod(const std::string& address, const std::string& map,
                                         const std::string& traversal, const SequenceSettings& sequence) {
  return std::make_unique<ServerMethod>(address, map, traversal, sequence);
}

MethodResult FusedResult(const std::string& label, const MethodResult& base, const MethodResult& second,
                         size_t num_references, size_t num_queries, int shortlist, float weight, size_t keep) {
  for (const auto* m : {&base, &second})
    if (m->distances.size() != num_references * num_queries)
      throw std::runtime_error("method '" + m->label + "' has no distance matrix to re-rank with");
  MethodResult r = base;
  r.label = label;
  r.spec = fmt::format("{} re-ranked by {} (shortlist {}, weight {})", base.label, second.label, shortlist, weight);
  r.note = "re-ranked offline (index/rerank.h); times are the first stage's";
  r.distances.clear();
  const auto order = RankFromMatrix(base.distances, num_references, num_queries,
                                    std::max(keep, static_cast<size_t>(std::max(shortlist, 0))));
  r.rankings.assign(num_queries, {});
  for (size_t q = 0; q < num_queries; ++q) {
    const size_t n = std::min(order[q].size(), static_cast<size_t>(std::max(shortlist, 0)));
    std::vector<float> first(n), other(n);
    for (size_t i = 0; i < n; ++i) {
      first[i] = order[q][i].distance;
      other[i] = second.distances[static_cast<size_t>(order[q][i].ref) * num_queries + q];
    }
    const index::Reranking ranked = index::Rerank(first, other, weight);
    for (size_t i = 0; i < n && r.rankings[q].size() < keep; ++i)
      r.rankings[q].push_back({order[q][ranked.order[i]].ref, ranked.scores[ranked.order[i]]});
    for (size_t i = n; i < order[q].size() && r.rankings[q].size() < keep; ++i) r.rankings[q].push_back(order[q][i]);
    std::vector<float> scores;
    std::vector<int> refs;
    for (size_t i = 0; ranked.reranked && i < n; ++i) {
      scores.push_back(ranked.scores[ranked.order[i]]);
      refs.push_back(order[q][ranked.order[i]].ref);
    }
    r.confidence_features.push_back(ranked.reranked ? FeaturesOf(scores, refs) : index::ConfidenceFeatures{NAN, NAN});
  }
  // Sequences over both stages (the second's query vectors as the method gave them, unquantised).
  r.two_stages = MethodResult::TwoStages{base.distances, second.distances, weight, std::nullopt};
  return r;
}

MethodResult SequenceResult(const MethodResult& single, size_t num_references, size_t num_queries,
                            const SequenceSettings& sequence, size_t keep) {
  const MethodResult::TwoStages* two = single.two_stages ? &*single.two_stages : nullptr;
  const std::vector<float>& first = two ? two->first : single.distances;
  if (first.size() != num_references * num_queries || (two && two->second.size() != first.size()))
    throw std::runtime_error("method '" + single.label + "' has no distance matrix to score sequences on");
  MethodResult r = single;
  r.label = single.label + "+seq" + std::to_string(sequence.frames);
  r.spec = single.spec + " (sequence " + std::to_string(sequence.frames) + ")";
  r.distances.clear();
  r.two_stages.reset();
  r.confidence_features.clear();
  r.confidence.clear();
  r.rankings.assign(num_queries, {});
  const int slots = static_cast<int>(num_references);
  // Each query's z-scored column, computed once.
  std::vector<float> z;
  z.reserve(num_queries * num_references);
  for (size_t q = 0; q < num_queries; ++q) {
    const std::vector<float> col = Column(first, num_references, num_queries, q);
    std::vector<float> other;
    if (two) other = Column(two->second, num_references, num_queries, q);
    const std::vector<float> zq = FrameZ(col, two ? &other : nullptr, two ? two->weight : 0, sequence.shortlist);
    z.insert(z.end(), zq.begin(), zq.end());
  }
  auto t0 = Clock::now();
  std::vector<index::SequenceMatch> matches;
  for (size_t q = 0; q < num_queries; ++q) {
    const size_t from = q + 1 >= static_cast<size_t>(sequence.frames) ? q + 1 - sequence.frames : 0;
    const int frames = static_cast<int>(q - from + 1);
    const std::vector<float> window(z.begin() + from * num_references, z.begin() + (q + 1) * num_references);
    matches.clear();
    index::ScoreSequenceEnds(window, frames, slots, 0, slots,
                             index::VelocityGrid(frames, sequence.min_velocity, sequence.max_velocity), &matches,
                             sequence.velocity_prior);
    std::sort(matches.begin(), matches.end(), [](const auto& a, const auto& b) {
      return a.score < b.score || (a.score == b.score && a.end_slot < b.end_slot);
    });
    for (size_t i = 0; i < matches.size() && i < keep; ++i)
      r.rankings[q].push_back({matches[i].end_slot, matches[i].score});
    if (two) {
      // As revisitd: from every end scored.
      std::vector<float> scores;
      std::vector<int> refs;
      for (const auto& m : matches) {
        scores.push_back(m.score);
        refs.push_back(m.end_slot);
      }
      r.confidence_features.push_back(FeaturesOf(scores, refs));
      if (two->sequence_confidence)
        r.confidence.push_back(two->sequence_confidence->Probability(r.confidence_features.back()));
    }
  }
  const double ms = MsSince(t0) / std::max<size_t>(1, num_queries);
  r.ms_per_query = single.ms_per_query >= 0 ? single.ms_per_query + ms : ms;
  r.note = (single.note.empty() ? "" : single.note + "; ") + "scored as sequences of " +
           std::to_string(sequence.frames) + " frames (velocity " +
           fmt::format("{}-{}", sequence.min_velocity, sequence.max_velocity) + ") on " +
           (two ? fmt::format("both stages (z-scored over each frame's {} nearest, weight {})", sequence.shortlist,
                              two->weight)
                : std::string("its distance matrix")) +
           "; distances are sequence scores (mean z-scored distance along the best path)";
  return r;
}

}  // namespace revisit::eval
