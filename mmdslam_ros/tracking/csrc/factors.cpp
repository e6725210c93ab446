// Point and line residuals with analytic Jacobians (paper eqs. 1-6), the same arithmetic as
// `factors.py` (its numpy functions are the reference): left perturbation of T_cw, NaN rows
// for a point behind the camera, unweighted residuals. Every function takes the poses
// [K, 4, 4] with one index per observation and the landmarks [L, d] with one index per
// observation, so a pose-only fit and BA share them. C ABI, row-major float64 / int64.
#include <cmath>
#include <cstdint>
#include <limits>

namespace {

const double kNaN = std::numeric_limits<double>::quiet_NaN();

struct Camera {
    const double* T;  // [4, 4]
    void to_camera(const double* X, double* Xc) const {
        for (int i = 0; i < 3; ++i)
            Xc[i] = T[4 * i] * X[0] + T[4 * i + 1] * X[1] + T[4 * i + 2] * X[2] + T[4 * i + 3];
    }
    // out [3] = J_X [3] @ R
    void chain(const double* JX, double* out) const {
        for (int j = 0; j < 3; ++j)
            out[j] = JX[0] * T[j] + JX[1] * T[4 + j] + JX[2] * T[8 + j];
    }
};

inline double inverse_depth(double z) { return z > 0 ? 1.0 / z : kNaN; }

// J_pose row [6] from J_X row [3] at X_c: [J_X | X_c x J_X].
inline void pose_row(const double* a, const double* X, double* J) {
    J[0] = a[0];
    J[1] = a[1];
    J[2] = a[2];
    J[3] = X[1] * a[2] - X[2] * a[1];
    J[4] = X[2] * a[0] - X[0] * a[2];
    J[5] = X[0] * a[1] - X[1] * a[0];
}

inline void cross(const double* a, const double* b, double* out) {
    out[0] = a[1] * b[2] - a[2] * b[1];
    out[1] = a[2] * b[0] - a[0] * b[2];
    out[2] = a[0] * b[1] - a[1] * b[0];
}

}  // namespace

