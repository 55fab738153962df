/* The attention of fa's extractors, scores, softmax and value product in one pass per block.

   fa_cli/native.py compiles this file on first use and fa_cli/nets.py calls it through
   ctypes; without a C compiler nets.py runs the same functions as torch ops. Six kernels,
   each with its backward:

   fa_core, Frame Attention from H~ to ReLU(Z^) (nets.FrameAttentionExtractor): the effective
   queries, the attention below, the output projection and the ReLU, sample by sample. Its
   attention, per sample b, with d tokens, F frames, H heads and C = d * H columns
   c = i * H + h (query i, head h):

     scores[j, c] = sum_f h~[j, f] q[c, f]           keys and values are H~ itself
     weights[j, c] = softmax over j of scores[j, c]
     att[c, f] = sum_j weights[j, c] h~[j, f]         row i of A_h H~, head h

   with h (n, d, F), q (n, C, F), weights (n, d, C), att (n, C, F).

   variant_attend, the variants' attention block (nets._NewestFrameAttention): per sample and
   head softmax(q k^T) v, the scores from the newest frame's features and products of the
   folded weights, the values formed in the kernel (Hard-Gated Attention reads its output).

   feature_core, Feature- and Selective-Attention from the newest frame's features to ReLU(Z^)
   (nets._NewestFrameAttention.attend_relu): variant_attend's blocks, the output projection and
   the ReLU, a group of samples at a time.

   fa_fold, Frame Attention's folds: the products of its weights that fa_core's queries and
   output projection are formed from, once per batch (a dozen torch ops on matrices of a few
   hundred values each, forward and backward, where each op's fixed cost is the cost).

   variant_fold, the variants' folds that variant_attend reads, likewise once per batch.

   feature_readout, Hard-Gated Attention's per-feature read-out (nets.HardGatedAttentionExtractor):
   two dot products per sample and feature, where torch's batched products are at their slowest.

   Every array is float32 and C-contiguous (the rows of the variants' x may lie further apart).
   A block's scores (12.5 kB at 28 tokens) stay in the core's cache from the product through
   the softmax to the value product, where torch's ops pass them through memory kernel by
   kernel. The inner loops run over contiguous values, and the compiler vectorizes them. */

#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef __SSE__ /* every x86-64 CPU; AVX's part is under __AVX__ below */
#include <immintrin.h>
#endif

/* exp(x) for x <= 0 (a score minus its column's maximum): Cephes' expf polynomial, within
   2 float32 ulp; 0 below -87.3, where exp(x) is a subnormal float, as the torch path's
   flushed softmax gives. */
static inline float exp_nonpositive(float x) {
    const float below = x < -87.3f;
    x = below ? -87.3f : x; /* keeps 2^n a normal float; the result is 0 then anyway */
    float n = __builtin_floorf(x * 1.44269504088896341f + 0.5f);
    float r = x - n * 0.693359375f + n * 2.12194440e-4f;
    float p = ((((1.9875691500e-4f * r + 1.3981999507e-3f) * r + 8.3334519073e-3f) * r
                + 4.1665795894e-2f) * r + 1.6666665459e-1f) * r + 5.0000001201e-1f;
    float y = p * r * r + r + 1.0f;
    int32_t bits = ((int32_t)n + 127) << 23;
    float two_n;
    memcpy(&two_n, &bits, sizeof two_n);
    return below ? 0.0f : y * two_n;
}

/* (rows, cols) -> (cols, rows), the input's rows `ld_in` floats apart and the output's `ld_out` */
static void transpose_strided(int rows, int cols, const float *restrict in, int ld_in, float *restrict out, int ld_out) {
    for (int r = 0; r < rows; r++)
        for (int c = 0; c < cols; c++) out[(size_t)c * ld_out + r] = in[(size_t)r * ld_in + c];
}

/* (rows, cols) -> (cols, rows) as transpose_strided, 8 x 8 blocks in registers where AVX has them */
static void transpose8(int rows, int cols, const float *restrict in, int ld_in, float *restrict out, int ld_out) {
    int r = 0;
#ifdef __AVX__
    if (cols % 8 == 0)
        for (; r + 8 <= rows; r += 8)
            for (int c = 0; c < cols; c += 8) {
                const float *p = in + (size_t)r * ld_in + c;
                __m256 r0 = _mm256_loadu_ps(p), r1 = _mm256_loadu_ps(p + ld_in), r2 = _mm256_loadu_ps(p + 2 * (size_t)ld_in),
                       r3 = _mm256_loadu_ps(p + 3 * (size_t)ld_in), r4 = _mm256_loadu_ps(p + 4 * (size_t)ld_in),
                       r5 = _mm256_loadu_ps(p + 5 * (size_t)ld_in), r6 = _mm256_loadu_ps(p + 6 * (size_t)ld_in),
                       r7 = _mm256_loadu_ps(p + 7 * (size_t)ld_in);
                __m256 t0 = _mm256_unpacklo_ps(r0, r1), t1 = _mm256_unpackhi_ps(r0, r1), t2 = _mm256_unpacklo_ps(r2, r3),
                       t3 = _mm256_unpackhi_ps(r2, r3), t4 = _mm256_unpacklo_ps(r4, r5), t5 = _mm256_unpackhi_ps(r4, r5),
                       t6 = _mm256_unpacklo_ps(r6, r7), t7 = _mm256_unpackhi_ps(r6, r7);
                __m256 s0 = _mm256_shuffle_ps(t0, t2, 0x44), s1 = _mm256_shuffle_ps(t0, t2, 0xEE), s2 = _mm256_shuffle_ps(t1, t3, 0x44),
                       s3 = _mm256_shuffle_ps(t1, t3, 0xEE), s4 = _mm256_shuffle_ps(t4, t6, 0x44), s5 = _mm256_shuffle_ps(t4, t6, 0xEE),
                       s6 = _mm256_shuffle_ps(t5, t7, 0x44), s7 = _mm256_shuffle_ps(t5, t7, 0xEE);
                float *o = out + (size_t)c * ld_out + r;
                _mm256_storeu_ps(o, _mm256_permute2f128_ps(s0, s4, 0x20));
                _mm256_storeu_ps(o + ld_out, _mm256_permute2f128_ps(s1, s5, 0x20));
                _mm256_storeu_ps(o + 2 * (size_t)ld_out, _mm256_permute2f128_ps(s2, s6, 0x20));
                _mm256_storeu_ps(o + 3 * (size_t)ld_out, _mm256_permute2f128_ps(s3, s7, 0x20));
                _mm256_storeu_ps(o + 4 * (size_t)ld_out, _mm256_permute2f128_ps(s0, s4, 0x31));
                _mm256_storeu_ps(o + 5 * (size_t)ld_out, _mm256_permute2f128_ps(s1, s5, 0x31));
                _mm256_storeu_ps(o + 6 * (size_t)ld_out, _mm256_permute2f128_ps(s2, s6, 0x31));
                _mm256_storeu_ps(o + 7 * (size_t)ld_out, _mm256_permute2f128_ps(s3, s7, 0x31));
            }
#endif
    transpose_strided(rows - r, cols, in + (size_t)r * ld_in, ld_in, out + r, ld_out); /* the rows left */
}

/* (rows, cols) -> (cols, rows); in 4 x 4 blocks in registers where both are multiples of 4 (Frame
   Attention's (C, F) queries and gradients, F = 4), where the scalar loops' strided stores cost
   a tenth of the kernels' time */
