// Per-tile front-to-back alpha blending of projected Gaussians on the CPU, forward and
// backward (paper eqs. 14-15; the blending step of 3DGS's forward.cu / backward.cu).
//
// Plain C ABI over raw arrays so that it loads with ctypes: no torch headers, builds in a
// second or two. Worker threads take 16x16 tiles from a shared counter (std::thread, not
// an OpenMP runtime, whose spinning workers would fight torch's own on a busy 2-core
// machine); inside a tile, one pixel row at a time, each Gaussian of the depth-sorted list
// is evaluated on the 16 pixels of the row at once, branch-free, in explicit vectors (GCC
// vector extensions: GCC 12 left the former `omp simd` loops scalar, 3-5x slower).
// Per pixel the order of the list, and so the result, is that of the pixel-by-pixel loop
// of raster_torch.blend_tiles (the reference); the tests hold the two together.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <thread>
#include <vector>

namespace {

constexpr int kTile = 16;  // tile width and height; raster_torch.TILE_SIZE must match
constexpr double kAlphaMin = 1.0 / 255.0;
constexpr double kAlphaMax = 0.99;
constexpr double kTMin = 1e-4;


// Vectors of S (256-bit: 8 floats or 4 doubles; 512-bit with AVX-512, one 16-pixel tile row
// of floats) and their lane masks (-1 / 0 per lane). kTile is a multiple of every width.
#ifdef __AVX512F__
constexpr int kVecBytes = 64;
#else
constexpr int kVecBytes = 32;
#endif
template <typename S>
struct Vec;
template <>
struct Vec<float> {
  typedef float v __attribute__((vector_size(kVecBytes)));
  typedef int32_t m __attribute__((vector_size(kVecBytes)));
  typedef int32_t lane;
};
template <>
struct Vec<double> {
  typedef double v __attribute__((vector_size(kVecBytes)));
  typedef int64_t m __attribute__((vector_size(kVecBytes)));
  typedef int64_t lane;
};
template <typename S>
constexpr int kW = kVecBytes / sizeof(S);

template <typename T, typename P>
inline T vload(const P* p) {
  T v;
  std::memcpy(&v, p, sizeof(T));
  return v;
}
template <typename T, typename P>
inline void vstore(P* p, const T& v) {
  std::memcpy(p, &v, sizeof(T));
}

// exp() of every lane in explicit vectors: Cephes' single-precision polynomial (about 1 ulp,
// like torch's own vectorised expf); round-to-nearest by the 1.5 * 2^23 trick (nearbyint's
// default rounding for |x log2 e| < 2^22, x clamped to [-87, 88]). Double precision keeps
// std::exp per lane, for the exact tests.
inline Vec<float>::v vexp(Vec<float>::v x) {
  typedef Vec<float>::v vf;
  typedef Vec<float>::m vi;
  const vf zero = {};
  x = x < -87.0f ? zero - 87.0f : x;
  x = x > 88.0f ? zero + 88.0f : x;
  const vf n = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;
  const vf r = (x - n * 0.693359375f) + n * 2.12194440e-4f;
  vf p = zero + 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  // A cast between vectors of one size keeps the bits (GCC's vector extensions).
  const vi bits = (vi)p + (__builtin_convertvector(n, vi) << 23);
  return (vf)bits;
}
inline Vec<double>::v vexp(Vec<double>::v x) {
  for (int i = 0; i < kW<double>; ++i) x[i] = std::exp(x[i]);
  return x;
}

// Number of set lanes of a mask.
template <typename M>
inline int popcount(const M& m) {
  int n = 0;
  for (int i = 0; i < int(sizeof(M) / sizeof(m[0])); ++i) n += m[i] != 0;
  return n;
}
template <typename V>
inline auto hsum(const V& v) {
  auto t = v[0];
  for (int i = 1; i < int(sizeof(V) / sizeof(v[0])); ++i) t += v[i];
  return t;
}

// Run body(state, tile) for every tile on n_threads threads, each with its own `State`.
template <typename State, typename Body>
void for_each_tile(int64_t n_tiles, int n_threads, Body body) {
  std::atomic<int64_t> next{0};
  auto worker = [&]() {
    State state;
    for (int64_t ti = next++; ti < n_tiles; ti = next++) body(state, ti);
  };
  const int n = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(n_threads, n_tiles)));
  std::vector<std::thread> pool;
  for (int i = 1; i < n; ++i) pool.emplace_back(worker);
  worker();
  for (auto& th : pool) th.join();
}

