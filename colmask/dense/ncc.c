/* The matching cost of colmask's PatchMatch (patchmatch.py), as CPU loops.
 *
 * colmask_cost computes what PatchMatch._evaluate_batch computes in PyTorch: per
 * hypothesis k, pixel n and source view, the plane-induced homography, the source window
 * seen through it and sampled bilinearly (grid_sample with align_corners and border
 * padding), its bilateral-weighted NCC cost against the reference window (ncc_cost), the
 * deformable support's anchor windows (Eq. 19), whether the view counts (Eq. 17), the
 * geometric term of the geometric pass, and ACMM's view-weighted aggregation over the views
 * (_aggregate). PyTorch writes every sample's coordinates and grey level to memory and
 * reads them back several times; here they stay in registers, and the loops over a block of
 * pixels vectorise (docs/dense.md, "The native kernel").
 *
 * Built by colmask/dense/native.py with the system C compiler on first use; no Python or
 * torch headers. All arrays C-contiguous; float32 unless said:
 *   views [V]           SourceView below, one per source (native.py's ctypes mirror)
 *   K_r [3 x 3]         reference intrinsics (the geometric term's reprojection)
 *   idx [N] int64       reference pixels, flat in an image of row pixels and HW in all
 *   depth [K x N];  mk [K x N x 3] the plane's n / d times K_r^-1, so H = A - b mk^T
 *   off [S x 2], wt_all, wr_all [S x HW], var_all [HW]: the centre window's samples
 *                       (dx, dy), and for every reference pixel the weights (summing to 1
 *                       over S), the weights times the centred reference samples and their
 *                       weighted variance (PatchMatch._window_stats)
 *   na anchors (0: none): anchors [na x N] int64 flat anchor pixels (-1: none), aoff
 *                       [Sa x 2] and awt_all, awr_all [Sa x HW], avar_all [HW] the anchor
 *                       window's likewise; lam: Eq. 19's centre weight
 *   exact = 0: each window warped to first order about its centre (affine_window);
 *   exact = 1: the perspective division at every sample
 *   good, lo, hi        view selection's good-cost threshold; the depth range
 *   scratch [V x K x N] float and [V x K x N] uint8: per-view costs and Eq. 17 validity
 * Output: out [K x N], the aggregated cost, +inf where no view counts or out of range.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#endif

/* Comparisons, not fmaxf / fminf: those are library calls unless NaN is ruled out. */
static inline float maxf(float v, float lo) { return v > lo ? v : lo; } /* NaN -> lo */

static inline float clampf(float v, float lo, float hi) {
    v = maxf(v, lo);
    return v < hi ? v : hi;
}


#define BLOCK 64
/* The loops over BLOCK pixels vectorise (AVX2 gathers where native.py's -march=native has
 * them). */
#define INLINE static inline
#define ALIGNED __attribute__((aligned(32)))

typedef struct {
    const uint16_t *grey; /* [h x (w + 1)] grey levels x 256 (native.py: exact, see there) */
    int32_t w, h;
    float sx, sy; /* grid_sample coordinates -> pixels: (u + 1) * sx */
} Image;

/* One source view; native.SourceView mirrors it. */
typedef struct {
    const uint16_t *grey;  /* [h x (w + 1)] grey levels x 256, the last column repeated */
    const uint8_t *valid;  /* [h x w] 1 = mask-valid */
    const float *depth;    /* [h x w] its depth map for the geometric term; NULL: none */
    int64_t h, w;
    float A[9], b[3]; /* N K_s R K_r^-1 and N K_s t (N: pixels -> grid_sample coordinates) */
    float K_inv[9], R[9], t[3]; /* K_s^-1; src_from_ref rotation and translation */
} SourceView;

/* A window per pixel of a block, in the terms window_cost samples it by: the centre's
 * homography value q and H's first two columns a, b (normalised coordinates, exact), or
 * the centre in pixels q0, q1 and the first-order terms a0, a1 (per dx), b0, b1 (per dy). */