static void transpose(int rows, int cols, const float *restrict in, float *restrict out) {
#ifdef __SSE__
    if (rows % 4 == 0 && cols % 4 == 0) {
        for (int r = 0; r < rows; r += 4)
            for (int c = 0; c < cols; c += 4) {
                const float *p = in + (size_t)r * cols + c;
                __m128 r0 = _mm_loadu_ps(p), r1 = _mm_loadu_ps(p + cols), r2 = _mm_loadu_ps(p + 2 * (size_t)cols),
                       r3 = _mm_loadu_ps(p + 3 * (size_t)cols);
                _MM_TRANSPOSE4_PS(r0, r1, r2, r3);
                float *o = out + (size_t)c * rows + r;
                _mm_storeu_ps(o, r0);
                _mm_storeu_ps(o + rows, r1);
                _mm_storeu_ps(o + 2 * (size_t)rows, r2);
                _mm_storeu_ps(o + 3 * (size_t)rows, r3);
            }
        return;
    }
#endif
    transpose_strided(rows, cols, in, cols, out, rows);
}

/* Both kernels' products are small matrix products (28 x 4 by 4 x 112 for Frame Attention,
   28 x 16 by 16 x 32 for the variants), written as one helper: 4 rows by 16 (or 8) columns of
   the output at a time, held in registers (GCC's and Clang's vector types) while the inner
   dimension runs. The variants pad their queries to a multiple of 8, dp, so that their vectors
   run over whole blocks of 8 queries; the pads are queries of feature 0, whose weights fill the
   weights' padding and never reach u. */
typedef float vec8 __attribute__((vector_size(32)));
typedef int32_t vint8 __attribute__((vector_size(32)));

static inline int padded(int d) { return (d + 7) & ~7; }
static inline vec8 load8(const float *p) { vec8 x; memcpy(&x, p, sizeof x); return x; }
static inline void store8(float *p, vec8 x) { memcpy(p, &x, sizeof x); }
static inline float sum8(vec8 x) { return ((x[0] + x[4]) + (x[1] + x[5])) + ((x[2] + x[6]) + (x[3] + x[7])); }
static inline vec8 max8(vec8 a, vec8 b) { /* a > b ? a : b lane by lane, which is what MAXPS computes */
#ifdef __AVX__
    return (vec8)_mm256_max_ps((__m256)a, (__m256)b); /* one instruction: a chain of maxima runs at one a cycle */
#else
    const vint8 take_a = a > b;
    return (vec8)(((vint8)a & take_a) | ((vint8)b & ~take_a));
#endif
}
static inline vec8 exp8(vec8 x) { /* exp_nonpositive lane by lane: the compiler vectorizes it */
    vec8 y;
    for (int l = 0; l < 8; l++) y[l] = exp_nonpositive(x[l]);
    return y;
}

/* Keeps a vector in a register: GCC otherwise loads it again from memory into each multiply-add
   that reads it, and the loads, not the multiply-adds, then bound the products (two vector loads
   a cycle against two multiply-adds) */
static inline void in_register(vec8 *x) {
#if defined(__GNUC__) && defined(__AVX__)
    __asm__("" : "+x"(*x));
#else
    (void)x;
#endif
}

/* out (m, n) = a (m, k) times b (k, n), or out += that product where `accumulate` is 1; a's element
   (i, p) is a[i * a_row + p * a_col] (so a transposed is the same product with the strides swapped),
   b's and out's rows `ldb` and `ldo` floats apart */
static void matmul(int m, int k, int n, const float *restrict a, int a_row, int a_col, const float *restrict b,
                   int ldb, float *restrict out, int ldo, int accumulate) {
    if (n % 8) { /* not whole vectors: the plain loops */
        for (int i = 0; i < m; i++)
            for (int c = 0; c < n; c++) {
                float sum = accumulate ? out[(size_t)i * ldo + c] : 0.0f;
                for (int p = 0; p < k; p++) sum += a[(size_t)i * a_row + (size_t)p * a_col] * b[(size_t)p * ldb + c];
                out[(size_t)i * ldo + c] = sum;
            }
        return;
    }
    /* 4 rows by 16 columns (8 accumulators: enough to keep both FMA units busy), else by 8 */
    const int wide = n % 16 == 0;
    const vec8 zero = {0};
    int i = 0;
    for (; i + 4 <= m; i += 4) {
        const float *a0 = a + (size_t)i * a_row, *a1 = a0 + a_row, *a2 = a1 + a_row, *a3 = a2 + a_row;
        float *o = out + (size_t)i * ldo;
        for (int c = 0; c < n; c += wide ? 16 : 8) {
            vec8 s0 = accumulate ? load8(o + c) : zero, s1 = accumulate ? load8(o + ldo + c) : zero;
            vec8 s2 = accumulate ? load8(o + 2 * (size_t)ldo + c) : zero, s3 = accumulate ? load8(o + 3 * (size_t)ldo + c) : zero;
            vec8 t0 = zero, t1 = zero, t2 = zero, t3 = zero;
            if (wide && accumulate) {
                t0 = load8(o + c + 8);
                t1 = load8(o + ldo + c + 8);
                t2 = load8(o + 2 * (size_t)ldo + c + 8);
                t3 = load8(o + 3 * (size_t)ldo + c + 8);
            }
            for (int p = 0; p < k; p++) {
                const float *bp = b + (size_t)p * ldb + c;
                vec8 x = load8(bp);
                in_register(&x);
                s0 += a0[(size_t)p * a_col] * x;
                s1 += a1[(size_t)p * a_col] * x;
                s2 += a2[(size_t)p * a_col] * x;
                s3 += a3[(size_t)p * a_col] * x;
                if (wide) {
                    vec8 y = load8(bp + 8);
                    in_register(&y);
                    t0 += a0[(size_t)p * a_col] * y;
                    t1 += a1[(size_t)p * a_col] * y;
                    t2 += a2[(size_t)p * a_col] * y;
                    t3 += a3[(size_t)p * a_col] * y;
                }
            }
            store8(o + c, s0);
            store8(o + ldo + c, s1);
            store8(o + 2 * (size_t)ldo + c, s2);
            store8(o + 3 * (size_t)ldo + c, s3);
            if (wide) {
                store8(o + c + 8, t0);
                store8(o + ldo + c + 8, t1);
                store8(o + 2 * (size_t)ldo + c + 8, t2);
                store8(o + 3 * (size_t)ldo + c + 8, t3);
            }
        }
    }
    for (; i < m; i++)
        for (int c = 0; c < n; c += 8) {
            vec8 sum = accumulate ? load8(out + (size_t)i * ldo + c) : zero;
            for (int p = 0; p < k; p++) sum += a[(size_t)i * a_row + (size_t)p * a_col] * load8(b + (size_t)p * ldb + c);
            store8(out + (size_t)i * ldo + c, sum);
        }
}

/* One sample of Frame Attention's attention: from h~ (d, F) and the effective queries q (C, F)
   to the weights (d, C) and att (C, F), the layout of the header's comment. q_t and att_t hold
   F * C values, col_max and col_sum C. */