extern "C" {

// Eq. 1 (rgbd = 0: obs [n, 2] = uv) or eq. 2 (rgbd = 1: obs [n, 3] = [u, v, u - bf/d]).
// With row_scale [n] (eq. 2 only) the third row is whitened as (r2 - r0) * row_scale.
// Writes r [n, m], J_pose [n, m, 6], J_P [n, m, 3] (J_P may be null).
void factor_point(int64_t n, int rgbd, const double* poses, const int64_t* pose_idx,
                  const double* P, const int64_t* lm_idx, const double* obs, double fx,
                  double fy, double cx, double cy, double bf, const double* row_scale,
                  double* r, double* J_pose, double* J_P) {
    const int m = rgbd ? 3 : 2;
    for (int64_t o = 0; o < n; ++o) {
        const Camera cam{poses + 16 * pose_idx[o]};
        const double* X = P + 3 * (lm_idx ? lm_idx[o] : o);
        double Xc[3];
        cam.to_camera(X, Xc);
        const double iz = inverse_depth(Xc[2]);
        const double u = fx * Xc[0] * iz + cx, v = fy * Xc[1] * iz + cy;
        const double* ob = obs + m * o;
        double JX[3][3] = {{-fx * iz, -0.0, -(-fx * Xc[0] * iz * iz)},
                           {-0.0, -fy * iz, -(-fy * Xc[1] * iz * iz)},
                           {0.0, 0.0, 0.0}};
        double* ro = r + m * o;
        ro[0] = ob[0] - u;
        ro[1] = ob[1] - v;
        if (rgbd) {
            ro[2] = ob[2] - (u - bf * iz);
            JX[2][0] = JX[0][0];
            JX[2][1] = JX[0][1];
            JX[2][2] = JX[0][2] - bf * iz * iz;
        }
        double* Jp = J_pose + 6 * m * o;
        double* Jl = J_P ? J_P + 3 * m * o : nullptr;
        for (int k = 0; k < m; ++k) {
            pose_row(JX[k], Xc, Jp + 6 * k);
            if (Jl) cam.chain(JX[k], Jl + 3 * k);
        }
        if (rgbd && row_scale) {
            const double s = row_scale[o];
            ro[2] = (ro[2] - ro[0]) * s;
            for (int j = 0; j < 6; ++j) Jp[12 + j] = (Jp[12 + j] - Jp[j]) * s;
            if (Jl)
                for (int j = 0; j < 3; ++j) Jl[6 + j] = (Jl[6 + j] - Jl[j]) * s;
        }
    }
}

// Eq. 3: lines [n, 3] observed image lines; landmarks L [., 6] = [P, Q].
// Writes r [n, 2], J_pose [n, 2, 6], J_L [n, 2, 6] (may be null; row 0 in P, row 1 in Q).
void factor_line_2d(int64_t n, const double* poses, const int64_t* pose_idx, const double* L,
                    const int64_t* lm_idx, const double* lines, double fx, double fy,
                    double cx, double cy, double* r, double* J_pose, double* J_L) {
    for (int64_t o = 0; o < n; ++o) {
        const Camera cam{poses + 16 * pose_idx[o]};
        const double* PQ = L + 6 * (lm_idx ? lm_idx[o] : o);
        const double* l = lines + 3 * o;
        if (J_L)
            for (int j = 0; j < 12; ++j) J_L[12 * o + j] = 0.0;
        for (int row = 0; row < 2; ++row) {
            double Xc[3];
            cam.to_camera(PQ + 3 * row, Xc);
            const double iz = inverse_depth(Xc[2]);
            const double u = fx * Xc[0] * iz + cx, v = fy * Xc[1] * iz + cy;
            r[2 * o + row] = l[0] * u + l[1] * v + l[2];
            const double JX[3] = {l[0] * (fx * iz) + l[1] * 0.0, l[0] * 0.0 + l[1] * (fy * iz),
                                  l[0] * (-fx * Xc[0] * iz * iz) + l[1] * (-fy * Xc[1] * iz * iz)};
            pose_row(JX, Xc, J_pose + 12 * o + 6 * row);
            if (J_L) cam.chain(JX, J_L + 12 * o + 6 * row + 3 * row);
        }
    }
}

// Eqs. 4-6: Bp, Bq [n, 3] back-projected observed endpoints (camera frame), weight omega,
// smoothing eps. Writes r [n, 2], J_pose [n, 2, 6], J_L [n, 2, 6] (may be null).
// Returns the first observation with a degenerate segment plus one, 0 if none.
int64_t factor_line_3d(int64_t n, const double* poses, const int64_t* pose_idx,
                       const double* L, const int64_t* lm_idx, const double* Bp,
                       const double* Bq, double omega, double eps, double* r, double* J_pose,
                       double* J_L) {
    const double tiny = 1e-12;
    for (int64_t o = 0; o < n; ++o) {
        const double* bp = Bp + 3 * o;
        const double* bq = Bq + 3 * o;
        const double seg[3] = {bq[0] - bp[0], bq[1] - bp[1], bq[2] - bp[2]};
        const double seg_len = std::sqrt(seg[0] * seg[0] + seg[1] * seg[1] + seg[2] * seg[2]);
        if (seg_len < tiny) return o + 1;
    }
    for (int64_t o = 0; o < n; ++o) {
        const Camera cam{poses + 16 * pose_idx[o]};
        const double* PQ = L + 6 * (lm_idx ? lm_idx[o] : o);
        const double* bp = Bp + 3 * o;
        const double* bq = Bq + 3 * o;
        const double seg[3] = {bq[0] - bp[0], bq[1] - bp[1], bq[2] - bp[2]};
        const double seg_len = std::sqrt(seg[0] * seg[0] + seg[1] * seg[1] + seg[2] * seg[2]);
        if (J_L)
            for (int j = 0; j < 12; ++j) J_L[12 * o + j] = 0.0;
        for (int row = 0; row < 2; ++row) {
            const double* BX = row == 0 ? bp : bq;
            double Xc[3];
            cam.to_camera(PQ + 3 * row, Xc);
            const double a[3] = {Xc[0] - bp[0], Xc[1] - bp[1], Xc[2] - bp[2]};
            const double b[3] = {Xc[0] - bq[0], Xc[1] - bq[1], Xc[2] - bq[2]};
            double c[3];
            cross(a, b, c);
            for (int k = 0; k < 3; ++k) c[k] /= seg_len;
            const double root_l = std::sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2] + eps * eps);
            const double e[3] = {Xc[0] - BX[0], Xc[1] - BX[1], Xc[2] - BX[2]};
            const double root_e = std::sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2] + eps * eps);
            r[2 * o + row] = (root_l - eps) + omega * (root_e - eps);
            const double dl = root_l > tiny ? root_l : tiny, de = root_e > tiny ? root_e : tiny;
            const double gl[3] = {c[0] / dl, c[1] / dl, c[2] / dl};
            double gx[3];
            cross(gl, seg, gx);
            double JX[3];
            for (int k = 0; k < 3; ++k) JX[k] = gx[k] / seg_len + omega * (e[k] / de);
            pose_row(JX, Xc, J_pose + 12 * o + 6 * row);
            if (J_L) cam.chain(JX, J_L + 12 * o + 6 * row + 3 * row);
        }
    }
    return 0;
}

}  // extern "C"
