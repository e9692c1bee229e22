/* The matching cost of colmask's PatchMatch (estimator.py), as CPU loops.
 *
 * colmask_cost computes what TorchKernel.cost (kernels/torch.py) computes: per
 * hypothesis k, pixel n and source view, the plane (n / d times K_r^-1), its homography,
 * the source window seen through it and sampled bilinearly (grid_sample with
 * align_corners and border padding), its bilateral-weighted NCC cost against the reference
 * window (ncc_cost), the deformable support's anchor windows (Eq. 19), whether the view
 * counts (Eq. 17), the geometric term of the geometric pass, and ACMM's view-weighted
 * aggregation over the views (_aggregate). PyTorch writes every sample's coordinates and
 * grey level to memory and reads them back several times; here they stay in registers, and
 * the loops over a block of pixels vectorise (docs/dense.md, "The native kernel").
 *
 * Built by kernels/native.py with the system C compiler on first use; no Python or
 * torch headers. Each entry point takes one argument struct (CostArgs, PropagateArgs,
 * WindowStatsArgs below), which native.py mirrors as a ctypes.Structure field by field;
 * colmask_args_size lets it check the layouts agree. colmask_cost's fields, all arrays
 * C-contiguous; float32 unless said:
 *   views [V]           SourceView below, one per source (native.py's ctypes mirror)
 *   K_r, K_inv [3 x 3]  reference intrinsics and their inverse; rays [HW x 3] K_r^-1 p
 *   gw, gmax            the geometric term's weight (0: none) and cap (px)
 *   idx [N] int64       reference pixels, flat in an image of row pixels and HW in all
 *   depth [N x K], normal [N x K x 3]: the hypotheses (camera frame)
 *   off [S x 2], wt_all, wr_all [S x HW], var_all [HW]: the centre window's samples
 *                       (dx, dy), and for every reference pixel the weights (summing to 1
 *                       over S), the weights times the centred reference samples and their
 *                       weighted variance (CostKernel.stats)
 *   na anchors (0: none): anchors [N x na] int64 flat anchor pixels (-1: none), aoff
 *                       [Sa x 2] and awt_all, awr_all [Sa x HW], avar_all [HW] the anchor
 *                       window's likewise; lam: Eq. 19's centre weight
 *   exact = 0: each window warped to first order about its centre (affine_window);
 *   exact = 1: the perspective division at every sample
 *   good, lo, hi        view selection's good-cost threshold; the depth range
 *   scratch [V x K x N] float and [(V + 1) x K x N] uint8: per-view costs and Eq. 17
 *                       validity, then whether the plane faces the camera
 * Output: out [N x K], the aggregated cost, +inf where no view counts, the depth is out of
 * range or the plane is seen from behind.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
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
/* The entry points unpack their argument struct into these, compiled as they were when
 * they took positional arguments (inlined, their float code could be contracted anew). */
#define NOINLINE __attribute__((noinline))
#define ALIGNED __attribute__((aligned(32)))

typedef struct {
    const uint64_t *quad; /* [h x w] 2 x 2 neighbourhoods (SourceView.quad) */
    int32_t w, h;
    float sx, sy; /* grid_sample coordinates -> pixels: (u + 1) * sx */
} Image;

/* One source view; native.SourceView mirrors it. */
typedef struct {
    /* [h x w] per pixel its 2 x 2 neighbourhood as grey levels x 256 in uint16: the pixel,
     * its right, lower and lower-right neighbours (border pixels repeated; native.py's
     * quad_image: exact, see there), so that one 64-bit load serves a bilinear sample */
    const uint64_t *quad;
    const uint8_t *valid;  /* [h x w] 1 = mask-valid */
    const float *depth;    /* [h x w] its depth map for the geometric term; NULL: none */
    int64_t h, w;
    float A[9], b[3]; /* N K_s R K_r^-1 and N K_s t (N: pixels -> grid_sample coordinates) */
    float K_inv[9], R[9], t[3]; /* K_s^-1; src_from_ref rotation and translation */
} SourceView;

/* The window's warps, samples and NCC: window_cost and what it calls. */
#include "ncc_window.c"

/* The geometric term of the block's pixels: gw times the forward-backward reprojection
 * error (px, capped at gmax) of reference pixel (px, py) through its source pixel (sx, sy)
 * and the source's depth ds there (0: none), gw * gmax where the view does not count
 * (TorchKernel._reprojection_error). No branch: the loop vectorises. */
