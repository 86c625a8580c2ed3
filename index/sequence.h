// Sequence matching (SeqSLAM-style): a robot's last N frames, oldest first, are aligned along
// one traversal's places in seq order, and each possible end place is scored by the best
// straight path through the frames' normalised distances over a range of velocities.
//
// The caller lays one traversal's span out in slots (slot j = seq first_seq + j; a slot
// without a place is empty) and gives each frame's distances to the span's places, already
// normalised (e.g. z-scored against the frame's distances to typical places, so that a night
// frame whose distances are all large weighs as much as a day frame). Lower is better.
#pragma once

#include <vector>

namespace revisit::index {

// Velocities (places per frame) tried for a window of `frames`: from `min_velocity` to
// `max_velocity` in steps of 1 / (frames - 1), so that consecutive velocities move the oldest
// frame by one place (coarser when that would give more than about `max_count`); both ends,
// and 1.0 when it lies in the range, are included. One frame: {1}.
std::vector<double> VelocityGrid(int frames, double min_velocity, double max_velocity, int max_count = 64);

struct SequenceMatch {
  int end_slot = 0;        // slot of the place the newest frame is matched to
  float score = 0;         // mean normalised distance over the frames along the best path, plus the
                           // velocity prior's term (lower is better)
  float velocity = 1;      // places per frame of that path
  int frames_matched = 0;  // frames that found a place on that path (the others count as 0)
};

// `z`: frames x slots, row f = frame f (0 = oldest, frames - 1 = newest), NaN in empty
// slots. Scores every end slot in [end_begin, end_end) that holds a place, appending one match
// each to *out. Frame f of a path ending at e at velocity v sits at slot e - v (frames - 1 - f),
// rounded; where that slot is empty (a deleted place) the nearer neighbour within one slot is
// used. A frame whose slot falls outside [0, slots) or finds no place counts as a typical place
// (0) in the path's mean (the span starts at the traversal's first place, or far enough before
// end_begin that no path leaves it inside the traversal): a path is always the mean over all
// frames, so a short one cannot win on fewer, noisier values. Ties between velocities go to the
// one nearest 1.
//
// `velocity_prior` (>= 0) adds prior * |log2 v| to a path's score (v below 1/16 counts as 1/16):
// a robot mostly drives a route at the speed it was mapped at, and without the prior a wide
// velocity range lets a path at an unlikely speed thread through chance lows of the frames'
// z-scores. 0 scores every velocity alike.
void ScoreSequenceEnds(const std::vector<float>& z, int frames, int slots, int end_begin, int end_end,
                       const std::vector<double>& velocities, std::vector<SequenceMatch>* out,
                       float velocity_prior = 0);
// The prior revisitd and revisit-eval align with (chosen with environments left out: docs/model.md).
inline constexpr float kVelocityPrior = 0.25f;
// The prior's term for a path at `velocity` (see above).
float VelocityPenalty(double velocity, float prior);

// Mean and standard deviation of `d` (deviation 1 when it is below 1e-6 or d has < 2 values):
// the normalisation of a frame's distances, z = (d - mean) / deviation.
void MeanDeviation(const std::vector<float>& d, float* mean, float* deviation);

}  // namespace revisit::index