template <typename S>
struct TileData {
  // Structure of arrays of one tile's depth-sorted list, gathered for locality.
  std::vector<S> mx, my, ca, cb, cc, op, c0, c1, c2, z;
  // Half extents of the ellipse outside which alpha < 1/255 for certain (widened a little
  // so that the exact per-pixel test, not this bound, decides); -1 = never visible.
  std::vector<S> ex, ey;

  void gather(const int64_t* ids, int64_t n, const S* means2d, const S* conics,
              const S* colors, const S* opac, const S* depths) {
    for (auto* v : {&mx, &my, &ca, &cb, &cc, &op, &c0, &c1, &c2, &z, &ex, &ey}) v->resize(n);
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
      // o exp(-q/2) >= 1/255 needs q <= 2 log(255 o); the ellipse q = m has half extents
      // sqrt(m Sigma_xx), sqrt(m Sigma_yy) with Sigma = conic^-1.
      const double m = 2.0 * std::log(double(op[k]) / kAlphaMin);
      const double det = double(ca[k]) * double(cc[k]) - double(cb[k]) * double(cb[k]);
      const bool ok = m > 0 && det > 0 && ca[k] > 0;
      const double slack = 1.001;
      ex[k] = ok ? S(std::sqrt(m * double(cc[k]) / det) * slack + 1e-3) : S(-1);
      ey[k] = ok ? S(std::sqrt(m * double(ca[k]) / det) * slack + 1e-3) : S(-1);
    }
  }

  bool crosses(int64_t k, S y, S xa, S xb) const {
    return std::fabs(my[k] - y) <= ey[k] && mx[k] + ex[k] >= xa && mx[k] - ex[k] <= xb;
  }
};