INLINE void geometric_term(const SourceView *v, const float *restrict K_r, int m,
                           const float *restrict px, const float *restrict py,
                           const float *restrict sx, const float *restrict sy,
                           const float *restrict ds, const uint8_t *restrict counts,
                           float gw, float gmax, float *restrict out) {
    const float *Ki = v->K_inv, *R = v->R, *t = v->t;
    for (int i = 0; i < m; ++i) {
        float X[3], Y[3];
        for (int r = 0; r < 3; ++r) /* X_s = K_s^-1 (sx, sy, 1) d_s - t */
            X[r] = (Ki[3 * r] * sx[i] + Ki[3 * r + 1] * sy[i] + Ki[3 * r + 2]) * ds[i] - t[r];
        for (int r = 0; r < 3; ++r) /* X_r = R^T X */
            Y[r] = R[r] * X[0] + R[3 + r] * X[1] + R[6 + r] * X[2];
        float pz = K_r[6] * Y[0] + K_r[7] * Y[1] + K_r[8] * Y[2];
        float bx = (K_r[0] * Y[0] + K_r[1] * Y[1] + K_r[2] * Y[2]) / pz - px[i];
        float by = (K_r[3] * Y[0] + K_r[4] * Y[1] + K_r[5] * Y[2]) / pz - py[i];
        float err = sqrtf(bx * bx + by * by); /* NaN or inf where pz is 0: not kept below */
        int kept = counts[i] && ds[i] > 0 && pz > 0 && err < gmax;
        out[i] = gw * (kept ? err : gmax);
    }
}

/* A block of pixels and their reference side, gathered once for every view and hypothesis:
 * the centre window's statistics [S x BLOCK] and [BLOCK], and per anchor (ax < 0: none) its
 * pixel and window statistics [Sa x na x BLOCK] and [na x BLOCK]. */
typedef struct {
    int m;
    float px[BLOCK], py[BLOCK], var[BLOCK];
    float *wt, *wr, *ax, *ay, *awt, *awr, *avar;
    float *m0, *m1, *m2, *z; /* [K x BLOCK] each hypothesis's plane m and depth */
} Block;

/* One view's cost [K x N] (Eq. 19, plus the geometric term where the view has a depth map)
 * and Eq. 17 validity [K x N] at the block of pixels from n0. Each step is a loop over the
 * block's pixels; only the lookups in the source's mask and depth map are scalar. */