static void attend_sample(int d, int F, int C, const float *restrict hb, const float *restrict qb, float *restrict wb,
                          float *restrict att_b, float *restrict q_t, float *restrict att_t, float *restrict col_max,
                          float *restrict col_sum) {
    transpose(C, F, qb, q_t);
    matmul(d, F, C, hb, F, 1, q_t, C, wb, C, 0);
    memcpy(col_max, wb, sizeof(float) * C);
    for (int j = 1; j < d; j++) {
        const float *row = wb + (size_t)j * C;
        for (int c = 0; c < C; c++) col_max[c] = row[c] > col_max[c] ? row[c] : col_max[c];
    }
    memset(col_sum, 0, sizeof(float) * C);
    for (int j = 0; j < d; j++) {
        float *row = wb + (size_t)j * C;
        for (int c = 0; c < C; c++) {
            row[c] = exp_nonpositive(row[c] - col_max[c]);
            col_sum[c] += row[c];
        }
    }
    for (int c = 0; c < C; c++) col_sum[c] = 1.0f / col_sum[c];
    for (int j = 0; j < d; j++) {
        float *row = wb + (size_t)j * C;
        for (int c = 0; c < C; c++) row[c] *= col_sum[c];
    }
    matmul(F, d, C, hb, 1, F, wb, C, att_t, C, 0); /* h~^T: strides swapped */
    transpose(F, C, att_t, att_b);
}

/* The backward of attend_sample: from g, the gradient of att (C, F), to gh (F, d), the sum of the
   values' and the keys' paths, and gq (C, F). grad_scores holds d * C values, q_t, g_t and gq_t
   F * C each, col_dot C. */
static void attend_sample_backward(int d, int F, int C, const float *restrict hb, const float *restrict qb,
                                   const float *restrict wb, const float *restrict g_b, float *restrict gh,
                                   float *restrict gq, float *restrict grad_scores, float *restrict q_t,
                                   float *restrict g_t, float *restrict gq_t, float *restrict col_dot) {
    transpose(C, F, qb, q_t);
    transpose(C, F, g_b, g_t);
    /* Into the weights (h g_t), then the softmax's backward in place:
       grad_scores = weights * (grad_weights - column sum of weights * grad_weights). */
    matmul(d, F, C, hb, F, 1, g_t, C, grad_scores, C, 0);
    memset(col_dot, 0, sizeof(float) * C);
    for (int j = 0; j < d; j++) {
        const float *row = grad_scores + (size_t)j * C, *w = wb + (size_t)j * C;
        for (int c = 0; c < C; c++) col_dot[c] += row[c] * w[c];
    }
    for (int j = 0; j < d; j++) {
        float *row = grad_scores + (size_t)j * C;
        const float *w = wb + (size_t)j * C;
        for (int c = 0; c < C; c++) row[c] = w[c] * (row[c] - col_dot[c]);
    }
    /* Into h~ as values (g_t[f] . weights[j]) and as keys (q_t[f] . grad_scores[j]). */
    for (int f = 0; f < F; f++) {
        const float *g = g_t + (size_t)f * C, *qf = q_t + (size_t)f * C;
        int j = 0;
        for (; j + 4 <= d; j += 4) { /* four sums at once: four chains of additions, not one */
            const float *w = wb + (size_t)j * C, *row = grad_scores + (size_t)j * C;
            float s0 = 0.0f, s1 = 0.0f, s2 = 0.0f, s3 = 0.0f;
            for (int c = 0; c < C; c++) {
                s0 += g[c] * w[c] + qf[c] * row[c];
                s1 += g[c] * w[C + c] + qf[c] * row[C + c];
                s2 += g[c] * w[2 * C + c] + qf[c] * row[2 * C + c];
                s3 += g[c] * w[3 * C + c] + qf[c] * row[3 * C + c];
            }
            gh[f * d + j] = s0;
            gh[f * d + j + 1] = s1;
            gh[f * d + j + 2] = s2;
            gh[f * d + j + 3] = s3;
        }
        for (; j < d; j++) {
            const float *w = wb + (size_t)j * C, *row = grad_scores + (size_t)j * C;
            float sum = 0.0f;
            for (int c = 0; c < C; c++) sum += g[c] * w[c] + qf[c] * row[c];
            gh[f * d + j] = sum;
        }
    }
    /* Into the queries: h~^T grad_scores. */
    matmul(F, d, C, hb, 1, F, grad_scores, C, gq_t, C, 0);
    transpose(F, C, gq_t, gq);
}

/* Frame Attention from H~ to ReLU(Z^) (nets._native_core), sample by sample, so that each
   sample's queries, weights, A_h H~ and Z^ stay in the core's cache from one step to the next.
   With K = H F and g_cat = [G; r] (F+1, K), value_out (K, m) and value_bias (m):

     q_eff[b] = scale (h~[b] G + 1 r)                  (d, K), which is (C, F) as attend_sample reads it
     attended[b] = the attention of q_eff[b] over h~[b]  (d, K), row i = [A_h H~]_i, head after head
     y[b] = ReLU(attended[b] value_out + 1 value_bias)  (d, m)

   h (n, d, F); q_eff, attended (n, d, K); weights (n, d, C); y (n, d, m). Returns 0, or 1 when
   scratch memory could not be had (nothing is written then). */
int fa_core(int n, int d, int F, int H, int m, float scale, const float *restrict h, const float *restrict g_cat,
            const float *restrict value_out, const float *restrict value_bias, float *restrict q_eff,
            float *restrict weights, float *restrict attended, float *restrict y) {
    const int C = d * H, K = H * F;
    float *scratch = malloc(sizeof(float) * ((size_t)2 * F * C + 2 * C));
    if (!scratch) return 1;
    float *q_t = scratch, *att_t = q_t + (size_t)F * C, *col_max = att_t + (size_t)F * C, *col_sum = col_max + C;
    const float *r = g_cat + (size_t)F * K;
    for (int b = 0; b < n; b++) {
        const float *hb = h + (size_t)b * d * F;
        float *qb = q_eff + (size_t)b * d * K, *att_b = attended + (size_t)b * d * K, *yb = y + (size_t)b * d * m;
        matmul(d, F, K, hb, F, 1, g_cat, K, qb, K, 0);
        for (int i = 0; i < d; i++)
            for (int k = 0; k < K; k++) qb[i * K + k] = scale * (qb[i * K + k] + r[k]);
        attend_sample(d, F, C, hb, qb, weights + (size_t)b * d * C, att_b, q_t, att_t, col_max, col_sum);
        matmul(d, K, m, att_b, K, 1, value_out, m, yb, m, 0);
        for (int i = 0; i < d; i++)
            for (int s = 0; s < m; s++) {
                const float z = yb[i * m + s] + value_bias[s];
                yb[i * m + s] = z > 0.0f ? z : 0.0f;
            }
    }
    free(scratch);
    return 0;
}

/* The backward of fa_core: from grad_y (n, d, m) to grad_h (n, F, d), the sum of the values', the
   keys' and the queries' paths, and to grad_g_cat (F+1, K) (before the scale: h~^T and 1^T times
   the queries' gradient), grad_value_out (K, m) and grad_value_bias (m), summed over the samples.
   Returns 0, or 1 as fa_core. */
