/* staq_sb3 native kernel: the whole stacked MLP for a small batch (acting).
 *
 *   h_0 = x[m],  h_{l+1} = act(bias_l[m] + h_l @ w_l[m]),  out[m] = h_L      for every slot m
 *   w_l: (M, I_l, O_l), bias_l: (M, O_l), x: (B, I_0) shared by all slots (x_stride 0) or (M, B, I_0),
 *   out: (M, B, O_{L-1}); act is ReLU between layers (relu = 1) or the identity, none after the last.
 *
 * Acting reads every slot's weights once per step, so it is memory-bandwidth bound. One slot at a time,
 * this kernel runs all its layers with the activations in L1 (B x width floats), so each weight is
 * read once and no intermediate leaves the cache. Each layer keeps a register block of
 * (rows x outputs) accumulators: broadcast h[b, i], FMA with a row of w. Blocks with few
 * accumulators (narrow outputs, few rows) split the inner loop into interleaved partial sums, so that
 * FMA latency does not serialise them. While slot m computes, the weights of slot m + ahead are
 * prefetched into L2, spread evenly over slot m's inner iterations (except where a single row reads
 * the weights in order: the hardware prefetcher does better there).
 * Single-threaded; compiled at run time by staq_sb3/kernels/__init__.py with -DSTAQ_AVX512 or
 * -DSTAQ_AVX2. Any sizes (the last O % VW outputs use masked loads). C-contiguous.
 *
 * x, the activations and out are float32; w and bias are float32, float16 or bfloat16 (one element type
 * for all layers, `dtype`). Half weights are converted to float32 in registers as they are loaded
 * (float16: F16C / AVX-512F vcvtph2ps; bfloat16: its 16 bits are the high half of a float32, a shift),
 * both exact, and accumulate with the same FMAs in the same order: a half stack gives bit for bit what the
 * float32 kernel gives on its weights converted to float32, from half the bytes. One kernel body serves the
 * three types: its functions take the element type as a parameter, and the entry point calls the inlined
 * body with each constant, so the compiler folds the type's loads and strides into three specialised loops.
 * With half the bytes to read, batches of 4 or more become FMA bound on AVX2 (B x I x O / 8 FMAs a layer).
 */
#include <cpuid.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <immintrin.h>

#if defined(STAQ_AVX512)
typedef __m512 vec;
#define VW 16  /* floats per vector */
#define ACC 16 /* accumulators per register block (of 32 registers) */
#define MAX_ROWS 8 /* batch rows per register block at most */
#define VLOAD _mm512_loadu_ps
#define VSTORE _mm512_storeu_ps
#define VSET1 _mm512_set1_ps
#define VFMA _mm512_fmadd_ps
#define VADD _mm512_add_ps
#define VRELU(v) _mm512_max_ps(_mm512_setzero_ps(), v)
typedef __mmask16 vmask;
#define VMASK(n) ((__mmask16)((1u << (n)) - 1u))
#define VLOADM(p, m) _mm512_maskz_loadu_ps(m, p)
#define VSTOREM(p, m, v) _mm512_mask_storeu_ps(p, m, v)
#define VKEEP(m, v) _mm512_maskz_mov_ps(m, v) /* v in the lanes of mask m, 0 in the others */
#define VLOAD_F16(p) _mm512_cvtph_ps(_mm256_loadu_si256((const __m256i*)(p)))
#define VLOAD_BF16(p) \
  _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_loadu_si256((const __m256i*)(p))), 16))
#elif defined(STAQ_AVX2)
typedef __m256 vec;
#define VW 8
#define ACC 8 /* of 16 registers */
/* 4 rows x 2 vectors (6 loads per 8 FMAs) rather than 8 x 1 (9: one weight vector, 8 broadcasts): though
 * batches of 8 then read the weights twice (the second time from L2), M = 300 Hopper nets at batch 8-16
 * run 5-20% faster on a Zen 2 EPYC, where those batches are FMA and load bound */
