/* The support window of colmask's PatchMatch cost (ncc.c), seen through a plane's
 * homography: the block's warps, bilinear samples as grid_sample takes them, and the
 * window's NCC against the reference window (ncc_cost in kernels/torch.py), with the AVX2
 * path where -march=native gives AVX2 and FMA.
 *
 * Not compiled alone: ncc.c includes it after its Image, BLOCK, INLINE and ALIGNED, so
 * that the two make one translation unit and these functions inline into view_cost as
 * they did when they were one file (the same code, the same rounding).
 */

/* A window per pixel of a block, in the terms window_cost samples it by: the centre's
 * homography value q and H's first two columns a, b (normalised coordinates, exact), or
 * the centre in pixels q0, q1 and the first-order terms a0, a1 (per dx), b0, b1 (per dy). */
typedef struct {
    ALIGNED float q0[BLOCK], q1[BLOCK], q2[BLOCK], a0[BLOCK], a1[BLOCK], a2[BLOCK];
    ALIGNED float b0[BLOCK], b1[BLOCK], b2[BLOCK];
} Warp;

/* The block's windows ``wp`` centred where the homographies map to q0, q1, q2 [m], with
 * their first two columns from ``h`` (exact terms): copied where ``exact``, else each
 * window's first-order warp about its centre, in pixels. One loop over the block: it
 * vectorises. */
INLINE void set_warps(Warp *restrict wp, const float *restrict q0, const float *restrict q1,
                      const float *restrict q2, const Warp *restrict h, int m,
                      const Image *im, int exact) {
    if (exact) {
        for (int i = 0; i < m; ++i) {
            wp->q0[i] = q0[i], wp->q1[i] = q1[i], wp->q2[i] = q2[i];
            wp->a0[i] = h->a0[i], wp->a1[i] = h->a1[i], wp->a2[i] = h->a2[i];
            wp->b0[i] = h->b0[i], wp->b1[i] = h->b1[i], wp->b2[i] = h->b2[i];
        }
        return;
    }
    const float sx = im->sx, sy = im->sy;
    for (int i = 0; i < m; ++i) {
        float inv_z = 1.0f / maxf(q2[i], 1e-8f);
        float gx = q0[i] * inv_z, gy = q1[i] * inv_z;
        wp->q0[i] = (gx + 1.0f) * sx, wp->q1[i] = (gy + 1.0f) * sy;
        wp->a0[i] = (h->a0[i] - gx * h->a2[i]) * inv_z * sx;
        wp->a1[i] = (h->a1[i] - gy * h->a2[i]) * inv_z * sy;
        wp->b0[i] = (h->b0[i] - gx * h->b2[i]) * inv_z * sx;
        wp->b1[i] = (h->b1[i] - gy * h->b2[i]) * inv_z * sy;
    }
}

/* Bilinear sample at pixel coordinates (x, y), clamped to the border (grid_sample with
 * border padding), from the pixel's 2 x 2 neighbourhood. */
