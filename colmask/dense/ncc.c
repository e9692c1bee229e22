/* One source view's matching cost in colmask's PatchMatch (patchmatch.py), as CPU loops.
 *
 * colmask_view_cost computes what PatchMatch._evaluate_batch computes in PyTorch for one
 * source view: per hypothesis k and pixel n, the plane-induced homography, the source
 * window seen through it and sampled bilinearly (grid_sample with align_corners and border
 * padding), its bilateral-weighted NCC cost against the reference window (ncc_cost), the
 * deformable support's anchor windows (Eq. 19) and whether the view counts (Eq. 17).
 * PyTorch writes every sample's coordinates and grey level to memory and reads them back
 * several times; here they stay in registers, and the loops over a block of pixels
 * vectorise (docs/dense.md, "The native kernel").
 *
 * Built by colmask/dense/native.py with the system C compiler on first use; no Python or
 * torch headers. All arrays C-contiguous; float32 unless said:
 *   gray   [h x w]      source grey levels;  valid [h x w] uint8, 1 = mask-valid
 *   A, b   [3 x 3], [3] N K_s R K_r^-1 and N K_s t (N: pixels -> grid_sample coordinates)
 *   px, py [N]          reference pixel;  depth [K x N];  mk [K x N x 3] the plane's
 *                       n / d times K_r^-1, so H = A - b mk^T
 *   off [S x 2], wt, wr [S x N], var_r [N]: the centre window's samples (dx, dy), the
 *                       reference weights (summing to 1 over S), the weights times the
 *                       centred reference samples and their weighted variance (ncc_cost)
 *   na anchors (0: none): ax, ay [na x N] anchor pixels (ax < 0: none), aoff [Sa x 2],
 *                       awt, awr [Sa x na x N], avar [na x N]; lam: Eq. 19's centre weight
 *   exact = 0: each window warped to first order about its centre (affine_window);
 *   exact = 1: the perspective division at every sample
 * Outputs, [K x N] each: cost (0-2, 2 = undefined), ok (uint8, Eq. 17: the projected
 * centre is in front, inside and mask-valid) and flat (int64, its nearest source pixel,
 * clamped to the image).
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

/* Comparisons, not fmaxf / fminf: those are library calls unless NaN is ruled out. */
static inline float maxf(float v, float lo) { return v > lo ? v : lo; } /* NaN -> lo */

static inline float clampf(float v, float lo, float hi) {
    v = maxf(v, lo);
    return v < hi ? v : hi;
}

static inline float low(uint64_t v) {
    uint32_t u = (uint32_t)v;
    float f;
    memcpy(&f, &u, 4);
    return f;
}

static inline float high(uint64_t v) { return low(v >> 32); }

#define BLOCK 64
/* The loops over BLOCK pixels vectorise (AVX2 gathers where native.py's -march=native has
 * them). */
#define INLINE static inline

typedef struct {
    const uint64_t *pairs; /* per pixel its grey level and its right neighbour's (native.py) */
    int32_t w, h;
    float sx, sy; /* grid_sample coordinates -> pixels: (u + 1) * sx */
} Image;

/* A window per pixel of a block, in the terms window_cost samples it by: the centre's
 * homography value q and H's first two columns a, b (normalised coordinates, exact), or
 * the centre in pixels q0, q1 and the first-order terms a0, a1 (per dx), b0, b1 (per dy). */
typedef struct {
    float q0[BLOCK], q1[BLOCK], q2[BLOCK], a0[BLOCK], a1[BLOCK], a2[BLOCK];
    float b0[BLOCK], b1[BLOCK], b2[BLOCK];
} Warp;

INLINE void set_warp(Warp *wp, int i, const float *q, const float *a, const float *b,
                            const Image *im, int exact) {
    if (exact) {
        wp->q0[i] = q[0], wp->q1[i] = q[1], wp->q2[i] = q[2];
        wp->a0[i] = a[0], wp->a1[i] = a[1], wp->a2[i] = a[2];
        wp->b0[i] = b[0], wp->b1[i] = b[1], wp->b2[i] = b[2];
        return;
    }
    float inv_z = 1.0f / maxf(q[2], 1e-8f);
    float gx = q[0] * inv_z, gy = q[1] * inv_z;
    wp->q0[i] = (gx + 1.0f) * im->sx, wp->q1[i] = (gy + 1.0f) * im->sy;
    wp->a0[i] = (a[0] - gx * a[2]) * inv_z * im->sx;
    wp->a1[i] = (a[1] - gy * a[2]) * inv_z * im->sy;
    wp->b0[i] = (b[0] - gx * b[2]) * inv_z * im->sx;
    wp->b1[i] = (b[1] - gy * b[2]) * inv_z * im->sy;
}