#define MAX_ROWS 4
#define VLOAD _mm256_loadu_ps
#define VSTORE _mm256_storeu_ps
#define VSET1 _mm256_set1_ps
#define VFMA _mm256_fmadd_ps
#define VADD _mm256_add_ps
#define VRELU(v) _mm256_max_ps(_mm256_setzero_ps(), v)
typedef __m256i vmask;
#define VMASK(n) _mm256_cmpgt_epi32(_mm256_set1_epi32(n), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
#define VLOADM(p, m) _mm256_maskload_ps(p, m)
#define VSTOREM(p, m, v) _mm256_maskstore_ps(p, m, v)
#define VKEEP(m, v) _mm256_and_ps(_mm256_castsi256_ps(m), v)
#define VLOAD_F16(p) _mm256_cvtph_ps(_mm_loadu_si128((const __m128i*)(p))) /* F16C */
#define VLOAD_BF16(p) \
  _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_cvtepu16_epi32(_mm_loadu_si128((const __m128i*)(p))), 16))
#else
#error "define STAQ_AVX512 or STAQ_AVX2"
#endif
/* VRELU is max(0, v) with the zero first: x86's maxps returns its *second* operand when either is NaN,
 * so a NaN activation stays NaN (as torch.relu) instead of becoming 0; same instruction, same speed. */
#define LINE 64 /* bytes per cache line */
#define MAX_LAYERS 16
#define INLINE static inline __attribute__((always_inline))

/* Element types of the weights and biases (DTYPES in __init__.py). */
enum { F32 = 0, F16 = 1, BF16 = 2 };
#define ELEM_BYTES(t) ((t) == F32 ? 4 : 2)

/* The k-th element of an array p of element type t. */
INLINE const void* elem(const void* p, size_t k, int t) { return (const char*)p + k * ELEM_BYTES(t); }

/* VW elements of type t at p, as floats (the conversions are exact). */
INLINE vec load(const void* p, int t) {
  return t == F16 ? VLOAD_F16(p) : t == BF16 ? VLOAD_BF16(p) : VLOAD((const float*)p);
}

/* The first n < VW elements at p as floats, zeros in the other lanes (mask: VMASK(n)); end: the end of
 * p's array. There is no 16-bit masked load in AVX2 or AVX-512F: where VW elements from p lie inside the
 * array (the rest belong to the next row, read anyway) a full load with the extra lanes cleared, and only
 * at the array's end (the last rows of the last slot) a zero-padded copy, so nothing past it is read. */
INLINE vec load_tail(const void* p, int n, const void* end, vmask mask, int t) {
  if (t == F32) return VLOADM((const float*)p, mask);
  const uint16_t* q = p;
  if ((const uint16_t*)end - q >= VW) return VKEEP(mask, load(q, t));
  uint16_t pad[VW] = {0};
  memcpy(pad, q, (size_t)n * sizeof(uint16_t));
  return load(pad, t);
}

/* The software-prefetch stream: the weight matrices of one slot (bytes), segment by segment, paced at
 * `lines` prefetches per `iters` inner iterations (a running credit, so that fewer lines than iterations
 * spread over all of them instead of one per iteration up front: when bursts fill the miss buffers, the
 * FMAs wait; M = 300 Hopper nets at batch 8, AVX2 on a 2-core EPYC (Zen 2): 1.4x the read floor, against
 * 2.0x). A register block copies the current segment (cur, end) and the credit into locals for its loop,
 * so that they stay in registers. */
typedef struct {
  const char* p[MAX_LAYERS];
  const char* end[MAX_LAYERS];
  const char *cur, *cur_end;
  long credit, lines, iters;
  int seg, n_seg;
} prefetcher;

