/* Row kernels for inference: each row of a batch computed on its own.

   sdp_moe_rows: the MoE layer's dispatch in one call, every routed row through its expert's MLP,
     y[n] = sum_k gate[n, k] * (gelu(x[n] @ w1[e] + b1[e]) @ w2[e] + b2[e]),  e = idx[n, k];
   sdp_linear_rows: y = x @ w + b;
   sdp_attention: softmax(q k / sqrt(dh) + mask) v, per (batch, query, head).

   Exactness by construction: each routed row has its own accumulators, and every output element
   is summed over the input dimension in ascending order with the same instruction sequence,
   whatever else is in the batch. Rows that share an expert are computed together in tiles of up
   to TR rows (the expert's weights are read once per tile, not once per row); the tile height
   changes how many rows share a weight load, never a row's own operations (a lone row takes two
   column blocks at a time, for more independent FMA chains: the same operations per element). So a row's result
   depends on that row and its expert only: a micro-batched request returns what it returns alone.

   Expert weights come as float32 or, when `half`, as IEEE float16 (sdp.kernels' SDP_EXPERT_DTYPE):
   each half weight is widened to float32 exactly as it is loaded, and everything else (inputs,
   biases, accumulators) stays float32. So a half expert computes what the float32 path computes
   on its weights rounded to float16, bit for bit, with half the bytes to read: the batch-1 cost of
   a large pool is the experts' weight traffic (issue 17).

   Plain C11 with GCC vector extensions (no torch headers): sdp/kernels/__init__.py compiles it
   on first use and calls it through ctypes with raw pointers. */

#if defined(__F16C__) || defined(__AVX512F__)
#include <immintrin.h>
#endif
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(__AVX512F__)
#define LANES 16
#else
#define LANES 8
#endif
typedef float vf __attribute__((vector_size(LANES * 4), aligned(4))); /* unaligned loads ok */

#if defined(__AVX512F__)
#define TR 4 /* rows per tile */
#else
#define TR 3 /* AVX2 has 16 vector registers: 3 x 4 accumulators (4 x 4 spilled: 15-20% slower) */
#endif
#define NV 4 /* vectors per output block: TR * NV accumulators stay in registers */
#define JB (NV * LANES)
_Static_assert(TR >= 1 && TR <= 4, "tile_linear specialises tile heights 1 to 4");

/* A vector of -0.0: x + -0 == x for every x (+0 + -0 is +0), so the compiler drops the add and
   broadcasts; with +0 it may not (-0 + +0 is +0), and each row paid a scalar add per input. */
#define NEGZ ((vf){0} * -1.0f)

static inline vf vload(const float *p) { return *(const vf *)p; }
static inline void vstore(float *p, vf v) { *(vf *)p = v; }

/* LANES float16 values (IEEE binary16 bits) widened to float32: exact, whatever the instructions. */
#if defined(__AVX512F__)
static inline vf hload(const uint16_t *p) { return (vf)_mm512_cvtph_ps(_mm256_loadu_si256((const __m256i *)p)); }
#elif defined(__F16C__) && LANES == 8
static inline vf hload(const uint16_t *p) { return (vf)_mm256_cvtph_ps(_mm_loadu_si128((const __m128i *)p)); }
#else
static inline float h2f(uint16_t h) {
    uint32_t sign = (uint32_t)(h & 0x8000u) << 16, e = (h >> 10) & 0x1fu, m = h & 0x3ffu, bits;
    float f;
    if (e == 0) { /* zero or subnormal: m * 2^-24, exact in float32 */
        f = (float)m * 0x1p-24f;
        memcpy(&bits, &f, 4);
        bits |= sign;
    } else if (e == 31) {
        bits = sign | 0x7f800000u | (m << 13); /* inf, nan */
    } else {
        bits = sign | ((e + 112u) << 23) | (m << 13);
    }
    memcpy(&f, &bits, 4);
    return f;
}
static inline vf hload(const uint16_t *p) {
    vf v;
    for (int l = 0; l < LANES; l++) v[l] = h2f(p[l]);
    return v;
}
#endif

/* Weight element `off` of a packed matrix of float32 (half 0) or float16 (half 1), as float32;
   half is a constant in every specialisation below, so the test folds away. */
