// Per-tile front-to-back alpha blending of projected Gaussians on the CPU, forward and
// backward (paper eqs. 14-15; the blending step of 3DGS's forward.cu / backward.cu).
//
// Plain C ABI over raw arrays so that it loads with ctypes: no torch headers, builds in a
// second or two. OpenMP runs one tile per task. The formulas are exactly those of
// raster_torch.blend_tiles (the reference); the tests hold the two together.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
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
  std::vector<double> inv_ca, ey;  // 1 / conic_a; half height of the power >= skip ellipse

  void gather(const int64_t* ids, int64_t n, const S* means2d, const S* conics,
              const S* colors, const S* opac, const S* depths) {
    for (auto* v : {&mx, &my, &ca, &cb, &cc, &op, &c0, &c1, &c2, &z, &skip}) v->resize(n);
    inv_ca.resize(n);
    ey.resize(n);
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
      const double det = double(ca[k]) * double(cc[k]) - double(cb[k]) * double(cb[k]);
      const bool ok = ca[k] > 0 && det > 0 && skip[k] < 0;
      inv_ca[k] = ok ? 1.0 / double(ca[k]) : 0.0;
      ey[k] = ok ? std::sqrt(-2.0 * double(skip[k]) * double(ca[k]) / det) + 1e-3 : -1.0;
    }
  }
};

// exp() that the compiler can vectorise: Cephes' single-precision polynomial (about 1 ulp,
// as torch's own vectorised expf). Double precision keeps std::exp, for the exact tests.
inline float vexp(float x) {
  x = x < -87.0f ? -87.0f : (x > 88.0f ? 88.0f : x);
  const float n = std::nearbyint(x * 1.44269504088896341f);
  const float r = (x - n * 0.693359375f) + n * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  int32_t bits;
  const int32_t e = (static_cast<int32_t>(n) + 127) << 23;
  std::memcpy(&bits, &p, sizeof(bits));
  bits += e - (127 << 23);
  float out;
  std::memcpy(&out, &bits, sizeof(out));
  return out;
}
inline double vexp(double x) { return std::exp(x); }

struct Span {
  int32_t k, x0, x1;  // list entry k may reach alpha >= 1/255 only on pixels x0..x1
};

