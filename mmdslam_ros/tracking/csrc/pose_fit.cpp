// Motion-only bundle adjustment of one pose against fixed points and lines (paper §III-A,
// eqs. 1-6 under Huber, with chi-square outlier rounds): `optimizer.optimize_pose` over
// the blocks of `ba_problem.refine_pose` is the numpy reference, step for step (LM with
// Nielsen's damping, the same stopping rules, rounds skipped when nothing would move).
// The residuals come from the kernels of factors.cpp. C ABI.
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

extern "C" {
void factor_point(int64_t n, int rgbd, const double* poses, const int64_t* pose_idx,
                  const double* P, const int64_t* lm_idx, const double* obs, double fx,
                  double fy, double cx, double cy, double bf, const double* row_scale,
                  double* r, double* J_pose, double* J_P);
void factor_line_2d(int64_t n, const double* poses, const int64_t* pose_idx, const double* L,
                    const int64_t* lm_idx, const double* lines, double fx, double fy,
                    double cx, double cy, double* r, double* J_pose, double* J_L);
int64_t factor_line_3d(int64_t n, const double* poses, const int64_t* pose_idx,
                       const double* L, const int64_t* lm_idx, const double* Bp,
                       const double* Bq, double omega, double eps, double* r, double* J_pose,
                       double* J_L);
}

namespace {

const double kInf = std::numeric_limits<double>::infinity();

// One residual block: kind 0 point RGB-D (a = obs [n, 3], b = row_scale), 1 point 2D
// (a = obs [n, 2]), 2 line 2D (a = line coefficients [n, 3]), 3 line 3D (a = Bp, b = Bq),
// 4 motion prior (lm = predicted T_cw [n, 16], a = inverse stds [n, 6]).
struct Block {
    int64_t kind, n;
    const double *lm, *a, *b, *info;
    double thr, delta;
    const uint8_t* active;
    int m() const { return kind == 0 ? 3 : kind == 4 ? 6 : 2; }
};

// The motion prior's residual (ba_problem.motion_prior_block): D = T T_p^-1, r =
// [t_D, vee(R_D - R_D^T) / 2] scaled by the inverse stds, Jacobian diag(scales).
void factor_prior(int64_t n, const double* T, const double* Tp, const double* scale,
                  double* r, double* J) {
    for (int64_t o = 0; o < n; ++o) {
        const double* P = Tp + 16 * o;
        const double* s = scale + 6 * o;
        double R[9], t[3];
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) {
                double v = 0.0;   // R_T R_p^T
                for (int k = 0; k < 3; ++k) v += T[i * 4 + k] * P[j * 4 + k];
                R[i * 3 + j] = v;
            }
        for (int i = 0; i < 3; ++i) {
            double v = T[i * 4 + 3];
            for (int k = 0; k < 3; ++k) v -= R[i * 3 + k] * P[k * 4 + 3];
            t[i] = v;
        }
        double* ro = r + 6 * o;
        ro[0] = s[0] * t[0], ro[1] = s[1] * t[1], ro[2] = s[2] * t[2];
        ro[3] = s[3] * 0.5 * (R[7] - R[5]);
        ro[4] = s[4] * 0.5 * (R[2] - R[6]);
        ro[5] = s[5] * 0.5 * (R[3] - R[1]);
        double* Jo = J + 36 * o;
        for (int i = 0; i < 36; ++i) Jo[i] = 0.0;
        for (int i = 0; i < 6; ++i) Jo[i * 7] = s[i];
    }
}

struct Params {
    double fx, fy, cx, cy, bf, omega, eps;
};

struct Lin {
    std::vector<double> r, J, chi2;
};