static inline __attribute__((always_inline)) vf wload(const void *w, int half, int64_t off) {
    return half ? hload((const uint16_t *)w + off) : vload((const float *)w + off);
}
static inline __attribute__((always_inline)) const void *wadd(const void *w, int half, int64_t off) {
    return half ? (const void *)((const uint16_t *)w + off) : (const void *)((const float *)w + off);
}

/* out[r][0:nb*JB] = bias + sum_{i ascending} in[r][i] * w[i][:], for tr <= TR rows. The weight is
   packed in column blocks, wp (nb, n_in, JB), so that one block's reads are one sequential stream.
   Each row has its own accumulators and the same instruction sequence whatever tr is: tr only
   sets how many rows share each weight load. */
static inline __attribute__((always_inline)) void tile_linear_n(const int tr, const int half,
                                                                const float *const in[TR], const void *wp,
                                                                const float *bias, int64_t n_in, int64_t nb,
                                                                float *const out[TR]) {
    for (int64_t b = 0; b < nb; b++) {
        const int64_t wb = b * n_in * JB;
        vf acc[TR][NV];
        for (int r = 0; r < tr; r++)
            for (int v = 0; v < NV; v++) acc[r][v] = (vf){0};
        for (int64_t i = 0; i < n_in; i++) {
            vf wv[NV];
            for (int v = 0; v < NV; v++) wv[v] = wload(wp, half, wb + i * JB + v * LANES);
            for (int r = 0; r < tr; r++) {
                vf xb = NEGZ + in[r][i]; /* x + -0 is x, bit for bit: a plain broadcast */
                for (int v = 0; v < NV; v++) acc[r][v] += xb * wv[v];
            }
        }
        for (int r = 0; r < tr; r++)
            for (int v = 0; v < NV; v++)
                vstore(out[r] + b * JB + v * LANES, acc[r][v] + vload(bias + b * JB + v * LANES));
    }
}

/* One row, two column blocks at a time: 2 * NV accumulators instead of NV, so that the row's FMA
   chains are not bound by the FMA latency (with NV = 4 chains, a lone row ran at half the FMA rate).
   Each output element gets the same operations as in tile_linear_n, so the same bits. */
static inline __attribute__((always_inline)) void row_linear(const int half, const float *in, const void *wp,
                                                             const float *bias, int64_t n_in, int64_t nb,
                                                             float *out) {
    int64_t b = 0;
    for (; b + 2 <= nb; b += 2) {
        const int64_t w0 = b * n_in * JB, w1 = w0 + n_in * JB;
        vf acc[2 * NV];
        for (int v = 0; v < 2 * NV; v++) acc[v] = (vf){0};
        for (int64_t i = 0; i < n_in; i++) {
            vf xb = NEGZ + in[i];
            for (int v = 0; v < NV; v++) acc[v] += xb * wload(wp, half, w0 + i * JB + v * LANES);
            for (int v = 0; v < NV; v++) acc[NV + v] += xb * wload(wp, half, w1 + i * JB + v * LANES);
        }
        for (int v = 0; v < 2 * NV; v++)
            vstore(out + b * JB + v * LANES, acc[v] + vload(bias + b * JB + v * LANES));
    }
    if (b < nb) {
        const float *const one_in[TR] = {in};
        float *const one_out[TR] = {out + b * JB};
        tile_linear_n(1, half, one_in, wadd(wp, half, b * n_in * JB), bias + b * JB, n_in, nb - b, one_out);
    }
}

/* half: the weights wp are float16 (1) or float32 (0); the biases are float32 either way. */
static void tile_linear(int tr, int half, const float *const in[TR], const void *wp, const float *bias,
                        int64_t n_in, int64_t nb, float *const out[TR]) {
    /* one specialisation per tile height and weight type, so the accumulators stay in registers */
    switch (tr * 2 + (half != 0)) {
        case 2: row_linear(0, in[0], wp, bias, n_in, nb, out[0]); break;
        case 3: row_linear(1, in[0], wp, bias, n_in, nb, out[0]); break;
        case 4: tile_linear_n(2, 0, in, wp, bias, n_in, nb, out); break;
        case 5: tile_linear_n(2, 1, in, wp, bias, n_in, nb, out); break;
        case 6: tile_linear_n(3, 0, in, wp, bias, n_in, nb, out); break;
        case 7: tile_linear_n(3, 1, in, wp, bias, n_in, nb, out); break;
        default:
            if (half)
                tile_linear_n(TR, 1, in, wp, bias, n_in, nb, out);
            else
                tile_linear_n(TR, 0, in, wp, bias, n_in, nb, out);
            break;
    }
}

