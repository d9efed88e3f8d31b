// Fused multi-level deformable sampling on the CPU (the reference "DeformableAggregationFunction" of
// Sparse4D / GaussianFormer-2, restricted to the valid (key point, camera) pairs).
//
// Built with splat_cpu.cpp into one library by vg3s.ops.cpu (used by vg3s.ops.deform). For pair i of n, with image
// img[i] = b * S + s, output row gid[i] = b * A + a, normalised coordinates (u, v) = uv[i] and attention
// weights w[i, l, g]:
//
//   out[gid[i], g * Dg + c] += sum_l w[i, l, g] * bilinear(map_l[img[i]], u * w_l - 0.5, v * h_l - 0.5)[g * Dg + c]
//
// where map_l is level l in channels-last layout [B * S, h_l, w_l, D] and a corner outside the map reads 0:
// exactly F.grid_sample(bilinear, zeros padding, align_corners=False) at the grid 2 uv - 1.
//
// Parallel layout. Forward: the output rows are split into contiguous ranges, one per thread; each row sums
// its pairs (found by a counting sort on gid) in pair order, so no two threads write the same row and the
// result does not depend on the thread count. Backward: a pair's gradients w.r.t. uv and w are its own;
// the map gradient is scattered into the pair's image, so whole images go to threads (largest first, to
// the least-loaded thread) and no two threads write the same image. The channel loops (Dg contiguous
// values) are marked `omp simd` and vectorised by GCC (-fopenmp-simd, no OpenMP runtime).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <numeric>
#include <vector>

#include "threads.h"

namespace {

using vg3s::run_threads;

struct Layout {
  int64_t n;        // pairs
  int L, G, D;      // levels, groups, channels (D = G * Dg)
  int64_t rows;     // output rows (B * A)
  int64_t images;   // B * S
  const int64_t* hw;  // [L, 2] map heights and widths
};

// The four bilinear taps of one sample: flat pixel offsets (or -1 outside the map) and their weights, plus
// the fractional position needed by the backward.
template <typename T>
struct Taps {
  int64_t at[4];
  T wt[4];
  T fx, fy;
  int64_t h, w;

