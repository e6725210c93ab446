// Shared by the descriptor matchers: 256-bit Hamming distance and the best / second-best
// bookkeeping of a ratio test, as `matching.py` does it (an empty candidate list counts as
// the distance 1 << 20; a later candidate equal to the best becomes the second best).
#pragma once
#include <cstdint>
#include <cstring>

namespace binary_match {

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

struct BestTwo {
    static constexpr int64_t NONE = int64_t(1) << 20;
    int64_t best = NONE, second = NONE, best_at = -1;

    void add(int64_t h, int64_t at) {
        if (h < best) {
            second = best;
            best = h;
            best_at = at;
        } else if (h < second) {
            second = h;
        }
    }

    // Write (query, best_at, best) at out[n] and return n + 1 if the match passes the
    // distance bound and the ratio test; return n otherwise.
    int64_t emit(int64_t query, int64_t max_dist, double ratio, int64_t* out_q,
                 int64_t* out_t, int64_t* out_d, int64_t n) const {
        if (best > max_dist || !(second >= NONE || double(best) < ratio * double(second)))
            return n;
        out_q[n] = query;
        out_t[n] = best_at;
        out_d[n] = best;
        return n + 1;
    }
};

}  // namespace binary_match