/* erf as a rational minimax approximation on [-4, 4] (Eigen's float erf), written once for vectors
   and once for scalars (the tail) with the same operations; within a few float ulps of erff.
   gelu(x) = x / 2 * (1 + erf(x / sqrt 2)), as torch's exact gelu. */
#define ERF_BODY(T, x)                                          \
    T x2 = x * x;                                               \
    T p = x2 * -2.72614225801306e-10f + 2.77068142495902e-08f; \
    p = x2 * p + -2.10102402082508e-06f;                        \
    p = x2 * p + -5.69250639462346e-05f;                        \
    p = x2 * p + -7.34990630326855e-04f;                        \
    p = x2 * p + -2.95459980854025e-03f;                        \
    p = x2 * p + -1.60960333262415e-02f;                        \
    p = x * p;                                                  \
    T q = x2 * -1.45660718464996e-05f + -2.13374055278905e-04f; \
    q = x2 * q + -1.68282697438203e-03f;                        \
    q = x2 * q + -7.37332916720468e-03f;                        \
    q = x2 * q + -1.42647390514189e-02f;                        \
    return p / q;

typedef int32_t vi __attribute__((vector_size(LANES * 4)));

static inline vf verf(vf x) {
    vf lo = (vf){0} - 4.0f, hi = (vf){0} + 4.0f;
    vi below = x < lo, above = x > hi;
    x = (vf)(((vi)lo & below) | ((vi)x & ~below));
    x = (vf)(((vi)hi & above) | ((vi)x & ~above));
    ERF_BODY(vf, x)
}

static inline float serf(float x) {
    x = x < -4.0f ? -4.0f : (x > 4.0f ? 4.0f : x);
    ERF_BODY(float, x)
}

static void gelu_row(float *h, int64_t n) {
    int64_t j = 0;
    for (; j + LANES <= n; j += LANES) {
        vf v = vload(h + j);
        vstore(h + j, 0.5f * v * (1.0f + verf(v * 0.70710678118654752f)));
    }
    for (; j < n; j++) h[j] = 0.5f * h[j] * (1.0f + serf(h[j] * 0.70710678118654752f));
}

/* The column block width the packed weights use. */
int sdp_moe_block(void) { return JB; }

/* x (N, d), idx (N, K) int64 in [0, C), gate (N, K) -> y (N, d). Expert c's weights, packed in
   column blocks of JB (zero padded), are at w1[c] (nb1, d, JB), b1[c] (nb1 * JB), w2[c] (nb2, h, JB),
   b2[c] (nb2 * JB), with nb1 * JB >= h and nb2 * JB >= d. Contiguous; w1 and w2 float16 when half,
   else float32; everything else float32. Returns 0, or -1 on a bad index or no memory. */