template <typename S>
void forward(int64_t n_tiles, const int64_t* ranges, const int64_t* gauss_ids,
             const S* means2d, const S* conics, const S* colors, const S* opac,
             const S* depths, const S* bg, int64_t width, int64_t height, int64_t tiles_x,
             S* out_color, S* out_depth, S* out_alpha, S* out_T, int32_t* out_count,
             int n_threads) {
  struct State {
    TileData<S> t;
    alignas(64) S T[kTile], r[kTile], g[kTile], b[kTile], d[kTile];
    alignas(64) typename Vec<S>::lane count[kTile], done[kTile];  // done: -1 / 0
  };
  for_each_tile<State>(n_tiles, n_threads, [&](State& st, int64_t ti) {
    TileData<S>& t = st.t;
    S* T = st.T;
    S* r = st.r;
    S* g = st.g;
    S* b = st.b;
    S* d = st.d;
    auto* count = st.count;
    auto* done = st.done;
    const int64_t start = ranges[2 * ti], n = ranges[2 * ti + 1] - start;
    t.gather(gauss_ids + start, n, means2d, conics, colors, opac, depths);
    const int64_t xa = (ti % tiles_x) * kTile, y0 = (ti / tiles_x) * kTile;
    const int nx = static_cast<int>(std::min<int64_t>(kTile, width - xa));
    const S xa_s = S(xa), xb_s = S(xa + nx - 1);
    for (int64_t y = y0; y < y0 + kTile && y < height; ++y) {
      for (int i = 0; i < kTile; ++i) {
        T[i] = 1;
        r[i] = g[i] = b[i] = d[i] = 0;
        count[i] = 0;
        done[i] = i >= nx ? -1 : 0;  // pixels right of the image never blend
      }
      int active = nx;
      const S py = S(y);
      for (int64_t k = 0; k < n && active > 0; ++k) {
        if (!t.crosses(k, py, xa_s, xb_s)) continue;
        const S dx0 = t.mx[k] - xa_s, dy = t.my[k] - py;
        const S ca = t.ca[k], cb = t.cb[k], cc = t.cc[k], op = t.op[k];
        const S c0 = t.c0[k], c1 = t.c1[k], c2 = t.c2[k], z = t.z[k];
        typedef typename Vec<S>::v vf;
        typedef typename Vec<S>::m vm;
        const typename Vec<S>::lane kk = k + 1;
        const vf zero = {};
        vf lane;
        for (int i = 0; i < kW<S>; ++i) lane[i] = S(i);
        int stopped = 0;
        for (int i = 0; i < kTile; i += kW<S>) {
          const vf dx = dx0 - (lane + S(i));
          const vf power = S(-0.5) * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
          const vf raw = op * vexp(power);
          const vf a = raw < S(kAlphaMax) ? raw : zero + S(kAlphaMax);
          const vm done_i = vload<vm>(done + i);
          const vm valid = (done_i == 0) & (power <= S(0)) & (a >= S(kAlphaMin));
          const vf T_i = vload<vf>(T + i);
          const vf test_T = T_i * (S(1) - a);
          const vm stop = valid & (test_T < S(kTMin));  // 3DGS stops before this one
          const vm use = valid & ~stop;
          vstore(done + i, done_i | stop);
          stopped += popcount(stop);
          const vf w = use ? a * T_i : zero;
          vstore(r + i, vload<vf>(r + i) + c0 * w);
          vstore(g + i, vload<vf>(g + i) + c1 * w);
          vstore(b + i, vload<vf>(b + i) + c2 * w);
          vstore(d + i, vload<vf>(d + i) + z * w);
          vstore(T + i, use ? test_T : T_i);
          vstore(count + i, use ? vm{} + kk : vload<vm>(count + i));
        }
        active -= stopped;
      }
      for (int i = 0; i < nx; ++i) {
        const int64_t p = y * width + xa + i;
        out_color[3 * p] = r[i] + T[i] * bg[0];
        out_color[3 * p + 1] = g[i] + T[i] * bg[1];
        out_color[3 * p + 2] = b[i] + T[i] * bg[2];
        out_depth[p] = d[i];
        out_alpha[p] = S(1) - T[i];
        out_T[p] = T[i];
        out_count[p] = static_cast<int32_t>(count[i]);
      }
    }
  });
}

template <typename S>
inline void atomic_add(S* dst, S v) {
  S old;
  __atomic_load(dst, &old, __ATOMIC_RELAXED);
  S want = old + v;
  while (!__atomic_compare_exchange(dst, &old, &want, true, __ATOMIC_RELAXED,
                                    __ATOMIC_RELAXED)) {
    want = old + v;
  }
}

// The backward walk takes kRows tile rows at once: the ten per-Gaussian gradient sums are
// then one horizontal reduction over kRows * 16 lanes instead of kRows reductions over 16
// (the reductions, not the per-pixel arithmetic, dominated the single-row walk).
constexpr int kRows = 2;
constexpr int kLanes = kTile * kRows;

template <typename S>
struct RowGrads {
  // Back-to-front state of the kLanes pixels of kRows tile rows, one array per quantity.
  alignas(64) S T[kLanes], T_final[kLanes], dC0[kLanes], dC1[kLanes], dC2[kLanes], dD[kLanes];
  alignas(64) S bg_term[kLanes], acc_r[kLanes], acc_g[kLanes], acc_b[kLanes], acc_d[kLanes];
  alignas(64) S last_a[kLanes], last_r[kLanes], last_g[kLanes], last_b[kLanes], last_d[kLanes];
  alignas(64) S lx[kLanes], ly[kLanes];   // lane offsets: column, row within the band
  alignas(64) typename Vec<S>::lane count[kLanes];
};