/* NCC cost [m] of the windows ``wp`` against the reference statistics (wt, wr: sample j's
 * row at j * stride; var_r [m]), as ncc_cost. */
INLINE void window_cost(const Image *im, const Warp *wp, int m, int exact,
                               const float *restrict off, int64_t S,
                               const float *restrict wt, const float *restrict wr,
                               int64_t stride, const float *restrict var_r,
                               float *restrict cost) {
    const float xmax = (float)(im->w - 1), ymax = (float)(im->h - 1);
    const int32_t y_last = im->h - 1, row = im->w;
    const uint64_t *restrict pairs = im->pairs;
    float first[BLOCK], mean[BLOCK], cov[BLOCK], sq[BLOCK];
    for (int i = 0; i < m; ++i) mean[i] = cov[i] = sq[i] = 0.0f;
    for (int64_t j = 0; j < S; ++j) {
        const float dx = off[2 * j], dy = off[2 * j + 1];
        const float *restrict wj = wt + j * stride, *restrict rj = wr + j * stride;
        float smp[BLOCK], xs[BLOCK], ys[BLOCK];
        if (exact) {
            for (int i = 0; i < m; ++i) {
                float z = maxf(wp->q2[i] + dx * wp->a2[i] + dy * wp->b2[i], 1e-8f);
                xs[i] = ((wp->q0[i] + dx * wp->a0[i] + dy * wp->b0[i]) / z + 1.0f) * im->sx;
                ys[i] = ((wp->q1[i] + dx * wp->a1[i] + dy * wp->b1[i]) / z + 1.0f) * im->sy;
            }
        } else {
            for (int i = 0; i < m; ++i) {
                xs[i] = wp->q0[i] + dx * wp->a0[i] + dy * wp->b0[i];
                ys[i] = wp->q1[i] + dx * wp->a1[i] + dy * wp->b1[i];
            }
        }
        for (int i = 0; i < m; ++i) { /* bilinear, border padding */
            float x = clampf(xs[i], 0.0f, xmax), y = clampf(ys[i], 0.0f, ymax);
            int32_t x0 = (int32_t)x, y0 = (int32_t)y, dy1 = (y0 < y_last) * row;
            float fx = x - (float)x0, fy = y - (float)y0;
            /* two 64-bit loads, not four 32-bit gathers: a quarter of the time */
            int32_t o = y0 * row + x0;
            uint64_t t = pairs[o], u = pairs[o + dy1];
            float g00 = low(t), g01 = high(t), g10 = low(u), g11 = high(u);
            float top = g00 + fx * (g01 - g00), bottom = g10 + fx * (g11 - g10);
            smp[i] = top + fy * (bottom - top);
        }
        /* relative to the first sample, as ncc_cost: no cancellation of 255^2 */
        if (j == 0)
            for (int i = 0; i < m; ++i) first[i] = smp[i];
        for (int i = 0; i < m; ++i) {
            float d = smp[i] - first[i];
            mean[i] += wj[i] * d;
            cov[i] += rj[i] * d;
            sq[i] += wj[i] * d * d;
        }
    }
    for (int i = 0; i < m; ++i) {
        float var_s = sq[i] - mean[i] * mean[i], c = 2.0f;
        if (var_s > 1e-5f && var_r[i] > 1e-5f)
            c = clampf(1.0f - cov[i] / sqrtf(maxf(var_r[i] * var_s, 1e-12f)), 0.0f, 2.0f);
        cost[i] = c;
    }
}