int sdp_moe_rows(const float *x, const int64_t *idx, const float *gate, const void *const *w1,
                 const float *const *b1, const void *const *w2, const float *const *b2, float *y, int64_t N,
                 int64_t K, int64_t C, int64_t d, int64_t h, int64_t nb1, int64_t nb2, int half) {
    int64_t R = N * K, hp = nb1 * JB, dp = nb2 * JB;
    for (int64_t r = 0; r < R; r++)
        if (idx[r] < 0 || idx[r] >= C) return -1;
    int64_t *start = calloc((size_t)C + 1, sizeof *start);
    int64_t *fill = malloc((size_t)C * sizeof *fill);
    int64_t *order = malloc((size_t)(R ? R : 1) * sizeof *order);
    float *outs = malloc((size_t)(R ? R : 1) * d * sizeof *outs); /* (N*K, d), (token, k) order */
    float *hid = malloc((size_t)TR * hp * sizeof *hid);
    float *tmp = malloc((size_t)TR * dp * sizeof *tmp);
    if (!start || !fill || !order || !outs || !hid || !tmp ) {
        free(start), free(fill), free(order), free(outs), free(hid), free(tmp);
        return -1;
    }
    /* counting sort of the routed rows by expert, stable */
    for (int64_t r = 0; r < R; r++) start[idx[r] + 1]++;
    for (int64_t c = 0; c < C; c++) start[c + 1] += start[c];
    memcpy(fill, start, (size_t)C * sizeof *fill);
    for (int64_t r = 0; r < R; r++) order[fill[idx[r]]++] = r;

    for (int64_t c = 0; c < C; c++) {
        const void *W1 = w1[c], *W2 = w2[c];
        const float *B1 = b1[c], *B2 = b2[c];
        for (int64_t t = start[c]; t < start[c + 1]; t += TR) {
            int tr = start[c + 1] - t < TR ? (int)(start[c + 1] - t) : TR;
            const float *in[TR], *mid_in[TR];
            float *mid[TR], *out[TR];
            for (int s = 0; s < tr; s++) {
                in[s] = x + (order[t + s] / K) * d;
                mid[s] = hid + s * hp;
                mid_in[s] = mid[s];
                out[s] = tmp + s * dp;
            }
            tile_linear(tr, half, in, W1, B1, d, nb1, mid);
            for (int s = 0; s < tr; s++) gelu_row(mid[s], h);
            tile_linear(tr, half, mid_in, W2, B2, h, nb2, out);
            for (int s = 0; s < tr; s++) memcpy(outs + order[t + s] * d, out[s], (size_t)d * sizeof *outs);
        }
    }
    for (int64_t n = 0; n < N; n++) { /* combine in k order */
        float *yn = y + n * d;
        const float *o = outs + n * K * d;
        for (int64_t j = 0; j < d; j++) yn[j] = gate[n * K] * o[j];
        for (int64_t k = 1; k < K; k++)
            for (int64_t j = 0; j < d; j++) yn[j] += gate[n * K + k] * o[k * d + j];
    }
    free(start), free(fill), free(order), free(outs), free(hid), free(tmp);
    return 0;
}

/* y (M, n_out) = x (M, n_in) @ w + bias, each row on its own (the same instruction sequence
   whatever M is): the dense layers' inference path. w packed as one expert's matrix, wp (nb, n_in,
   JB), bias (nb * JB), zero padded. Returns 0, or -1 on no memory. */
int sdp_linear_rows(const float *x, const float *wp, const float *bias, float *y, int64_t M, int64_t n_in,
                    int64_t n_out, int64_t nb) {
    int64_t np = nb * JB;
    float *tmp = np == n_out ? NULL : malloc((size_t)TR * np * sizeof *tmp);
    if (np != n_out && !tmp) return -1;
    for (int64_t t = 0; t < M; t += TR) {
        int tr = M - t < TR ? (int)(M - t) : TR;
        const float *in[TR];
        float *out[TR];
        for (int s = 0; s < tr; s++) {
            in[s] = x + (t + s) * n_in;
            out[s] = tmp ? tmp + s * np : y + (t + s) * n_out;
        }
        tile_linear(tr, 0, in, wp, bias, n_in, nb, out);
        if (tmp)
            for (int s = 0; s < tr; s++) memcpy(y + (t + s) * n_out, out[s], (size_t)n_out * sizeof *y);
    }
    free(tmp);
    return 0;
}

/* sum of a[0:n] * b[0:n] in a fixed order: vector lanes first, then the lanes in index order,
   then the scalar tail. */
static inline float dot(const float *a, const float *b, int64_t n) {
    vf acc = (vf){0};
    int64_t i = 0;
    for (; i + LANES <= n; i += LANES) acc += vload(a + i) * vload(b + i);
    float s = 0.0f;
    for (int l = 0; l < LANES; l++) s += acc[l];
    for (; i < n; i++) s += a[i] * b[i];
    return s;
}

