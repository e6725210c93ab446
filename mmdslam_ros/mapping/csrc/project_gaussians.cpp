// EWA projection of 3D Gaussians to the image, forward and analytic backward, on the CPU
// (3DGS's preprocess / computeCov2D and their backward). The formulas are exactly those of
// raster_torch.project_gaussians (the reference; the tests hold the two together):
// Sigma = R S S^T R^T, Sigma' = J W Sigma W^T J^T + d I (d the screen-space dilation, 3DGS's
// 0.3 px^2) with the mean clamped to a 1.3x guard band for J, conic = Sigma'^-1, 3-sigma
// radius, near/far and off-image culling.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <thread>
#include <vector>

namespace {

constexpr double kGuardBand = 1.3;

struct Intrinsics {
  double fx, fy, cx, cy, lim_x, lim_y, near, far, low_pass;
  int64_t tiles_x, tiles_y, tile;
};

template <typename Body>
void parallel_for(int64_t n, int n_threads, Body body) {
  const int64_t chunk = 4096;
  std::atomic<int64_t> next{0};
  auto worker = [&]() {
    for (int64_t s = next.fetch_add(chunk); s < n; s = next.fetch_add(chunk))
      for (int64_t i = s; i < std::min(n, s + chunk); ++i) body(i);
  };
  const int64_t jobs = (n + chunk - 1) / chunk;
  const int nt = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(n_threads, jobs)));
  std::vector<std::thread> pool;
  for (int i = 1; i < nt; ++i) pool.emplace_back(worker);
  worker();
  for (auto& th : pool) th.join();
}

template <typename S>
void quat_to_rotmat(const S* q, S* R, S* qn, S& norm) {
  norm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  norm = norm > S(1e-12) ? norm : S(1e-12);
  const S w = q[0] / norm, x = q[1] / norm, y = q[2] / norm, z = q[3] / norm;
  qn[0] = w, qn[1] = x, qn[2] = y, qn[3] = z;
  R[0] = 1 - 2 * (y * y + z * z), R[1] = 2 * (x * y - w * z), R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z), R[4] = 1 - 2 * (x * x + z * z), R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y), R[7] = 2 * (y * z + w * x), R[8] = 1 - 2 * (x * x + y * y);
}

// Everything one Gaussian's projection needs, kept for the backward pass.
template <typename S>
struct Proj {
  S pc[3], z, inv_z, tx, ty;
  bool clamp_x, clamp_y, in_range;
  S R[9], qn[4], qnorm, M[9], Sig[9], T[6], a, b, c, det;
};

template <typename S>
void project_one(const S* mean, const S* quat, const S* scale, const S* Rcw, const S* tcw,
                 const Intrinsics& in, Proj<S>& p) {
  for (int r = 0; r < 3; ++r)
    p.pc[r] = Rcw[3 * r] * mean[0] + Rcw[3 * r + 1] * mean[1] + Rcw[3 * r + 2] * mean[2]
              + tcw[r];
  p.in_range = p.pc[2] > S(in.near) && p.pc[2] < S(in.far);
  p.z = p.in_range ? p.pc[2] : S(1);  // harmless depth for culled Gaussians, as torch
  p.inv_z = S(1) / p.z;
  const S rx = p.pc[0] / p.z, ry = p.pc[1] / p.z;
  const S lx = S(in.lim_x), ly = S(in.lim_y);
  p.clamp_x = rx < -lx || rx > lx;
  p.clamp_y = ry < -ly || ry > ly;
  p.tx = std::min(std::max(rx, -lx), lx) * p.z;
  p.ty = std::min(std::max(ry, -ly), ly) * p.z;
  quat_to_rotmat(quat, p.R, p.qn, p.qnorm);
  for (int r = 0; r < 3; ++r)
    for (int col = 0; col < 3; ++col) p.M[3 * r + col] = p.R[3 * r + col] * scale[col];
  for (int r = 0; r < 3; ++r)
    for (int col = 0; col < 3; ++col)
      p.Sig[3 * r + col] = p.M[3 * r] * p.M[3 * col] + p.M[3 * r + 1] * p.M[3 * col + 1]
                           + p.M[3 * r + 2] * p.M[3 * col + 2];
  const S fx = S(in.fx), fy = S(in.fy), iz = p.inv_z;
  const S J[6] = {fx * iz, 0, -fx * p.tx * iz * iz, 0, fy * iz, -fy * p.ty * iz * iz};
  for (int r = 0; r < 2; ++r)
    for (int col = 0; col < 3; ++col)
      p.T[3 * r + col] = J[3 * r] * Rcw[col] + J[3 * r + 1] * Rcw[3 + col]
                         + J[3 * r + 2] * Rcw[6 + col];
  S TS[6];
  for (int r = 0; r < 2; ++r)
    for (int col = 0; col < 3; ++col)
      TS[3 * r + col] = p.T[3 * r] * p.Sig[col] + p.T[3 * r + 1] * p.Sig[3 + col]
                        + p.T[3 * r + 2] * p.Sig[6 + col];
  p.a = TS[0] * p.T[0] + TS[1] * p.T[1] + TS[2] * p.T[2] + S(in.low_pass);
  p.b = TS[0] * p.T[3] + TS[1] * p.T[4] + TS[2] * p.T[5];
  p.c = TS[3] * p.T[3] + TS[4] * p.T[4] + TS[5] * p.T[5] + S(in.low_pass);
  p.det = p.a * p.c - p.b * p.b;
}

