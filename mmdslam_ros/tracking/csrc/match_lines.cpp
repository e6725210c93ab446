// Matching of predicted map-line segments to detected segments (paper §III-A), as
// `matching.line_candidates` + `matching.match_lines` do in numpy (the reference): a
// candidate is nearly parallel to the prediction, its midpoint near the predicted infinite
// line and overlapping it along the line; among the candidates the best LBD Hamming
// distance is accepted if within max_hamming and below ratio x the second best. C ABI.
#include <cmath>
#include <cstdint>
#include <cstring>

namespace {

inline int64_t hamming32(const uint8_t* a, const uint8_t* b) {
    int64_t s = 0;
    for (int w = 0; w < 4; ++w) {
        uint64_t x, y;
        std::memcpy(&x, a + 8 * w, 8);
        std::memcpy(&y, b + 8 * w, 8);
        s += __builtin_popcountll(x ^ y);
    }
    return s;
}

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

// seg_pred [L, 4], desc_map [L, 32]; seg_feat [M, 4], desc_feat [M, 32].
// geo [L, M] uint8 out (may be null): the geometric candidates. Writes the accepted
// matches (map index, segment index, distance) to out_q, out_t, out_d ([L] each) and
// returns how many.
int64_t match_lines(int64_t L, const double* seg_pred, const uint8_t* desc_map, int64_t M,
                    const double* seg_feat, const uint8_t* desc_feat, double max_angle_rad,
                    double max_dist, int64_t max_hamming, double ratio, uint8_t* geo,
                    int64_t* out_q, int64_t* out_t, int64_t* out_d) {
    const int64_t NONE = int64_t(1) << 20;
    const double pi = 3.141592653589793;
    int64_t n_out = 0;
    for (int64_t l = 0; l < L; ++l) {
        const double* sp = seg_pred + 4 * l;
        const double dx = sp[2] - sp[0], dy = sp[3] - sp[1];
        const double ang_p = std::atan2(dy, dx);
        double length = std::sqrt(dx * dx + dy * dy);
        if (length < 1e-9) length = 1e-9;
        const double nx = -dy / length, ny = dx / length, ux = dx / length, uy = dy / length;
        int64_t best = NONE, second = NONE, best_at = -1;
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
            if (geo) geo[l * M + m] = ok;
            if (!ok) continue;
            const int64_t h = hamming32(desc_map + 32 * l, desc_feat + 32 * m);
            if (h < best) {
                second = best;
                best = h;
                best_at = m;
            } else if (h < second) {
                second = h;
            }
        }
        if (best <= max_hamming && (second >= NONE || double(best) < ratio * double(second))) {
            out_q[n_out] = l;
            out_t[n_out] = best_at;
            out_d[n_out] = best;
            ++n_out;
        }
    }
    return n_out;
}

}  // extern "C"