void colmask_view_cost(const uint64_t *restrict pairs, const uint8_t *restrict valid, int64_t h,
                       int64_t w, const float *restrict A, const float *restrict b,
                       const float *restrict px, const float *restrict py,
                       const float *restrict depth, const float *restrict mk, int64_t K,
                       int64_t N, const float *restrict off, int64_t S,
                       const float *restrict wt, const float *restrict wr,
                       const float *restrict var_r, int64_t na, const float *restrict ax,
                       const float *restrict ay, const float *restrict aoff, int64_t Sa,
                       const float *restrict awt, const float *restrict awr,
                       const float *restrict avar, float lam, int32_t exact,
                       float *restrict cost, uint8_t *restrict ok, int64_t *restrict flat) {
    const Image im = {pairs, (int32_t)w, (int32_t)h, 0.5f * (float)(w - 1),
                      0.5f * (float)(h - 1)};
    for (int64_t k = 0; k < K; ++k) {
        for (int64_t n0 = 0; n0 < N; n0 += BLOCK) {
            const int m = (int)(N - n0 < BLOCK ? N - n0 : BLOCK);
            const int64_t kn = k * N + n0;
            Warp wp;
            float cols[BLOCK][6]; /* H's first two columns, kept for the anchors */
            float mz[BLOCK][3], centre[BLOCK];
            for (int i = 0; i < m; ++i) {
                const float *mi = mk + (kn + i) * 3, z = depth[kn + i];
                const float p[3] = {px[n0 + i], py[n0 + i], 1.0f};
                float q[3];
                for (int r = 0; r < 3; ++r) {
                    /* H p = A p + b / z (m . p = -1 / z on the plane); columns A_j - b m_j */
                    q[r] = A[3 * r] * p[0] + A[3 * r + 1] * p[1] + A[3 * r + 2] + b[r] / z;
                    cols[i][r] = A[3 * r] - b[r] * mi[0];
                    cols[i][3 + r] = A[3 * r + 1] - b[r] * mi[1];
                }
                mz[i][0] = mi[0], mz[i][1] = mi[1], mz[i][2] = mi[2];
                set_warp(&wp, i, q, cols[i], cols[i] + 3, &im, exact);
                /* Eq. 17: the nearest source pixel of the projected centre */
                float zc = q[2], inv = 1.0f / maxf(zc, 1e-8f);
                float sxf = rintf((q[0] * inv + 1.0f) * im.sx);
                float syf = rintf((q[1] * inv + 1.0f) * im.sy);
                int inside = zc > 1e-8f && sxf >= 0.0f && sxf < (float)w && syf >= 0.0f &&
                             syf < (float)h;
                int64_t fx = (int64_t)clampf(sxf, 0.0f, (float)(w - 1));
                int64_t fy = (int64_t)clampf(syf, 0.0f, (float)(h - 1));
                flat[kn + i] = fy * w + fx;
                ok[kn + i] = (uint8_t)(inside && valid[fy * w + fx]);
            }
            window_cost(&im, &wp, m, exact, off, S, wt + n0, wr + n0, N, var_r + n0, centre);
            if (na > 0) { /* Eq. 19: the centre term and the mean over mask-valid anchors */
                float sum[BLOCK] = {0}, count[BLOCK] = {0}, anchor[BLOCK];
                for (int64_t a = 0; a < na; ++a) {
                    const int64_t an = a * N + n0;
                    for (int i = 0; i < m; ++i) {
                        /* H q = A q - b (m . q) at the anchor pixel q */
                        const float qa[3] = {ax[an + i] < 0 ? 0.0f : ax[an + i],
                                             ax[an + i] < 0 ? 0.0f : ay[an + i], 1.0f};
                        float mq = mz[i][0] * qa[0] + mz[i][1] * qa[1] + mz[i][2], q[3];
                        for (int r = 0; r < 3; ++r)
                            q[r] = A[3 * r] * qa[0] + A[3 * r + 1] * qa[1] + A[3 * r + 2] -
                                   b[r] * mq;
                        set_warp(&wp, i, q, cols[i], cols[i] + 3, &im, exact);
                    }
                    window_cost(&im, &wp, m, exact, aoff, Sa, awt + an, awr + an, na * N,
                                avar + an, anchor);
                    for (int i = 0; i < m; ++i) {
                        float has = ax[an + i] >= 0 ? 1.0f : 0.0f;
                        sum[i] += has * anchor[i], count[i] += has;
                    }
                }
                for (int i = 0; i < m; ++i)
                    if (count[i] > 0)
                        centre[i] = lam * centre[i] + (1.0f - lam) * sum[i] / count[i];
            }
            for (int i = 0; i < m; ++i) cost[kn + i] = centre[i];
        }
    }
}