template <typename S>
void forward(int64_t n, const S* means, const S* quats, const S* scales, const S* Rcw,
             const S* tcw, const Intrinsics& in, S* means2d, S* conics, S* depths,
             int32_t* radii, int64_t* rect, int n_threads) {
  parallel_for(n, n_threads, [&](int64_t g) {
    Proj<S> p;
    project_one(means + 3 * g, quats + 4 * g, scales + 3 * g, Rcw, tcw, in, p);
    const S u = S(in.fx) * p.pc[0] * p.inv_z + S(in.cx);
    const S v = S(in.fy) * p.pc[1] * p.inv_z + S(in.cy);
    means2d[2 * g] = u;
    means2d[2 * g + 1] = v;
    depths[g] = p.z;
    const bool ok = p.in_range && p.det > 0;
    const S det = ok ? p.det : S(1);
    conics[3 * g] = p.c / det;
    conics[3 * g + 1] = -p.b / det;
    conics[3 * g + 2] = p.a / det;
    S radius = 0;
    if (ok) {
      const S mid = S(0.5) * (p.a + p.c);
      const S lam = mid + std::sqrt(std::max(mid * mid - det, S(0.1)));
      radius = std::ceil(S(3) * std::sqrt(lam));
    }
    const S ts = S(in.tile);
    auto clampf = [](S x, int64_t hi) {
      return static_cast<int64_t>(std::min(std::max(x, S(0)), S(hi)));
    };
    int64_t r4[4] = {clampf(std::floor((u - radius) / ts), in.tiles_x),
                     clampf(std::floor((v - radius) / ts), in.tiles_y),
                     clampf(std::floor((u + radius + ts - 1) / ts), in.tiles_x),
                     clampf(std::floor((v + radius + ts - 1) / ts), in.tiles_y)};
    const bool touches = ok && r4[2] > r4[0] && r4[3] > r4[1];
    radii[g] = touches ? static_cast<int32_t>(radius) : 0;
    for (int k = 0; k < 4; ++k) rect[4 * g + k] = touches ? r4[k] : 0;
  });
}