void linearize(const std::vector<Block>& blocks, const Params& p, const double* T,
               std::vector<int64_t>& zeros, std::vector<Lin>& lins) {
    for (size_t k = 0; k < blocks.size(); ++k) {
        const Block& B = blocks[k];
        const int m = B.m();
        Lin& L = lins[k];
        L.r.resize(B.n * m);
        L.J.resize(B.n * m * 6);
        L.chi2.resize(B.n);
        if ((int64_t)zeros.size() < B.n) zeros.assign(B.n, 0);
        if (B.kind <= 1)
            factor_point(B.n, B.kind == 0, T, zeros.data(), B.lm, nullptr, B.a, p.fx, p.fy,
                         p.cx, p.cy, p.bf, B.kind == 0 ? B.b : nullptr, L.r.data(),
                         L.J.data(), nullptr);
        else if (B.kind == 2)
            factor_line_2d(B.n, T, zeros.data(), B.lm, nullptr, B.a, p.fx, p.fy, p.cx, p.cy,
                           L.r.data(), L.J.data(), nullptr);
        else if (B.kind == 3)
            factor_line_3d(B.n, T, zeros.data(), B.lm, nullptr, B.a, B.b, p.omega, p.eps,
                           L.r.data(), L.J.data(), nullptr);
        else
            factor_prior(B.n, T, B.lm, B.a, L.r.data(), L.J.data());
        for (int64_t o = 0; o < B.n; ++o) {
            double s = 0.0;
            bool finite = true;
            for (int i = 0; i < m; ++i) {
                const double v = L.r[o * m + i];
                s += v * v;
                finite = finite && std::isfinite(v);
            }
            for (int i = 0; i < 6 * m; ++i) finite = finite && std::isfinite(L.J[o * 6 * m + i]);
            if (finite) {
                L.chi2[o] = B.info[o] * s;
            } else {  // an outlier for the solver: no residual, no Jacobian
                L.chi2[o] = kInf;
                for (int i = 0; i < m; ++i) L.r[o * m + i] = 0.0;
                for (int i = 0; i < 6 * m; ++i) L.J[o * 6 * m + i] = 0.0;
            }
        }
    }
}

double robust_cost(double chi2, double delta, bool robust) {
    if (!robust) return chi2;
    const double norm = std::sqrt(chi2 > 0 ? chi2 : 0.0);
    return norm <= delta ? chi2 : 2.0 * delta * norm - delta * delta;
}

double cost(const std::vector<Block>& blocks, const std::vector<Lin>& lins,
            const std::vector<std::vector<uint8_t>>& uses, bool robust) {
    double total = 0.0;
    for (size_t k = 0; k < blocks.size(); ++k) {
        double s = 0.0;
        for (int64_t o = 0; o < blocks[k].n; ++o)
            if (uses[k][o]) s += robust_cost(lins[k].chi2[o], blocks[k].delta, robust);
        total += s;
    }
    return total;
}

void system(const std::vector<Block>& blocks, const std::vector<Lin>& lins,
            const std::vector<std::vector<uint8_t>>& uses, bool robust, double* H, double* g) {
    for (int i = 0; i < 36; ++i) H[i] = 0.0;
    for (int i = 0; i < 6; ++i) g[i] = 0.0;
    for (size_t k = 0; k < blocks.size(); ++k) {
        const Block& B = blocks[k];
        const int m = B.m();
        for (int64_t o = 0; o < B.n; ++o) {
            if (!uses[k][o]) continue;
            double w = B.info[o];
            if (robust) {
                const double c = lins[k].chi2[o];
                const double norm = std::sqrt(c > 0 ? c : 0.0);
                w *= B.delta / (norm > B.delta ? norm : B.delta);
            }
            const double* J = lins[k].J.data() + o * 6 * m;
            const double* r = lins[k].r.data() + o * m;
            for (int i = 0; i < 6; ++i) {
                for (int j = 0; j < 6; ++j) {
                    double s = 0.0;
                    for (int q = 0; q < m; ++q) s += J[q * 6 + i] * w * J[q * 6 + j];
                    H[i * 6 + j] += s;
                }
                double s = 0.0;
                for (int q = 0; q < m; ++q) s += J[q * 6 + i] * w * r[q];
                g[i] += s;
            }
        }
    }
}

