#include "index/confidence.h"

#include <cmath>
#include <cstdlib>

namespace revisit::index {

ConfidenceFeatures ConfidenceOf(const std::vector<float>& scores, const std::vector<int64_t>& seqs,
                                const std::vector<bool>& same_traversal, int64_t gap) {
  ConfidenceFeatures f;
  if (scores.empty()) return f;
  f.best = scores.front();
  for (size_t i = 1; i < scores.size(); ++i)
    if (same_traversal[i] && std::llabs(seqs[i] - seqs.front()) >= gap) {
      f.margin = scores[i] - f.best;
      return f;
    }
  f.margin = scores.back() - f.best;
  return f;
}

float ConfidenceModel::Probability(const ConfidenceFeatures& f) const {
  const double t = bias + w_best * static_cast<double>(f.best) + w_margin * static_cast<double>(f.margin);
  return static_cast<float>(1.0 / (1.0 + std::exp(-t)));
}

}  // namespace revisit::index