template <typename S>
void backward(int64_t n, const S* means, const S* quats, const S* scales, const S* Rcw,
              const S* tcw, const Intrinsics& in, const S* dl_means2d, const S* dl_conics,
              const S* dl_depths, S* g_means, S* g_quats, S* g_scales, int n_threads) {
  parallel_for(n, n_threads, [&](int64_t g) {
    Proj<S> p;
    project_one(means + 3 * g, quats + 4 * g, scales + 3 * g, Rcw, tcw, in, p);
    for (int k = 0; k < 3; ++k) g_means[3 * g + k] = g_scales[3 * g + k] = 0;
    for (int k = 0; k < 4; ++k) g_quats[4 * g + k] = 0;
    // Culled: zero gradients. Torch's where() only stops the gradient through z; its
    // harmless-depth arithmetic still passes one through x and y (means2d = fx x + cx).
    // The two agree because a culled Gaussian has radii = 0, is in no tile, and so never
    // gets an upstream gradient from the rasteriser.
    if (!p.in_range) return;
    const S fx = S(in.fx), fy = S(in.fy), iz = p.inv_z;
    S dpc[3] = {0, 0, 0};
    // means2d = (fx x / z + cx, fy y / z + cy); depth = z.
    const S du = dl_means2d[2 * g], dv = dl_means2d[2 * g + 1];
    dpc[0] += du * fx * iz;
    dpc[1] += dv * fy * iz;
    dpc[2] += -(du * fx * p.pc[0] + dv * fy * p.pc[1]) * iz * iz + dl_depths[g];
    if (p.det > 0) {
      // conic = (c, -b, a) / det  ->  dL/d(a, b, c).
      const S D = p.det, A = p.a, B = p.b, C = p.c, iD2 = S(1) / (D * D);
      const S g0 = dl_conics[3 * g], g1 = dl_conics[3 * g + 1], g2 = dl_conics[3 * g + 2];
      const S dA = (-C * C * g0 + B * C * g1 - B * B * g2) * iD2;
      const S dB = (2 * B * C * g0 - (D + 2 * B * B) * g1 + 2 * A * B * g2) * iD2;
      const S dC = (-B * B * g0 + A * B * g1 - A * A * g2) * iD2;
      const S G[4] = {dA, dB / 2, dB / 2, dC};  // dL/dcov, symmetric
      // cov = T Sigma T^T: dL/dT = 2 G T Sigma, dL/dSigma = T^T G T.
      S GT[6];
      for (int r = 0; r < 2; ++r)
        for (int col = 0; col < 3; ++col)
          GT[3 * r + col] = G[2 * r] * p.T[col] + G[2 * r + 1] * p.T[3 + col];
      S dT[6];
      for (int r = 0; r < 2; ++r)
        for (int col = 0; col < 3; ++col)
          dT[3 * r + col] = 2 * (GT[3 * r] * p.Sig[col] + GT[3 * r + 1] * p.Sig[3 + col]
                                 + GT[3 * r + 2] * p.Sig[6 + col]);
      S dSig[9];
      for (int r = 0; r < 3; ++r)
        for (int col = 0; col < 3; ++col)
          dSig[3 * r + col] = p.T[r] * GT[col] + p.T[3 + r] * GT[3 + col];
      // Sigma = M M^T: dL/dM = 2 dL/dSigma M; M = R diag(s).
      S dR[9];
      for (int r = 0; r < 3; ++r)
        for (int col = 0; col < 3; ++col) {
          const S dM = 2 * (dSig[3 * r] * p.M[col] + dSig[3 * r + 1] * p.M[3 + col]
                            + dSig[3 * r + 2] * p.M[6 + col]);
          g_scales[3 * g + col] += dM * p.R[3 * r + col];
          dR[3 * r + col] = dM * scales[3 * g + col];
        }
      const S w = p.qn[0], x = p.qn[1], y = p.qn[2], z = p.qn[3];
      const S dq[4] = {
          2 * (-z * dR[1] + y * dR[2] + z * dR[3] - x * dR[5] - y * dR[6] + x * dR[7]),
          2 * (y * dR[1] + z * dR[2] + y * dR[3] - 2 * x * dR[4] - w * dR[5] + z * dR[6]
               + w * dR[7] - 2 * x * dR[8]),
          2 * (-2 * y * dR[0] + x * dR[1] + w * dR[2] + x * dR[3] + z * dR[5] - w * dR[6]
               + z * dR[7] - 2 * y * dR[8]),
          2 * (-2 * z * dR[0] - w * dR[1] + x * dR[2] + w * dR[3] - 2 * z * dR[4] + y * dR[5]
               + x * dR[6] + y * dR[7])};
      const S dot = w * dq[0] + x * dq[1] + y * dq[2] + z * dq[3];
      for (int k = 0; k < 4; ++k) g_quats[4 * g + k] = (dq[k] - p.qn[k] * dot) / p.qnorm;
      // T = J W: dL/dJ = dL/dT W^T; J00 = fx/z, J02 = -fx tx/z^2, J11 = fy/z,
      // J12 = -fy ty/z^2, with tx = x (or +-lim z when clamped, then tx/z^2 = +-lim/z).
      S dJ[6];
      for (int r = 0; r < 2; ++r)
        for (int col = 0; col < 3; ++col)
          dJ[3 * r + col] = dT[3 * r] * Rcw[3 * col] + dT[3 * r + 1] * Rcw[3 * col + 1]
                            + dT[3 * r + 2] * Rcw[3 * col + 2];
      dpc[2] += -(dJ[0] * fx + dJ[4] * fy) * iz * iz;
      if (p.clamp_x) {
        dpc[2] += dJ[2] * fx * p.tx * iz * iz * iz;  // J02 = -fx (tx / z) / z, tx / z const
      } else {
        dpc[0] += -dJ[2] * fx * iz * iz;
        dpc[2] += dJ[2] * 2 * fx * p.tx * iz * iz * iz;
      }
      if (p.clamp_y) {
        dpc[2] += dJ[5] * fy * p.ty * iz * iz * iz;
      } else {
        dpc[1] += -dJ[5] * fy * iz * iz;
        dpc[2] += dJ[5] * 2 * fy * p.ty * iz * iz * iz;
      }
    }
    // p_c = R_cw p + t_cw.
    for (int k = 0; k < 3; ++k)
      g_means[3 * g + k] = Rcw[k] * dpc[0] + Rcw[3 + k] * dpc[1] + Rcw[6 + k] * dpc[2];
  });
}