typedef struct {
    ALIGNED float q0[BLOCK], q1[BLOCK], q2[BLOCK], a0[BLOCK], a1[BLOCK], a2[BLOCK];
    ALIGNED float b0[BLOCK], b1[BLOCK], b2[BLOCK];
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
/* Bilinear sample at pixel coordinates (x, y), clamped to the border (grid_sample with
 * border padding). The grey levels are stored x 256 in uint16, the last column repeated,
 * so that one 32-bit load fetches a pixel and its right neighbour. */
INLINE float sample(const Image *im, float x, float y) {
    x = clampf(x, 0.0f, (float)(im->w - 1)), y = clampf(y, 0.0f, (float)(im->h - 1));
    int32_t x0 = (int32_t)x, y0 = (int32_t)y, row = im->w + 1, o = y0 * row + x0;
    int32_t below = (y0 < im->h - 1) * row;
    float fx = x - (float)x0, fy = y - (float)y0;
    const uint16_t *g = im->grey + o, *u = g + below;
    float top = (float)g[0] + fx * ((float)g[1] - (float)g[0]);
    float bottom = (float)u[0] + fx * ((float)u[1] - (float)u[0]);
    return (top + fy * (bottom - top)) * (1.0f / 256.0f);
}

/* Window sample (dx, dy) of pixel i of the block, at its first-order or exact warp. */
INLINE float affine_sample(const Image *im, const Warp *wp, int i, float dx, float dy) {
    return sample(im, wp->q0[i] + dx * wp->a0[i] + dy * wp->b0[i],
                  wp->q1[i] + dx * wp->a1[i] + dy * wp->b1[i]);
}

INLINE float exact_sample(const Image *im, const Warp *wp, int i, float dx, float dy) {
    float z = maxf(wp->q2[i] + dx * wp->a2[i] + dy * wp->b2[i], 1e-8f);
    return sample(im, ((wp->q0[i] + dx * wp->a0[i] + dy * wp->b0[i]) / z + 1.0f) * im->sx,
                  ((wp->q1[i] + dx * wp->a1[i] + dy * wp->b1[i]) / z + 1.0f) * im->sy);
}

/* The sums ncc_cost accumulates, over the samples taken relative to the first one (no
 * cancellation of grey levels of ~255^2 in float32); the first adds nothing. */
#define WINDOW_SUMS(SAMPLE)                                                               \
    for (int i = 0; i < m; ++i) first[i] = SAMPLE(im, wp, i, off[0], off[1]);            \
    for (int64_t j = 1; j < S; ++j) {                                                     \
        const float dx = off[2 * j], dy = off[2 * j + 1];                                 \
        const float *restrict wj = wt + j * stride, *restrict rj = wr + j * stride;       \
        for (int i = 0; i < m; ++i) {                                                     \
            float d = SAMPLE(im, wp, i, dx, dy) - first[i];                               \
            mean[i] += wj[i] * d, cov[i] += rj[i] * d, sq[i] += wj[i] * d * d;            \
        }                                                                                 \
    }

/* NCC cost [m] of the windows ``wp`` against the reference statistics (wt, wr: sample j's
 * row at j * stride; var_r [m]), as ncc_cost. */
#if defined(__AVX2__) && defined(__FMA__)
/* affine_sample for 8 pixels i..i+7 at once: one 32-bit gather fetches a pixel and its
 * right neighbour (two uint16), so two gathers per sample instead of four. Lanes past the
 * block's last pixel compute on stale values, clamped into the image. */
INLINE __m256 affine_sample8(const Image *im, const Warp *wp, int i, __m256 dx, __m256 dy) {
    const __m256 zero = _mm256_setzero_ps();
    const __m256i low16 = _mm256_set1_epi32(0xFFFF);
    __m256 x = _mm256_fmadd_ps(dy, _mm256_load_ps(wp->b0 + i),
                               _mm256_fmadd_ps(dx, _mm256_load_ps(wp->a0 + i),
                                               _mm256_load_ps(wp->q0 + i)));
    __m256 y = _mm256_fmadd_ps(dy, _mm256_load_ps(wp->b1 + i),
                               _mm256_fmadd_ps(dx, _mm256_load_ps(wp->a1 + i),
                                               _mm256_load_ps(wp->q1 + i)));
    /* max_ps returns its second operand for NaN, as maxf */
    x = _mm256_min_ps(_mm256_max_ps(x, zero), _mm256_set1_ps((float)(im->w - 1)));
    y = _mm256_min_ps(_mm256_max_ps(y, zero), _mm256_set1_ps((float)(im->h - 1)));
    __m256i x0 = _mm256_cvttps_epi32(x), y0 = _mm256_cvttps_epi32(y);
    __m256 fx = _mm256_sub_ps(x, _mm256_cvtepi32_ps(x0));
    __m256 fy = _mm256_sub_ps(y, _mm256_cvtepi32_ps(y0));
    const __m256i row = _mm256_set1_epi32(im->w + 1);
    __m256i o = _mm256_add_epi32(_mm256_mullo_epi32(y0, row), x0);
    __m256i below = _mm256_and_si256(_mm256_cmpgt_epi32(_mm256_set1_epi32(im->h - 1), y0), row);
    __m256 rows[2];
    for (int r = 0; r < 2; ++r) {
        __m256i at = r ? _mm256_add_epi32(o, below) : o;
        /* 4 bytes at 2 * at: the pixel in the low half, its right neighbour in the high */
        __m256i both = _mm256_i32gather_epi32((const int *)im->grey, at, 2);
        __m256 l = _mm256_cvtepi32_ps(_mm256_and_si256(both, low16));
        __m256 h = _mm256_cvtepi32_ps(_mm256_srli_epi32(both, 16));
        rows[r] = _mm256_fmadd_ps(fx, _mm256_sub_ps(h, l), l);
    }
    __m256 value = _mm256_fmadd_ps(fy, _mm256_sub_ps(rows[1], rows[0]), rows[0]);
    return _mm256_mul_ps(value, _mm256_set1_ps(1.0f / 256.0f));
}

/* WINDOW_SUMS(affine_sample), 8 pixels at a time. */
INLINE void affine_sums8(const Image *im, const Warp *wp, int m, const float *restrict off,
                         int64_t S, const float *restrict wt, const float *restrict wr,
                         int64_t stride, float *first, float *mean, float *cov, float *sq) {
    const __m256 dx0 = _mm256_set1_ps(off[0]), dy0 = _mm256_set1_ps(off[1]);
    for (int i = 0; i < m; i += 8)
        _mm256_store_ps(first + i, affine_sample8(im, wp, i, dx0, dy0));
    for (int64_t j = 1; j < S; ++j) {
        const __m256 dx = _mm256_set1_ps(off[2 * j]), dy = _mm256_set1_ps(off[2 * j + 1]);
        const float *wj = wt + j * stride, *rj = wr + j * stride;
        for (int i = 0; i < m; i += 8) {
            __m256 d = _mm256_sub_ps(affine_sample8(im, wp, i, dx, dy),
                                     _mm256_load_ps(first + i));
            __m256 w = _mm256_loadu_ps(wj + i), dw = _mm256_mul_ps(w, d);
            _mm256_store_ps(mean + i, _mm256_add_ps(_mm256_load_ps(mean + i), dw));
            _mm256_store_ps(cov + i, _mm256_fmadd_ps(_mm256_loadu_ps(rj + i), d,
                                                     _mm256_load_ps(cov + i)));
            _mm256_store_ps(sq + i, _mm256_fmadd_ps(dw, d, _mm256_load_ps(sq + i)));
        }
    }
}
#endif

INLINE void window_cost(const Image *im, const Warp *wp, int m, int exact,
                        const float *restrict off, int64_t S, const float *restrict wt,
                        const float *restrict wr, int64_t stride,
                        const float *restrict var_r, float *restrict cost) {
    ALIGNED float first[BLOCK], mean[BLOCK], cov[BLOCK], sq[BLOCK];
    for (int i = 0; i < BLOCK; ++i) mean[i] = cov[i] = sq[i] = 0.0f;
    if (exact) {
        WINDOW_SUMS(exact_sample)
    } else {
#if defined(__AVX2__) && defined(__FMA__)
        affine_sums8(im, wp, m, off, S, wt, wr, stride, first, mean, cov, sq);
#else
        WINDOW_SUMS(affine_sample)
#endif
    }
    for (int i = 0; i < m; ++i) {
        float var_s = sq[i] - mean[i] * mean[i], c = 2.0f;
        if (var_s > 1e-5f && var_r[i] > 1e-5f)
            c = clampf(1.0f - cov[i] / sqrtf(maxf(var_r[i] * var_s, 1e-12f)), 0.0f, 2.0f);
        cost[i] = c;
    }
}

/* The forward-backward reprojection error (px, capped at gmax) of reference pixel (x, y)
 * through source pixel (sx, sy) and the source's depth there (PatchMatch._reprojection_error). */
INLINE float reprojection_error(const SourceView *v, const float *K_r, int64_t sx, int64_t sy,
                                float x, float y, float gmax) {
    float ds = v->depth[sy * v->w + sx];
    if (!(ds > 0)) return gmax;
    const float *Ki = v->K_inv, *R = v->R, *t = v->t;
    float X[3], Y[3];
    for (int r = 0; r < 3; ++r) /* X_s = K_s^-1 (sx, sy, 1) d_s - t */
        X[r] = (Ki[3 * r] * (float)sx + Ki[3 * r + 1] * (float)sy + Ki[3 * r + 2]) * ds - t[r];
    for (int r = 0; r < 3; ++r) /* X_r = R^T X */
        Y[r] = R[r] * X[0] + R[3 + r] * X[1] + R[6 + r] * X[2];
    float pz = K_r[6] * Y[0] + K_r[7] * Y[1] + K_r[8] * Y[2];
    if (!(pz > 0)) return gmax;
    float bx = (K_r[0] * Y[0] + K_r[1] * Y[1] + K_r[2] * Y[2]) / pz - x;
    float by = (K_r[3] * Y[0] + K_r[4] * Y[1] + K_r[5] * Y[2]) / pz - y;
    float err = sqrtf(bx * bx + by * by);
    return err < gmax ? err : gmax;
}

/* A block of pixels and their reference side, gathered once for every view and hypothesis:
 * the centre window's statistics [S x BLOCK] and [BLOCK], and per anchor (ax < 0: none) its
 * pixel and window statistics [Sa x na x BLOCK] and [na x BLOCK]. */
typedef struct {
    int m;
    float px[BLOCK], py[BLOCK], var[BLOCK];
    float *wt, *wr, *ax, *ay, *awt, *awr, *avar;
} Block;

/* One view's cost [K x N] (Eq. 19, plus the geometric term where the view has a depth map)
 * and Eq. 17 validity [K x N] at the block of pixels from n0. */
static void view_cost(const SourceView *v, const Block *blk, int64_t n0, int64_t N,
                      const float *restrict K_r, float gw, float gmax,
                      const float *restrict depth, const float *restrict mk, int64_t K,
                      const float *restrict off, int64_t S, int64_t na,
                      const float *restrict aoff, int64_t Sa, float lam, int32_t exact,
                      float *restrict cost, uint8_t *restrict ok) {
    const int64_t h = v->h, w = v->w;
    const float *A = v->A, *b = v->b;
    const Image im = {v->grey, (int32_t)w, (int32_t)h, 0.5f * (float)(w - 1),
                      0.5f * (float)(h - 1)};
    const int m = blk->m;
    for (int64_t k = 0; k < K; ++k) {
        const int64_t kn = k * N + n0;
        Warp wp;
        float cols[BLOCK][6]; /* H's first two columns, kept for the anchors */
        float mz[BLOCK][3], centre[BLOCK], geometric[BLOCK];
        for (int i = 0; i < m; ++i) {
            const float *mi = mk + (kn + i) * 3, z = depth[kn + i];
            const float p[3] = {blk->px[i], blk->py[i], 1.0f};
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
            int valid = inside && v->valid[fy * w + fx];
            ok[kn + i] = (uint8_t)valid;
            geometric[i] = 0.0f;
            if (v->depth != NULL)
                geometric[i] =
                    gw * (valid ? reprojection_error(v, K_r, fx, fy, p[0], p[1], gmax) : gmax);
        }
        window_cost(&im, &wp, m, exact, off, S, blk->wt, blk->wr, BLOCK, blk->var, centre);
        if (na > 0) { /* Eq. 19: the centre term and the mean over mask-valid anchors */
            float sum[BLOCK] = {0}, count[BLOCK] = {0}, anchor[BLOCK];
            for (int64_t a = 0; a < na; ++a) {
                const float *ax = blk->ax + a * BLOCK, *ay = blk->ay + a * BLOCK;
                for (int i = 0; i < m; ++i) {
                    /* H q = A q - b (m . q) at the anchor pixel q */
                    float mq = mz[i][0] * ax[i] + mz[i][1] * ay[i] + mz[i][2], q[3];
                    for (int r = 0; r < 3; ++r)
                        q[r] = A[3 * r] * ax[i] + A[3 * r + 1] * ay[i] + A[3 * r + 2] -
                               b[r] * mq;
                    set_warp(&wp, i, q, cols[i], cols[i] + 3, &im, exact);
                }
                window_cost(&im, &wp, m, exact, aoff, Sa, blk->awt + a * BLOCK,
                            blk->awr + a * BLOCK, na * BLOCK, blk->avar + a * BLOCK, anchor);
                const float *has = blk->ax + (na + a) * BLOCK; /* 1 = a real anchor */
                for (int i = 0; i < m; ++i) sum[i] += has[i] * anchor[i], count[i] += has[i];
            }
            for (int i = 0; i < m; ++i)
                if (count[i] > 0)
                    centre[i] = lam * centre[i] + (1.0f - lam) * sum[i] / count[i];
        }
        for (int i = 0; i < m; ++i) cost[kn + i] = centre[i] + geometric[i];
    }
}

/* The reference side of the block from n0: pixels idx [N] (flat, row length wr_ref) and
 * anchors [na x N] (flat, -1 = none), their statistics gathered from the whole-image ones
 * (wt_all, wr_all [S x HW], var_all [HW]; the anchor window's likewise). */
static void gather_block(Block *blk, int64_t n0, int64_t N, const int64_t *restrict idx,
                         int64_t row, int64_t HW, int64_t S, const float *restrict wt_all,
                         const float *restrict wr_all, const float *restrict var_all,
                         int64_t na, const int64_t *restrict anchors, int64_t Sa,
                         const float *restrict awt_all, const float *restrict awr_all,
                         const float *restrict avar_all) {
    const int m = blk->m = (int)(N - n0 < BLOCK ? N - n0 : BLOCK);
    for (int i = 0; i < m; ++i) {
        int64_t p = idx[n0 + i];
        blk->px[i] = (float)(p % row), blk->py[i] = (float)(p / row), blk->var[i] = var_all[p];
    }
    for (int64_t j = 0; j < S; ++j)
        for (int i = 0; i < m; ++i) {
            blk->wt[j * BLOCK + i] = wt_all[j * HW + idx[n0 + i]];
            blk->wr[j * BLOCK + i] = wr_all[j * HW + idx[n0 + i]];
        }
    for (int64_t a = 0; a < na; ++a)
        for (int i = 0; i < m; ++i) {
            int64_t q = anchors[a * N + n0 + i], p = q < 0 ? 0 : q; /* none: pixel 0, unused */
            blk->ax[a * BLOCK + i] = (float)(p % row), blk->ay[a * BLOCK + i] = (float)(p / row);
            blk->ax[(na + a) * BLOCK + i] = q < 0 ? 0.0f : 1.0f;
            blk->avar[a * BLOCK + i] = avar_all[p];
            for (int64_t j = 0; j < Sa; ++j) {
                blk->awt[(j * na + a) * BLOCK + i] = awt_all[j * HW + p];
                blk->awr[(j * na + a) * BLOCK + i] = awr_all[j * HW + p];
            }
        }
}

/* 1 where the AVX2 path is compiled in (x86-64 with AVX2 and FMA under -march=native): only
 * then is this faster than PyTorch (docs/dense.md), and ``auto`` takes it. */
int colmask_vectorised(void) {
#if defined(__AVX2__) && defined(__FMA__)
    return 1;
#else
    return 0;
#endif
}

/* Returns 0, or -1 when the block buffers cannot be allocated. */
int colmask_cost(const SourceView *restrict views, int64_t V, const float *restrict K_r,
                 float gw, float gmax, const int64_t *restrict idx, int64_t row, int64_t HW,
                 const float *restrict depth, const float *restrict mk, int64_t K, int64_t N,
                 const float *restrict off, int64_t S, const float *restrict wt_all,
                 const float *restrict wr_all, const float *restrict var_all, int64_t na,
                 const int64_t *restrict anchors, const float *restrict aoff, int64_t Sa,
                 const float *restrict awt_all, const float *restrict awr_all,
                 const float *restrict avar_all, float lam, int32_t exact, float good,
                 float lo, float hi, float *restrict scratch, uint8_t *restrict scratch_ok,
                 float *restrict out) {
    Block blk;
    float *buffer = malloc(sizeof(float) * BLOCK * (2 * S + na * (2 * Sa + 4)));
    if (buffer == NULL) return -1;
    blk.wt = buffer, blk.wr = blk.wt + S * BLOCK, blk.awt = blk.wr + S * BLOCK;
    blk.awr = blk.awt + Sa * na * BLOCK, blk.avar = blk.awr + Sa * na * BLOCK;
    blk.ay = blk.avar + na * BLOCK, blk.ax = blk.ay + na * BLOCK; /* ax, then the has flags */
    /* block by block, every view and hypothesis: the block's reference side stays in the
     * cache meanwhile */
    const int64_t KN = K * N;
    for (int64_t n0 = 0; n0 < N; n0 += BLOCK) {
        gather_block(&blk, n0, N, idx, row, HW, S, wt_all, wr_all, var_all, na, anchors, Sa,
                     awt_all, awr_all, avar_all);
        for (int64_t v = 0; v < V; ++v)
            view_cost(views + v, &blk, n0, N, K_r, gw, gmax, depth, mk, K, off, S, na, aoff,
                      Sa, lam, exact, scratch + v * KN, scratch_ok + v * KN);
    }
    free(buffer);
    /* ACMM's view selection: a view's weight is the mean likelihood of its good costs over
     * the K hypotheses (all views alike where none has any); the cost is the weighted mean
     * over the views valid for each hypothesis */
    float weight[64];
    for (int64_t n = 0; n < N; ++n) {
        float sum = 0.0f;
        for (int64_t v = 0; v < V && v < 64; ++v) {
            float like = 0.0f;
            for (int64_t k = 0; k < K; ++k) {
                float c = scratch[v * KN + k * N + n];
                if (scratch_ok[v * KN + k * N + n] && c < good) like += expf(-c * c / 0.18f);
            }
            weight[v] = like / (float)K;
            sum += weight[v];
        }
        for (int64_t k = 0; k < K; ++k) {
            float total = 0.0f, acc = 0.0f, z = depth[k * N + n];
            for (int64_t v = 0; v < V && v < 64; ++v) {
                float wv = scratch_ok[v * KN + k * N + n] ? (sum > 0 ? weight[v] : 1.0f) : 0.0f;
                total += wv, acc += wv * scratch[v * KN + k * N + n];
            }
            int keep = total > 0 && z >= lo && z <= hi && isfinite(z);
            out[k * N + n] = keep ? acc / maxf(total, 1e-12f) : INFINITY;
        }
    }
    return 0;
}