int fa_core_backward(int n, int d, int F, int H, int m, float scale, const float *restrict h, const float *restrict q_eff,
                     const float *restrict weights, const float *restrict attended, const float *restrict y,
                     const float *restrict g_cat, const float *restrict value_out, const float *restrict grad_y,
                     float *restrict grad_h, float *restrict grad_g_cat, float *restrict grad_value_out,
                     float *restrict grad_value_bias) {
    const int C = d * H, K = H * F;
    float *scratch = malloc(sizeof(float) * ((size_t)d * C + (size_t)3 * F * C + C + (size_t)m * K + (size_t)d * m +
                                             (size_t)2 * d * K));
    if (!scratch) return 1;
    float *grad_scores = scratch, *q_t = grad_scores + (size_t)d * C, *g_t = q_t + (size_t)F * C;
    float *gq_t = g_t + (size_t)F * C, *col_dot = gq_t + (size_t)F * C, *value_t = col_dot + C;
    float *grad_z = value_t + (size_t)m * K, *grad_att = grad_z + (size_t)d * m, *grad_q = grad_att + (size_t)d * K;
    transpose(K, m, value_out, value_t);
    memset(grad_g_cat, 0, sizeof(float) * (F + 1) * K);
    memset(grad_value_out, 0, sizeof(float) * K * m);
    memset(grad_value_bias, 0, sizeof(float) * m);
    float *grad_r = grad_g_cat + (size_t)F * K;
    for (int b = 0; b < n; b++) {
        const float *hb = h + (size_t)b * d * F, *att_b = attended + (size_t)b * d * K;
        const float *yb = y + (size_t)b * d * m, *gyb = grad_y + (size_t)b * d * m;
        float *gh = grad_h + (size_t)b * F * d;
        /* Z^ = attended value_out + value_bias, then ReLU: into value_out, value_bias and attended. */
        for (int i = 0; i < d; i++)
            for (int s = 0; s < m; s++) {
                const float g = yb[i * m + s] > 0.0f ? gyb[i * m + s] : 0.0f;
                grad_z[i * m + s] = g;
                grad_value_bias[s] += g;
            }
        matmul(K, d, m, att_b, 1, K, grad_z, m, grad_value_out, m, 1);
        matmul(d, m, K, grad_z, m, 1, value_t, K, grad_att, K, 0);
        attend_sample_backward(d, F, C, hb, q_eff + (size_t)b * d * K, weights + (size_t)b * d * C, grad_att, gh, grad_q,
                               grad_scores, q_t, g_t, gq_t, col_dot);
        /* q_eff = scale (h~ G + 1 r): into h~ (grad_h[f, i] += scale G[f] . grad_q[i]) and into g_cat. */
        for (int f = 0; f < F; f++) {
            const float *gf = g_cat + (size_t)f * K;
            for (int i = 0; i < d; i++) {
                const float *gqi = grad_q + (size_t)i * K;
                float sum = 0.0f;
                for (int k = 0; k < K; k++) sum += gf[k] * gqi[k];
                gh[f * d + i] += scale * sum;
            }
        }
        matmul(F, d, K, hb, 1, F, grad_q, K, grad_g_cat, K, 1);
        for (int i = 0; i < d; i++)
            for (int k = 0; k < K; k++) grad_r[k] += grad_q[i * K + k];
    }
    free(scratch);
    return 0;
}

/* The variants' attention from the newest frame's features (nets._NewestFrameAttention). Per
   sample b and head h, with d tokens and H heads of e = d_k values, the tokens are
   q_i = x_i a_i + c_i, k_j = x_j p_j + r_j and v_j = x_j w_j + t_j, the vectors (e values each)
   being the folds of the tokens' embedding into the Q, K and V projections. So

     q_i . k_j = x_i x_j (a_i . p_j) + x_i (a_i . r_j) + x_j (c_i . p_j) + c_i . r_j
     weights[b, h, i, j] = softmax over j of q_i . k_j / sqrt(e)
     u[b, i, h e + s] = sum_j weights[b, h, i, j] v_j[s]

   The four d x d products of the folds are formed once per batch, as pair (H, 2d, 2d) =
   [a; c] [p; r]^T / sqrt(e) (one batched product in nets), and each score costs three
   multiply-adds instead of e. x is (n, d) with rows `ldx` floats apart (the newest frame, a view
   of the stacked observation); value (H, 2d, e) is [w; t] per head; u (n, d, H e), the layout
   the output projection reads. The weights are written keys first and the queries padded to a
   multiple of 8, dp: weights (n, H, d, dp) with weights[b, h, j, i] the weight of key j for query
   i (nets hands out the view of the first d queries, transposed). So the vectors run over 8
   queries at a time, each query's softmax (its maximum, its sum) runs down the lanes of whole
   vectors instead of across the lanes of one, and no sum crosses a vector; the pads (queries of
   feature 0 and weights 0, so their scores are 0 and their weights 1/d) never reach u, and their
   gradients are 0. The scores are formed and normalized in place in the weights, and the
   backward reads them there. A block's values are formed in the cache from x and never stored. */

/* out[i, s] = x[i] w[i, s] + c[i, s], for the rows i < rows of `cols` values */
static inline void tokens(int rows, int cols, const float *restrict x, const float *restrict w, const float *restrict c,
                          float *restrict out) {
    for (int i = 0; i < rows; i++)
        for (int s = 0; s < cols; s++) out[(size_t)i * cols + s] = x[i] * w[(size_t)i * cols + s] + c[(size_t)i * cols + s];
}

/* The pair products of one head, (2d, 2d), as the kernels read them: (d, 4, dp), row j holding
   column j of a.p, a.r, c.p and c.r (over the queries i), each padded with 0 to dp */
static void pair_columns(int d, int dp, const float *restrict pair, float *restrict out) {
    memset(out, 0, sizeof(float) * d * 4 * dp);
    for (int part = 0; part < 4; part++)
        for (int i = 0; i < d; i++) {
            const float *row = pair + ((size_t)(part / 2) * d + i) * 2 * d + (size_t)(part % 2) * d;
            for (int j = 0; j < d; j++) out[((size_t)j * 4 + part) * dp + i] = row[j];
        }
}

/* One sample's and head's block: the scores from xp (the sample's x, padded with 0 to dp) and the
   head's pair columns m, their softmax in place in wb (d, dp: keys first), the values (x_j w_j + t_j)
   in v (d, e), and u_block = weights v, d rows `ldu` floats apart. */
static void variant_block(int d, int dp, int e, const float *restrict xp, const float *restrict m,
                          const float *restrict w, float *restrict v, float *restrict wb, float *restrict u_block, int ldu) {
    for (int ib = 0; ib < dp; ib += 8) { /* queries ib .. ib + 7: the scores, their softmax down the keys j */
        const vec8 xi = load8(xp + ib);
        vec8 col_max = {0};
        for (int j = 0; j < d; j++) {
            const float *mj = m + (size_t)j * 4 * dp + ib;
            const float xj = xp[j];
            const vec8 s = xi * (xj * load8(mj) + load8(mj + dp)) + (xj * load8(mj + 2 * dp) + load8(mj + 3 * dp));
            store8(wb + (size_t)j * dp + ib, s);
            if (j == 0) col_max = s;
            col_max = max8(s, col_max);
        }
        vec8 col_sum = {0};
        for (int j = 0; j < d; j++) {
            const vec8 y = exp8(load8(wb + (size_t)j * dp + ib) - col_max);
            store8(wb + (size_t)j * dp + ib, y);
            col_sum += y;
        }
        const vec8 inverse = 1.0f / col_sum;
        for (int j = 0; j < d; j++) store8(wb + (size_t)j * dp + ib, load8(wb + (size_t)j * dp + ib) * inverse);
    }
    tokens(d, e, xp, w, w + (size_t)d * e, v);
    matmul(d, d, e, wb, 1, dp, v, e, u_block, ldu, 0);
}