Intrinsics make_intrinsics(const double* k, const int64_t* dims) {
  // k = fx, fy, cx, cy, near, far, dilation (px^2); dims = width, height, tile.
  Intrinsics in;
  in.fx = k[0], in.fy = k[1], in.cx = k[2], in.cy = k[3], in.near = k[4], in.far = k[5];
  in.low_pass = k[6];
  in.lim_x = kGuardBand * 0.5 * double(dims[0]) / in.fx;
  in.lim_y = kGuardBand * 0.5 * double(dims[1]) / in.fy;
  in.tile = dims[2];
  in.tiles_x = (dims[0] + in.tile - 1) / in.tile;
  in.tiles_y = (dims[1] + in.tile - 1) / in.tile;
  return in;
}

}  // namespace

#define MMD_EXPORT(S, SUFFIX)                                                               \
  extern "C" void project_forward_##SUFFIX(                                                \
      int64_t n, const S* means, const S* quats, const S* scales, const S* Rcw,            \
      const S* tcw, const double* k, const int64_t* dims, S* means2d, S* conics,           \
      S* depths, int32_t* radii, int64_t* rect, int n_threads) {                           \
    forward<S>(n, means, quats, scales, Rcw, tcw, make_intrinsics(k, dims), means2d,       \
               conics, depths, radii, rect, n_threads);                                    \
  }                                                                                        \
  extern "C" void project_backward_##SUFFIX(                                               \
      int64_t n, const S* means, const S* quats, const S* scales, const S* Rcw,            \
      const S* tcw, const double* k, const int64_t* dims, const S* dl_means2d,             \
      const S* dl_conics, const S* dl_depths, S* g_means, S* g_quats, S* g_scales,         \
      int n_threads) {                                                                     \
    backward<S>(n, means, quats, scales, Rcw, tcw, make_intrinsics(k, dims), dl_means2d,   \
                dl_conics, dl_depths, g_means, g_quats, g_scales, n_threads);              \
  }

MMD_EXPORT(float, f32)
MMD_EXPORT(double, f64)
