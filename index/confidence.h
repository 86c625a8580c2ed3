// Confidence of an answer: a calibrated probability that a ranked list's best candidate is a
// true revisit, so that a robot can accept a loop closure by a threshold that means the same on
// every map. Two features of the list are mapped by logistic regression,
//
//   p = 1 / (1 + exp(-(bias + w_best * best + w_margin * margin)))
//
//   best    the best candidate's score (the fused z-score a re-ranked query or a sequence ranks
//           by; lower is better, about -3 to -8 for a true revisit)
//   margin  how far the next *other place* is behind it: the score of the best candidate on the
//           same traversal at least `gap` seqs away from it, minus `best` (>= 0). Candidates of
//           other traversals are left out: a map with several traversals of one route holds
//           the same place more than once, and that is no reason to doubt it.
//
// The coefficients are fitted offline on environments other than the one scored
// (eval/fit_confidence.py) and shipped in the model's sidecar ("confidence": one model for
// single re-ranked queries, one for sequences), the same for every map. Pure functions, no I/O;
// revisitd and revisit-eval share them so that offline and server figures agree.
#pragma once

#include <cstdint>
#include <vector>

namespace revisit::index {

// Candidates on the best one's traversal closer to it than this many seqs count as the same
// place when the margin is taken.
constexpr int64_t kConfidenceGap = 10;

struct ConfidenceFeatures {
  float best = 0;
  float margin = 0;
};

// `scores` ascending (best first); `seqs[i]` and `same_traversal[i]` describe candidate i
// (same_traversal[0] is true). A list with no other place on the best one's traversal takes the
// margin to its last score (0 for a list of one).
ConfidenceFeatures ConfidenceOf(const std::vector<float>& scores, const std::vector<int64_t>& seqs,
                                const std::vector<bool>& same_traversal, int64_t gap = kConfidenceGap);

struct ConfidenceModel {
  float bias = 0, w_best = 0, w_margin = 0;
  // The probability from which an answer is accepted: where the fitting environments reached
  // 99% precision (documented in the sidecar's block).
  float accept = 1;

  float Probability(const ConfidenceFeatures& f) const;
};

}  // namespace revisit::index
