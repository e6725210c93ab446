// Matching of predicted map-line segments to detected segments (paper §III-A), as
// `matching.line_candidates` + `matching.match_lines` do in numpy (the reference): a
// candidate is nearly parallel to the prediction, its midpoint near the predicted infinite
// line and overlapping it along the line; among the candidates the best LBD Hamming
// distance is accepted if within max_hamming and below ratio x the second best. C ABI.
#include <cmath>
#include <cstdint>

#include "binary_match.h"

namespace {

// numpy's floored remainder (npy_divmod): fmod, moved into the divisor's sign.
inline double floored_mod(double a, double b) {
    double mod = std::fmod(a, b);
    if (mod != 0.0) {
        if ((b < 0) != (mod < 0)) mod += b;
    } else {
        mod = std::copysign(0.0, b);
    }
    return mod;
}

}  // namespace

extern "C" {

// seg_pred [L, 4], desc_map [L, 32]; seg_feat [M, 4], desc_feat [M, 32]. Writes the
// accepted matches (map index, segment index, distance) to out_q, out_t, out_d ([L] each)
// and returns how many.
int64_t match_lines(int64_t L, const double* seg_pred, const uint8_t* desc_map, int64_t M,
                    const double* seg_feat, const uint8_t* desc_feat, double max_angle_rad,
                    double max_dist, int64_t max_hamming, double ratio, int64_t* out_q,
                    int64_t* out_t, int64_t* out_d) {
    const double pi = 3.141592653589793;
    int64_t n_out = 0;
    for (int64_t l = 0; l < L; ++l) {
        const double* sp = seg_pred + 4 * l;
        const double dx = sp[2] - sp[0], dy = sp[3] - sp[1];
        const double ang_p = std::atan2(dy, dx);
        double length = std::sqrt(dx * dx + dy * dy);
        if (length < 1e-9) length = 1e-9;
        const double nx = -dy / length, ny = dx / length, ux = dx / length, uy = dy / length;
        binary_match::BestTwo two;
        for (int64_t m = 0; m < M; ++m) {
            const double* sf = seg_feat + 4 * m;
            double da = ang_p - std::atan2(sf[3] - sf[1], sf[2] - sf[0]);
            da = std::fabs(floored_mod(da + pi / 2, pi) - pi / 2);
            const double mx = 0.5 * (sf[0] + sf[2]), my = 0.5 * (sf[1] + sf[3]);
            const double rx = mx - sp[0], ry = my - sp[1];
            const double perp = std::fabs(rx * nx + ry * ny);
            const double along = rx * ux + ry * uy;
            const double fx = sf[2] - sf[0], fy = sf[3] - sf[1];
            const double half_f = 0.5 * std::sqrt(fx * fx + fy * fy);
            const bool ok = da < max_angle_rad && perp < max_dist && along > -half_f &&
                            along < length + half_f;
            if (!ok) continue;
            two.add(binary_match::hamming32(desc_map + 32 * l, desc_feat + 32 * m), m);
        }
        n_out = two.emit(l, max_hamming, ratio, out_q, out_t, out_d, n_out);
    }
    return n_out;
}

}  // extern "C"
