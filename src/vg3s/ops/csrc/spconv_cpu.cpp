// Sub-manifold sparse convolution on the CPU without materialising the gathered [pairs, C] matrices.
//
// Built with the other kernels into one library by vg3s.ops.cpu. The rulebook (built in Python,
// vg3s.occupancy.sparse_conv.build_rulebook) lists pairs (o, i) grouped by kernel offset k, offsets in
// order, and within one offset sorted by the output row o; start[k] .. start[k + 1] are offset k's pairs.
//
//   apply:        out[o] += x[i] @ W[k]                    for every pair (o, i) of offset k
//   weight_grad:  G[k]   += x[i]^T grad_out[o]             (outer products, [C_in, C_out] per offset)
//
// The forward is `apply` with the layer's W; the input gradient is `apply` again on grad_out with
// W'[k] = W[K - 1 - k]^T (a sub-manifold rulebook is symmetric: (o, i) at offset k iff (i, o) at the
// opposite offset K - 1 - k), so neither pass writes through the input rows.
//
// Parallel layout: `apply` splits the output rows into contiguous ranges, one per thread, and walks the
// offsets in order (one W[k], 64 KB at C = 128, stays in L2 while its pairs stream by), so no two threads
// write the same row and the result does not depend on the thread count. `weight_grad` gives whole offsets
// to threads (no two write the same G[k]) and, when C_in % 4 == 0 and C_out is a multiple of four vectors,
// accumulates G in 4 x (kTileVectors vectors) register tiles over chunks of 128 pairs (the previous layout, four rank-1
// updates streamed through each 64 KB G[k], was bound by moving G through L2: 2x slower). `apply` keeps its
// rows in a local buffer of compile-time width when C_out is 64 or 128 (registers), else in place.
//
//   pack:         the weight between nn.Conv3d's layout [C_out, C_in, K] and the kernels' per-offset layouts
//                 (W[k] as [C_in, C_out], W[K - 1 - k]^T as [C_out, C_in]) and back for the weight gradient.
//                 A strided 2-D copy in 8 x 8 tiles: the flipped transpose through torch's generic copy walked
//                 the source at a stride of K * C_in floats and cost 3-5x more at the demo's 64 x 64 x 125.

#include <algorithm>
#include <cstdint>
#include <vector>

#include "simd.h"
#include "threads.h"