  Taps(T u, T v, int64_t h_, int64_t w_) : h(h_), w(w_) {
    const T x = u * static_cast<T>(w) - static_cast<T>(0.5);
    const T y = v * static_cast<T>(h) - static_cast<T>(0.5);
    const T xf = std::floor(x), yf = std::floor(y);
    fx = x - xf;
    fy = y - yf;
    const int64_t x0 = static_cast<int64_t>(xf), y0 = static_cast<int64_t>(yf);
    const int64_t xs[4] = {x0, x0 + 1, x0, x0 + 1}, ys[4] = {y0, y0, y0 + 1, y0 + 1};
    const T one = static_cast<T>(1);
    const T ws[4] = {(one - fx) * (one - fy), fx * (one - fy), (one - fx) * fy, fx * fy};
    for (int k = 0; k < 4; ++k) {
      const bool inside = xs[k] >= 0 && xs[k] < w && ys[k] >= 0 && ys[k] < h;
      at[k] = inside ? ys[k] * w + xs[k] : -1;
      wt[k] = ws[k];
    }
  }
};

// Counting sort of 0 .. n-1 by key[i] in [0, buckets): returns (start [buckets + 1], order [n]), stable.
void bucket(const int64_t* key, int64_t n, int64_t buckets, std::vector<int64_t>& start,
            std::vector<int64_t>& order) {
  start.assign(buckets + 1, 0);
  for (int64_t i = 0; i < n; ++i) ++start[key[i] + 1];
  std::partial_sum(start.begin(), start.end(), start.begin());
  order.resize(n);
  std::vector<int64_t> fill(start.begin(), start.end() - 1);
  for (int64_t i = 0; i < n; ++i) order[fill[key[i]]++] = i;
}

// DG > 0: the channels per group known at compile time (16 at the demo's D = 64, 32 at the paper's D = 128, with
// G = 4), so the channel loops are whole vectors without a remainder loop; DG = 0: any width
template <typename T, int DG>
void forward(const Layout& lay, const T* const* maps, const int64_t* img, const int64_t* gid, const T* uv,
             const T* w, T* out, int nthreads) {
  std::vector<int64_t> start, order;
  bucket(gid, lay.n, lay.rows, start, order);
  const int D = lay.D, Dg = DG > 0 ? DG : lay.D / lay.G;
  run_threads(nthreads, [&](int tid) {
    const int64_t lo = lay.rows * tid / nthreads, hi = lay.rows * (tid + 1) / nthreads;
    std::vector<T> acc(D);
    for (int64_t r = lo; r < hi; ++r) {
      std::fill(acc.begin(), acc.end(), static_cast<T>(0));
      for (int64_t k = start[r]; k < start[r + 1]; ++k) {
        const int64_t i = order[k];
        for (int l = 0; l < lay.L; ++l) {
          const Taps<T> tp(uv[2 * i], uv[2 * i + 1], lay.hw[2 * l], lay.hw[2 * l + 1]);
          const T* base = maps[l] + img[i] * tp.h * tp.w * D;
          const T* wl = w + (i * lay.L + l) * lay.G;
          for (int t = 0; t < 4; ++t) {
            if (tp.at[t] < 0) continue;
            const T* px = base + tp.at[t] * D;
            for (int g = 0; g < lay.G; ++g) {
              const T s = wl[g] * tp.wt[t];
              T* a = acc.data() + g * Dg;
              const T* p = px + g * Dg;
#pragma omp simd
              for (int c = 0; c < Dg; ++c) a[c] += s * p[c];
            }
          }
        }
      }
      std::copy(acc.begin(), acc.end(), out + r * D);
    }
  });
}

template <typename T, int DG>
void backward(const Layout& lay, const T* const* maps, const int64_t* img, const int64_t* gid, const T* uv,
              const T* w, const T* grad_out, T* const* g_maps, T* g_uv, T* g_w, int nthreads) {
  std::vector<int64_t> start, order;
  bucket(img, lay.n, lay.images, start, order);
  // whole images per thread, largest first onto the least-loaded thread
  const std::vector<int> owner = vg3s::assign_largest_first(start.data(), lay.images, nthreads);
  const int D = lay.D, Dg = DG > 0 ? DG : lay.D / lay.G;
  run_threads(nthreads, [&](int tid) {
    for (int64_t im = 0; im < lay.images; ++im) {
      if (owner[im] != tid) continue;
      for (int64_t k = start[im]; k < start[im + 1]; ++k) {
        const int64_t i = order[k];
        const T* go = grad_out + gid[i] * D;
        T du = 0, dv = 0;
        for (int l = 0; l < lay.L; ++l) {
          const Taps<T> tp(uv[2 * i], uv[2 * i + 1], lay.hw[2 * l], lay.hw[2 * l + 1]);
          const int64_t offset = im * tp.h * tp.w * D;
          const T* base = maps[l] + offset;
          T* gbase = g_maps[l] + offset;
          const T* wl = w + (i * lay.L + l) * lay.G;
          T* gwl = g_w + (i * lay.L + l) * lay.G;
          // dot(grad_out, corner value) per group and tap: gives d/dw and, through the taps' weights, d/duv
          T dot[4][64];  // G <= 64 is checked by the caller
          for (int t = 0; t < 4; ++t) {
            for (int g = 0; g < lay.G; ++g) {
              T s = 0;
              if (tp.at[t] >= 0) {
                const T* p = base + tp.at[t] * D + g * Dg;
                const T* q = go + g * Dg;
#pragma omp simd reduction(+ : s)
                for (int c = 0; c < Dg; ++c) s += p[c] * q[c];
                // map gradient of this tap
                const T sc = wl[g] * tp.wt[t];
                T* gp = gbase + tp.at[t] * D + g * Dg;
#pragma omp simd
                for (int c = 0; c < Dg; ++c) gp[c] += sc * q[c];
              }
              dot[t][g] = s;
            }
          }
          const T one = static_cast<T>(1);
          T dx = 0, dy = 0;
          for (int g = 0; g < lay.G; ++g) {
            gwl[g] = tp.wt[0] * dot[0][g] + tp.wt[1] * dot[1][g] + tp.wt[2] * dot[2][g] + tp.wt[3] * dot[3][g];
            // d bilinear / dx = (1 - fy)(v10 - v00) + fy (v11 - v01); d / dy = (1 - fx)(v01 - v00) + fx (v11 - v10)
            dx += wl[g] * ((one - tp.fy) * (dot[1][g] - dot[0][g]) + tp.fy * (dot[3][g] - dot[2][g]));
            dy += wl[g] * ((one - tp.fx) * (dot[2][g] - dot[0][g]) + tp.fx * (dot[3][g] - dot[1][g]));
          }
          du += dx * static_cast<T>(tp.w);
          dv += dy * static_cast<T>(tp.h);
        }
        g_uv[2 * i] = du;
        g_uv[2 * i + 1] = dv;
      }
    }
  });
}

// the compile-time channel widths of forward / backward, else the generic loops
template <typename F16, typename F32, typename F>
void by_group_width(const Layout& lay, F16 f16, F32 f32, F f) {
  const int dg = lay.D / lay.G;
  if (dg == 16)
    f16();
  else if (dg == 32)
    f32();
  else
    f();
}

}  // namespace

extern "C" {

#define VG3S_DEFINE(SUFFIX, T)                                                                                   \
  void vg3s_deform_forward_##SUFFIX(int64_t n, int L, int G, int D, int64_t rows, int64_t images,             \
                                    const int64_t* hw, const T* const* maps, const int64_t* img,                \
                                    const int64_t* gid, const T* uv, const T* w, T* out, int nthreads) {        \
    const Layout lay{n, L, G, D, rows, images, hw};                                                            \
    by_group_width(                                                                                         \
        lay, [&] { forward<T, 16>(lay, maps, img, gid, uv, w, out, nthreads); },                               \
        [&] { forward<T, 32>(lay, maps, img, gid, uv, w, out, nthreads); },                                    \
        [&] { forward<T, 0>(lay, maps, img, gid, uv, w, out, nthreads); });                                    \
  }                                                                                                            \
  void vg3s_deform_backward_##SUFFIX(int64_t n, int L, int G, int D, int64_t rows, int64_t images,            \
                                     const int64_t* hw, const T* const* maps, const int64_t* img,               \
                                     const int64_t* gid, const T* uv, const T* w, const T* grad_out,            \
                                     T* const* g_maps, T* g_uv, T* g_w, int nthreads) {                         \
    const Layout lay{n, L, G, D, rows, images, hw};                                                            \
    by_group_width(                                                                                         \
        lay, [&] { backward<T, 16>(lay, maps, img, gid, uv, w, grad_out, g_maps, g_uv, g_w, nthreads); },      \
        [&] { backward<T, 32>(lay, maps, img, gid, uv, w, grad_out, g_maps, g_uv, g_w, nthreads); },           \
        [&] { backward<T, 0>(lay, maps, img, gid, uv, w, grad_out, g_maps, g_uv, g_w, nthreads); });           \
  }

VG3S_DEFINE(f32, float)
VG3S_DEFINE(f64, double)

}  // extern "C"
