// Matching of projected map points to keypoints (paper §III-A), as
// `matching.match_by_projection` does with a k-d tree and numpy: for each map point, the k
// keypoints nearest its predicted position within its radius (nearest first), the Hamming
// distance of their ORB descriptors, the best one and the ratio test against the second.
// Keypoints are bucketed in a grid of cells one largest radius wide, so a query reads the
// 3x3 cells around it. C ABI over row-major arrays.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "binary_match.h"

extern "C" {

// uv_pred [L, 2], desc_map [L, 32], radius [L]; uv_feat [N, 2] finite, desc_feat [N, 32].
// Writes the accepted matches (map index, keypoint index, distance) to out_q, out_t, out_d
// ([L] each, in map order) and returns how many; -1 when k is out of range.
int64_t match_projection(int64_t L, const double* uv_pred, const uint8_t* desc_map,
                         const double* radius, int64_t N, const double* uv_feat,
                         const uint8_t* desc_feat, int64_t k, int64_t max_dist, double ratio,
                         int64_t* out_q, int64_t* out_t, int64_t* out_d) {
    if (L == 0 || N == 0) return 0;
    if (k < 1 || k > 64) return -1;
    double r_max = 0.0;
    for (int64_t i = 0; i < L; ++i) r_max = std::max(r_max, radius[i]);
    double cell = std::max(r_max, 1.0);
    double u0 = uv_feat[0], v0 = uv_feat[1], u1 = u0, v1 = v0;
    for (int64_t j = 0; j < N; ++j) {
        u0 = std::min(u0, uv_feat[2 * j]);
        u1 = std::max(u1, uv_feat[2 * j]);
        v0 = std::min(v0, uv_feat[2 * j + 1]);
        v1 = std::max(v1, uv_feat[2 * j + 1]);
    }
    // Wider cells still hold every neighbour inside the 3x3 block; they keep a widely spread
    // keypoint set (any caller's) from asking for a grid larger than the keypoints need.
    while (((u1 - u0) / cell + 1) * ((v1 - v0) / cell + 1) > double(4 * N + 1024)) cell *= 2.0;
    const int64_t gw = int64_t((u1 - u0) / cell) + 1, gh = int64_t((v1 - v0) / cell) + 1;
    // Keypoints sorted by cell (counting sort), index order kept inside a cell.
    std::vector<int64_t> start(gw * gh + 1, 0), order(N), cell_of(N);
    for (int64_t j = 0; j < N; ++j) {
        const int64_t cx = int64_t((uv_feat[2 * j] - u0) / cell);
        const int64_t cy = int64_t((uv_feat[2 * j + 1] - v0) / cell);
        cell_of[j] = cy * gw + cx;
        ++start[cell_of[j] + 1];
    }
    for (int64_t c = 0; c < gw * gh; ++c) start[c + 1] += start[c];
    std::vector<int64_t> fill(start.begin(), start.end() - 1);
    for (int64_t j = 0; j < N; ++j) order[fill[cell_of[j]]++] = j;
    k = std::min(k, N);
    std::vector<double> best_d2(k);
    std::vector<int64_t> best_j(k);
    int64_t n_out = 0;
    for (int64_t i = 0; i < L; ++i) {
        const double u = uv_pred[2 * i], v = uv_pred[2 * i + 1], r = radius[i];
        if (!(std::isfinite(u) && std::isfinite(v))) continue;  // the k-d tree finds none
        const double bound2 = r_max * r_max;
        int64_t n = 0;
        const double fx = std::floor((u - u0) / cell), fy = std::floor((v - v0) / cell);
        for (int64_t cy = int64_t(fy) - 1; cy <= int64_t(fy) + 1; ++cy) {
            if (cy < 0 || cy >= gh) continue;
            for (int64_t cx = int64_t(fx) - 1; cx <= int64_t(fx) + 1; ++cx) {
                if (cx < 0 || cx >= gw) continue;
                const int64_t c = cy * gw + cx;
                for (int64_t a = start[c]; a < start[c + 1]; ++a) {
                    const int64_t j = order[a];
                    const double du = uv_feat[2 * j] - u, dv = uv_feat[2 * j + 1] - v;
                    const double d2 = du * du + dv * dv;
                    // The k-d tree keeps neighbours strictly inside the largest radius.
                    if (!(d2 < bound2)) continue;
                    // Insert into the k nearest, ties by keypoint index.
                    int64_t pos = n;
                    while (pos > 0 && (best_d2[pos - 1] > d2 ||
                                       (best_d2[pos - 1] == d2 && best_j[pos - 1] > j)))
                        --pos;
                    if (pos >= k) continue;
                    for (int64_t b = std::min(n, k - 1); b > pos; --b) {
                        best_d2[b] = best_d2[b - 1];
                        best_j[b] = best_j[b - 1];
                    }
                    best_d2[pos] = d2;
                    best_j[pos] = j;
                    n = std::min(n + 1, k);
                }
            }
        }
        // Best and second-best distance among the slots inside this point's radius; the
        // first (nearest) slot wins a tie, as the reference's stable sort of k slots does.
        binary_match::BestTwo two;
        for (int64_t s = 0; s < n; ++s) {
            if (std::sqrt(best_d2[s]) > r) continue;
            two.add(binary_match::hamming32(desc_map + 32 * i, desc_feat + 32 * best_j[s]),
                    best_j[s]);
        }
        n_out = two.emit(i, max_dist, ratio, out_q, out_t, out_d, n_out);
    }
    return n_out;
}

}  // extern "C"
