// Exact farthest point sampling on the CPU (what vg3s.occupancy.lifter.farthest_point_sampling computes).
//
// Built with the other kernels into one library by vg3s.occupancy.kernels. Sample b uses its first
// counts[b] points of [N, 3] (row-major xyz); the first pick is point 0, each next pick the point with
// the largest squared distance to the chosen set (the first such point on ties). The distance is
// fma(dz, dz, fma(dy, dy, dx * dx)), the rounding of the PyTorch loop's sub / square_ / addcmul_ on a CPU
// with FMA, so the picks equal the PyTorch loop's (tested at paper scale). A pick is one vectorised pass
// of the distance update with a running maximum per 1024-point chunk, then a scan of the first chunk
// holding the overall maximum for its first index; samples run on separate threads.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "threads.h"

namespace {

using vg3s::run_threads;

// d[j] = min(d[j], |p_j - c|^2) for j in [j0, j1); returns the largest new d[j]. Kept out of line: inlined
// into fps_one's pick loop GCC left this loop scalar ("no vectype"), 5x slower.
__attribute__((noinline)) float update_chunk(const float* __restrict x, const float* __restrict y,
                                             const float* __restrict z, float* __restrict d, int j0, int j1,
                                             float cx, float cy, float cz) {
  float chunk_max = -std::numeric_limits<float>::infinity();
#pragma omp simd reduction(max : chunk_max)
  for (int j = j0; j < j1; ++j) {
    const float dx = x[j] - cx, dy = y[j] - cy, dz = z[j] - cz;
    const float e = std::min(std::fma(dz, dz, std::fma(dy, dy, dx * dx)), d[j]);
    d[j] = e;
    chunk_max = std::max(chunk_max, e);
  }
  return chunk_max;
}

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
  // the update runs over chunks, each with its own running maximum: the first chunk holding the global
  // maximum is then the only one scanned for its first index (the scan from point 0 cost as much as the update)
  constexpr int kChunk = 1024;
  for (int64_t i = 1; i < k; ++i) {
    const float cx = x[last], cy = y[last], cz = z[last];
    float best = -std::numeric_limits<float>::infinity();
    int best_chunk = 0;
    for (int j0 = 0; j0 < m; j0 += kChunk) {
      const float chunk_max = update_chunk(x, y, z, d, j0, std::min(m, j0 + kChunk), cx, cy, cz);
      if (chunk_max > best) {  // strictly: on a tie the earlier chunk keeps the first index
        best = chunk_max;
        best_chunk = j0;
      }
    }
    int64_t pick = best_chunk;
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