namespace {

using vg3s::run_threads;

// acc[0 .. cout) += x[0 .. cin) @ W, W row-major [cin, cout]
template <typename T, int CO>
inline void row_times_matrix(const T* __restrict x, const T* __restrict w, int cin, int cout, T* __restrict out) {
  if constexpr (CO > 0) {
    T acc[CO];
    for (int c = 0; c < CO; ++c) acc[c] = out[c];
    for (int a = 0; a < cin; ++a) {
      const T s = x[a];
      const T* wr = w + static_cast<int64_t>(a) * CO;
#pragma omp simd
      for (int c = 0; c < CO; ++c) acc[c] += s * wr[c];
    }
    for (int c = 0; c < CO; ++c) out[c] = acc[c];
  } else {
    for (int a = 0; a < cin; ++a) {
      const T s = x[a];
      const T* wr = w + static_cast<int64_t>(a) * cout;
#pragma omp simd
      for (int c = 0; c < cout; ++c) out[c] += s * wr[c];
    }
  }
}

// Columns of one register-tile panel: vg3s::kTileVectors vectors of the host's width (simd.h).
template <typename T>
constexpr int kPanel = vg3s::kTileVectors * vg3s::kVectorBytes / static_cast<int>(sizeof(T));

// Rows of one `apply` register tile: R x kTileVectors accumulators, kTileVectors weight vectors and one
// broadcast fill the register file (AVX2: 6 x 2 + 2 + 1 of 16; AVX-512: 6 x 4 + 4 + 1 of 32).
constexpr int kApplyRows = (vg3s::kVectorRegisters - vg3s::kTileVectors - 1) / vg3s::kTileVectors;

// Keeps v in a register: without it GCC folds each weight load into the FMAs as a memory operand, so a
// tile loads every weight vector R times and the loop is bound by the load ports, not the FMAs.
template <typename V>
inline void in_register(V& v) {
#if defined(__x86_64__) && defined(__AVX__)
  asm("" : "+v"(v));
#else
  (void)v;
#endif
}

// R pairs of one offset at once: out_r[0 .. CO) += x_r @ W for r < R, with xt = the R rows of x transposed,
// [cin][R] (so one pointer walks all of them). Their output rows are distinct (an output site has one
// neighbour per offset). The columns go in panels of kTileVectors vectors whose R x kTileVectors
// accumulators stay in registers over all of C_in, so each W vector loaded feeds R FMAs: the GEMM
// micro-kernel's shape. Written with GCC vector types; the earlier four-row version with arrays and
// `omp simd` ran at ~20 GFLOP/s on one Zen 3 core, against ~70 for a dense GEMM there.
template <typename T, int CO, int R>
inline void rows_times_matrix(const T* __restrict xt, const T* __restrict w, int cin, T* const* out) {
  typedef T V __attribute__((vector_size(vg3s::kVectorBytes), aligned(alignof(T))));
  constexpr int L = vg3s::kVectorBytes / static_cast<int>(sizeof(T));
  constexpr int NV = vg3s::kTileVectors;
  constexpr int PW = NV * L;
  static_assert(CO % PW == 0, "CO must be a multiple of the panel width");
  for (int c0 = 0; c0 < CO; c0 += PW) {
    V acc[R][NV];
    for (int r = 0; r < R; ++r)
      for (int v = 0; v < NV; ++v) acc[r][v] = *reinterpret_cast<const V*>(out[r] + c0 + v * L);
    const T* xa = xt;
    for (int a = 0; a < cin; ++a, xa += R) {
      const T* wr = w + static_cast<int64_t>(a) * CO + c0;
      V wv[NV];
      for (int v = 0; v < NV; ++v) {
        wv[v] = *reinterpret_cast<const V*>(wr + v * L);
        in_register(wv[v]);
      }
      for (int r = 0; r < R; ++r) {
        const T s = xa[r];
        for (int v = 0; v < NV; ++v) acc[r][v] += s * wv[v];
      }
    }
    for (int r = 0; r < R; ++r)
      for (int v = 0; v < NV; ++v) *reinterpret_cast<V*>(out[r] + c0 + v * L) = acc[r][v];
  }
}

// The pairs [p, e) of one offset (fewer than kApplyRows) in one tile of their count.
template <typename T, int CO, int R = kApplyRows - 1>
inline void tail_times_matrix(int64_t n, const T* xt, const T* w, int cin, T* const* out) {
  if constexpr (R > 0) {
    if (n == R) return rows_times_matrix<T, CO, R>(xt, w, cin, out);
    tail_times_matrix<T, CO, R - 1>(n, xt, w, cin, out);
  }
}

// acc[0 .. cout) += x[0 .. cin) @ W, W row-major [cin, cout] (any width)
template <typename T>
inline void row_times_matrix(const T* __restrict x, const T* __restrict w, int cin, int cout, T* __restrict out) {
  for (int a = 0; a < cin; ++a) {
    const T s = x[a];
    const T* wr = w + static_cast<int64_t>(a) * cout;
#pragma omp simd
    for (int c = 0; c < cout; ++c) out[c] += s * wr[c];
  }
}

template <typename T, int CO>
void apply_rows(int64_t rows, int cin, int cout, int K, const int64_t* start, const int64_t* out_rows,
                const int64_t* in_rows, const T* x, const T* w, T* out, int nthreads) {
  run_threads(nthreads, [&](int tid) {
    const int64_t lo = rows * tid / nthreads, hi = rows * (tid + 1) / nthreads;
    std::vector<T> xt(CO > 0 ? static_cast<size_t>(cin) * kApplyRows : 0);  // a tile's x rows, transposed
    for (int k = 0; k < K; ++k) {
      const int64_t* first = out_rows + start[k];
      const int64_t* last = out_rows + start[k + 1];
      const int64_t b = std::lower_bound(first, last, lo) - out_rows;
      const int64_t e = std::lower_bound(first, last, hi) - out_rows;
      const T* wk = w + static_cast<int64_t>(k) * cin * cout;
      if constexpr (CO > 0) {
        constexpr int R = kApplyRows;
        T* os[R];
        for (int64_t p = b; p < e; p += R) {
          const int n = static_cast<int>(std::min<int64_t>(R, e - p));
          for (int r = 0; r < n; ++r) {
            const T* xr = x + in_rows[p + r] * cin;
            for (int a = 0; a < cin; ++a) xt[a * n + r] = xr[a];
            os[r] = out + out_rows[p + r] * cout;
          }
          if (n == R)
            rows_times_matrix<T, CO, R>(xt.data(), wk, cin, os);
          else
            tail_times_matrix<T, CO>(n, xt.data(), wk, cin, os);
        }
      } else {
        for (int64_t p = b; p < e; ++p)
          row_times_matrix<T>(x + in_rows[p] * cin, wk, cin, cout, out + out_rows[p] * cout);
      }
    }
  });
}

template <typename T>
void apply(int64_t rows, int cin, int cout, int K, const int64_t* start, const int64_t* out_rows,
           const int64_t* in_rows, const T* x, const T* w, T* out, int nthreads) {
  if (cout == 128)
    apply_rows<T, 128>(rows, cin, cout, K, start, out_rows, in_rows, x, w, out, nthreads);
  else if (cout == 64)
    apply_rows<T, 64>(rows, cin, cout, K, start, out_rows, in_rows, x, w, out, nthreads);
  else
    apply_rows<T, 0>(rows, cin, cout, K, start, out_rows, in_rows, x, w, out, nthreads);
}

// G[a0 .. a0 + 4) x [c0 .. c0 + NV vectors) += sum over pairs p in [pb, pe) of x[in_p][a0 + r] * grad_out[out_p][c]
// (NV = vg3s::kTileVectors): the 4 x NV tile stays in registers for the whole chunk of pairs, so each pair costs
// 4 broadcasts and NV vector loads for 4 NV FMAs, and G is loaded and stored once per chunk. Written with GCC vector types: with
// plain loops and `omp simd` GCC unrolled-and-jammed the pair loop and left the column loop scalar (6x slower).
template <typename T>
inline void weight_grad_tile(const T* __restrict x, const T* __restrict grad_out, const int64_t* __restrict in_rows,
                             const int64_t* __restrict out_rows, int64_t pb, int64_t pe, int cin, int cout, int a0,
                             int c0, T* __restrict g) {
  // one vector of the host's width, unaligned access
  typedef T V __attribute__((vector_size(vg3s::kVectorBytes), aligned(alignof(T))));
  constexpr int L = vg3s::kVectorBytes / static_cast<int>(sizeof(T));
  constexpr int NV = vg3s::kTileVectors;
  V acc[4][NV];
  for (int r = 0; r < 4; ++r)
    for (int v = 0; v < NV; ++v) acc[r][v] = *reinterpret_cast<const V*>(g + (a0 + r) * cout + c0 + v * L);
  for (int64_t p = pb; p < pe; ++p) {
    const T* xr = x + in_rows[p] * cin + a0;
    const T* gr = grad_out + out_rows[p] * cout + c0;
    V go[NV];
    for (int v = 0; v < NV; ++v) go[v] = *reinterpret_cast<const V*>(gr + v * L);
    for (int r = 0; r < 4; ++r) {
      const T s = xr[r];
      for (int v = 0; v < NV; ++v) acc[r][v] += s * go[v];
    }
  }
  for (int r = 0; r < 4; ++r)
    for (int v = 0; v < NV; ++v) *reinterpret_cast<V*>(g + (a0 + r) * cout + c0 + v * L) = acc[r][v];
}

// G[k] += sum over offset k's pairs of x[i]^T grad_out[o], one pair at a time (any widths)
template <typename T>
void weight_grad_rows(const T* x, const T* grad_out, const int64_t* in_rows, const int64_t* out_rows, int64_t pb,
                      int64_t pe, int cin, int cout, T* g) {
  for (int64_t p = pb; p < pe; ++p) {
    const T* xp = x + in_rows[p] * cin;
    const T* gp = grad_out + out_rows[p] * cout;
    for (int a = 0; a < cin; ++a) {
      const T s = xp[a];
      T* gr = g + static_cast<int64_t>(a) * cout;
#pragma omp simd
      for (int c = 0; c < cout; ++c) gr[c] += s * gp[c];
    }
  }
}

template <typename T>
void weight_grad(int cin, int cout, int K, const int64_t* start, const int64_t* out_rows, const int64_t* in_rows,
                 const T* x, const T* grad_out, T* grad_w, int nthreads) {
  constexpr int PW = kPanel<T>;
  // chunks of 128 pairs: their grad_out panels (128 x PW values, 32 KB) stay in L1 across the cin / 4 tiles
  constexpr int64_t kChunk = 128;
  const bool tiled = cin % 4 == 0 && cout % PW == 0;
  // offsets to threads, largest first onto the least-loaded thread (no two threads write the same G[k])
  const std::vector<int> owner = vg3s::assign_largest_first(start, K, nthreads);
  run_threads(nthreads, [=, &owner](int tid) {
    for (int k = 0; k < K; ++k) {
      if (owner[k] != tid) continue;
      T* g = grad_w + static_cast<int64_t>(k) * cin * cout;
      std::fill(g, g + static_cast<int64_t>(cin) * cout, static_cast<T>(0));
      if (!tiled) {
        weight_grad_rows(x, grad_out, in_rows, out_rows, start[k], start[k + 1], cin, cout, g);
        continue;
      }
      for (int64_t pb = start[k]; pb < start[k + 1]; pb += kChunk) {
        const int64_t pe = std::min(start[k + 1], pb + kChunk);
        for (int c0 = 0; c0 < cout; c0 += PW)
          for (int a0 = 0; a0 < cin; a0 += 4)
            weight_grad_tile(x, grad_out, in_rows, out_rows, pb, pe, cin, cout, a0, c0, g);
      }
    }
  });
}

// dst[c * dst_c + r * dst_r] = src[r * src_r + c * src_c] for r < R, c < C (strides may be negative), in 8 x 8
// tiles with the inner loop along dst_r (the callers make it the destination's unit stride). The conv layouts'
// strides are powers of two (K * C_in, C_in * C_out floats): 8 lines of a tile share an L1 set, which 16 overflowed.
template <typename T>
void copy_2d(const T* src, int64_t src_r, int64_t src_c, T* dst, int64_t dst_r, int64_t dst_c, int64_t R, int64_t C) {
  constexpr int64_t kTile = 8;
  for (int64_t c0 = 0; c0 < C; c0 += kTile)
    for (int64_t r0 = 0; r0 < R; r0 += kTile) {
      const int64_t r1 = std::min(R, r0 + kTile), c1 = std::min(C, c0 + kTile);
      for (int64_t c = c0; c < c1; ++c)
        for (int64_t r = r0; r < r1; ++r) dst[c * dst_c + r * dst_r] = src[r * src_r + c * src_c];
    }
}

// mode 0: dst[k][i][o] = w[o][i][k]; mode 1: dst[k][o][i] = w[o][i][K - 1 - k]; mode 2: dst[o][i][k] = w[k][i][o]
// (w, dst as named; cout, cin, K the conv's sizes in every mode)
template <typename T>
void pack(int cout, int cin, int K, int mode, const T* w, T* dst) {
  const int64_t O = cout, I = cin, KK = K;
  if (mode == 0) {
    for (int64_t i = 0; i < I; ++i) copy_2d(w + i * KK, I * KK, 1, dst + i * O, 1, I * O, O, KK);
  } else if (mode == 1) {
    // rows i of w[o] (stride K), columns k read backwards from K - 1
    for (int64_t o = 0; o < O; ++o) copy_2d(w + o * I * KK + (KK - 1), KK, -1, dst + o * I, 1, O * I, I, KK);
  } else {
    for (int64_t i = 0; i < I; ++i) copy_2d(w + i * O, I * O, 1, dst + i * KK, 1, I * KK, KK, O);
  }
}

}  // namespace

extern "C" {

#define VG3S_DEFINE(SUFFIX, T)                                                                                   \
  void vg3s_spconv_apply_##SUFFIX(int64_t rows, int cin, int cout, int K, const int64_t* start,               \
                                  const int64_t* out_rows, const int64_t* in_rows, const T* x, const T* w,     \
                                  T* out, int nthreads) {                                                      \
    apply<T>(rows, cin, cout, K, start, out_rows, in_rows, x, w, out, nthreads);                                \
  }                                                                                                            \
  void vg3s_spconv_weight_grad_##SUFFIX(int cin, int cout, int K, const int64_t* start, const int64_t* out_rows, \
                                        const int64_t* in_rows, const T* x, const T* grad_out, T* grad_w,      \
                                        int nthreads) {                                                        \
    weight_grad<T>(cin, cout, K, start, out_rows, in_rows, x, grad_out, grad_w, nthreads);                     \
  }                                                                                                            \
  void vg3s_spconv_pack_##SUFFIX(int cout, int cin, int K, int mode, const T* w, T* dst) {                     \
    pack<T>(cout, cin, K, mode, w, dst);                                                                       \
  }

VG3S_DEFINE(f32, float)
VG3S_DEFINE(f64, double)

}  // extern "C"