/* One inner iteration's prefetches (into L2); *cur, *end: the stream's current segment, *credit its pacing. */
INLINE void prefetch_step(prefetcher* pf, const char** cur, const char** end, long* credit) {
  for (*credit += pf->lines; *credit >= pf->iters; *credit -= pf->iters) {
    if (*cur >= *end) {
      if (pf->seg >= pf->n_seg) return;
      *cur = pf->p[pf->seg];
      *end = pf->end[pf->seg];
      pf->seg++;
    }
    _mm_prefetch((const char*)*cur, _MM_HINT_T1);
    *cur += LINE;
  }
}

/* A register block: NB batch rows x NV vectors of outputs over all I inputs, with K interleaved
 * partial sums over the inputs. MASKED: a single vector of the last n < VW outputs. w, bias: element type
 * t; w_end, b_end: the ends of the arrays they lie in (for a masked tail's loads). */
#define BLOCK(NAME, NB, NV, K, MASKED)                                                             \
  INLINE void NAME(int O, int I, int n, const void* w, const void* bias, const void* w_end,      \
                   const void* b_end, const float* h, float* out, int relu, prefetcher* pf,       \
                   int t) {                                                                       \
    const vmask mask = VMASK(MASKED ? n : 0);                                                     \
    (void)mask, (void)w_end, (void)b_end;                                                         \
    vec acc[K][NB][NV];                                                                           \
    const char *pf_cur = pf->cur, *pf_end = pf->cur_end;                                          \
    long pf_credit = pf->credit;                                                                  \
    _Pragma("GCC unroll 16") for (int v = 0; v < NV; v++) {                                       \
      vec b = MASKED ? load_tail(bias, n, b_end, mask, t) : load(elem(bias, v * VW, t), t);       \
      _Pragma("GCC unroll 16") for (int r = 0; r < NB; r++) {                                     \
        acc[0][r][v] = b;                                                                         \
        _Pragma("GCC unroll 16") for (int k = 1; k < K; k++) acc[k][r][v] = VSET1(0.0f);          \
      }                                                                                           \
    }                                                                                             \
    int i = 0;                                                                                    \
    for (; i + K <= I; i += K) {                                                                  \
      prefetch_step(pf, &pf_cur, &pf_end, &pf_credit);                                            \
      _Pragma("GCC unroll 16") for (int k = 0; k < K; k++) {                                      \
        const void* wi = elem(w, (size_t)(i + k) * O, t);                                         \
        vec x[NV];                                                                                \
        _Pragma("GCC unroll 16") for (int v = 0; v < NV; v++)                                     \
          x[v] = MASKED ? load_tail(wi, n, w_end, mask, t) : load(elem(wi, v * VW, t), t);        \
        _Pragma("GCC unroll 16") for (int r = 0; r < NB; r++) {                                   \
          vec hr = VSET1(h[(size_t)r * I + i + k]);                                               \
          _Pragma("GCC unroll 16") for (int v = 0; v < NV; v++)                                   \
            acc[k][r][v] = VFMA(x[v], hr, acc[k][r][v]);                                          \
        }                                                                                         \
      }                                                                                           \
    }                                                                                             \
    for (; i < I; i++) {                                                                          \
      const void* wi = elem(w, (size_t)i * O, t);                                                 \
      _Pragma("GCC unroll 16") for (int v = 0; v < NV; v++) {                                     \
        vec x = MASKED ? load_tail(wi, n, w_end, mask, t) : load(elem(wi, v * VW, t), t);         \
        _Pragma("GCC unroll 16") for (int r = 0; r < NB; r++)                                     \
          acc[0][r][v] = VFMA(x, VSET1(h[(size_t)r * I + i]), acc[0][r][v]);                      \
      }                                                                                           \
    }                                                                                             \
    pf->cur = pf_cur;                                                                             \
    pf->cur_end = pf_end;                                                                         \
    pf->credit = pf_credit;                                                                       \
    _Pragma("GCC unroll 16") for (int r = 0; r < NB; r++)                                         \
      _Pragma("GCC unroll 16") for (int v = 0; v < NV; v++) {                                     \
        vec a = acc[0][r][v];                                                                     \
        _Pragma("GCC unroll 16") for (int k = 1; k < K; k++) a = VADD(a, acc[k][r][v]);           \
        if (relu) a = VRELU(a);                                                                   \
        if (MASKED) VSTOREM(out + (size_t)r * O, mask, a);                                        \
        else VSTORE(out + (size_t)r * O + v * VW, a);                                             \
      }                                                                                           \
  }