template <typename S>
void backward(int64_t n_tiles, const int64_t* ranges, const int64_t* gauss_ids,
              const S* means2d, const S* conics, const S* colors, const S* opac,
              const S* depths, const S* bg, int64_t width, int64_t height, int64_t tiles_x,
              const S* final_T, const int32_t* counts, const S* dl_color, const S* dl_depth,
              const S* dl_alpha, S* g_means2d, S* g_conics, S* g_colors, S* g_opac,
              S* g_depths, int n_threads) {
  constexpr int kG = 10;
  struct State {
    TileData<S> t;
    RowGrads<S> s;
    std::vector<S> acc;  // per list entry: mx, my, ca, cb, cc, r, g, b, o, z
  };
  for_each_tile<State>(n_tiles, n_threads, [&](State& st, int64_t ti) {
    TileData<S>& t = st.t;
    RowGrads<S>& s = st.s;
    std::vector<S>& acc = st.acc;
    const int64_t start = ranges[2 * ti], n = ranges[2 * ti + 1] - start;
    if (n == 0) return;
    t.gather(gauss_ids + start, n, means2d, conics, colors, opac, depths);
    acc.assign(n * kG, S(0));
    const int64_t xa = (ti % tiles_x) * kTile, y0 = (ti / tiles_x) * kTile;
    const int nx = static_cast<int>(std::min<int64_t>(kTile, width - xa));
    const S xa_s = S(xa), xb_s = S(xa + nx - 1);
    for (int i = 0; i < kLanes; ++i) {
      s.lx[i] = S(i % kTile);
      s.ly[i] = S(i / kTile);
    }
    for (int64_t y = y0; y < y0 + kTile && y < height; y += kRows) {
      int64_t max_count = 0;
      for (int i = 0; i < kLanes; ++i) {
        const int64_t row = y + i / kTile, col = i % kTile;
        const bool inside = row < height && col < nx;
        const int64_t p = std::min(row, height - 1) * width + xa + std::min<int64_t>(col, nx - 1);
        s.T[i] = s.T_final[i] = final_T[p];
        s.dC0[i] = dl_color[3 * p];
        s.dC1[i] = dl_color[3 * p + 1];
        s.dC2[i] = dl_color[3 * p + 2];
        s.dD[i] = dl_depth[p];
        // alpha = 1 - prod(1 - a_j) and background * prod(1 - a_j).
        s.bg_term[i] = dl_alpha[p] - (bg[0] * s.dC0[i] + bg[1] * s.dC1[i] + bg[2] * s.dC2[i]);
        s.acc_r[i] = s.acc_g[i] = s.acc_b[i] = s.acc_d[i] = 0;
        s.last_a[i] = s.last_r[i] = s.last_g[i] = s.last_b[i] = s.last_d[i] = 0;
        s.count[i] = inside ? counts[p] : 0;
        max_count = std::max<int64_t>(max_count, s.count[i]);
      }
      // The band of rows y .. y + kRows - 1 as one test: centre and half height.
      const S py = S(y), half = S(0.5) * S(kRows - 1), band_y = py + half;
      for (int64_t k = max_count - 1; k >= 0; --k) {
        if (!(std::fabs(t.my[k] - band_y) <= t.ey[k] + half && t.mx[k] + t.ex[k] >= xa_s
              && t.mx[k] - t.ex[k] <= xb_s)) continue;
        const S dx0 = t.mx[k] - xa_s, dy0 = t.my[k] - py;
        const S ca = t.ca[k], cb = t.cb[k], cc = t.cc[k], op = t.op[k];
        const S c0 = t.c0[k], c1 = t.c1[k], c2 = t.c2[k], z = t.z[k];
        typedef typename Vec<S>::v vf;
        typedef typename Vec<S>::m vm;
        const typename Vec<S>::lane kk = k;
        const vf zero = {};
        vf g0 = zero, g1 = zero, g2 = zero, g3 = zero, g4 = zero, g5 = zero, g6 = zero,
           g7 = zero, g8 = zero, g9 = zero;
        for (int i = 0; i < kLanes; i += kW<S>) {
          const vf dx = dx0 - vload<vf>(s.lx + i);
          const vf dy = dy0 - vload<vf>(s.ly + i);
          const vf power = S(-0.5) * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
          const vf G = vexp(power);
          const vf raw = op * G;
          const vf a = raw < S(kAlphaMax) ? raw : zero + S(kAlphaMax);
          const vm valid = (kk < vload<vm>(s.count + i)) & (power <= S(0)) & (a >= S(kAlphaMin));
          const vf inv_one_minus = S(1) / (S(1) - a);
          const vf T_i = vload<vf>(s.T + i);
          const vf T = valid ? T_i * inv_one_minus : T_i;  // in front of Gaussian k
          const vf w = valid ? a * T : zero;
          const vf dC0 = vload<vf>(s.dC0 + i), dC1 = vload<vf>(s.dC1 + i);
          const vf dC2 = vload<vf>(s.dC2 + i), dD = vload<vf>(s.dD + i);
          g5 += w * dC0;
          g6 += w * dC1;
          g7 += w * dC2;
          g9 += w * dD;
          // Colour / depth of everything behind k, as seen through k.
          const vf la = vload<vf>(s.last_a + i);
          const vf old_r = vload<vf>(s.acc_r + i), old_g = vload<vf>(s.acc_g + i);
          const vf old_b = vload<vf>(s.acc_b + i), old_d = vload<vf>(s.acc_d + i);
          const vf last_r = vload<vf>(s.last_r + i), last_g = vload<vf>(s.last_g + i);
          const vf last_b = vload<vf>(s.last_b + i), last_d = vload<vf>(s.last_d + i);
          const vf acc_r = valid ? la * last_r + (S(1) - la) * old_r : old_r;
          const vf acc_g = valid ? la * last_g + (S(1) - la) * old_g : old_g;
          const vf acc_b = valid ? la * last_b + (S(1) - la) * old_b : old_b;
          const vf acc_d = valid ? la * last_d + (S(1) - la) * old_d : old_d;
          const vf dl_da = ((c0 - acc_r) * dC0 + (c1 - acc_g) * dC1 + (c2 - acc_b) * dC2
                            + (z - acc_d) * dD) * T
                           + vload<vf>(s.bg_term + i) * vload<vf>(s.T_final + i) * inv_one_minus;
          // A clamped alpha passes no gradient to the opacity or the Gaussian's shape.
          const vf dl_dG = (valid & (raw <= S(kAlphaMax))) ? dl_da : zero;
          g8 += G * dl_dG;
          const vf dl_dpower = op * G * dl_dG;
          g0 += -dl_dpower * (ca * dx + cb * dy);
          g1 += -dl_dpower * (cc * dy + cb * dx);
          g2 += S(-0.5) * dl_dpower * dx * dx;
          g3 += -dl_dpower * dx * dy;
          g4 += S(-0.5) * dl_dpower * dy * dy;
          vstore(s.T + i, T);
          vstore(s.acc_r + i, acc_r);
          vstore(s.acc_g + i, acc_g);
          vstore(s.acc_b + i, acc_b);
          vstore(s.acc_d + i, acc_d);
          vstore(s.last_a + i, valid ? a : la);
          vstore(s.last_r + i, valid ? zero + c0 : last_r);
          vstore(s.last_g + i, valid ? zero + c1 : last_g);
          vstore(s.last_b + i, valid ? zero + c2 : last_b);
          vstore(s.last_d + i, valid ? zero + z : last_d);
        }
        S* gk = &acc[k * kG];
        gk[0] += hsum(g0);
        gk[1] += hsum(g1);
        gk[2] += hsum(g2);
        gk[3] += hsum(g3);
        gk[4] += hsum(g4);
        gk[5] += hsum(g5);
        gk[6] += hsum(g6);
        gk[7] += hsum(g7);
        gk[8] += hsum(g8);
        gk[9] += hsum(g9);
      }
    }
    // A Gaussian appears once per tile but may appear in several tiles at once.
    for (int64_t k = 0; k < n; ++k) {
      const int64_t gid = gauss_ids[start + k];
      const S* gk = &acc[k * kG];
      atomic_add(&g_means2d[2 * gid], gk[0]);
      atomic_add(&g_means2d[2 * gid + 1], gk[1]);
      atomic_add(&g_conics[3 * gid], gk[2]);
      atomic_add(&g_conics[3 * gid + 1], gk[3]);
      atomic_add(&g_conics[3 * gid + 2], gk[4]);
      atomic_add(&g_colors[3 * gid], gk[5]);
      atomic_add(&g_colors[3 * gid + 1], gk[6]);
      atomic_add(&g_colors[3 * gid + 2], gk[7]);
      atomic_add(&g_opac[gid], gk[8]);
      atomic_add(&g_depths[gid], gk[9]);
    }
  });
}

}  // namespace

