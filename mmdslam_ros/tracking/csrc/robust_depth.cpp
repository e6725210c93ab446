// Keypoint depth from its neighbourhood, refused across a depth edge (features.robust_depth
// is the numpy reference): the median of the valid pixels of the (2r+1)^2 window, 0 when
// fewer than half are valid or (max - min) exceeds max_jump x median. C ABI.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

extern "C" {

// depth [H, W] float32 metres (0 = invalid), uv [N, 2]; writes out [N] float64.
void robust_depth(int64_t H, int64_t W, const float* depth, int64_t N, const double* uv,
                  int64_t radius, double max_jump, double* out) {
    const int64_t size = (2 * radius + 1) * (2 * radius + 1);
    std::vector<double> vals(size);
    for (int64_t i = 0; i < N; ++i) {
        out[i] = 0.0;
        if (!(std::isfinite(uv[2 * i]) && std::isfinite(uv[2 * i + 1]))) continue;
        // np.rint rounds half to even, as nearbyint in the default rounding mode.
        const int64_t u = int64_t(std::nearbyint(uv[2 * i]));
        const int64_t v = int64_t(std::nearbyint(uv[2 * i + 1]));
        int64_t n = 0;
        for (int64_t y = v - radius; y <= v + radius; ++y) {
            if (y < 0 || y >= H) continue;
            for (int64_t x = u - radius; x <= u + radius; ++x) {
                if (x < 0 || x >= W) continue;
                const double d = depth[y * W + x];
                if (d > 0) vals[n++] = d;
            }
        }
        if (2 * n < size) continue;
        // The order statistics a full sort would give: min, max and the middle one or two.
        double lo = vals[0], hi = vals[0];
        for (int64_t a = 1; a < n; ++a) {
            lo = std::min(lo, vals[a]);
            hi = std::max(hi, vals[a]);
        }
        const int64_t last = n - 1, k1 = last / 2, k2 = (last + 1) / 2;
        std::nth_element(vals.begin(), vals.begin() + k1, vals.begin() + n);
        const double m1 = vals[k1];
        const double m2 = k2 == k1 ? m1 : *std::min_element(vals.begin() + k1 + 1,
                                                             vals.begin() + n);
        const double med = 0.5 * (m1 + m2);
        if (hi - lo <= max_jump * med) out[i] = med;
    }
}

}  // extern "C"