/* Scratch floats of variant_block_backward */
static size_t block_backward_scratch(int d, int dp, int e) { return (size_t)e * dp + (size_t)2 * d * e + (size_t)d * dp + dp; }

/* The backward of variant_block, from its block of grad_u (d rows `ldgu` floats apart) and the weights
   wp it wrote: adds the pair columns' gradient into grad_m, the value folds' into grad_w and grad_t
   (the head's [w; t] halves) and x's into grad_xb (d values), unless it is NULL. gu_t's pads must be 0
   on entry (they stay 0). */
static void variant_block_backward(int d, int dp, int e, const float *restrict xp, const float *restrict m,
                                   const float *restrict w, const float *restrict wp, const float *restrict gu, int ldgu,
                                   float *restrict scratch, float *restrict grad_m, float *restrict grad_w,
                                   float *restrict grad_t, float *restrict grad_xb) {
    float *gu_t = scratch, *v = gu_t + (size_t)e * dp, *grad_v = v + (size_t)d * e;
    float *grad_scores = grad_v + (size_t)d * e, *grad_xq = grad_scores + (size_t)d * dp;
    transpose8(d, e, gu, ldgu, gu_t, dp); /* grad_u's block transposed, queries along the rows (0 in the pads) */
    tokens(d, e, xp, w, w + (size_t)d * e, v);
    /* Into the weights (v grad_u^T, keys by queries), then the softmax's backward, column by column */
    matmul(d, e, dp, v, e, 1, gu_t, dp, grad_scores, dp, 0);
    for (int ib = 0; ib < dp; ib += 8) {
        /* four sums down the keys, not one chain of additions, each waiting on the last */
        vec8 dot0 = {0}, dot1 = {0}, dot2 = {0}, dot3 = {0};
        int j = 0;
        for (; j + 4 <= d; j += 4) {
            const float *wj = wp + (size_t)j * dp + ib, *g = grad_scores + (size_t)j * dp + ib;
            dot0 += load8(wj) * load8(g);
            dot1 += load8(wj + dp) * load8(g + dp);
            dot2 += load8(wj + 2 * dp) * load8(g + 2 * dp);
            dot3 += load8(wj + 3 * dp) * load8(g + 3 * dp);
        }
        for (; j < d; j++) dot0 += load8(wp + (size_t)j * dp + ib) * load8(grad_scores + (size_t)j * dp + ib);
        const vec8 dot = (dot0 + dot1) + (dot2 + dot3);
        for (int j = 0; j < d; j++) {
            float *g = grad_scores + (size_t)j * dp + ib;
            store8(g, load8(wp + (size_t)j * dp + ib) * (load8(g) - dot));
        }
    }
    /* Into the values (weights^T grad_u: the keys' rows of wp), their folds and x. */
    matmul(d, d, e, wp, dp, 1, gu, ldgu, grad_v, e, 0);
    for (int j = 0; j < d; j++) {
        const float *gj = grad_v + (size_t)j * e, *wj = w + (size_t)j * e;
        float *gwj = grad_w + (size_t)j * e, *gtj = grad_t + (size_t)j * e;
        float dot = 0.0f;
        for (int s = 0; s < e; s++) {
            gwj[s] += xp[j] * gj[s];
            gtj[s] += gj[s];
            dot += gj[s] * wj[s];
        }
        if (grad_xb) grad_xb[j] += dot;
    }
    /* Into the pair products and x, through the scores' four terms. */
    memset(grad_xq, 0, sizeof(float) * dp);
    for (int j = 0; j < d; j++) {
        const float *mj = m + (size_t)j * 4 * dp, *row = grad_scores + (size_t)j * dp;
        float *gm = grad_m + (size_t)j * 4 * dp;
        const float xj = xp[j];
        vec8 grad_xk = {0};
        for (int ib = 0; ib < dp; ib += 8) {
            const vec8 g = load8(row + ib), xi = load8(xp + ib), gx = g * xi, a = load8(mj + ib);
            store8(gm + ib, load8(gm + ib) + xj * gx);
            store8(gm + dp + ib, load8(gm + dp + ib) + gx);
            store8(gm + 2 * dp + ib, load8(gm + 2 * dp + ib) + xj * g);
            store8(gm + 3 * dp + ib, load8(gm + 3 * dp + ib) + g);
            store8(grad_xq + ib, load8(grad_xq + ib) + g * (xj * a + load8(mj + dp + ib)));
            grad_xk += g * (xi * a + load8(mj + 2 * dp + ib));
        }
        if (grad_xb) grad_xb[j] += sum8(grad_xk);
    }
    if (grad_xb)
        for (int i = 0; i < d; i++) grad_xb[i] += grad_xq[i];
}

/* grad_pair's head (2d, 2d) from the gradient of its pair columns (pair_columns' layout) */
static void pair_from_columns(int d, int dp, const float *restrict grad_m, float *restrict gp) {
    for (int part = 0; part < 4; part++)
        for (int i = 0; i < d; i++) {
            float *row = gp + ((size_t)(part / 2) * d + i) * 2 * d + (size_t)(part % 2) * d;
            for (int j = 0; j < d; j++) row[j] = grad_m[((size_t)j * 4 + part) * dp + i];
        }
}

/* Returns 0, or 1 when scratch memory could not be had (nothing is written then). */
int variant_attend(int n, int d, int H, int e, const float *restrict x, int ldx, const float *restrict pair,
                   const float *restrict value, float *restrict weights, float *restrict u) {
    const int dp = padded(d);
    float *scratch = malloc(sizeof(float) * ((size_t)4 * d * dp + (size_t)d * e + dp));
    if (!scratch) return 1;
    float *m = scratch, *v = m + (size_t)4 * d * dp, *xp = v + (size_t)d * e;
    memset(xp, 0, sizeof(float) * dp);
    for (int h = 0; h < H; h++) { /* heads outside, so a head's pair products stay in the core's cache */
        pair_columns(d, dp, pair + (size_t)h * 4 * d * d, m);
        for (int b = 0; b < n; b++) {
            memcpy(xp, x + (size_t)b * ldx, sizeof(float) * d);
            variant_block(d, dp, e, xp, m, value + (size_t)h * 2 * d * e, v, weights + ((size_t)b * H + h) * d * dp,
                          u + (size_t)b * d * H * e + (size_t)h * e, H * e);
        }
    }
    free(scratch);
    return 0;
}

/* The backward of variant_attend: from grad_u (n, d, H e) and the weights as variant_attend wrote
   them (keys first, queries padded) to grad_pair (H, 2d, 2d) and grad_value (H, 2d, e), summed
   over the samples, and to grad_x (n, d), unless it is NULL. */