// For one pixel row, the entries of the tile list whose footprint crosses it and the
// pixel span where each can matter: power >= skip solved for dx (a quadratic), widened by
// a margin so that the exact per-pixel test, not this bound, decides. Keeps list order.
template <typename S>
void row_spans(const TileData<S>& t, int64_t n, int64_t y, int64_t xa, int64_t xb,
               std::vector<Span>& spans) {
  spans.clear();
  for (int64_t k = 0; k < n; ++k) {
    const double dy = double(t.my[k]) - double(y);
    if (!(std::fabs(dy) <= t.ey[k])) continue;  // the ellipse misses this row
    const double ca = t.ca[k], cb = t.cb[k], cc = t.cc[k];
    // 0.5 ca dx^2 + cb dy dx + 0.5 cc dy^2 + skip <= 0
    const double disc = cb * cb * dy * dy - ca * (cc * dy * dy + 2.0 * double(t.skip[k]));
    if (!(disc >= 0.0)) continue;
    const double root = std::sqrt(disc);
    const double dx_lo = (-cb * dy - root) * t.inv_ca[k], dx_hi = (-cb * dy + root) * t.inv_ca[k];
    const double mx = t.mx[k];
    const double lo = std::ceil(mx - dx_hi - 1e-3), hi = std::floor(mx - dx_lo + 1e-3);
    const int64_t x0 = lo > double(xa) ? int64_t(lo) : xa;
    const int64_t x1 = hi < double(xb) ? int64_t(hi) : xb;
    if (x0 <= x1) spans.push_back({int32_t(k), int32_t(x0), int32_t(x1)});
  }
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
    std::vector<Span> spans;
    std::vector<S> T, r, g, b, d;
    std::vector<int32_t> count;
    std::vector<int32_t> done;
#pragma omp for schedule(dynamic, 1)
    for (int64_t ti = 0; ti < n_tiles; ++ti) {
      const int64_t start = ranges[2 * ti], n = ranges[2 * ti + 1] - start;
      t.gather(gauss_ids + start, n, means2d, conics, colors, opac, depths);
      const int64_t xa = (ti % tiles_x) * tile, y0 = (ti / tiles_x) * tile;
      const int64_t xb = std::min(xa + tile, width) - 1;
      const int64_t nx = xb - xa + 1;
      for (int64_t y = y0; y < y0 + tile && y < height; ++y) {
        row_spans(t, n, y, xa, xb, spans);
        T.assign(nx, S(1));
        for (auto* v : {&r, &g, &b, &d}) v->assign(nx, S(0));
        count.assign(nx, 0);
        done.assign(nx, 0);
        int64_t active = nx;
        const S py = S(y);
        // Gaussian-major order visits only candidate pixels; per pixel the list order,
        // and so the result, is that of the pixel-by-pixel loop.
        for (const Span& sp : spans) {
          const int64_t k = sp.k;
          const S mx = t.mx[k], dy = t.my[k] - py, ca = t.ca[k], cb = t.cb[k], cc = t.cc[k];
          const S op = t.op[k], c0 = t.c0[k], c1 = t.c1[k], c2 = t.c2[k], z = t.z[k];
          const int32_t kk = static_cast<int32_t>(k + 1);
          int64_t stopped = 0;
          // Branch-free so that it vectorises over the pixels of the span.
#pragma omp simd reduction(+ : stopped)
          for (int64_t x = sp.x0; x <= sp.x1; ++x) {
            const int64_t i = x - xa;
            const S dx = mx - S(x);
            const S power = S(-0.5) * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
            const S raw = op * vexp(power);
            const S a = raw < S(kAlphaMax) ? raw : S(kAlphaMax);
            const bool valid = !done[i] && power <= S(0) && a >= S(kAlphaMin);
            const S test_T = T[i] * (S(1) - a);
            const bool stop = valid && test_T < S(kTMin);
            const bool use = valid && !stop;
            done[i] = done[i] || stop;
            stopped += stop ? 1 : 0;
            const S w = use ? a * T[i] : S(0);
            r[i] += c0 * w;
            g[i] += c1 * w;
            b[i] += c2 * w;
            d[i] += z * w;
            T[i] = use ? test_T : T[i];
            count[i] = use ? kk : count[i];
          }
          active -= stopped;
          if (active == 0) break;
        }
        for (int64_t i = 0; i < nx; ++i) {
          const int64_t p = y * width + xa + i;
          out_color[3 * p] = r[i] + T[i] * bg[0];
          out_color[3 * p + 1] = g[i] + T[i] * bg[1];
          out_color[3 * p + 2] = b[i] + T[i] * bg[2];
          out_depth[p] = d[i];
          out_alpha[p] = S(1) - T[i];
          out_T[p] = T[i];
          out_count[p] = count[i];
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
struct PixelGrads {
  // Back-to-front state of the pixels of one tile row, one array per quantity (vectorises).
  std::vector<S> T, T_final, dC0, dC1, dC2, dD, bg_term;
  std::vector<S> acc_r, acc_g, acc_b, acc_d, last_a, last_r, last_g, last_b, last_d;
  std::vector<int32_t> count;

  void reset(int64_t n) {
    for (auto* v : {&T, &T_final, &dC0, &dC1, &dC2, &dD, &bg_term}) v->resize(n);
    for (auto* v : {&acc_r, &acc_g, &acc_b, &acc_d, &last_a, &last_r, &last_g, &last_b,
                    &last_d}) v->assign(n, S(0));
    count.resize(n);
  }
};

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
    std::vector<Span> spans;
    PixelGrads<S> ps;
    std::vector<S> acc;  // per list entry: mx, my, ca, cb, cc, r, g, b, o, z
    constexpr int kG = 10;
#pragma omp for schedule(dynamic, 1)
    for (int64_t ti = 0; ti < n_tiles; ++ti) {
      const int64_t start = ranges[2 * ti], n = ranges[2 * ti + 1] - start;
      if (n == 0) continue;
      t.gather(gauss_ids + start, n, means2d, conics, colors, opac, depths);
      acc.assign(n * kG, S(0));
      const int64_t xa = (ti % tiles_x) * tile, y0 = (ti / tiles_x) * tile;
      const int64_t xb = std::min(xa + tile, width) - 1;
      const int64_t nx = xb - xa + 1;
      for (int64_t y = y0; y < y0 + tile && y < height; ++y) {
        ps.reset(nx);
        int32_t max_count = 0;
        for (int64_t i = 0; i < nx; ++i) {
          const int64_t p = y * width + xa + i;
          ps.T[i] = ps.T_final[i] = final_T[p];
          ps.dC0[i] = dl_color[3 * p];
          ps.dC1[i] = dl_color[3 * p + 1];
          ps.dC2[i] = dl_color[3 * p + 2];
          ps.dD[i] = dl_depth[p];
          // alpha = 1 - prod(1 - a_j) and background * prod(1 - a_j).
          ps.bg_term[i] = dl_alpha[p] - (bg[0] * ps.dC0[i] + bg[1] * ps.dC1[i]
                                         + bg[2] * ps.dC2[i]);
          ps.count[i] = counts[p];
          max_count = std::max(max_count, ps.count[i]);
        }
        if (max_count == 0) continue;
        row_spans(t, max_count, y, xa, xb, spans);
        const S py = S(y);
        for (auto it = spans.rbegin(); it != spans.rend(); ++it) {
          const int64_t k = it->k;
          const S mx = t.mx[k], dy = t.my[k] - py, ca = t.ca[k], cb = t.cb[k], cc = t.cc[k];
          const S op = t.op[k], c0 = t.c0[k], c1 = t.c1[k], c2 = t.c2[k], z = t.z[k];
          const int32_t kk = static_cast<int32_t>(k);
          S g0 = 0, g1 = 0, g2 = 0, g3 = 0, g4 = 0, g5 = 0, g6 = 0, g7 = 0, g8 = 0, g9 = 0;
#pragma omp simd reduction(+ : g0, g1, g2, g3, g4, g5, g6, g7, g8, g9)
          for (int64_t x = it->x0; x <= it->x1; ++x) {
            const int64_t i = x - xa;
            const S dx = mx - S(x);
            const S power = S(-0.5) * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
            const S G = vexp(power);
            const S raw = op * G;
            const S a = raw < S(kAlphaMax) ? raw : S(kAlphaMax);
            const bool valid = kk < ps.count[i] && power <= S(0) && a >= S(kAlphaMin);
            const S one_minus = S(1) - a;
            const S T = valid ? ps.T[i] / one_minus : ps.T[i];  // in front of Gaussian k
            const S w = valid ? a * T : S(0);
            g5 += w * ps.dC0[i];
            g6 += w * ps.dC1[i];
            g7 += w * ps.dC2[i];
            g9 += w * ps.dD[i];
            // Colour / depth of everything behind k, as seen through k.
            const S la = ps.last_a[i];
            const S acc_r = valid ? la * ps.last_r[i] + (S(1) - la) * ps.acc_r[i] : ps.acc_r[i];
            const S acc_g = valid ? la * ps.last_g[i] + (S(1) - la) * ps.acc_g[i] : ps.acc_g[i];
            const S acc_b = valid ? la * ps.last_b[i] + (S(1) - la) * ps.acc_b[i] : ps.acc_b[i];
            const S acc_d = valid ? la * ps.last_d[i] + (S(1) - la) * ps.acc_d[i] : ps.acc_d[i];
            const S dl_da = ((c0 - acc_r) * ps.dC0[i] + (c1 - acc_g) * ps.dC1[i]
                             + (c2 - acc_b) * ps.dC2[i] + (z - acc_d) * ps.dD[i]) * T
                            + ps.bg_term[i] * ps.T_final[i] / one_minus;
            // A clamped alpha passes no gradient to the opacity or the Gaussian's shape.
            const S dl_dG = valid && raw <= S(kAlphaMax) ? dl_da : S(0);
            g8 += G * dl_dG;
            const S dl_dpower = op * G * dl_dG;
            g0 += -dl_dpower * (ca * dx + cb * dy);
            g1 += -dl_dpower * (cc * dy + cb * dx);
            g2 += S(-0.5) * dl_dpower * dx * dx;
            g3 += -dl_dpower * dx * dy;
            g4 += S(-0.5) * dl_dpower * dy * dy;
            ps.T[i] = T;
            ps.acc_r[i] = acc_r;
            ps.acc_g[i] = acc_g;
            ps.acc_b[i] = acc_b;
            ps.acc_d[i] = acc_d;
            ps.last_a[i] = valid ? a : la;
            ps.last_r[i] = valid ? c0 : ps.last_r[i];
            ps.last_g[i] = valid ? c1 : ps.last_g[i];
            ps.last_b[i] = valid ? c2 : ps.last_b[i];
            ps.last_d[i] = valid ? z : ps.last_d[i];
          }
          S* gk = &acc[k * kG];
          gk[0] += g0;
          gk[1] += g1;
          gk[2] += g2;
          gk[3] += g3;
          gk[4] += g4;
          gk[5] += g5;
          gk[6] += g6;
          gk[7] += g7;
          gk[8] += g8;
          gk[9] += g9;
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