static void view_cost(const SourceView *v, const Block *blk, int64_t n0, int64_t N,
                      const float *restrict K_r, float gw, float gmax, int64_t K,
                      const float *restrict off, int64_t S, int64_t na,
                      const float *restrict aoff, int64_t Sa, float lam, int32_t exact,
                      float *restrict cost, uint8_t *restrict ok) {
    const int32_t h = (int32_t)v->h, w = (int32_t)v->w;
    const float *A = v->A, *b = v->b;
    const Image im = {v->quad, w, h, 0.5f * (float)(w - 1), 0.5f * (float)(h - 1)};
    const int m = blk->m;
    const float *px = blk->px, *py = blk->py;
    for (int64_t k = 0; k < K; ++k) {
        const int64_t kn = k * N + n0;
        Warp hom, wp; /* hom: the homographies, exact terms; wp: the windows sampled */
        ALIGNED float sxf[BLOCK], syf[BLOCK], ds[BLOCK], centre[BLOCK], geometric[BLOCK];
        ALIGNED int32_t at[BLOCK];
        ALIGNED uint8_t counts[BLOCK];
        const float *m0 = blk->m0 + k * BLOCK, *m1 = blk->m1 + k * BLOCK;
        const float *m2 = blk->m2 + k * BLOCK, *z = blk->z + k * BLOCK;
        for (int i = 0; i < m; ++i) {
            /* H p = A p + b / z (m . p = -1 / z on the plane); columns A_j - b m_j */
            hom.q0[i] = A[0] * px[i] + A[1] * py[i] + A[2] + b[0] / z[i];
            hom.q1[i] = A[3] * px[i] + A[4] * py[i] + A[5] + b[1] / z[i];
            hom.q2[i] = A[6] * px[i] + A[7] * py[i] + A[8] + b[2] / z[i];
            hom.a0[i] = A[0] - b[0] * m0[i], hom.b0[i] = A[1] - b[0] * m1[i];
            hom.a1[i] = A[3] - b[1] * m0[i], hom.b1[i] = A[4] - b[1] * m1[i];
            hom.a2[i] = A[6] - b[2] * m0[i], hom.b2[i] = A[7] - b[2] * m1[i];
            /* Eq. 17: the nearest source pixel of the projected centre, -1 outside */
            float zc = hom.q2[i], inv = 1.0f / maxf(zc, 1e-8f);
            float x = rintf((hom.q0[i] * inv + 1.0f) * im.sx);
            float y = rintf((hom.q1[i] * inv + 1.0f) * im.sy);
            int inside = zc > 1e-8f && x >= 0.0f && x < (float)w && y >= 0.0f && y < (float)h;
            sxf[i] = clampf(x, 0.0f, (float)(w - 1)), syf[i] = clampf(y, 0.0f, (float)(h - 1));
            at[i] = inside ? (int32_t)syf[i] * w + (int32_t)sxf[i] : -1;
        }
        for (int i = 0; i < m; ++i) {
            counts[i] = at[i] >= 0 && v->valid[at[i]];
            ok[kn + i] = counts[i];
        }
        for (int i = m; i < BLOCK; ++i) counts[i] = 0;
        if (v->depth != NULL) {
            for (int i = 0; i < m; ++i) ds[i] = counts[i] ? v->depth[at[i]] : 0.0f;
            geometric_term(v, K_r, m, px, py, sxf, syf, ds, counts, gw, gmax, geometric);
        } else {
            for (int i = 0; i < m; ++i) geometric[i] = 0.0f;
        }
        set_warps(&wp, hom.q0, hom.q1, hom.q2, &hom, m, &im, exact);
        window_cost(&im, &wp, m, exact, off, S, blk->wt, blk->wr, BLOCK, blk->var, counts,
                    centre);
        if (na > 0) { /* Eq. 19: the centre term and the mean over mask-valid anchors */
            ALIGNED float sum[BLOCK] = {0}, count[BLOCK] = {0}, anchor[BLOCK];
            ALIGNED float q0[BLOCK], q1[BLOCK], q2[BLOCK];
            for (int64_t a = 0; a < na; ++a) {
                const float *ax = blk->ax + a * BLOCK, *ay = blk->ay + a * BLOCK;
                for (int i = 0; i < m; ++i) { /* H q = A q - b (m . q) at the anchor pixel q */
                    float mq = m0[i] * ax[i] + m1[i] * ay[i] + m2[i];
                    q0[i] = A[0] * ax[i] + A[1] * ay[i] + A[2] - b[0] * mq;
                    q1[i] = A[3] * ax[i] + A[4] * ay[i] + A[5] - b[1] * mq;
                    q2[i] = A[6] * ax[i] + A[7] * ay[i] + A[8] - b[2] * mq;
                }
                set_warps(&wp, q0, q1, q2, &hom, m, &im, exact);
                window_cost(&im, &wp, m, exact, aoff, Sa, blk->awt + a * BLOCK,
                            blk->awr + a * BLOCK, na * BLOCK, blk->avar + a * BLOCK, counts,
                            anchor);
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

/* The reference side of the block from n0: pixels idx [N] (flat, ``row`` pixels a row) and
 * anchors [N x na] (flat, -1 = none), their statistics gathered from the whole-image ones
 * (wt_all, wr_all [S x HW], var_all [HW]; the anchor window's likewise). */
static void gather_block(Block *blk, int64_t n0, int64_t N, const int64_t *restrict idx,
                         const float *restrict K_inv, const float *restrict rays,
                         const float *restrict depth, const float *restrict normal, int64_t K,
                         uint8_t *restrict front, int64_t row, int64_t HW, int64_t S,
                         const float *restrict wt_all,
                         const float *restrict wr_all, const float *restrict var_all,
                         int64_t na, const int64_t *restrict anchors, int64_t Sa,
                         const float *restrict awt_all, const float *restrict awr_all,
                         const float *restrict avar_all) {
    const int m = blk->m = (int)(N - n0 < BLOCK ? N - n0 : BLOCK);
    for (int i = 0; i < m; ++i) {
        int64_t p = idx[n0 + i];
        blk->px[i] = (float)(p % row), blk->py[i] = (float)(p / row), blk->var[i] = var_all[p];
    }
    /* the planes n . X + d = 0 through X = z K_r^-1 p, as m = n / d times K_r^-1 (a row
     * vector): d = -z n . ray, and a plane seen from behind (d <= 0) is none at all */
    for (int i = 0; i < m; ++i) {
        const float *ray = rays + 3 * idx[n0 + i];
        for (int64_t k = 0; k < K; ++k) {
            const float *nk = normal + ((n0 + i) * K + k) * 3, z = depth[(n0 + i) * K + k];
            float d = -z * (nk[0] * ray[0] + nk[1] * ray[1] + nk[2] * ray[2]);
            float inv = 1.0f / maxf(d, 1e-9f);
            float n0_ = nk[0] * inv, n1_ = nk[1] * inv, n2_ = nk[2] * inv;
            blk->m0[k * BLOCK + i] = n0_ * K_inv[0] + n1_ * K_inv[3] + n2_ * K_inv[6];
            blk->m1[k * BLOCK + i] = n0_ * K_inv[1] + n1_ * K_inv[4] + n2_ * K_inv[7];
            blk->m2[k * BLOCK + i] = n0_ * K_inv[2] + n1_ * K_inv[5] + n2_ * K_inv[8];
            blk->z[k * BLOCK + i] = z;
            front[k * N + n0 + i] = d > 1e-9f;
        }
    }
    for (int64_t j = 0; j < S; ++j)
        for (int i = 0; i < m; ++i) {
            blk->wt[j * BLOCK + i] = wt_all[j * HW + idx[n0 + i]];
            blk->wr[j * BLOCK + i] = wr_all[j * HW + idx[n0 + i]];
        }
    for (int64_t a = 0; a < na; ++a)
        for (int i = 0; i < m; ++i) {
            int64_t q = anchors[(n0 + i) * na + a], p = q < 0 ? 0 : q; /* none: pixel 0 */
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

/* colmask_cost's arguments (the header comment); native.CostArgs mirrors it. */
typedef struct {
    const SourceView *views;
    int64_t V;
    const float *K_r, *K_inv, *rays;
    float gw, gmax;
    const int64_t *idx;
    int64_t row, HW;
    const float *depth, *normal;
    int64_t K, N;
    const float *off;
    int64_t S;
    const float *wt_all, *wr_all, *var_all;
    int64_t na;
    const int64_t *anchors;
    const float *aoff;
    int64_t Sa;
    const float *awt_all, *awr_all, *avar_all;
    float lam;
    int32_t exact;
    float good, lo, hi;
    float *scratch;
    uint8_t *scratch_ok;
    float *out;
} CostArgs;

NOINLINE static int cost(const SourceView *restrict views, int64_t V, const float *restrict K_r,
                         const float *restrict K_inv, const float *restrict rays, float gw,
                         float gmax, const int64_t *restrict idx, int64_t row, int64_t HW,
                         const float *restrict depth, const float *restrict normal, int64_t K,
                         int64_t N, const float *restrict off, int64_t S,
                         const float *restrict wt_all, const float *restrict wr_all,
                         const float *restrict var_all, int64_t na, const int64_t *restrict anchors,
                         const float *restrict aoff, int64_t Sa, const float *restrict awt_all,
                         const float *restrict awr_all, const float *restrict avar_all, float lam,
                         int32_t exact, float good, float lo, float hi, float *restrict scratch,
                         uint8_t *restrict scratch_ok, float *restrict out) {
    Block blk;
    float *buffer = malloc(sizeof(float) * BLOCK * (2 * S + na * (2 * Sa + 4) + 4 * K));
    if (buffer == NULL) return -1;
    blk.wt = buffer, blk.wr = blk.wt + S * BLOCK, blk.awt = blk.wr + S * BLOCK;
    blk.awr = blk.awt + Sa * na * BLOCK, blk.avar = blk.awr + Sa * na * BLOCK;
    blk.ay = blk.avar + na * BLOCK, blk.ax = blk.ay + na * BLOCK; /* ax, then the has flags */
    blk.m0 = blk.ax + 2 * na * BLOCK, blk.m1 = blk.m0 + K * BLOCK, blk.m2 = blk.m1 + K * BLOCK;
    blk.z = blk.m2 + K * BLOCK;
    /* block by block, every view and hypothesis: the block's reference side stays in the
     * cache meanwhile */
    const int64_t KN = K * N;
    uint8_t *front = scratch_ok + V * KN; /* whether each plane faces the camera */
    for (int64_t n0 = 0; n0 < N; n0 += BLOCK) {
        gather_block(&blk, n0, N, idx, K_inv, rays, depth, normal, K, front, row, HW, S,
                     wt_all, wr_all, var_all, na, anchors, Sa, awt_all, awr_all, avar_all);
        for (int64_t v = 0; v < V; ++v)
            view_cost(views + v, &blk, n0, N, K_r, gw, gmax, K, off, S, na, aoff, Sa, lam, exact,
                      scratch + v * KN, scratch_ok + v * KN);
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
            float total = 0.0f, acc = 0.0f, z = depth[n * K + k];
            for (int64_t v = 0; v < V && v < 64; ++v) {
                float wv = scratch_ok[v * KN + k * N + n] ? (sum > 0 ? weight[v] : 1.0f) : 0.0f;
                total += wv, acc += wv * scratch[v * KN + k * N + n];
            }
            int keep = total > 0 && z >= lo && z <= hi && isfinite(z) && front[k * N + n];
            out[n * K + k] = keep ? acc / maxf(total, 1e-12f) : INFINITY;
        }
    }
    return 0;
}

/* Returns 0, or -1 when the block buffers cannot be allocated. */
int colmask_cost(const CostArgs *a) {
    return cost(a->views, a->V, a->K_r, a->K_inv, a->rays, a->gw, a->gmax, a->idx, a->row,
                a->HW, a->depth, a->normal, a->K, a->N, a->off, a->S, a->wt_all, a->wr_all,
                a->var_all, a->na, a->anchors, a->aoff, a->Sa, a->awt_all, a->awr_all,
                a->avar_all, a->lam, a->exact, a->good, a->lo, a->hi, a->scratch,
                a->scratch_ok, a->out);
}

/* ACMM's propagation candidates (CostKernel.propagate): for each pixel idx[n] (flat, W a
 * row) and region r (offsets off [M x 2], region r the rows start[r] to start[r + 1] - 1),
 * the neighbour of lowest cost (the first of equal ones; +inf outside the image), and its
 * plane [z_out [N x R], n_out [N x R x 3]] met along the pixel's ray: its own depth where
 * the plane does not face the ray, the pixel's own plane where the neighbour has no finite
 * cost. cost, depth [HW]; normal, rays [HW x 3]. The arguments as one PropagateArgs
 * (native.PropagateArgs mirrors it). */
typedef struct {
    const float *cost, *depth, *normal, *rays;
    int64_t H, W;
    const int64_t *idx;
    int64_t N;
    const int32_t *off;
    const int64_t *start;
    int64_t R;
    float *z_out, *n_out;
} PropagateArgs;

NOINLINE static void propagate(const float *restrict cost, const float *restrict depth,
                               const float *restrict normal, const float *restrict rays,
                               int64_t H, int64_t W, const int64_t *restrict idx, int64_t N,
                               const int32_t *restrict off, const int64_t *restrict start,
                               int64_t R, float *restrict z_out, float *restrict n_out) {
    for (int64_t n = 0; n < N; ++n) {
        const int64_t p = idx[n], x = p % W, y = p / W;
        const float *ray = rays + 3 * p;
        for (int64_t r = 0; r < R; ++r) {
            int64_t best = start[r];
            float low = INFINITY;
            for (int64_t j = start[r]; j < start[r + 1]; ++j) {
                int64_t cx = x + off[2 * j], cy = y + off[2 * j + 1];
                float c = cx >= 0 && cx < W && cy >= 0 && cy < H ? cost[cy * W + cx] : INFINITY;
                if (c < low) low = c, best = j;
            }
            int64_t cx = x + off[2 * best], cy = y + off[2 * best + 1];
            cx = cx < 0 ? 0 : cx >= W ? W - 1 : cx, cy = cy < 0 ? 0 : cy >= H ? H - 1 : cy;
            const int64_t q = cy * W + cx;
            const float *nq = normal + 3 * q, *rq = rays + 3 * q;
            float *zo = z_out + n * R + r, *no = n_out + 3 * (n * R + r);
            if (!isfinite(cost[q])) { /* unusable: the pixel's own hypothesis */
                *zo = depth[p], no[0] = normal[3 * p], no[1] = normal[3 * p + 1];
                no[2] = normal[3 * p + 2];
                continue;
            }
            float denom = nq[0] * ray[0] + nq[1] * ray[1] + nq[2] * ray[2];
            float along = nq[0] * rq[0] + nq[1] * rq[1] + nq[2] * rq[2];
            float z = depth[q] * along / (fabsf(denom) > 1e-6f ? denom : 1.0f);
            *zo = denom < -1e-6f && z > 0 ? z : depth[q];
            no[0] = nq[0], no[1] = nq[1], no[2] = nq[2];
        }
    }
}

void colmask_propagate(const PropagateArgs *a) {
    propagate(a->cost, a->depth, a->normal, a->rays, a->H, a->W, a->idx, a->N, a->off, a->start,
              a->R, a->z_out, a->n_out);
}

/* A grey level 0-255 times 256, rounded to even, in a uint16. */
static inline uint64_t level(float g) {
    return (uint64_t)clampf(rintf(g * 256.0f), 0.0f, 65535.0f);
}

/* Each pixel's 2 x 2 neighbourhood of a grey image [H x W] as a source is sampled
 * (SourceView.quad): the pixel, its right, lower and lower-right neighbours (the last
 * column and row repeated) as four uint16 levels, low to high. */
void colmask_quad(const float *restrict gray, int64_t H, int64_t W, uint64_t *restrict out) {
    for (int64_t y = 0; y < H; ++y) {
        const float *row = gray + y * W, *below = gray + (y + 1 < H ? y + 1 : y) * W;
        uint64_t *dst = out + y * W;
        for (int64_t x = 0; x < W; ++x) {
            const int64_t r = x + 1 < W ? x + 1 : x;
            dst[x] = level(row[x]) | level(row[r]) << 16 | level(below[x]) << 32
                     | level(below[r]) << 48;
        }
    }
}

/* The reference side of the cost for every pixel of a grey image [H x W]
 * (CostKernel.window_stats): over the window's offsets off [S x 2] (clamped at the
 * border), the bilateral weights w [S x HW] (exp(-|o|^2 / 2 sigma_s^2 - (g - g_c)^2 /
 * 2 sigma_c^2), normalised to sum 1), w times the samples minus their weighted mean
 * wr [S x HW], and their weighted variance var [HW]. The arguments as one WindowStatsArgs
 * (native.WindowStatsArgs mirrors it). Returns 0, or -1 when its buffer cannot be
 * allocated. */
typedef struct {
    const float *gray;
    int64_t H, W;
    const int32_t *off;
    int64_t S;
    float sigma_s, sigma_c;
    float *w, *wr, *var;
} WindowStatsArgs;

NOINLINE static int window_stats(const float *restrict gray, int64_t H, int64_t W,
                                 const int32_t *restrict off, int64_t S, float sigma_s,
                                 float sigma_c, float *restrict w, float *restrict wr,
                                 float *restrict var) {
    const int64_t HW = H * W;
    const float cs = 1.0f / (2.0f * sigma_s * sigma_s), cc = 1.0f / (2.0f * sigma_c * sigma_c);
    float *r = malloc(sizeof(float) * 2 * (size_t)S);
    if (r == NULL) return -1;
    float *e = r + S;
    for (int64_t p = 0; p < HW; ++p) {
        const int64_t x = p % W, y = p / W;
        const float g = gray[p];
        float sum = 0.0f, mean = 0.0f, v = 0.0f;
        for (int64_t j = 0; j < S; ++j) {
            int64_t sx = x + off[2 * j], sy = y + off[2 * j + 1];
            sx = sx < 0 ? 0 : sx >= W ? W - 1 : sx, sy = sy < 0 ? 0 : sy >= H ? H - 1 : sy;
            float dx = (float)off[2 * j], dy = (float)off[2 * j + 1];
            r[j] = gray[sy * W + sx];
            e[j] = expf(-(dx * dx + dy * dy) * cs - (r[j] - g) * (r[j] - g) * cc);
            sum += e[j];
        }
        for (int64_t j = 0; j < S; ++j) e[j] /= sum, mean += e[j] * r[j];
        for (int64_t j = 0; j < S; ++j) {
            float rc = r[j] - mean;
            w[j * HW + p] = e[j], wr[j * HW + p] = e[j] * rc, v += e[j] * rc * rc;
        }
        var[p] = v > 0.0f ? v : 0.0f;
    }
    free(r);
    return 0;
}

int colmask_window_stats(const WindowStatsArgs *a) {
    return window_stats(a->gray, a->H, a->W, a->off, a->S, a->sigma_s, a->sigma_c, a->w, a->wr,
                        a->var);
}

/* sizeof CostArgs (0), PropagateArgs (1), WindowStatsArgs (2), -1 otherwise: native.py
 * refuses a library whose structs do not match its ctypes mirrors. */
int64_t colmask_args_size(int32_t which) {
    switch (which) {
    case 0: return (int64_t)sizeof(CostArgs);
    case 1: return (int64_t)sizeof(PropagateArgs);
    case 2: return (int64_t)sizeof(WindowStatsArgs);
    default: return -1;
    }
}