int variant_attend_backward(int n, int d, int H, int e, const float *restrict x, int ldx, const float *restrict pair,
                            const float *restrict value, const float *restrict weights, const float *restrict grad_u,
                            float *restrict grad_x, float *restrict grad_pair, float *restrict grad_value) {
    const int dp = padded(d);
    const size_t cols = (size_t)d * 4 * dp;
    float *scratch = malloc(sizeof(float) * (2 * cols + dp + block_backward_scratch(d, dp, e)));
    if (!scratch) return 1;
    float *m = scratch, *grad_m = m + cols, *xp = grad_m + cols, *block = xp + dp;
    memset(xp, 0, sizeof(float) * dp);
    memset(block, 0, sizeof(float) * e * dp); /* gu_t's pads */
    memset(grad_value, 0, sizeof(float) * H * 2 * d * e);
    if (grad_x) memset(grad_x, 0, sizeof(float) * n * d);
    for (int h = 0; h < H; h++) {
        float *grad_w = grad_value + (size_t)h * 2 * d * e;
        pair_columns(d, dp, pair + (size_t)h * 4 * d * d, m);
        memset(grad_m, 0, sizeof(float) * cols);
        for (int b = 0; b < n; b++) {
            memcpy(xp, x + (size_t)b * ldx, sizeof(float) * d);
            variant_block_backward(d, dp, e, xp, m, value + (size_t)h * 2 * d * e, weights + ((size_t)b * H + h) * d * dp,
                                   grad_u + (size_t)b * d * H * e + (size_t)h * e, H * e, block, grad_m, grad_w,
                                   grad_w + (size_t)d * e, grad_x ? grad_x + (size_t)b * d : NULL);
        }
        pair_from_columns(d, dp, grad_m, grad_pair + (size_t)h * 4 * d * d);
    }
    free(scratch);
    return 0;
}

/* Feature- and Selective-Attention from the newest frame's features to ReLU(Z^): the heads' blocks
   of variant_attend into u (n, d, M), M = H e, then

     y[b, i, c] = max(0, sum_p u[b, i, p] out_weight[c, p])       Z^ = U W^O^T, and its ReLU

   with out_weight (M, M) the output projection's weight as torch's Linear holds it, y (n, d, M).
   In groups of GROUP samples: a group's attention head by head (a head's pair columns stay in the
   core's cache over the group's samples), then the group's output projection while its U
   (GROUP d x M, 57 kB at the runs' sizes) is still in the cache; u is written for the backward.
   The weights as variant_attend writes them. */
enum { GROUP = 8 };

int feature_core(int n, int d, int H, int e, const float *restrict x, int ldx, const float *restrict pair,
                 const float *restrict value, const float *restrict out_weight, float *restrict weights,
                 float *restrict u, float *restrict y) {
    const int dp = padded(d), M = H * e;
    const size_t cols = (size_t)d * 4 * dp, sample = (size_t)d * M;
    float *scratch = malloc(sizeof(float) * (H * cols + (size_t)M * M + (size_t)d * e + dp));
    if (!scratch) return 1;
    float *m = scratch, *out_t = m + H * cols, *v = out_t + (size_t)M * M, *xp = v + (size_t)d * e;
    memset(xp, 0, sizeof(float) * dp);
    for (int h = 0; h < H; h++) pair_columns(d, dp, pair + (size_t)h * 4 * d * d, m + h * cols);
    transpose(M, M, out_weight, out_t); /* W^O^T, rows along the product's inner dimension */
    for (int b0 = 0; b0 < n; b0 += GROUP) {
        const int count = n - b0 < GROUP ? n - b0 : GROUP;
        for (int h = 0; h < H; h++)
            for (int b = b0; b < b0 + count; b++) {
                memcpy(xp, x + (size_t)b * ldx, sizeof(float) * d);
                variant_block(d, dp, e, xp, m + h * cols, value + (size_t)h * 2 * d * e, v,
                              weights + ((size_t)b * H + h) * d * dp, u + b * sample + (size_t)h * e, M);
            }
        float *yg = y + b0 * sample;
        matmul(count * d, M, M, u + b0 * sample, M, 1, out_t, M, yg, M, 0);
        for (size_t k = 0; k < count * sample; k++) yg[k] = yg[k] > 0.0f ? yg[k] : 0.0f;
    }
    free(scratch);
    return 0;
}

/* The backward of feature_core: from grad_y (n, d, M) and what feature_core wrote (the weights, u and
   y, whose positive entries are the ReLU's mask) to grad_x (n, d, unless NULL), and, summed over the
   samples, grad_pair (H, 2d, 2d), grad_value (H, 2d, e) and grad_out_weight (M, M). Group by group,
   as the forward. */
int feature_core_backward(int n, int d, int H, int e, const float *restrict x, int ldx, const float *restrict pair,
                          const float *restrict value, const float *restrict out_weight, const float *restrict weights,
                          const float *restrict u, const float *restrict y, const float *restrict grad_y,
                          float *restrict grad_x, float *restrict grad_pair, float *restrict grad_value,
                          float *restrict grad_out_weight) {
    const int dp = padded(d), M = H * e;
    const size_t cols = (size_t)d * 4 * dp, sample = (size_t)d * M;
    float *scratch = malloc(sizeof(float) * (2 * H * cols + 2 * GROUP * sample + dp + block_backward_scratch(d, dp, e)));
    if (!scratch) return 1;
    float *m = scratch, *grad_m = m + H * cols, *grad_z = grad_m + H * cols, *grad_ug = grad_z + GROUP * sample;
    float *xp = grad_ug + GROUP * sample, *block = xp + dp;
    memset(xp, 0, sizeof(float) * dp);
    memset(block, 0, sizeof(float) * e * dp); /* gu_t's pads */
    memset(grad_m, 0, sizeof(float) * H * cols);
    memset(grad_value, 0, sizeof(float) * H * 2 * d * e);
    memset(grad_out_weight, 0, sizeof(float) * M * M);
    if (grad_x) memset(grad_x, 0, sizeof(float) * n * d);
    for (int h = 0; h < H; h++) pair_columns(d, dp, pair + (size_t)h * 4 * d * d, m + h * cols);
    for (int b0 = 0; b0 < n; b0 += GROUP) {
        const int count = n - b0 < GROUP ? n - b0 : GROUP;
        const float *yg = y + b0 * sample, *gyg = grad_y + b0 * sample;
        for (size_t k = 0; k < count * sample; k++) grad_z[k] = yg[k] > 0.0f ? gyg[k] : 0.0f;
        matmul(M, count * d, M, grad_z, 1, M, u + b0 * sample, M, grad_out_weight, M, 1); /* += grad_Z^T U */
        matmul(count * d, M, M, grad_z, M, 1, out_weight, M, grad_ug, M, 0);               /* grad_U = grad_Z W^O */
        for (int h = 0; h < H; h++) {
            float *grad_w = grad_value + (size_t)h * 2 * d * e;
            for (int b = b0; b < b0 + count; b++) {
                memcpy(xp, x + (size_t)b * ldx, sizeof(float) * d);
                variant_block_backward(d, dp, e, xp, m + h * cols, value + (size_t)h * 2 * d * e,
                                       weights + ((size_t)b * H + h) * d * dp, grad_ug + (b - b0) * sample + (size_t)h * e,
                                       M, block, grad_m + h * cols, grad_w, grad_w + (size_t)d * e,
                                       grad_x ? grad_x + (size_t)b * d : NULL);
            }
        }
    }
    for (int h = 0; h < H; h++) pair_from_columns(d, dp, grad_m + h * cols, grad_pair + (size_t)h * 4 * d * d);
    free(scratch);
    return 0;
}

/* Hard-Gated Attention's read-out (nets.HardGatedAttentionExtractor): per sample b and feature i,

     out[b, i, k] = bias[i, k] + u[b, i] . w[i, k]     for k < K, vectors of `width` values

   with u (n, d, width), w (d, K, width), bias (d, K) and out (n, d, K). nets folds the output
   projection into w, so u is the heads' output. K is 2 there (the attended value and the gate's
   logit): one batched product of d matrices a column or two wide, which torch runs far below
   its speed on wide ones. */