/* Multi-head attention on projected rows, each (batch, query, head) on its own:
   q (B, T, H*dh), kv (B, S, 2*H*dh) with keys then values, mask (T, S) added to the scores (0 or
   -inf; every query row must allow one key) -> out (B, T, H*dh). softmax(q k / sqrt(dh) + mask) v.
   Returns 0, or -1 on no memory. */
int sdp_attention(const float *q, const float *kv, const float *mask, float *out, int64_t B, int64_t T,
                  int64_t S, int64_t H, int64_t dh) {
    int64_t d = H * dh;
    float scale = 1.0f / sqrtf((float)dh);
    float *p = malloc((size_t)(S ? S : 1) * sizeof *p);
    if (!p) return -1;
    for (int64_t b = 0; b < B; b++)
        for (int64_t t = 0; t < T; t++)
            for (int64_t hh = 0; hh < H; hh++) {
                const float *qv = q + (b * T + t) * d + hh * dh;
                const float *keys = kv + b * S * 2 * d + hh * dh;
                float m = -INFINITY;
                for (int64_t j = 0; j < S; j++) {
                    p[j] = dot(qv, keys + j * 2 * d, dh) * scale + mask[t * S + j];
                    m = p[j] > m ? p[j] : m;
                }
                float sum = 0.0f;
                for (int64_t j = 0; j < S; j++) {
                    p[j] = expf(p[j] - m);
                    sum += p[j];
                }
                float *o = out + (b * T + t) * d + hh * dh;
                int64_t i = 0;
                for (; i + LANES <= dh; i += LANES) {
                    vf acc = (vf){0};
                    for (int64_t j = 0; j < S; j++) acc += (p[j] / sum) * vload(keys + j * 2 * d + d + i);
                    vstore(o + i, acc);
                }
                for (; i < dh; i++) {
                    float acc = 0.0f;
                    for (int64_t j = 0; j < S; j++) acc += (p[j] / sum) * keys[j * 2 * d + d + i];
                    o[i] = acc;
                }
            }
    free(p);
    return 0;
}

/* An attention sublayer from its normalised input h (B, T, d) to its output projection (B, T, d):
   q = h wq + bq; keys/values kv = mem_kv (B, S, 2d), or h wkv + bkv when mem_kv is NULL (self
   attention, S = T); out = attention(q, kv, mask) wo + bo. Weights packed as for sdp_linear_rows.
   One call for what is four row-wise steps; each row still on its own. Returns 0, or -1. */
int sdp_attention_block(const float *h, const float *mem_kv, const float *mask, const float *wq, const float *bq,
                        const float *wkv, const float *bkv, const float *wo, const float *bo, float *out, int64_t B,
                        int64_t T, int64_t S, int64_t H, int64_t dh, int64_t nbq, int64_t nbkv, int64_t nbo) {
    int64_t d = H * dh, M = B * T;
    float *q = malloc((size_t)M * d * sizeof *q);
    float *att = malloc((size_t)M * d * sizeof *att);
    float *kv = mem_kv ? NULL : malloc((size_t)M * 2 * d * sizeof *kv);
    int rc = -1;
    if (!q || !att || (!mem_kv && !kv)) goto done;
    if (sdp_linear_rows(h, wq, bq, q, M, d, d, nbq)) goto done;
    if (!mem_kv) {
        if (sdp_linear_rows(h, wkv, bkv, kv, M, d, 2 * d, nbkv)) goto done;
        S = T;
    }
    if (sdp_attention(q, mem_kv ? mem_kv : kv, mask, att, B, T, S, H, dh)) goto done;
    rc = sdp_linear_rows(att, wo, bo, out, M, d, d, nbo);
done:
    free(q), free(att), free(kv);
    return rc;
}

/* The MoE layer from its normalised input x (N, d): router logits x wr (wr packed, no bias), softmax
   over the C candidates -> probs (N, C), the top_k largest (the lower index first on ties) -> idx
   (N, top_k), gates = their probabilities (renormalised to sum to 1 when renorm), then
   sdp_moe_rows -> y (N, d) (half: the experts' weights are float16). Returns 0, or -1. */
