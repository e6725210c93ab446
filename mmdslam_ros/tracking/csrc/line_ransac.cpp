// RANSAC of 3D lines through the depth samples of 2D segments (features.py,
// `_ransac_inliers` is the numpy reference): per segment, each hypothesis is the line
// through two samples; a sample is an inlier when its squared distance to the line is
// below (tol z)^2; the hypothesis with most inliers (the first of equals) wins. The
// distances use the reference's expansion |X|^2 - 2 A.X + |A|^2 - ((X - A).u)^2. C ABI.
#include <cmath>
#include <cstdint>

namespace {

// Count the inliers of the line through samples a, b (0 if it is not usable); mark them
// in `mark` [S] when given.
int64_t hypothesis(const double* X, const uint8_t* valid, const double* z, int64_t S,
                   int64_t a, int64_t b, double tol, uint8_t* mark) {
    const double* A = X + 3 * a;
    const double* B = X + 3 * b;
    const double d[3] = {B[0] - A[0], B[1] - A[1], B[2] - A[2]};
    const double len = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
    const bool ok = valid[a] && valid[b] && len > 1e-3;
    if (!ok) {
        if (mark)
            for (int64_t s = 0; s < S; ++s) mark[s] = 0;
        return 0;
    }
    const double u[3] = {d[0] / len, d[1] / len, d[2] / len};  // len > 1e-3 > 1e-9
    const double Au = A[0] * u[0] + A[1] * u[1] + A[2] * u[2];
    const double AA = A[0] * A[0] + A[1] * A[1] + A[2] * A[2];
    int64_t count = 0;
    for (int64_t s = 0; s < S; ++s) {
        const double* Xs = X + 3 * s;
        const double along = (u[0] * Xs[0] + u[1] * Xs[1] + u[2] * Xs[2]) - Au;
        const double XX = Xs[0] * Xs[0] + Xs[1] * Xs[1] + Xs[2] * Xs[2];
        const double AX = A[0] * Xs[0] + A[1] * Xs[1] + A[2] * Xs[2];
        const double dist2 = (XX - 2.0 * AX + AA) - along * along;
        const double thr = tol * (z[s] > 1e-3 ? z[s] : 1e-3);
        const bool in = valid[s] && dist2 < thr * thr;
        count += in;
        if (mark) mark[s] = in;
    }
    return count;
}

}  // namespace

extern "C" {

// X [M, S, 3], valid [M, S] uint8, z [M, S]; hypotheses i, j [M, H] sample indices.
// Writes inliers [M, S] uint8 of each segment's best hypothesis.
void line_ransac(int64_t M, int64_t S, int64_t H, const double* X, const uint8_t* valid,
                 const double* z, const int64_t* hi, const int64_t* hj, double tol,
                 uint8_t* inliers) {
    for (int64_t m = 0; m < M; ++m) {
        const double* Xm = X + m * S * 3;
        const uint8_t* vm = valid + m * S;
        const double* zm = z + m * S;
        int64_t best_count = -1, best_h = 0;
        for (int64_t h = 0; h < H; ++h) {
            const int64_t count = hypothesis(Xm, vm, zm, S, hi[m * H + h], hj[m * H + h], tol,
                                             nullptr);
            if (count > best_count) {
                best_count = count;
                best_h = h;
            }
        }
        hypothesis(Xm, vm, zm, S, hi[m * H + best_h], hj[m * H + best_h], tol,
                   inliers + m * S);
    }
}

}  // extern "C"
