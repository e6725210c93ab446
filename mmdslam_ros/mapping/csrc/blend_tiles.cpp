// Per-tile front-to-back alpha blending of projected Gaussians on the CPU, forward and
// backward (paper eqs. 14-15; the blending step of 3DGS's forward.cu / backward.cu).
//
// Plain C ABI over raw arrays so that it loads with ctypes: no torch headers, builds in a
// second or two. OpenMP runs one tile per task. The formulas are exactly those of
// raster_torch.blend_tiles (the reference); the tests hold the two together.
#include <cmath>
#include <cstdint>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
#endif

namespace {

constexpr double kAlphaMin = 1.0 / 255.0;
constexpr double kAlphaMax = 0.99;
constexpr double kTMin = 1e-4;

template <typename S>
struct TileData {
  // Structure of arrays of one tile's depth-sorted list, gathered for locality.
  std::vector<S> mx, my, ca, cb, cc, op, c0, c1, c2, z, skip;

  void gather(const int64_t* ids, int64_t n, const S* means2d, const S* conics,
              const S* colors, const S* opac, const S* depths) {
    for (auto* v : {&mx, &my, &ca, &cb, &cc, &op, &c0, &c1, &c2, &z, &skip}) v->resize(n);
    for (int64_t k = 0; k < n; ++k) {
      const int64_t g = ids[k];
      mx[k] = means2d[2 * g];
      my[k] = means2d[2 * g + 1];
      ca[k] = conics[3 * g];
      cb[k] = conics[3 * g + 1];
      cc[k] = conics[3 * g + 2];
      op[k] = opac[g];
      c0[k] = colors[3 * g];
      c1[k] = colors[3 * g + 1];
      c2[k] = colors[3 * g + 2];
      z[k] = depths[g];
      // Below this power o*exp(power) < 1/255 for certain (margin 1e-3 keeps the exact
      // test in charge near the threshold), so exp() need not run.
      skip[k] = op[k] > 0 ? static_cast<S>(std::log(kAlphaMin / op[k]) - 1e-3)
                          : static_cast<S>(INFINITY);
    }
  }
};

template <typename S>
inline bool eval_alpha(const TileData<S>& t, int64_t k, S px, S py, S& dx, S& dy, S& power,
                       S& G, S& raw, S& a) {
  dx = t.mx[k] - px;
  dy = t.my[k] - py;
  power = S(-0.5) * (t.ca[k] * dx * dx + t.cc[k] * dy * dy) - t.cb[k] * dx * dy;
  if (power > 0 || power < t.skip[k]) return false;
  G = std::exp(power);
  raw = t.op[k] * G;
  a = raw < S(kAlphaMax) ? raw : S(kAlphaMax);
  return a >= S(kAlphaMin);
}

template <typename S>
void forward(int64_t n_tiles, const int64_t* ranges, const int64_t* gauss_ids,
             const S* means2d, const S* conics, const S* colors, const S* opac,
             const S* depths, const S* bg, int64_t width, int64_t height, int64_t tiles_x,
             int64_t tile, S* out_color, S* out_depth, S* out_alpha, S* out_T,
             int32_t* out_count, int n_threads) {
#pragma omp parallel num_threads(n_threads)
  {
    TileData<S> t;
#pragma omp for schedule(dynamic, 1)
    for (int64_t ti = 0; ti < n_tiles; ++ti) {
      const int64_t start = ranges[2 * ti], n = ranges[2 * ti + 1] - start;
      t.gather(gauss_ids + start, n, means2d, conics, colors, opac, depths);
      const int64_t x0 = (ti % tiles_x) * tile, y0 = (ti / tiles_x) * tile;
      for (int64_t y = y0; y < y0 + tile && y < height; ++y) {
        for (int64_t x = x0; x < x0 + tile && x < width; ++x) {
          const S px = S(x), py = S(y);
          S T = 1, r = 0, g = 0, b = 0, d = 0;
          int32_t count = 0;
          for (int64_t k = 0; k < n; ++k) {
            S dx, dy, power, G, raw, a;
            if (!eval_alpha(t, k, px, py, dx, dy, power, G, raw, a)) continue;
            const S test_T = T * (S(1) - a);
            if (test_T < S(kTMin)) break;
            const S w = a * T;
            r += t.c0[k] * w;
            g += t.c1[k] * w;
            b += t.c2[k] * w;
            d += t.z[k] * w;
            T = test_T;
            count = static_cast<int32_t>(k + 1);
          }
          const int64_t p = y * width + x;
          out_color[3 * p] = r + T * bg[0];
          out_color[3 * p + 1] = g + T * bg[1];
          out_color[3 * p + 2] = b + T * bg[2];
          out_depth[p] = d;
          out_alpha[p] = S(1) - T;
          out_T[p] = T;
          out_count[p] = count;
        }
      }
    }
  }
}

template <typename S>
inline void atomic_add(S* dst, S v) {
#pragma omp atomic
  *dst += v;
}

template <typename S>
void backward(int64_t n_tiles, const int64_t* ranges, const int64_t* gauss_ids,
              const S* means2d, const S* conics, const S* colors, const S* opac,
              const S* depths, const S* bg, int64_t width, int64_t height, int64_t tiles_x,
              int64_t tile, const S* final_T, const int32_t* counts, const S* dl_color,
              const S* dl_depth, const S* dl_alpha, S* g_means2d, S* g_conics, S* g_colors,
              S* g_opac, S* g_depths, int n_threads) {
#pragma omp parallel num_threads(n_threads)
  {
    TileData<S> t;
    std::vector<S> acc;  // per list entry: mx, my, ca, cb, cc, r, g, b, o, z
    constexpr int kG = 10;
#pragma omp for schedule(dynamic, 1)
    for (int64_t ti = 0; ti < n_tiles; ++ti) {
      const int64_t start = ranges[2 * ti], n = ranges[2 * ti + 1] - start;
      if (n == 0) continue;
      t.gather(gauss_ids + start, n, means2d, conics, colors, opac, depths);
      acc.assign(n * kG, S(0));
      const int64_t x0 = (ti % tiles_x) * tile, y0 = (ti / tiles_x) * tile;
      for (int64_t y = y0; y < y0 + tile && y < height; ++y) {
        for (int64_t x = x0; x < x0 + tile && x < width; ++x) {
          const int64_t p = y * width + x;
          const S px = S(x), py = S(y);
          const S T_final = final_T[p];
          const S dC0 = dl_color[3 * p], dC1 = dl_color[3 * p + 1], dC2 = dl_color[3 * p + 2];
          const S dD = dl_depth[p], dA = dl_alpha[p];
          const S bg_dot = bg[0] * dC0 + bg[1] * dC1 + bg[2] * dC2;
          S T = T_final;
          S acc_r = 0, acc_g = 0, acc_b = 0, acc_d = 0;
          S last_a = 0, last_r = 0, last_g = 0, last_b = 0, last_d = 0;
          for (int64_t k = counts[p] - 1; k >= 0; --k) {
            S dx, dy, power, G, raw, a;
            if (!eval_alpha(t, k, px, py, dx, dy, power, G, raw, a)) continue;
            const S one_minus = S(1) - a;
            T = T / one_minus;  // transmittance in front of Gaussian k
            const S w = a * T;
            S* gk = &acc[k * kG];
            gk[5] += w * dC0;
            gk[6] += w * dC1;
            gk[7] += w * dC2;
            gk[9] += w * dD;
            // Colour / depth of everything behind k, as seen through k.
            acc_r = last_a * last_r + (S(1) - last_a) * acc_r;
            acc_g = last_a * last_g + (S(1) - last_a) * acc_g;
            acc_b = last_a * last_b + (S(1) - last_a) * acc_b;
            acc_d = last_a * last_d + (S(1) - last_a) * acc_d;
            last_a = a;
            last_r = t.c0[k];
            last_g = t.c1[k];
            last_b = t.c2[k];
            last_d = t.z[k];
            S dl_da = ((t.c0[k] - acc_r) * dC0 + (t.c1[k] - acc_g) * dC1
                       + (t.c2[k] - acc_b) * dC2 + (t.z[k] - acc_d) * dD) * T;
            // alpha = 1 - prod(1 - a_j) and background * prod(1 - a_j).
            dl_da += (dA - bg_dot) * T_final / one_minus;
            if (raw > S(kAlphaMax)) continue;  // clamped: no gradient to o or G
            gk[8] += G * dl_da;
            const S dl_dpower = t.op[k] * G * dl_da;
            gk[0] += -dl_dpower * (t.ca[k] * dx + t.cb[k] * dy);
            gk[1] += -dl_dpower * (t.cc[k] * dy + t.cb[k] * dx);
            gk[2] += S(-0.5) * dl_dpower * dx * dx;
            gk[3] += -dl_dpower * dx * dy;
            gk[4] += S(-0.5) * dl_dpower * dy * dy;
          }
        }
      }
      // A Gaussian appears once per tile but may appear in several tiles at once.
      for (int64_t k = 0; k < n; ++k) {
        const int64_t g = gauss_ids[start + k];
        const S* gk = &acc[k * kG];
        atomic_add(&g_means2d[2 * g], gk[0]);
        atomic_add(&g_means2d[2 * g + 1], gk[1]);
        atomic_add(&g_conics[3 * g], gk[2]);
        atomic_add(&g_conics[3 * g + 1], gk[3]);
        atomic_add(&g_conics[3 * g + 2], gk[4]);
        atomic_add(&g_colors[3 * g], gk[5]);
        atomic_add(&g_colors[3 * g + 1], gk[6]);
        atomic_add(&g_colors[3 * g + 2], gk[7]);
        atomic_add(&g_opac[g], gk[8]);
        atomic_add(&g_depths[g], gk[9]);
      }
    }
  }
}

}  // namespace

