#pragma once
// Latency measurement of a Predictor on synthetic frames, shared by the C++
// micro-benchmark and `aopredict bench core` (through the bindings).
#include <vector>

#include "aopredict/local_filter.hpp"
#include "aopredict/predictor.hpp"

namespace aopredict {

struct PredictorTimes {
  std::vector<double> predict_us;      // newest frame in -> prediction out
  std::vector<double> prepare_us;      // partial sum for the next frame
  std::vector<double> frame_us;        // push(): the full per-frame cost
  std::vector<double> memory_floor_us; // one read pass over the filter matrix
  std::vector<double> hot_f0_us;       // the F_0 product with F_0 in cache
  std::vector<double> swap_us;         // swap_filter() then the next push(), after a prepare()
};

// Time n_frames frames of each kind on the predictor (which is reset first).
PredictorTimes time_predictor(Predictor& p, int n_frames, unsigned seed = 1);
// The same for a local filter; the memory floor is one read pass over its
// coefficients (delay 0 and the older delays), and hot_f0_us is left empty.
PredictorTimes time_predictor(LocalPredictor& p, int n_frames, unsigned seed = 1);

}  // namespace aopredict
