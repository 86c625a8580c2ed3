#include "index/sequence.h"

#include <algorithm>
#include <cmath>

namespace revisit::index {

std::vector<double> VelocityGrid(int frames, double min_velocity, double max_velocity, int max_count) {
  if (frames <= 1) return {1.0};
  const double step = std::max(1.0 / (frames - 1), (max_velocity - min_velocity) / std::max(1, max_count - 2));
  std::vector<double> v;
  // Integer steps from min_velocity, so that rounding never skips or repeats a velocity.
  const int n = static_cast<int>(std::floor((max_velocity - min_velocity) / step + 1e-9));
  for (int i = 0; i <= n; ++i) v.push_back(min_velocity + i * step);
  if (v.empty() || max_velocity - v.back() > 1e-9) v.push_back(max_velocity);
  if (min_velocity <= 1.0 && 1.0 <= max_velocity &&
      std::none_of(v.begin(), v.end(), [](double x) { return std::abs(x - 1.0) < 1e-9; })) {
    v.push_back(1.0);
    std::sort(v.begin(), v.end());
  }
  return v;
}

float VelocityPenalty(double velocity, float prior) {
  return prior * static_cast<float>(std::abs(std::log2(std::max(velocity, 1.0 / 16))));
}

void ScoreSequenceEnds(const std::vector<float>& z, int frames, int slots, int end_begin, int end_end,
                       const std::vector<double>& velocities, std::vector<SequenceMatch>* out, float velocity_prior) {
  auto at = [&](int f, int s) { return z[static_cast<size_t>(f) * slots + s]; };
  const int newest = frames - 1;
  end_begin = std::max(end_begin, 0);
  end_end = std::min(end_end, slots);
  for (int e = end_begin; e < end_end; ++e) {
    if (std::isnan(at(newest, e))) continue;  // an end is a place
    SequenceMatch best;
    bool have = false;
    for (double v : velocities) {
      double sum = 0;
      int n = 0;
      for (int f = 0; f < frames; ++f) {
        const double t = e - v * (newest - f);
        const int r = static_cast<int>(std::lround(t));
        if (r < 0 || r >= slots) continue;  // before the traversal's first place (or past the span)
        float value = at(f, r);
        if (std::isnan(value)) {
          // A gap: the nearer neighbour first (ties towards the older place).
          const int first = t <= r ? r - 1 : r + 1, second = t <= r ? r + 1 : r - 1;
          for (int c : {first, second})
            if (std::isnan(value) && c >= 0 && c < slots) value = at(f, c);
        }
        if (std::isnan(value)) continue;
        sum += value;
        ++n;
      }
      // A frame without a place counts as a typical place (z = 0): a path that leaves the span
      // is not scored on fewer, noisier frames, which would let short paths win by chance.
      const float score = static_cast<float>(sum / frames) + (frames > 1 ? VelocityPenalty(v, velocity_prior) : 0.f);
      const bool better =
          !have || score < best.score || (score == best.score && std::abs(v - 1.0) < std::abs(best.velocity - 1.0));
      if (better) {
        best = {e, score, static_cast<float>(v), n};
        have = true;
      }
    }
    out->push_back(best);
  }
}

void MeanDeviation(const std::vector<float>& d, float* mean, float* deviation) {
  double s = 0, s2 = 0;
  for (float x : d) s += x;
  const double m = d.empty() ? 0 : s / d.size();
  for (float x : d) s2 += (x - m) * (x - m);
  const double sd = d.size() > 1 ? std::sqrt(s2 / (d.size() - 1)) : 0;
  *mean = static_cast<float>(m);
  *deviation = sd < 1e-6 ? 1.0f : static_cast<float>(sd);
}

}  // namespace revisit::index