int sdp_moe_layer(const float *x, const float *wr, const float *br, int64_t nbr, const void *const *w1,
                  const float *const *b1, const void *const *w2, const float *const *b2, float *y, float *probs,
                  int64_t *idx, int64_t N, int64_t C, int64_t K, int renorm, int64_t d, int64_t h, int64_t nb1,
                  int64_t nb2, int half) {
    float *gate = malloc((size_t)(N * K > 0 ? N * K : 1) * sizeof *gate);
    if (!gate) return -1;
    if (sdp_linear_rows(x, wr, br, probs, N, d, C, nbr)) {
        free(gate);
        return -1;
    }
    for (int64_t n = 0; n < N; n++) {
        float *p = probs + n * C;
        float m = p[0], sum = 0.0f;
        for (int64_t c = 1; c < C; c++) m = p[c] > m ? p[c] : m;
        for (int64_t c = 0; c < C; c++) {
            p[c] = expf(p[c] - m);
            sum += p[c];
        }
        for (int64_t c = 0; c < C; c++) p[c] /= sum;
        float gsum = 0.0f;
        for (int64_t k = 0; k < K; k++) {
            int64_t best = -1;
            for (int64_t c = 0; c < C; c++) {
                int taken = 0;
                for (int64_t j = 0; j < k; j++) taken |= idx[n * K + j] == c;
                if (!taken && (best < 0 || p[c] > p[best])) best = c;
            }
            idx[n * K + k] = best;
            gate[n * K + k] = p[best];
            gsum += p[best];
        }
        if (renorm)
            for (int64_t k = 0; k < K; k++) gate[n * K + k] /= gsum;
    }
    int rc = sdp_moe_rows(x, idx, gate, w1, b1, w2, b2, y, N, K, C, d, h, nb1, nb2, half);
    free(gate);
    return rc;
}

/* ---- a whole denoising step in one call ---------------------------------------------------------

   sdp_denoise_step runs one step of sdp.denoiser.Denoiser.step: the action tokens in, every decoder
   block (LayerNorms, the task's norm adapters, self and cross attention, the MoE layer or a dense
   FFN, the task's FFN adapter) and the head, with the operations in the order the torch path uses.
   The cross-attention keys and values of the step come in precomputed (Denoiser.condition). Every
   stage is one of the row kernels above or a per-row loop, so each row is still on its own. */

typedef struct {
    const float *w, *b; /* packed as for sdp_linear_rows; w NULL: absent */
    int64_t nb, n_in, n_out;
} sdp_lin;

typedef struct {
    const float *ln_w[3], *ln_b[3]; /* ln1, ln2, ln3 (d) */
    const float *norms;             /* the task's norm adapters of this block, (3, 2, d), or NULL */
    sdp_lin self_q, self_kv, self_o, cross_q, cross_o;
    const float *mem_kv; /* (B, S, 2d): this step's cross-attention keys and values */
    int64_t S;
    sdp_lin router; /* w NULL: a dense FFN, the single expert 0 with gate 1 */
    const void *const *w1;
    const float *const *b1;
    const void *const *w2;
    const float *const *b2;
    int64_t C, h, nb1, nb2; /* candidates, the experts' hidden width, their column blocks */
    int64_t half;           /* the experts' w1 and w2 are float16 */
    sdp_lin ad1, ad2; /* the task's FFN adapter d -> r -> d (Mish between); ad1.w NULL: none */
    float *probs;     /* (B*T, C) router probabilities out, or NULL */
    int64_t *idx;     /* (B*T, K) chosen candidates out, or NULL */
} sdp_block;

typedef struct {
    int64_t B, T, d, n_head, top_k, n_layer, renorm;
    float ln_eps;
    const float *sample; /* (B, T, Da) */
    sdp_lin in;          /* Da -> d */
    const float *pos_emb; /* (T, d) */
    const float *self_mask, *mem_mask; /* (T, T), (T, S) additive */
    const float *lnf_w, *lnf_b, *norms_f; /* final LayerNorm, its adapter (2, d) or NULL */
    sdp_lin head;                         /* d -> Da */
    float *eps;                           /* out (B, T, Da) */
} sdp_step;

