/* staq_sb3 native kernel: one layer of the stacked Q-network for a small batch (acting).
 *
 *   out[m, b, :] = bias[m, :] + h[m, b, :] @ w[m]        w: (M, I, O), h: (M, B, I), out: (M, B, O)
 *
 * Acting reads every slot's weights once per step, so it is memory-bandwidth bound: this kernel
 * streams each slot's (I, O) matrix once, keeps a register block of (rows x outputs) accumulators
 * (broadcast h[b, i], FMA with a row of w), and prefetches into L2 the weights `ahead` floats in front
 * of the slot it computes (the default, 64K floats, is one 256x256 slot), spreading one slot's worth of
 * prefetches evenly over each slot's inner iterations. Single-threaded;
 * compiled at run time by staq_sb3/kernels/__init__.py with -DSTAQ_AVX512 or -DSTAQ_AVX2.
 * Any sizes (the last O % VEC_WIDTH outputs use masked loads). fp32, C-contiguous.
 */
#include <stddef.h>
#include <immintrin.h>

#if defined(STAQ_AVX512)
typedef __m512 vec;
#define VW 16
#define VLOAD _mm512_loadu_ps
#define VSTORE _mm512_storeu_ps
#define VSET1 _mm512_set1_ps
#define VFMA _mm512_fmadd_ps
typedef __mmask16 vmask;
#define VMASK(n) ((__mmask16)((1u << (n)) - 1u))
#define VLOADM(p, m) _mm512_maskz_loadu_ps(m, p)
#define VSTOREM(p, m, v) _mm512_mask_storeu_ps(p, m, v)
#elif defined(STAQ_AVX2)
typedef __m256 vec;
#define VW 8
#define VLOAD _mm256_loadu_ps
#define VSTORE _mm256_storeu_ps
#define VSET1 _mm256_set1_ps
#define VFMA _mm256_fmadd_ps
typedef __m256i vmask;
#define VMASK(n) _mm256_cmpgt_epi32(_mm256_set1_epi32(n), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
#define VLOADM(p, m) _mm256_maskload_ps(p, m)
#define VSTOREM(p, m, v) _mm256_maskstore_ps(p, m, v)
#else
#error "define STAQ_AVX512 or STAQ_AVX2"
#endif
#define LINE 16 /* floats per 64-byte cache line */

/* Issue the next n_pf prefetches (into L2) of the software-prefetch stream `*pf`. */
static inline __attribute__((always_inline)) void prefetch_step(const float** pf, const float* pf_end, int n_pf) {
  for (int k = 0; k < n_pf && *pf < pf_end; k++, *pf += LINE) _mm_prefetch((const char*)*pf, _MM_HINT_T1);
}

/* A register block: NB batch rows x NV vectors of outputs, over all I inputs. */
#define BLOCK(NB, NV)                                                                              \
  static inline __attribute__((always_inline)) void block_##NB##_##NV(                             \
      int O, int I, const float* w, const float* bias, const float* h, float* out,                 \
      const float** pf, const float* pf_end, int n_pf) {                                            \
    vec acc[NB][NV];                                                                               \
    _Pragma("GCC unroll 16") for (int v = 0; v < NV; v++) {                                        \
      vec b = VLOAD(bias + v * VW);                                                                \
      _Pragma("GCC unroll 16") for (int r = 0; r < NB; r++) acc[r][v] = b;                         \
    }                                                                                              \
    for (int i = 0; i < I; i++) {                                                                  \
      const float* wi = w + (size_t)i * O;                                                         \
      vec x[NV];                                                                                   \
      _Pragma("GCC unroll 16") for (int v = 0; v < NV; v++) x[v] = VLOAD(wi + v * VW);             \
      prefetch_step(pf, pf_end, n_pf);                                                             \
      _Pragma("GCC unroll 16") for (int r = 0; r < NB; r++) {                                      \
        vec hr = VSET1(h[(size_t)r * I + i]);                                                      \
        _Pragma("GCC unroll 16") for (int v = 0; v < NV; v++) acc[r][v] = VFMA(x[v], hr, acc[r][v]); \
      }                                                                                            \
    }                                                                                              \
    _Pragma("GCC unroll 16") for (int r = 0; r < NB; r++)                                          \
      _Pragma("GCC unroll 16") for (int v = 0; v < NV; v++)                                        \
        VSTORE(out + (size_t)r * O + v * VW, acc[r][v]);                                           \
  }
