// Exact farthest point sampling on the CPU (what vg3s.occupancy.lifter.farthest_point_sampling computes).
//
// Built with the other kernels into one library by vg3s.occupancy.kernels. Sample b uses its first
// counts[b] points of [N, 3] (row-major xyz); the first pick is point 0, each next pick the point with
// the largest squared distance to the chosen set (the first such point on ties). The distance is
// fma(dz, dz, fma(dy, dy, dx * dx)), the rounding of the PyTorch loop's sub / square_ / addcmul_ on a CPU
// with FMA, so the picks equal the PyTorch loop's (tested at paper scale). A pick is one vectorised pass
// of the distance update with a running maximum, then a scan for the first index holding it; samples
// run on separate threads.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "threads.h"

namespace {

using vg3s::run_threads;

void fps_one(const float* pts, int64_t n, int64_t k, int64_t* out) {
  std::vector<float> xs(n), ys(n), zs(n), dist(n, std::numeric_limits<float>::infinity());
  for (int64_t j = 0; j < n; ++j) {
    xs[j] = pts[3 * j];
    ys[j] = pts[3 * j + 1];
    zs[j] = pts[3 * j + 2];
  }
  int64_t last = 0;
  out[0] = 0;
  float* __restrict d = dist.data();
  const float* __restrict x = xs.data();
  const float* __restrict y = ys.data();
  const float* __restrict z = zs.data();
  const int m = static_cast<int>(n);
  for (int64_t i = 1; i < k; ++i) {
    const float cx = x[last], cy = y[last], cz = z[last];
    float best = -std::numeric_limits<float>::infinity();
#pragma omp simd reduction(max : best)
    for (int j = 0; j < m; ++j) {
      const float dx = x[j] - cx, dy = y[j] - cy, dz = z[j] - cz;
      const float e = std::min(std::fma(dz, dz, std::fma(dy, dy, dx * dx)), d[j]);
      d[j] = e;
      best = std::max(best, e);
    }
    int64_t pick = 0;
    while (d[pick] != best) ++pick;
    out[i] = last = pick;
  }
}

}  // namespace

extern "C" {

// points [B, N, 3] float32, counts [B] (1 <= counts[b] <= N), out [B, k] int64
void vg3s_fps(int64_t B, int64_t N, int64_t k, const float* points, const int64_t* counts, int64_t* out,
              int nthreads) {
  run_threads(std::max(1, std::min<int>(nthreads, static_cast<int>(B))), [&](int tid) {
    const int step = std::max(1, std::min<int>(nthreads, static_cast<int>(B)));
    for (int64_t b = tid; b < B; b += step) fps_one(points + b * N * 3, counts[b], k, out + b * k);
  });
}

}  // extern "C"