/* y[m] = LN(x[m]) * w + b, then (norms) * (1 + scale) + shift: torch's layer_norm then addcmul. */
static void layer_norm_rows(const float *x, const float *w, const float *b, const float *norms, float eps,
                            float *y, int64_t M, int64_t d) {
    for (int64_t m = 0; m < M; m++) {
        const float *xm = x + m * d;
        float *ym = y + m * d;
        double mean = 0.0, var = 0.0;
        for (int64_t j = 0; j < d; j++) mean += xm[j];
        mean /= (double)d;
        for (int64_t j = 0; j < d; j++) var += ((double)xm[j] - mean) * ((double)xm[j] - mean);
        var /= (double)d;
        float mu = (float)mean, rstd = (float)(1.0 / sqrt(var + (double)eps));
        for (int64_t j = 0; j < d; j++) ym[j] = (xm[j] - mu) * rstd * w[j] + b[j];
        if (norms)
            for (int64_t j = 0; j < d; j++) ym[j] = norms[d + j] + ym[j] * (1.0f + norms[j]);
    }
}

static inline float mishf(float v) { return v > 20.0f ? v : v * tanhf(log1pf(expf(v))); }

static int lin(const float *x, const sdp_lin *l, float *y, int64_t M) {
    return sdp_linear_rows(x, l->w, l->b, y, M, l->n_in, l->n_out, l->nb);
}

int sdp_denoise_step(const sdp_step *s, const sdp_block *blocks) {
    int64_t M = s->B * s->T, d = s->d, dh = d / s->n_head, K = s->top_k;
    int64_t C_max = 1, r_max = 1;
    for (int64_t n = 0; n < s->n_layer; n++) {
        C_max = blocks[n].C > C_max ? blocks[n].C : C_max;
        r_max = blocks[n].ad1.w && blocks[n].ad1.n_out > r_max ? blocks[n].ad1.n_out : r_max;
    }
    float *x = malloc((size_t)M * d * sizeof *x), *h = malloc((size_t)M * d * sizeof *h);
    float *t = malloc((size_t)M * d * sizeof *t), *a = malloc((size_t)M * d * sizeof *a);
    float *ar = malloc((size_t)M * r_max * sizeof *ar);
    float *probs = malloc((size_t)M * C_max * sizeof *probs);
    int64_t *idx = malloc((size_t)M * K * sizeof *idx);
    float *gate = malloc((size_t)M * K * sizeof *gate);
    int rc = -1;
    if (!x || !h || !t || !a || !ar || !probs || !idx || !gate) goto done;
    if (lin(s->sample, &s->in, x, M)) goto done;
    for (int64_t m = 0; m < M; m++)
        for (int64_t j = 0; j < d; j++) x[m * d + j] += s->pos_emb[(m % s->T) * d + j];
    for (int64_t n = 0; n < s->n_layer; n++) {
        const sdp_block *bk = blocks + n;
        const float *nm = bk->norms;
        /* x = x + self_attn(adapt(ln1(x))) */
        layer_norm_rows(x, bk->ln_w[0], bk->ln_b[0], nm, s->ln_eps, h, M, d);
        if (sdp_attention_block(h, NULL, s->self_mask, bk->self_q.w, bk->self_q.b, bk->self_kv.w, bk->self_kv.b,
                                bk->self_o.w, bk->self_o.b, t, s->B, s->T, s->T, s->n_head, dh, bk->self_q.nb,
                                bk->self_kv.nb, bk->self_o.nb))
            goto done;
        for (int64_t i = 0; i < M * d; i++) x[i] += t[i];
        /* x = x + cross_attn(adapt(ln2(x)), mem_kv) */
        layer_norm_rows(x, bk->ln_w[1], bk->ln_b[1], nm ? nm + 2 * d : NULL, s->ln_eps, h, M, d);
        if (sdp_attention_block(h, bk->mem_kv, s->mem_mask, bk->cross_q.w, bk->cross_q.b, NULL, NULL, bk->cross_o.w,
                                bk->cross_o.b, t, s->B, s->T, bk->S, s->n_head, dh, bk->cross_q.nb, 0,
                                bk->cross_o.nb))
            goto done;
        for (int64_t i = 0; i < M * d; i++) x[i] += t[i];
        /* x = x + moe(h) [+ adapter(h)], h = adapt(ln3(x)) */
        layer_norm_rows(x, bk->ln_w[2], bk->ln_b[2], nm ? nm + 4 * d : NULL, s->ln_eps, h, M, d);
        if (bk->router.w) {
            if (sdp_moe_layer(h, bk->router.w, bk->router.b, bk->router.nb, bk->w1, bk->b1, bk->w2, bk->b2, t,
                              bk->probs ? bk->probs : probs, bk->idx ? bk->idx : idx, M, bk->C, K, (int)s->renorm, d,
                              bk->h, bk->nb1, bk->nb2, (int)bk->half))
                goto done;
        } else { /* dense FFN: expert 0, gate 1 */
            for (int64_t m = 0; m < M; m++) idx[m] = 0, gate[m] = 1.0f;
            if (sdp_moe_rows(h, idx, gate, bk->w1, bk->b1, bk->w2, bk->b2, t, M, 1, 1, d, bk->h, bk->nb1, bk->nb2,
                             (int)bk->half))
                goto done;
        }
        if (bk->ad1.w) {
            int64_t r = bk->ad1.n_out;
            if (lin(h, &bk->ad1, ar, M)) goto done;
            for (int64_t i = 0; i < M * r; i++) ar[i] = mishf(ar[i]);
            if (lin(ar, &bk->ad2, a, M)) goto done;
            for (int64_t i = 0; i < M * d; i++) x[i] += t[i] + a[i];
        } else {
            for (int64_t i = 0; i < M * d; i++) x[i] += t[i];
        }
    }
    layer_norm_rows(x, s->lnf_w, s->lnf_b, s->norms_f, s->ln_eps, h, M, d);
    rc = lin(h, &s->head, s->eps, M);
done:
    free(x), free(h), free(t), free(a), free(ar), free(probs), free(idx), free(gate);
    return rc;
}