// Solve A x = b for a symmetric positive-definite 6x6 A (Cholesky); false if not PD.
bool solve6(const double* A, const double* b, double* x) {
    double L[36] = {0};
    for (int i = 0; i < 6; ++i)
        for (int j = 0; j <= i; ++j) {
            double s = A[i * 6 + j];
            for (int k = 0; k < j; ++k) s -= L[i * 6 + k] * L[j * 6 + k];
            if (i == j) {
                if (!(s > 0)) return false;
                L[i * 6 + i] = std::sqrt(s);
            } else {
                L[i * 6 + j] = s / L[j * 6 + j];
            }
        }
    double y[6];
    for (int i = 0; i < 6; ++i) {
        double s = b[i];
        for (int k = 0; k < i; ++k) s -= L[i * 6 + k] * y[k];
        y[i] = s / L[i * 6 + i];
    }
    for (int i = 5; i >= 0; --i) {
        double s = y[i];
        for (int k = i + 1; k < 6; ++k) s -= L[k * 6 + i] * x[k];
        x[i] = s / L[i * 6 + i];
    }
    return true;
}

// T_out = se3_exp(xi) @ T (geometry.se3_exp: Rodrigues and the left Jacobian).
void exp_times(const double* xi, const double* T, double* out) {
    const double* rho = xi;
    const double* phi = xi + 3;
    const double theta = std::sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]);
    const double K[9] = {0, -phi[2], phi[1], phi[2], 0, -phi[0], -phi[1], phi[0], 0};
    double K2[9];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            double s = 0.0;
            for (int k = 0; k < 3; ++k) s += K[i * 3 + k] * K[k * 3 + j];
            K2[i * 3 + j] = s;
        }
    double a, b, c, d;  // R = I + a K + b K^2, V = I + c K + d K^2
    if (theta < 1e-8) {
        a = 1.0, b = 0.5, c = 0.5, d = 1.0 / 6.0;
    } else {
        a = std::sin(theta) / theta;
        b = (1.0 - std::cos(theta)) / (theta * theta);
        c = b;
        d = (theta - std::sin(theta)) / (theta * theta * theta);
    }
    double E[16] = {0};
    for (int i = 0; i < 3; ++i) {
        double t = 0.0;
        for (int j = 0; j < 3; ++j) {
            E[i * 4 + j] = (i == j) + a * K[i * 3 + j] + b * K2[i * 3 + j];
            t += ((i == j) + c * K[i * 3 + j] + d * K2[i * 3 + j]) * rho[j];
        }
        E[i * 4 + 3] = t;
    }
    E[15] = 1.0;
    for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 4; ++j) {
            double s = 0.0;
            for (int k = 0; k < 4; ++k) s += E[i * 4 + k] * T[k * 4 + j];
            out[i * 4 + j] = s;
        }
}

}  // namespace

