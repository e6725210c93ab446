// The band statistics of the Line Band Descriptor (Zhang & Koch 2013) of image segments;
// `line_descriptor.band_statistics_reference` is the numpy reference. A segment's support
// region is BANDS bands of WIDTH rows parallel to it; every row is sampled once a pixel
// along the segment, at most max_samples times (nearest pixel), each sample's gradient
// split into its positive and negative parts across (d_perp) and along (d_line) it. A
// row's four sums get the global Gaussian weight of its distance to the segment; band j's
// statistics are the mean and standard deviation, over the rows of bands j-1, j, j+1 with
// the local Gaussian weight of their distance to band j's centre, of those four sums. The
// segment's direction is flipped where the gradient across its centre row points against
// d_perp, so a segment and its reverse describe alike. C ABI.
#include <algorithm>
#include <cmath>
#include <cstdint>

namespace {

typedef double v4 __attribute__((vector_size(32)));
constexpr int BANDS = 9, WIDTH = 7, ROWS = BANDS * WIDTH, HALF = ROWS / 2;

// The four sums of row offset o (pixels along d_perp = (-uy, ux)) of the segment from
// (px, py) along (ux, uy), sampled at x = (px + o nx) + t (step ux), t = 0 .. n_t - 1.
void row_sums(int64_t H, int64_t W, const int16_t* g, double px, double py,
              double ux, double uy, int64_t n_t, double step, double o, double* acc) {
    const double nx = -uy, ny = ux;
    const double x0 = px + o * nx, y0 = py + o * ny, sx = step * ux, sy = step * uy;
    const double x1 = x0 + double(n_t - 1) * sx, y1 = y0 + double(n_t - 1) * sy;
    // A row is straight: inside the image at both ends, it is inside all along.
    const bool inside = std::min(x0, x1) >= 0.0 && std::min(y0, y1) >= 0.0 &&
                        std::max(x0, x1) < double(W) - 0.5 &&
                        std::max(y0, y1) < double(H) - 0.5;
    // (a, -a, b, -b) in one vector: its positive parts are the four sums' terms. Two
    // accumulators (even and odd t) keep the adds independent.
    v4 even = {0, 0, 0, 0}, odd = {0, 0, 0, 0};
    const v4 zero = {0, 0, 0, 0};
    for (int64_t t = 0; t < n_t; ++t) {
        const double x = x0 + double(t) * sx, y = y0 + double(t) * sy;
        int64_t at;
        if (inside) {  // x, y >= 0: truncation is the floor
            at = int64_t(y + 0.5) * W + int64_t(x + 0.5);
        } else {
            const int64_t xi = int64_t(std::floor(x + 0.5)), yi = int64_t(std::floor(y + 0.5));
            if (xi < 0 || yi < 0 || xi >= W || yi >= H) continue;
            at = yi * W + xi;
        }
        const double g0 = g[2 * at], g1 = g[2 * at + 1];
        const double a = g0 * nx + g1 * ny, b = g0 * ux + g1 * uy;
        const v4 v = {a, -a, b, -b};
        const v4 pos = v > zero ? v : zero;
        if (t & 1) odd += pos; else even += pos;
    }
    const v4 total = even + odd;
    for (int k = 0; k < 4; ++k) acc[k] = total[k];
}

}  // namespace

extern "C" {

// g [H, W, 2] int16 image gradients (x, y); seg [M, 4] float64 (px, py, qx, qy); rows
// sampled at min(floor(length) + 1, max_samples) points spread evenly along the segment.
// Writes out [M, BANDS * 8] float64: per band the 4 means, then the 4 standard deviations
// (zeros for a segment shorter than a pixel).
void lbd_band_statistics(int64_t H, int64_t W, const int16_t* g, int64_t M,
                         const double* seg, int64_t max_samples, double* out) {
    const double sigma_g = 0.5 * (ROWS - 1), sigma_l = WIDTH;
    // w[j][i]: the global x local weight of row i in band j's statistics.
    double w[BANDS][ROWS];
    for (int j = 0; j < BANDS; ++j) {
        const double centre = j * WIDTH + 0.5 * (WIDTH - 1);
        for (int i = 0; i < ROWS; ++i) {
            const double o = i - HALF, r = i - centre;
            w[j][i] = std::exp(-o * o / (2.0 * sigma_g * sigma_g)) *
                      std::exp(-r * r / (2.0 * sigma_l * sigma_l));
        }
    }
    for (int64_t m = 0; m < M; ++m) {
        double* d = out + m * BANDS * 8;
        for (int k = 0; k < BANDS * 8; ++k) d[k] = 0.0;
        const double* s = seg + 4 * m;
        double px = s[0], py = s[1], ux = s[2] - s[0], uy = s[3] - s[1];
        const double length = std::sqrt(ux * ux + uy * uy);
        if (!(length >= 1.0)) continue;
        ux /= length;
        uy /= length;
        const int64_t n_t = std::max<int64_t>(2, std::min(int64_t(std::floor(length)) + 1,
                                                          max_samples));
        const double step = length / double(n_t - 1);
        double acc[ROWS][4];
        row_sums(H, W, g, px, py, ux, uy, n_t, step, 0.0, acc[HALF]);
        if (acc[HALF][0] < acc[HALF][1]) {  // orient d_perp along the centre row's gradient
            px = s[2];
            py = s[3];
            ux = -ux;
            uy = -uy;
        }
        for (int i = 0; i < ROWS; ++i)
            row_sums(H, W, g, px, py, ux, uy, n_t, step, double(i - HALF), acc[i]);
        for (int j = 0; j < BANDS; ++j) {
            const int lo = j > 0 ? (j - 1) * WIDTH : 0;
            const int hi = j < BANDS - 1 ? (j + 2) * WIDTH : ROWS;
            double mean[4] = {0, 0, 0, 0}, sq[4] = {0, 0, 0, 0};
            for (int i = lo; i < hi; ++i) {
                for (int k = 0; k < 4; ++k) {
                    const double v = w[j][i] * acc[i][k];
                    mean[k] += v;
                    sq[k] += v * v;
                }
            }
            const double n = hi - lo;
            for (int k = 0; k < 4; ++k) {
                const double mu = mean[k] / n, var = sq[k] / n - mu * mu;
                d[8 * j + k] = mu;
                d[8 * j + 4 + k] = std::sqrt(var > 0 ? var : 0.0);
            }
        }
    }
}

}  // extern "C"
