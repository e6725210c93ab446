// Normal equations of bundle adjustment (paper eq. 8) from per-observation Jacobians, and
// the Schur complement of the landmarks, as plain loops over observations.
//
// The numpy reference is `optimizer._BAProblem.normal_equations` and `_Coupling`: the same
// sums in the same observation order; tiny per-observation products (6x3, 6x6) are what
// numpy's batched matmul is slowest at. C ABI, row-major float64 / int64 arrays.
#include <cstdint>

// One block's terms with the residual rows M and landmark dimension D (0: none) known at
// compile time, so the small products unroll; see ne_accumulate.
template <int M, int D>
static void accumulate_fixed(int64_t n, const double* r, const double* Jp, const double* Jl,
                             const double* w, const int64_t* kp, const int64_t* kl,
                             double* Hpp, double* gp, double* Hll, double* gl, double* B) {
    double JpW[6 * M], JlW[(D > 0 ? D : 1) * M];  // weighted transposes [6, M], [D, M]
    for (int64_t o = 0; o < n; ++o) {
        const double wo = w[o];
        if (wo == 0.0) continue;
        const double* ro = r + o * M;
        const double* Jpo = Jp + o * M * 6;
        const int64_t p = kp[o];
        for (int i = 0; i < 6; ++i)
            for (int k = 0; k < M; ++k) JpW[i * M + k] = Jpo[k * 6 + i] * wo;
        if (p >= 0) {
            double* H = Hpp + p * 36;
            double* g = gp + p * 6;
            for (int i = 0; i < 6; ++i) {
                for (int j = 0; j < 6; ++j) {
                    double s = 0.0;
                    for (int k = 0; k < M; ++k) s += JpW[i * M + k] * Jpo[k * 6 + j];
                    H[i * 6 + j] += s;
                }
                double s = 0.0;
                for (int k = 0; k < M; ++k) s += JpW[i * M + k] * ro[k];
                g[i] += s;
            }
        }
        if (D == 0) continue;
        const int64_t l = kl[o];
        if (l < 0) continue;
        const double* Jlo = Jl + o * M * D;
        for (int i = 0; i < D; ++i)
            for (int k = 0; k < M; ++k) JlW[i * M + k] = Jlo[k * D + i] * wo;
        double* H = Hll + l * D * D;
        double* g = gl + l * D;
        for (int i = 0; i < D; ++i) {
            for (int j = 0; j < D; ++j) {
                double s = 0.0;
                for (int k = 0; k < M; ++k) s += JlW[i * M + k] * Jlo[k * D + j];
                H[i * D + j] += s;
            }
            double s = 0.0;
            for (int k = 0; k < M; ++k) s += JlW[i * M + k] * ro[k];
            g[i] += s;
        }
        if (p < 0) continue;
        double* Bo = B + o * 6 * D;
        for (int i = 0; i < 6; ++i)
            for (int j = 0; j < D; ++j) {
                double s = 0.0;
                for (int k = 0; k < M; ++k) s += JpW[i * M + k] * Jlo[k * D + j];
                Bo[i * D + j] = s;
            }
    }
}

extern "C" {

// Add one residual block's terms to the normal equations.
//   r [n, m], Jp [n, m, 6], Jl [n, m, d] (d = 0: no landmarks), w [n] weights (0 = unused);
//   kp [n] free pose index or -1, kl [n] free landmark index or -1 (unused when d = 0).
// Adds to Hpp [Kf, 6, 6], gp [Kf, 6], Hll [Lf, d, d], gl [Lf, d]; writes
// B [n, 6, d] = Jpᵀ w Jl for the observations with both free (others untouched).
// m is 1..3 and d one of 0, 3, 6; returns 1 for other sizes.
int ne_accumulate(int64_t n, int64_t m, int64_t d, const double* r, const double* Jp,
                  const double* Jl, const double* w, const int64_t* kp, const int64_t* kl,
                  double* Hpp, double* gp, double* Hll, double* gl, double* B) {
#define NE_CASE(MM, DD)                                                               \
    if (m == MM && d == DD) {                                                         \
        accumulate_fixed<MM, DD>(n, r, Jp, Jl, w, kp, kl, Hpp, gp, Hll, gl, B);       \
        return 0;                                                                     \
    }
    NE_CASE(1, 0) NE_CASE(2, 0) NE_CASE(3, 0)
    NE_CASE(1, 3) NE_CASE(2, 3) NE_CASE(3, 3)
    NE_CASE(1, 6) NE_CASE(2, 6) NE_CASE(3, 6)
#undef NE_CASE
    return 1;
}

}  // extern "C"