void feature_readout(int n, int d, int K, int width, const float *restrict u, const float *restrict w,
                     const float *restrict bias, float *restrict out) {
    for (int b = 0; b < n; b++)
        for (int i = 0; i < d; i++) {
            const float *ui = u + ((size_t)b * d + i) * width;
            for (int k = 0; k < K; k++) {
                const float *wk = w + ((size_t)i * K + k) * width;
                float sum = 0.0f;
                for (int s = 0; s < width; s++) sum += ui[s] * wk[s];
                out[((size_t)b * d + i) * K + k] = bias[(size_t)i * K + k] + sum;
            }
        }
}

/* The backward of feature_readout: from grad_out (n, d, K) to grad_u (n, d, width), and to grad_w
   (d, K, width) and grad_bias (d, K), summed over the samples (they stay in the core's cache while
   the samples stream past). */
void feature_readout_backward(int n, int d, int K, int width, const float *restrict u, const float *restrict w,
                              const float *restrict grad_out, float *restrict grad_u, float *restrict grad_w,
                              float *restrict grad_bias) {
    memset(grad_w, 0, sizeof(float) * d * K * width);
    memset(grad_bias, 0, sizeof(float) * d * K);
    for (int b = 0; b < n; b++)
        for (int i = 0; i < d; i++) {
            const float *ui = u + ((size_t)b * d + i) * width, *gi = grad_out + ((size_t)b * d + i) * K;
            float *gui = grad_u + ((size_t)b * d + i) * width;
            memset(gui, 0, sizeof(float) * width);
            for (int k = 0; k < K; k++) {
                const float g = gi[k], *wk = w + ((size_t)i * K + k) * width;
                float *gwk = grad_w + ((size_t)i * K + k) * width;
                grad_bias[(size_t)i * K + k] += g;
                for (int s = 0; s < width; s++) gwk[s] += g * ui[s];
                for (int s = 0; s < width; s++) gui[s] += g * wk[s];
            }
        }
}

/* E^T = [W^T | b]^T (F+1, m) and W^O^T (m, m), what fa_fold and its backward read row by row */
static void fa_fold_operands(int m, int F, const float *restrict embed_weight, const float *restrict embed_bias,
                             const float *restrict out_weight, float *restrict emb_t, float *restrict out_t) {
    transpose(m, F, embed_weight, emb_t);
    memcpy(emb_t + (size_t)F * m, embed_bias, sizeof(float) * m);
    transpose(m, m, out_weight, out_t);
}

/* Frame Attention's folds (nets._frame_attention_fold). With m = d_model, e = m / H values a head,
   E = [W^T | b] (m, F+1: the embedding's weight W (F -> m) and bias b) and P = W^QKV E (3m, F+1),
   whose row h e + s is head h's query row s, m + h e + s its key row and 2m + h e + s its value row:

     g_cat[a, h F + f] = sum_s P[h e + s, a] P[m + h e + s, f]                 a <= F, f < F
     value(h, a)[n]    = sum_s P[2m + h e + s, a] W^O[n, h e + s]             n < m
     value_out[h F + a] = value(h, a) for a < F,  value_bias = sum over h of value(h, F)

   embed_weight (m, F), embed_bias (m), qkv_weight (3m, m), out_weight (m, m); proj (3m, F+1),
   g_cat (F+1, H F), value_out (H F, m), value_bias (m). Returns 0, or 1 when scratch memory could
   not be had. */
int fa_fold(int m, int H, int F, const float *restrict embed_weight, const float *restrict embed_bias,
            const float *restrict qkv_weight, const float *restrict out_weight, float *restrict proj,
            float *restrict g_cat, float *restrict value_out, float *restrict value_bias) {
    const int e = m / H, A = F + 1;
    float *scratch = malloc(sizeof(float) * ((size_t)A * m + (size_t)m * m + m));
    if (!scratch) return 1;
    float *emb_t = scratch, *out_t = emb_t + (size_t)A * m, *row = out_t + (size_t)m * m; /* E^T, W^O^T */
    fa_fold_operands(m, F, embed_weight, embed_bias, out_weight, emb_t, out_t);
    for (int r = 0; r < 3 * m; r++)
        for (int a = 0; a < A; a++) {
            float sum = 0.0f;
            for (int n = 0; n < m; n++) sum += qkv_weight[(size_t)r * m + n] * emb_t[(size_t)a * m + n];
            proj[(size_t)r * A + a] = sum;
        }
    memset(value_bias, 0, sizeof(float) * m);
    for (int h = 0; h < H; h++) {
        const float *pq = proj + (size_t)h * e * A, *pk = pq + (size_t)m * A, *pv = pk + (size_t)m * A;
        for (int a = 0; a < A; a++) {
            for (int f = 0; f < F; f++) {
                float sum = 0.0f;
                for (int s = 0; s < e; s++) sum += pq[(size_t)s * A + a] * pk[(size_t)s * A + f];
                g_cat[(size_t)a * H * F + h * F + f] = sum;
            }
            float *out = a < F ? value_out + ((size_t)h * F + a) * m : row;
            memset(out, 0, sizeof(float) * m);
            for (int s = 0; s < e; s++) {
                const float p = pv[(size_t)s * A + a], *w = out_t + ((size_t)h * e + s) * m;
                for (int n = 0; n < m; n++) out[n] += p * w[n];
            }
            if (a == F)
                for (int n = 0; n < m; n++) value_bias[n] += row[n];
        }
    }
    free(scratch);
    return 0;
}

/* The backward of fa_fold: from grad_g_cat (F+1, H F), grad_value_out (H F, m) and grad_value_bias (m)
   to the weights' gradients grad_embed_weight (m, F), grad_embed_bias (m), grad_qkv_weight (3m, m) and
   grad_out_weight (m, m); proj is fa_fold's. Returns 0, or 1 as fa_fold. */