// Per-tile Gaussian lists, depth-sorted: a counting sort by tile of the Gaussians taken in
// depth order (`order`, a stable argsort of depth), so each list comes out sorted without
// sorting the N x tiles pairs. rect [N, 4] = half-open tile rectangle (x0, y0, x1, y1).
extern "C" int64_t build_tile_lists(int64_t n, const int64_t* order, const int64_t* rect,
                                    int64_t n_tiles, int64_t tiles_x, int64_t* ranges,
                                    int64_t* ids, int64_t capacity) {
  std::vector<int64_t> fill(n_tiles, 0);
  for (int64_t g = 0; g < n; ++g) {
    const int64_t* r = rect + 4 * g;
    for (int64_t ty = r[1]; ty < r[3]; ++ty)
      for (int64_t tx = r[0]; tx < r[2]; ++tx) ++fill[ty * tiles_x + tx];
  }
  int64_t total = 0;
  for (int64_t t = 0; t < n_tiles; ++t) {
    ranges[2 * t] = total;
    total += fill[t];
    ranges[2 * t + 1] = total;
    fill[t] = ranges[2 * t];
  }
  if (total > capacity) return -total;  // the caller sized `ids` wrongly
  for (int64_t j = 0; j < n; ++j) {
    const int64_t g = order[j];
    const int64_t* r = rect + 4 * g;
    for (int64_t ty = r[1]; ty < r[3]; ++ty)
      for (int64_t tx = r[0]; tx < r[2]; ++tx) ids[fill[ty * tiles_x + tx]++] = g;
  }
  return total;
}

