// SSIM of two HxWxC float32 images and its gradient with respect to the first, for the
// mapper's D-SSIM loss (mapping/losses.py). The window is SSIM's 11-tap Gaussian (sigma
// 1.5) applied separably with zeros outside the image, K1 = 0.01, K2 = 0.03, data range 1.
//
// Forward: the five local moments of each channel (mu_x, mu_y, E[x^2], E[y^2], E[xy]) are
// blurred, the SSIM map S is formed and, while the moments are at hand, its partial
// derivatives with respect to mu_x, E[x^2] and E[xy] are stored. Backward: a blur is its
// own adjoint (symmetric kernel, zero padding), so dmean(S)/dx = (blur(dS/dmu_x)
// + 2 x blur(dS/dE[x^2]) + y blur(dS/dE[xy])) / N. Work is split over planes and rows with
// std::thread; every output element is written by one thread, so the gradient does not
// depend on the thread count (the mean's summation order does, in its last bits).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <thread>
#include <vector>

namespace {

constexpr int R = 5;           // window radius
// Planes are PAD floats longer than H * W: at 640x480 a plane is 300 x 4 KiB, so without
// it the 15 planes the pack loop writes side by side all fall in the same L1 cache sets
// (measured: that loop alone 16 ms instead of ~3).
constexpr int64_t PAD = 48;
constexpr float C1 = 0.01f * 0.01f;
constexpr float C2 = 0.03f * 0.03f;

struct Kernel {
  float g[2 * R + 1];
  Kernel() {
    double s = 0.0, t[2 * R + 1];
    for (int k = -R; k <= R; ++k) s += t[k + R] = std::exp(-(k * k) / (2.0 * 1.5 * 1.5));
    for (int k = 0; k < 2 * R + 1; ++k) g[k] = static_cast<float>(t[k] / s);
  }
};
const Kernel K;

template <class F>
void parallel(int64_t n, int64_t threads, F f) {
  threads = std::max<int64_t>(1, std::min(threads, n));
  if (threads == 1) { f(0, n); return; }
  std::vector<std::thread> pool;
  int64_t step = (n + threads - 1) / threads;
  for (int64_t b = 0; b < n; b += step) pool.emplace_back(f, b, std::min(n, b + step));
  for (auto& t : pool) t.join();
}

// Blur one H x W plane in place (tmp: H x W scratch).
void blur_plane(float* p, float* tmp, int64_t H, int64_t W) {
  for (int64_t i = 0; i < H; ++i) {
    const float* row = p + i * W;
    float* out = tmp + i * W;
    for (int64_t j = 0; j < W; ++j) out[j] = 0.f;
    // Tap by tap over the whole row (vectorised over j); taps that fall outside the
    // row are the zero padding, so their j range is simply cut.
    for (int k = 0; k < 2 * R + 1; ++k) {
      const int64_t d = k - R;
      const int64_t j0 = std::max<int64_t>(0, -d), j1 = std::min<int64_t>(W, W - d);
      const float w = K.g[k];
      const float* src = row + d;
      for (int64_t j = j0; j < j1; ++j) out[j] += w * src[j];
    }
  }
  for (int64_t i = 0; i < H; ++i) {
    float* out = p + i * W;
    for (int64_t j = 0; j < W; ++j) out[j] = 0.f;
    for (int k = 0; k < 2 * R + 1; ++k) {
      int64_t q = i + k - R;
      if (q < 0 || q >= H) continue;
      const float* src = tmp + q * W;
      const float w = K.g[k];
      for (int64_t j = 0; j < W; ++j) out[j] += w * src[j];
    }
  }
}

void blur_planes(float* planes, int64_t n, int64_t H, int64_t W, int64_t threads) {
  const int64_t PS = H * W + PAD;
  parallel(n, threads, [&](int64_t a, int64_t b) {
    std::vector<float> tmp(H * W);
    for (int64_t k = a; k < b; ++k) blur_plane(planes + k * PS, tmp.data(), H, W);
  });
}

}  // namespace