extern "C" {

// Blocks as parallel arrays: kind [nb], n [nb], and per block the pointers lm, a, b, info,
// active (uint8), and the outputs inliers (uint8 [n]) and chi2 ([n]); thr, delta [nb].
// T [4, 4] in/out. Writes stats [3] = (iterations, final cost, 0) and nonfinite [nb]
// (active observations non-finite at the start). Returns 0, or 1 if a damped system was
// not positive definite (the caller falls back to the reference).
int pose_fit(int64_t nb, const int64_t* kind, const int64_t* n, const double* const* lm,
             const double* const* a, const double* const* b, const double* const* info,
             const uint8_t* const* active, const double* thr, const double* delta,
             const double* params, int64_t iterations, int64_t rounds, double* T,
             uint8_t* const* inliers_out, double* const* chi2_out, double* stats,
             int64_t* nonfinite) {
    const Params p{params[0], params[1], params[2], params[3], params[4], params[5],
                   params[6]};
    std::vector<Block> blocks(nb);
    for (int64_t k = 0; k < nb; ++k)
        blocks[k] = Block{kind[k], n[k], lm[k], a[k], b[k], info[k], thr[k], delta[k],
                          active[k]};
    std::vector<int64_t> zeros;
    std::vector<Lin> lins(nb), trial(nb);
    linearize(blocks, p, T, zeros, lins);
    std::vector<std::vector<uint8_t>> inl(nb), used(nb), last_used;
    for (int64_t k = 0; k < nb; ++k) {
        inl[k].resize(n[k]);
        nonfinite[k] = 0;
        for (int64_t o = 0; o < n[k]; ++o) {
            const bool fin = std::isfinite(lins[k].chi2[o]);
            nonfinite[k] += active[k][o] && !fin;
            inl[k][o] = active[k][o] && fin;
        }
    }
    bool have_last = false, last_robust = false;
    int64_t total_its = 0;
    double cur_cost = 0.0;
    double Tc[16];
    for (int i = 0; i < 16; ++i) Tc[i] = T[i];
    for (int64_t rnd = 0; rnd < rounds; ++rnd) {
        const bool robust = rnd < rounds - 1 || rounds == 1;
        if (have_last && last_robust == robust && last_used == inl) continue;
        // --- LM on these observation sets (optimizer._lm_pose) ---
        double cst = cost(blocks, lins, inl, robust);
        bool converged = false;
        double H[36], g[6];
        system(blocks, lins, inl, robust, H, g);
        double lam = -1.0, nu = 2.0;
        for (int64_t it = 0; it < iterations; ++it) {
            ++total_its;
            if (lam < 0) {
                double dmax = H[0];
                for (int i = 1; i < 6; ++i) dmax = H[i * 7] > dmax ? H[i * 7] : dmax;
                lam = 1e-5 * (dmax > 1e-12 ? dmax : 1e-12);
            }
            bool accepted = false;
            double delta[6], decrease = 0.0;
            for (int tr = 0; tr < 10; ++tr) {
                double A[36], rhs[6];
                for (int i = 0; i < 36; ++i) A[i] = H[i];
                for (int i = 0; i < 6; ++i) {
                    A[i * 7] += lam;
                    rhs[i] = -g[i];
                }
                if (!solve6(A, rhs, delta)) return 1;
                double Tn[16];
                exp_times(delta, Tc, Tn);
                linearize(blocks, p, Tn, zeros, trial);
                const double cn = cost(blocks, trial, inl, robust);
                if (cn < cst) {
                    double predicted = 0.0;
                    for (int i = 0; i < 6; ++i) predicted += delta[i] * (lam * delta[i] - g[i]);
                    const double gain = (cst - cn) / (predicted > 1e-300 ? predicted : 1e-300);
                    const double f = 1.0 - std::pow(2.0 * gain - 1.0, 3);
                    lam *= f > 1.0 / 3.0 ? f : 1.0 / 3.0;
                    nu = 2.0;
                    decrease = cst - cn;
                    for (int i = 0; i < 16; ++i) Tc[i] = Tn[i];
                    lins.swap(trial);
                    cst = cn;
                    accepted = true;
                    break;
                }
                lam *= nu;
                nu *= 2.0;
            }
            if (!accepted) {
                converged = true;
                break;
            }
            double step = 0.0;
            for (int i = 0; i < 6; ++i) step = std::fabs(delta[i]) > step ? std::fabs(delta[i]) : step;
            if (step < 1e-5 || decrease <= 1e-5 * (cst > 1e-300 ? cst : 1e-300)) {
                converged = true;
                break;
            }
            system(blocks, lins, inl, robust, H, g);
        }
        cur_cost = cst;
        used = inl;
        for (int64_t k = 0; k < nb; ++k)
            for (int64_t o = 0; o < n[k]; ++o)
                inl[k][o] = active[k][o] && lins[k].chi2[o] <= blocks[k].thr;
        have_last = converged;
        last_robust = robust;
        if (converged) last_used = used;
    }
    for (int i = 0; i < 16; ++i) T[i] = Tc[i];
    for (int64_t k = 0; k < nb; ++k)
        for (int64_t o = 0; o < n[k]; ++o) {
            inliers_out[k][o] = inl[k][o];
            chi2_out[k][o] = lins[k].chi2[o];
        }
    stats[0] = double(total_its);
    stats[1] = cur_cost;
    stats[2] = 0.0;
    return 0;
}

}  // extern "C"