#define MMD_EXPORT(S, SUFFIX)                                                               \
  extern "C" int blend_tile_size_##SUFFIX() { return kTile; }                              \
  extern "C" void blend_forward_##SUFFIX(                                                  \
      int64_t n_tiles, const int64_t* ranges, const int64_t* ids, const S* means2d,        \
      const S* conics, const S* colors, const S* opac, const S* depths, const S* bg,       \
      int64_t w, int64_t h, int64_t tiles_x, S* color, S* depth, S* alpha, S* T,           \
      int32_t* count, int n_threads) {                                                     \
    forward<S>(n_tiles, ranges, ids, means2d, conics, colors, opac, depths, bg, w, h,      \
               tiles_x, color, depth, alpha, T, count, n_threads);                         \
  }                                                                                        \
  extern "C" void blend_backward_##SUFFIX(                                                 \
      int64_t n_tiles, const int64_t* ranges, const int64_t* ids, const S* means2d,        \
      const S* conics, const S* colors, const S* opac, const S* depths, const S* bg,       \
      int64_t w, int64_t h, int64_t tiles_x, const S* T, const int32_t* count,             \
      const S* dl_color, const S* dl_depth, const S* dl_alpha, S* g_means2d, S* g_conics,  \
      S* g_colors, S* g_opac, S* g_depths, int n_threads) {                                \
    backward<S>(n_tiles, ranges, ids, means2d, conics, colors, opac, depths, bg, w, h,     \
                tiles_x, T, count, dl_color, dl_depth, dl_alpha, g_means2d, g_conics,      \
                g_colors, g_opac, g_depths, n_threads);                                    \
  }

MMD_EXPORT(float, f32)
MMD_EXPORT(double, f64)