/* ---- a whole chunk: every DDIM step in one call -------------------------------------------------

   sdp.diffusion.NoiseSchedule.ddim_step (eta = 0) as torch computes it: each product, difference
   and quotient rounded to float32 on its own (no FMA contraction here), a true division, then the
   clamp, so the same bits as the torch loop. coef: sqrt(1 - ac_t), sqrt(ac_t), sqrt(ac_prev),
   sqrt(1 - ac_prev), each rounded to float32 as torch rounds a Python scalar. */
__attribute__((optimize("fp-contract=off"))) static void ddim_update(float *x, const float *eps, int64_t n,
                                                                      const float *coef, int clip) {
    const float a = coef[0], b = coef[1], c = coef[2], e = coef[3];
    for (int64_t j = 0; j < n; j++) {
        float t = a * eps[j];
        float x0 = (x[j] - t) / b;
        if (clip) x0 = x0 < -1.0f ? -1.0f : (x0 > 1.0f ? 1.0f : x0);
        float u = c * x0, v = e * eps[j];
        x[j] = u + v;
    }
}

/* x (B, T, Da) in: the initial noise; out: the denoised sample. Step i runs sdp_denoise_step with
   the blocks' cross-attention keys and values mem_kv[i * n_layer + layer], then the DDIM update with
   coef[4 i : 4 i + 4]. s->sample and s->eps are ignored (this call's own buffers). Returns 0, or -1. */
int sdp_denoise_chunk(const sdp_step *s, const sdp_block *blocks, int64_t n_steps, const float *const *mem_kv,
                      const float *coef, int clip, float *x) {
    int64_t n = s->B * s->T * s->head.n_out, L = s->n_layer;
    float *eps = malloc((size_t)(n ? n : 1) * sizeof *eps);
    sdp_block *blk = malloc((size_t)(L ? L : 1) * sizeof *blk);
    int rc = -1;
    if (!eps || !blk) goto done;
    memcpy(blk, blocks, (size_t)L * sizeof *blk);
    sdp_step st = *s;
    st.sample = x, st.eps = eps;
    for (int64_t i = 0; i < n_steps; i++) {
        for (int64_t l = 0; l < L; l++) blk[l].mem_kv = mem_kv[i * L + l];
        if (sdp_denoise_step(&st, blk)) goto done;
        ddim_update(x, eps, n, coef + 4 * i, clip);
    }
    rc = 0;
done:
    free(eps), free(blk);
    return rc;
}