INLINE float sample(const Image *im, float x, float y) {
    x = clampf(x, 0.0f, (float)(im->w - 1)), y = clampf(y, 0.0f, (float)(im->h - 1));
    int32_t x0 = (int32_t)x, y0 = (int32_t)y;
    uint64_t q = im->quad[y0 * im->w + x0];
    float fx = x - (float)x0, fy = y - (float)y0;
    float g0 = (float)(q & 0xFFFF), g1 = (float)((q >> 16) & 0xFFFF);
    float u0 = (float)((q >> 32) & 0xFFFF), u1 = (float)(q >> 48);
    float top = g0 + fx * (g1 - g0), bottom = u0 + fx * (u1 - u0);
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

#if defined(__AVX2__) && defined(__FMA__)
/* The first-order warps of 8 pixels of a block, as affine_sample reads them. */
typedef struct {
    __m256 q0, a0, b0, q1, a1, b1;
} Warp8;

INLINE Warp8 warp8(const Warp *wp, int i) {
    Warp8 w = {_mm256_load_ps(wp->q0 + i), _mm256_load_ps(wp->a0 + i),
               _mm256_load_ps(wp->b0 + i), _mm256_load_ps(wp->q1 + i),
               _mm256_load_ps(wp->a1 + i), _mm256_load_ps(wp->b1 + i)};
    return w;
}

/* affine_sample for 8 pixels at once: 8 64-bit loads fetch their 2 x 2 neighbourhoods (the
 * AVX2 gathers are slower on AMD Zen 3: docs/dense.md). Lanes past the block's last pixel
 * compute on stale values, clamped into the image. */
INLINE __m256 affine_sample8(const Image *im, const Warp8 *w, __m256 dx, __m256 dy) {
    const __m256 zero = _mm256_setzero_ps();
    const __m256i low16 = _mm256_set1_epi32(0xFFFF);
    __m256 x = _mm256_fmadd_ps(dy, w->b0, _mm256_fmadd_ps(dx, w->a0, w->q0));
    __m256 y = _mm256_fmadd_ps(dy, w->b1, _mm256_fmadd_ps(dx, w->a1, w->q1));
    /* max_ps returns its second operand for NaN, as maxf */
    x = _mm256_min_ps(_mm256_max_ps(x, zero), _mm256_set1_ps((float)(im->w - 1)));
    y = _mm256_min_ps(_mm256_max_ps(y, zero), _mm256_set1_ps((float)(im->h - 1)));
    __m256i x0 = _mm256_cvttps_epi32(x), y0 = _mm256_cvttps_epi32(y);
    __m256 fx = _mm256_sub_ps(x, _mm256_cvtepi32_ps(x0));
    __m256 fy = _mm256_sub_ps(y, _mm256_cvtepi32_ps(y0));
    __m256i o = _mm256_add_epi32(_mm256_mullo_epi32(y0, _mm256_set1_epi32(im->w)), x0);
    ALIGNED uint32_t at[8]; /* unsigned: no sign extension before the loads */
    _mm256_store_si256((__m256i *)at, o);
    const int64_t *quad = (const int64_t *)im->quad;
    /* lanes 0, 1, 4, 5 and 2, 3, 6, 7: the shuffles below then restore the order */
    __m256 lo = _mm256_castsi256_ps(
        _mm256_set_epi64x(quad[at[5]], quad[at[4]], quad[at[1]], quad[at[0]]));
    __m256 hi = _mm256_castsi256_ps(
        _mm256_set_epi64x(quad[at[7]], quad[at[6]], quad[at[3]], quad[at[2]]));
    /* the low 32 bits of each neighbourhood (the pixel and its right neighbour), the high */
    __m256i top = _mm256_castps_si256(_mm256_shuffle_ps(lo, hi, 0x88));
    __m256i bottom = _mm256_castps_si256(_mm256_shuffle_ps(lo, hi, 0xDD));
    __m256 rows[2];
    for (int r = 0; r < 2; ++r) {
        __m256i both = r ? bottom : top;
        __m256 l = _mm256_cvtepi32_ps(_mm256_and_si256(both, low16));
        __m256 h = _mm256_cvtepi32_ps(_mm256_srli_epi32(both, 16));
        rows[r] = _mm256_fmadd_ps(fx, _mm256_sub_ps(h, l), l);
    }
    __m256 value = _mm256_fmadd_ps(fy, _mm256_sub_ps(rows[1], rows[0]), rows[0]);
    return _mm256_mul_ps(value, _mm256_set1_ps(1.0f / 256.0f));
}

/* WINDOW_SUMS(affine_sample), 8 pixels at a time, each 8 through the whole window with
 * its warp and sums in registers; 8 pixels of which the view counts for none (``counts``
 * [BLOCK], 0 past m) keep zero sums, a cost of 2 that the aggregation never reads. */
INLINE void affine_sums8(const Image *im, const Warp *wp, int m, const float *restrict off,
                         int64_t S, const float *restrict wt, const float *restrict wr,
                         int64_t stride, const uint8_t *restrict counts, float *mean,
                         float *cov, float *sq) {
    for (int i = 0; i < m; i += 8) {
        uint64_t any;
        memcpy(&any, counts + i, sizeof any);
        if (any == 0) continue;
        const Warp8 w = warp8(wp, i);
        const __m256 f = affine_sample8(im, &w, _mm256_set1_ps(off[0]), _mm256_set1_ps(off[1]));
        __m256 sm = _mm256_setzero_ps(), sc = sm, ss = sm;
        for (int64_t j = 1; j < S; ++j) {
            __m256 d = _mm256_sub_ps(affine_sample8(im, &w, _mm256_set1_ps(off[2 * j]),
                                                    _mm256_set1_ps(off[2 * j + 1])), f);
            __m256 dw = _mm256_mul_ps(_mm256_loadu_ps(wt + j * stride + i), d);
            sm = _mm256_add_ps(sm, dw);
            sc = _mm256_fmadd_ps(_mm256_loadu_ps(wr + j * stride + i), d, sc);
            ss = _mm256_fmadd_ps(dw, d, ss);
        }
        _mm256_store_ps(mean + i, sm), _mm256_store_ps(cov + i, sc), _mm256_store_ps(sq + i, ss);
    }
}
#endif

/* NCC cost [m] of the windows ``wp`` against the reference statistics (wt, wr: sample j's
 * row at j * stride; var_r [m]), as ncc_cost. */
INLINE void window_cost(const Image *im, const Warp *wp, int m, int exact,
                        const float *restrict off, int64_t S, const float *restrict wt,
                        const float *restrict wr, int64_t stride,
                        const float *restrict var_r, const uint8_t *restrict counts,
                        float *restrict cost) {
    ALIGNED float first[BLOCK], mean[BLOCK], cov[BLOCK], sq[BLOCK];
    for (int i = 0; i < BLOCK; ++i) mean[i] = cov[i] = sq[i] = 0.0f;
    if (exact) {
        WINDOW_SUMS(exact_sample)
    } else {
#if defined(__AVX2__) && defined(__FMA__)
        affine_sums8(im, wp, m, off, S, wt, wr, stride, counts, mean, cov, sq);
#else
        WINDOW_SUMS(affine_sample)
#endif
    }
    for (int i = 0; i < m; ++i) { /* no branch: the loop vectorises */
        float var_s = sq[i] - mean[i] * mean[i];
        float c = clampf(1.0f - cov[i] / sqrtf(maxf(var_r[i] * var_s, 1e-12f)), 0.0f, 2.0f);
        cost[i] = var_s > 1e-5f && var_r[i] > 1e-5f ? c : 2.0f;
    }
}