extern "C" {

// Floats of the `work` buffer ssim_forward fills for ssim_backward.
int64_t ssim_work_size(int64_t H, int64_t W, int64_t C) { return 3 * C * (H * W + PAD); }

// x, y: [H, W, C] float32. work: ssim_work_size floats, filled with the planes dS/dmu_x,
// dS/dE[x^2] and dS/dE[xy] of each channel for ssim_backward. Returns the mean SSIM.
double ssim_forward(const float* x, const float* y, int64_t H, int64_t W, int64_t C,
                    float* work, int64_t threads) {
  const int64_t P = H * W + PAD;   // plane stride
  std::vector<float> m(5 * C * P);
  parallel(H, threads, [&](int64_t a, int64_t b) {
    for (int64_t i = a; i < b; ++i)
      for (int64_t j = 0; j < W; ++j) {
        const int64_t p = i * W + j, q = p * C;
        for (int64_t c = 0; c < C; ++c) {
          const float xv = x[q + c], yv = y[q + c];
          m[(0 * C + c) * P + p] = xv;
          m[(1 * C + c) * P + p] = yv;
          m[(2 * C + c) * P + p] = xv * xv;
          m[(3 * C + c) * P + p] = yv * yv;
          m[(4 * C + c) * P + p] = xv * yv;
        }
      }
  });
  blur_planes(m.data(), 5 * C, H, W, threads);
  std::vector<double> partial(std::max<int64_t>(1, threads) + 1, 0.0);
  const int64_t rows = C * H;   // (channel, row) pairs
  const int64_t step = (rows + std::max<int64_t>(1, threads) - 1) / std::max<int64_t>(1, threads);
  parallel(rows, threads, [&](int64_t a, int64_t b) {
    double s_sum = 0.0;
    std::vector<float> srow(W);
    for (int64_t r = a; r < b; ++r) {
      const int64_t c = r / H, i = r % H;
      // The map row first (a loop the compiler vectorises), its sum after: a double
      // accumulator inside would keep the whole loop scalar.
      const int64_t o = i * W;
      const float* __restrict mxr = m.data() + (0 * C + c) * P + o;
      const float* __restrict myr = m.data() + (1 * C + c) * P + o;
      const float* __restrict sxxr = m.data() + (2 * C + c) * P + o;
      const float* __restrict syyr = m.data() + (3 * C + c) * P + o;
      const float* __restrict sxyr = m.data() + (4 * C + c) * P + o;
      float* __restrict w0 = work + (0 * C + c) * P + o;
      float* __restrict w1 = work + (1 * C + c) * P + o;
      float* __restrict w2 = work + (2 * C + c) * P + o;
      float* __restrict sr = srow.data();
#pragma omp simd
      for (int64_t j = 0; j < W; ++j) {
        const float mx = mxr[j], my = myr[j], sxx = sxxr[j], syy = syyr[j], sxy = sxyr[j];
        const float a1 = 2.f * mx * my + C1, a2 = 2.f * (sxy - mx * my) + C2;
        const float b1 = mx * mx + my * my + C1, b2 = sxx + syy - mx * mx - my * my + C2;
        const float inv = 1.f / (b1 * b2);
        const float s = a1 * a2 * inv;
        sr[j] = s;
        w0[j] = 2.f * my * (a2 - a1) * inv - s * 2.f * mx * (1.f / b1 - 1.f / b2);
        w1[j] = -s / b2;
        w2[j] = 2.f * a1 * inv;
      }
      for (int64_t j = 0; j < W; ++j) s_sum += srow[j];
    }
    partial[a / step] += s_sum;
  });
  double total = 0.0;
  for (double v : partial) total += v;
  return total / static_cast<double>(C * H * W);
}

// grad_x[H, W, C] = scale * dmean(S)/dx, with `work` from ssim_forward (overwritten).
void ssim_backward(const float* x, const float* y, float* work, int64_t H, int64_t W,
                   int64_t C, float scale, float* grad_x, int64_t threads) {
  const int64_t P = H * W + PAD;   // plane stride
  blur_planes(work, 3 * C, H, W, threads);
  const float f = scale / static_cast<float>(C * H * W);
  parallel(H, threads, [&](int64_t a, int64_t b) {
    for (int64_t i = a; i < b; ++i)
      for (int64_t j = 0; j < W; ++j) {
        const int64_t p = i * W + j;
        for (int64_t c = 0; c < C; ++c) {
          const float g0 = work[(0 * C + c) * P + p], g1 = work[(1 * C + c) * P + p];
          const float g2 = work[(2 * C + c) * P + p];
          grad_x[p * C + c] = f * (g0 + 2.f * x[p * C + c] * g1 + y[p * C + c] * g2);
        }
      }
  });
}

}  // extern "C"