int fa_fold_backward(int m, int H, int F, const float *restrict embed_weight, const float *restrict embed_bias,
                     const float *restrict qkv_weight, const float *restrict out_weight, const float *restrict proj,
                     const float *restrict grad_g_cat, const float *restrict grad_value_out,
                     const float *restrict grad_value_bias, float *restrict grad_embed_weight,
                     float *restrict grad_embed_bias, float *restrict grad_qkv_weight, float *restrict grad_out_weight) {
    const int e = m / H, A = F + 1;
    float *scratch = malloc(sizeof(float) * (2 * (size_t)A * m + 2 * (size_t)m * m + 3 * (size_t)m * A));
    if (!scratch) return 1;
    float *emb_t = scratch, *out_t = emb_t + (size_t)A * m, *grad_out_t = out_t + (size_t)m * m;
    float *grad_emb_t = grad_out_t + (size_t)m * m, *grad_proj = grad_emb_t + (size_t)A * m;
    fa_fold_operands(m, F, embed_weight, embed_bias, out_weight, emb_t, out_t);
    for (int h = 0; h < H; h++) {
        const float *pq = proj + (size_t)h * e * A, *pk = pq + (size_t)m * A, *pv = pk + (size_t)m * A;
        float *gq = grad_proj + (size_t)h * e * A, *gk = gq + (size_t)m * A, *gv = gk + (size_t)m * A;
        for (int s = 0; s < e; s++) {
            /* into the query and key rows, through g_cat */
            for (int a = 0; a < A; a++) {
                float sum = 0.0f;
                for (int f = 0; f < F; f++) sum += pk[(size_t)s * A + f] * grad_g_cat[(size_t)a * H * F + h * F + f];
                gq[(size_t)s * A + a] = sum;
            }
            for (int f = 0; f < F; f++) {
                float sum = 0.0f;
                for (int a = 0; a < A; a++) sum += pq[(size_t)s * A + a] * grad_g_cat[(size_t)a * H * F + h * F + f];
                gk[(size_t)s * A + f] = sum;
            }
            gk[(size_t)s * A + F] = 0.0f; /* the key rows' bias column does not reach the scores */
            /* into the value rows and W^O, through value(h, a) */
            const float *w = out_t + ((size_t)h * e + s) * m;
            float *gw = grad_out_t + ((size_t)h * e + s) * m;
            memset(gw, 0, sizeof(float) * m);
            for (int a = 0; a < A; a++) {
                const float *g = a < F ? grad_value_out + ((size_t)h * F + a) * m : grad_value_bias;
                const float p = pv[(size_t)s * A + a];
                float sum = 0.0f;
                for (int n = 0; n < m; n++) {
                    sum += w[n] * g[n];
                    gw[n] += p * g[n];
                }
                gv[(size_t)s * A + a] = sum;
            }
        }
    }
    transpose(m, m, grad_out_t, grad_out_weight);
    /* P = W^QKV E: into E (as E^T) and into W^QKV */
    memset(grad_emb_t, 0, sizeof(float) * A * m);
    for (int r = 0; r < 3 * m; r++) {
        const float *q = qkv_weight + (size_t)r * m;
        float *gq = grad_qkv_weight + (size_t)r * m;
        memset(gq, 0, sizeof(float) * m);
        for (int a = 0; a < A; a++) {
            const float g = grad_proj[(size_t)r * A + a], *et = emb_t + (size_t)a * m;
            float *ge = grad_emb_t + (size_t)a * m;
            for (int n = 0; n < m; n++) {
                ge[n] += g * q[n];
                gq[n] += g * et[n];
            }
        }
    }
    transpose(F, m, grad_emb_t, grad_embed_weight);
    memcpy(grad_embed_bias, grad_emb_t + (size_t)F * m, sizeof(float) * m);
    free(scratch);
    return 0;
}

/* [a; b]: `count` values of a, then `count` of b (the tokens' embedding E = [w; b] of variant_fold) */
static void stack_rows(int count, const float *restrict a, const float *restrict b, float *restrict out) {
    memcpy(out, a, sizeof(float) * count);
    memcpy(out + count, b, sizeof(float) * count);
}

/* The variants' folds (nets._NewestFrameAttention._kernel_fold), what variant_attend reads. With m =
   d_model, e = m / H, the tokens' embedding E = [w; b] (2d, m: token_weight's rows, then
   token_bias's) and proj = E W^QKV^T (2d, 3m), whose columns h e + s, m + h e + s and 2m + h e + s
   are head h's query, key and value columns s:

     pair[h] = scale Q_h K_h^T    (2d, 2d), Q_h and K_h (2d, e) the query's and key's columns
     value[h] = V_h               (2d, e)

   token_weight and token_bias (d, m), qkv_weight (3m, m); proj (2d, 3m) is kept for the backward;
   pair (H, 2d, 2d), value (H, 2d, e). Returns 0, or 1 when scratch memory could not be had. */
int variant_fold(int d, int m, int H, float scale, const float *restrict token_weight, const float *restrict token_bias,
                 const float *restrict qkv_weight, float *restrict proj, float *restrict pair, float *restrict value) {
    const int e = m / H, t = 2 * d;
    float *scratch = malloc(sizeof(float) * ((size_t)t * m + (size_t)3 * m * m + (size_t)e * t));
    if (!scratch) return 1;
    float *emb = scratch, *qkv_t = emb + (size_t)t * m, *k_t = qkv_t + (size_t)3 * m * m;
    stack_rows(d * m, token_weight, token_bias, emb);
    transpose(3 * m, m, qkv_weight, qkv_t);
    matmul(t, m, 3 * m, emb, m, 1, qkv_t, 3 * m, proj, 3 * m, 0);
    for (int h = 0; h < H; h++) {
        transpose_strided(t, e, proj + (size_t)m + h * e, 3 * m, k_t, t);
        float *ph = pair + (size_t)h * t * t;
        matmul(t, e, t, proj + (size_t)h * e, 3 * m, 1, k_t, t, ph, t, 0);
        for (size_t i = 0; i < (size_t)t * t; i++) ph[i] *= scale;
        for (int r = 0; r < t; r++)
            memcpy(value + ((size_t)h * t + r) * e, proj + (size_t)r * 3 * m + 2 * m + h * e, sizeof(float) * e);
    }
    free(scratch);
    return 0;
}

/* The backward of variant_fold: from grad_pair (H, 2d, 2d) and grad_value (H, 2d, e) to
   grad_token_weight and grad_token_bias (d, m) and grad_qkv_weight (3m, m); proj is variant_fold's.
   Returns 0, or 1 as variant_fold. */
int variant_fold_backward(int d, int m, int H, float scale, const float *restrict token_weight,
                          const float *restrict token_bias, const float *restrict qkv_weight, const float *restrict proj,
                          const float *restrict grad_pair, const float *restrict grad_value,
                          float *restrict grad_token_weight, float *restrict grad_token_bias, float *restrict grad_qkv_weight) {
    const int e = m / H, t = 2 * d;
    float *scratch = malloc(sizeof(float) * (2 * (size_t)t * m + (size_t)t * 3 * m));
    if (!scratch) return 1;
    float *emb = scratch, *grad_emb = emb + (size_t)t * m, *grad_proj = grad_emb + (size_t)t * m;
    stack_rows(d * m, token_weight, token_bias, emb);
    for (int h = 0; h < H; h++) {
        const float *gp = grad_pair + (size_t)h * t * t;
        /* pair = scale Q K^T: into Q (grad_pair K) and into K (grad_pair^T Q, the transpose's strides swapped) */
        matmul(t, t, e, gp, t, 1, proj + (size_t)m + h * e, 3 * m, grad_proj + (size_t)h * e, 3 * m, 0);
        matmul(t, t, e, gp, 1, t, proj + (size_t)h * e, 3 * m, grad_proj + (size_t)m + h * e, 3 * m, 0);
        for (int r = 0; r < t; r++) {
            float *gq = grad_proj + (size_t)r * 3 * m + h * e, *gk = gq + m;
            for (int s = 0; s < e; s++) {
                gq[s] *= scale;
                gk[s] *= scale;
            }
            memcpy(gq + 2 * m, grad_value + ((size_t)h * t + r) * e, sizeof(float) * e);
        }
    }
    /* proj = E W^QKV^T: into E (grad_proj W^QKV) and into W^QKV (grad_proj^T E) */
    matmul(t, 3 * m, m, grad_proj, 3 * m, 1, qkv_weight, m, grad_emb, m, 0);
    matmul(3 * m, t, m, grad_proj, 1, 3 * m, emb, m, grad_qkv_weight, m, 0);
    memcpy(grad_token_weight, grad_emb, sizeof(float) * d * m);
    memcpy(grad_token_bias, grad_emb + (size_t)d * m, sizeof(float) * d * m);
    free(scratch);
    return 0;
}