/* 16 accumulators each; the *_1 blocks finish outputs that do not fill a wide block */
BLOCK(8, 2) BLOCK(4, 4) BLOCK(2, 8) BLOCK(1, 16)
BLOCK(8, 1) BLOCK(4, 1) BLOCK(2, 1) BLOCK(1, 1)

/* The last O % VW outputs: one masked vector. */
#define TAIL_BLOCK(NB)                                                                             \
  static inline __attribute__((always_inline)) void tail_##NB(                                     \
      int O, int I, int n, const float* w, const float* bias, const float* h, float* out,          \
      const float** pf, const float* pf_end, int n_pf) {                                            \
    const vmask mask = VMASK(n);                                                                   \
    vec acc[NB];                                                                                   \
    vec b = VLOADM(bias, mask);                                                                    \
    _Pragma("GCC unroll 16") for (int r = 0; r < NB; r++) acc[r] = b;                              \
    for (int i = 0; i < I; i++) {                                                                  \
      vec x = VLOADM(w + (size_t)i * O, mask);                                                     \
      prefetch_step(pf, pf_end, n_pf);                                                             \
      _Pragma("GCC unroll 16") for (int r = 0; r < NB; r++)                                        \
        acc[r] = VFMA(x, VSET1(h[(size_t)r * I + i]), acc[r]);                                      \
    }                                                                                              \
    _Pragma("GCC unroll 16") for (int r = 0; r < NB; r++) VSTOREM(out + (size_t)r * O, mask, acc[r]); \
  }
TAIL_BLOCK(8) TAIL_BLOCK(4) TAIL_BLOCK(2) TAIL_BLOCK(1)

static const int ROWS[4] = {8, 4, 2, 1};
static const int WIDTH[4] = {2, 4, 8, 16};

/* Returns 0, or -1 for bad sizes. `ahead`: how many floats ahead of the slot being computed the
 * software prefetch runs (0: none, leave it to the hardware prefetcher). */
int staq_stack_linear(int M, int B, int O, int I, const float* w, const float* bias, const float* h,
                      float* out, long ahead) {
  if (B < 1 || O < 1 || I < 1 || M < 1) return -1;
  /* inner iterations per slot, to spread one slot's worth of prefetches evenly over them */
  long iters = 0;
  for (int k = 0, b = 0; k < 4; k++)
    for (; b + ROWS[k] <= B; b += ROWS[k]) {
      int wide = WIDTH[k] * VW;
      iters += (long)I * (O / wide + (O % wide) / VW + (O % VW != 0));
    }
  const long lines = ((long)I * O + LINE - 1) / LINE;
  const int n_pf = ahead > 0 ? (int)((lines + iters - 1) / iters) : 0;
  const float* w_end = w + (size_t)M * I * O;
  const float* pf = w + ahead; /* runs `ahead` floats in front, one slot per slot */
  for (int m = 0; m < M; m++) {
    const float* wm = w + (size_t)m * I * O;
    const float* bm = bias + (size_t)m * O;
    const float* hm = h + (size_t)m * B * I;
    float* om = out + (size_t)m * B * O;
    if (pf < wm + ahead) pf = wm + ahead;
    int b = 0;
#define ROW_GROUP(NB, NV)                                                                         \
    for (; b + NB <= B; b += NB) {                                                                \
      const float* hb = hm + (size_t)b * I;                                                       \
      float* ob = om + (size_t)b * O;                                                             \
      int o = 0;                                                                                  \
      for (; o + NV * VW <= O; o += NV * VW)                                                      \
        block_##NB##_##NV(O, I, wm + o, bm + o, hb, ob + o, &pf, w_end, n_pf);                    \
      for (; o + VW <= O; o += VW)                                                                \
        block_##NB##_1(O, I, wm + o, bm + o, hb, ob + o, &pf, w_end, n_pf);                       \
      if (o < O) tail_##NB(O, I, O - o, wm + o, bm + o, hb, ob + o, &pf, w_end, n_pf);             \
    }
    ROW_GROUP(8, 2) ROW_GROUP(4, 4) ROW_GROUP(2, 8) ROW_GROUP(1, 16)
#undef ROW_GROUP
  }
  return 0;
}