// One landmark dimension D at compile time: the 6xD products unroll.
template <int D>
static void schur_fixed(int64_t Lf, int64_t Kf, const double* B, const int64_t* kp,
                        const int64_t* start, const int64_t* obs, const double* Hinv,
                        const double* gl, double* S, double* b, double* Y) {
    const int64_t n6 = 6 * Kf;
    for (int64_t l = 0; l < Lf; ++l) {
        const double* Hi = Hinv + l * D * D;
        const double* g = gl + l * D;
        for (int64_t a = start[l]; a < start[l + 1]; ++a) {
            const int64_t o = obs[a];
            const double* Bo = B + o * 6 * D;
            double* Yo = Y + o * 6 * D;
            for (int i = 0; i < 6; ++i)
                for (int j = 0; j < D; ++j) {
                    double s = 0.0;
                    for (int k = 0; k < D; ++k) s += Bo[i * D + k] * Hi[k * D + j];
                    Yo[i * D + j] = s;
                }
            double* bp = b + kp[o] * 6;
            for (int i = 0; i < 6; ++i) {
                double s = 0.0;
                for (int k = 0; k < D; ++k) s += Yo[i * D + k] * g[k];
                bp[i] += s;
            }
        }
        // S is symmetric: each unordered pair (o, o') is computed once and written to both
        // (kp_o, kp_o') and its transpose; the pair (o, o) once.
        for (int64_t a = start[l]; a < start[l + 1]; ++a) {
            const int64_t o = obs[a];
            const double* Yo = Y + o * 6 * D;
            const int64_t row = kp[o] * 6;
            for (int64_t c = a; c < start[l + 1]; ++c) {
                const int64_t o2 = obs[c];
                const double* B2 = B + o2 * 6 * D;
                const int64_t col = kp[o2] * 6;
                double blk[36];
                for (int i = 0; i < 6; ++i)
                    for (int j = 0; j < 6; ++j) {
                        double s = 0.0;
                        for (int k = 0; k < D; ++k) s += Yo[i * D + k] * B2[j * D + k];
                        blk[i * 6 + j] = s;
                    }
                double* Sblk = S + row * n6 + col;
                for (int i = 0; i < 6; ++i)
                    for (int j = 0; j < 6; ++j) Sblk[i * n6 + j] -= blk[i * 6 + j];
                if (c == a) continue;
                double* St = S + col * n6 + row;
                for (int i = 0; i < 6; ++i)
                    for (int j = 0; j < 6; ++j) St[j * n6 + i] -= blk[i * 6 + j];
            }
        }
    }
}

extern "C" {

// Subtract the landmarks' Schur terms from the reduced camera system.
//   B [n, 6, d] coupling blocks of observations at free poses kp [n] and free landmarks;
//   start [Lf + 1], obs [n]: the observations of landmark l are obs[start[l]:start[l+1]];
//   Hinv [Lf, d, d] inverse damped landmark blocks, gl [Lf, d]; Y [n, 6, d] scratch.
// S [6 Kf, 6 Kf] -= sum over landmarks, pairs (o, o') of B_o Hinv B_o'ᵀ;
// b [6 Kf] += sum over observations of B_o Hinv g_l. d is 3 (points) or 6 (lines).
int ne_schur(int64_t Lf, int64_t d, int64_t Kf, const double* B, const int64_t* kp,
             const int64_t* start, const int64_t* obs, const double* Hinv, const double* gl,
             double* S, double* b, double* Y) {
    if (d == 3) {
        schur_fixed<3>(Lf, Kf, B, kp, start, obs, Hinv, gl, S, b, Y);
    } else if (d == 6) {
        schur_fixed<6>(Lf, Kf, B, kp, start, obs, Hinv, gl, S, b, Y);
    } else {
        return 1;
    }
    return 0;
}

}  // extern "C"