#define MMD_EXPORT(S, SUFFIX)                                                               \
  extern "C" void blend_forward_##SUFFIX(                                                  \
      int64_t n_tiles, const int64_t* ranges, const int64_t* ids, const S* means2d,        \
      const S* conics, const S* colors, const S* opac, const S* depths, const S* bg,       \
      int64_t w, int64_t h, int64_t tiles_x, int64_t tile, S* color, S* depth, S* alpha,   \
      S* T, int32_t* count, int n_threads) {                                               \
    forward<S>(n_tiles, ranges, ids, means2d, conics, colors, opac, depths, bg, w, h,      \
               tiles_x, tile, color, depth, alpha, T, count, n_threads);                   \
  }                                                                                        \
  extern "C" void blend_backward_##SUFFIX(                                                 \
      int64_t n_tiles, const int64_t* ranges, const int64_t* ids, const S* means2d,        \
      const S* conics, const S* colors, const S* opac, const S* depths, const S* bg,       \
      int64_t w, int64_t h, int64_t tiles_x, int64_t tile, const S* T, const int32_t* count, \
      const S* dl_color, const S* dl_depth, const S* dl_alpha, S* g_means2d, S* g_conics,  \
      S* g_colors, S* g_opac, S* g_depths, int n_threads) {                                \
    backward<S>(n_tiles, ranges, ids, means2d, conics, colors, opac, depths, bg, w, h,     \
                tiles_x, tile, T, count, dl_color, dl_depth, dl_alpha, g_means2d,          \
                g_conics, g_colors, g_opac, g_depths, n_threads);                          \
  }

MMD_EXPORT(float, f32)
MMD_EXPORT(double, f64)