/* Partial sums of the one-vector blocks of NB rows: enough for ACC/2 independent FMA chains. */
#define PARTIALS(NB) (ACC / (2 * (NB)) > 1 ? ACC / (2 * (NB)) : 1)

/* For each row count NB: a wide block (NB x ACC/NB vectors), a one-vector block and a masked tail. */
#define ROW_BLOCKS(NB)                                                                             \
  BLOCK(wide_##NB, NB, ACC / NB, 1, 0)                                                            \
  BLOCK(one_##NB, NB, 1, PARTIALS(NB), 0)                                                         \
  BLOCK(tail_##NB, NB, 1, PARTIALS(NB), 1)
ROW_BLOCKS(8) ROW_BLOCKS(4) ROW_BLOCKS(2) ROW_BLOCKS(1)

static const int ROWS[4] = {8, 4, 2, 1};

/* Inner-loop iterations (prefetch steps) of one layer for B rows: the row groups and blocks of layer(). */
static long layer_iters(int B, int I, int O) {
  long iters = 0;
  for (int k = 0, b = 0; k < 4; k++)
    for (; ROWS[k] <= MAX_ROWS && b + ROWS[k] <= B; b += ROWS[k]) {
      int wide = (ACC / ROWS[k]) * VW;
      long narrow = (O % wide) / VW + (O % VW != 0);
      iters += (long)I * (O / wide) + narrow * (I / PARTIALS(ROWS[k]));
    }
  return iters;
}

/* One layer for one slot: out (B, O) = act(bias + h (B, I) @ w (I, O)); w, bias of element type t. */
INLINE void layer(int B, int I, int O, const void* w, const void* bias, const void* w_end, const void* b_end,
                  const float* h, float* out, int relu, prefetcher* pf, int t) {
  int b = 0;
#define ROW_GROUP(NB)                                                                             \
  for (; NB <= MAX_ROWS && b + NB <= B; b += NB) {                                                \
    const float* hb = h + (size_t)b * I;                                                          \
    float* ob = out + (size_t)b * O;                                                              \
    int o = 0;                                                                                    \
    for (; o + (ACC / NB) * VW <= O; o += (ACC / NB) * VW)                                        \
      wide_##NB(O, I, 0, elem(w, o, t), elem(bias, o, t), w_end, b_end, hb, ob + o, relu, pf, t); \
    for (; o + VW <= O; o += VW)                                                                  \
      one_##NB(O, I, 0, elem(w, o, t), elem(bias, o, t), w_end, b_end, hb, ob + o, relu, pf, t);  \
    if (o < O)                                                                                    \
      tail_##NB(O, I, O - o, elem(w, o, t), elem(bias, o, t), w_end, b_end, hb, ob + o, relu, pf, t); \
  }
  ROW_GROUP(8) ROW_GROUP(4) ROW_GROUP(2) ROW_GROUP(1)
#undef ROW_GROUP
}

/* All slots, all layers, for element type t (inlined once per type by staq_stack_mlp). */
INLINE int stack_mlp(int M, int B, int L, const int* sizes, const void* const* w, const void* const* bias,
                     const float* x, long x_stride, float* out, int relu, int ahead, int t) {
  int widest = 0;
  long lines = 0, iters = 0;
  for (int l = 0; l <= L; l++) {
    if (sizes[l] < 1) return -1;
    if (l > 0 && l < L && sizes[l] > widest) widest = sizes[l];
    if (l < L) {
      lines += ((long)sizes[l] * sizes[l + 1] * ELEM_BYTES(t) + LINE - 1) / LINE;
      iters += layer_iters(B, sizes[l], sizes[l + 1]);
    }
  }
  /* A single row whose blocks span every output reads each weight matrix in order, which the hardware
   * prefetcher streams faster than software prefetches into L2 do (M = 300 Hopper nets: 1.15-1.25x
   * the read floor, against 1.35x) */
  int in_order = B == 1;
  for (int l = 1; l <= L; l++) in_order = in_order && sizes[l] <= ACC * VW;
  if (in_order) ahead = 0;
  float* work = NULL; /* two ping-pong activation buffers (B x widest) */
  if (L > 1 && !(work = malloc(sizeof(float) * 2 * (size_t)B * widest))) return -2;
  if (iters < 1) iters = 1; /* narrow layers with fewer inputs than partial sums: no prefetch steps */
  prefetcher pf = {.n_seg = 0, .lines = ahead > 0 ? lines : 0, .iters = iters};
  const void *w_end[MAX_LAYERS], *b_end[MAX_LAYERS];
  for (int l = 0; l < L; l++) {
    w_end[l] = elem(w[l], (size_t)M * sizes[l] * sizes[l + 1], t);
    b_end[l] = elem(bias[l], (size_t)M * sizes[l + 1], t);
  }
  for (int m = 0; m < M; m++) {
    pf.seg = 0;
    pf.cur = pf.cur_end = NULL;
    pf.credit = 0;
    pf.n_seg = m + ahead < M && ahead > 0 ? L : 0;
    for (int l = 0; l < pf.n_seg; l++) {
      const size_t n = (size_t)sizes[l] * sizes[l + 1];
      pf.p[l] = elem(w[l], (size_t)(m + ahead) * n, t);
      pf.end[l] = elem(pf.p[l], n, t);
    }
    const float* h = x + (size_t)m * x_stride;
    for (int l = 0; l < L; l++) {
      const int I = sizes[l], O = sizes[l + 1];
      const int last = l == L - 1;
      float* dst = last ? out + (size_t)m * B * O : work + (size_t)(l % 2) * B * widest;
      layer(B, I, O, elem(w[l], (size_t)m * I * O, t), elem(bias[l], (size_t)m * O, t), w_end[l], b_end[l], h,
            dst, relu && !last, &pf, t);
      h = dst;
    }
  }
  free(work);
  return 0;
}

/* Returns 0, -1 for bad sizes or dtype, -2 when out of memory. sizes: L + 1 layer widths (I_0, O_0 = I_1,
 * ...). ahead: the slot distance of the software prefetch (0: none, leave it to the hardware prefetcher).
 * dtype: the element type of every w and bias, F32, F16 (needs F16C on AVX2: staq_has_f16c) or BF16. */
int staq_stack_mlp(int M, int B, int L, const int* sizes, const void* const* w, const void* const* bias,
                   const float* x, long x_stride, float* out, int relu, int ahead, int dtype) {
  if (M < 1 || B < 1 || L < 1 || L > MAX_LAYERS || ahead < 0) return -1;
  switch (dtype) {
    case F32: return stack_mlp(M, B, L, sizes, w, bias, x, x_stride, out, relu, ahead, F32);
    case F16: return stack_mlp(M, B, L, sizes, w, bias, x, x_stride, out, relu, ahead, F16);
    case BF16: return stack_mlp(M, B, L, sizes, w, bias, x, x_stride, out, relu, ahead, BF16);
    default: return -1;
  }
}

/* 1 when the CPU has F16C (CPUID leaf 1, ECX bit 29): the AVX2 build's float16 loads need it. */
int staq_has_f16c(void) {
  unsigned a, b, c, d;
  return __get_cpuid(1, &a, &b, &c, &d) && (c & bit_F16C) != 0;
}
