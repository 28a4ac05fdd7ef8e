// The CEM's bf16 scoring pass on AMX CPUs: Q([s, a]) through a ReLU MLP and a linear head, 32 rows at a time,
// every layer of a block done before the next block starts (see kernel.py for why, and for the layouts).
//
// Per block of 32 candidate rows: the [s, a] inputs are built in bf16 in a per-thread buffer; each hidden layer
// is AMX tile products (2 x 2 tiles of 16 x 16 fp32 accumulators, started from the bias) whose ReLU'd bf16
// output becomes the next layer's input in the other buffer; the last layer's fp32 outputs are ReLU'd and
// dotted with the fp32 head weight without leaving registers. Activations stay in L1 / L2: oneDNN's
// layer-at-a-time calls write and re-read 8 MB per layer at paper sizes.
#include <immintrin.h>
#include <math.h>
#include <omp.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/syscall.h>
#include <unistd.h>

#define ROWS 32         // candidate rows per block: two A tiles of 16 rows
#define MAX_WIDTH 1024  // widest padded layer (the per-thread buffers live on the stack: 2 x 64 KB)
#define TILE 512        // bf16 entries of one B tile: 16 rows of 16 VNNI pairs, 1 KB

#define ARCH_REQ_XCOMP_PERM 0x1023
#define XFEATURE_XTILEDATA 18

typedef struct {
    uint8_t palette_id, start_row, reserved[14];
    uint16_t colsb[16];
    uint8_t rows[16];
} tile_config;

// Linux hands AMX tile state to a process only on request; 0 on success.
int qt_request_amx(void) { return (int)syscall(SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA); }

int qt_max_width(void) { return MAX_WIDTH; }

static void configure_tiles(void) {  // 8 tiles of 16 rows x 64 bytes
    tile_config cfg;
    memset(&cfg, 0, sizeof cfg);
    cfg.palette_id = 1;
    for (int t = 0; t < 8; ++t) {
        cfg.colsb[t] = 64;
        cfg.rows[t] = 16;
    }
    _tile_loadconfig(&cfg);
}

// The 2 x 2 accumulator tiles (0-3: rows 0-15 and 16-31 of columns n0.. and n0 + 16..) every tile product of
// this file uses. Start: from 32 fp32 values in every row (a layer's bias: a tile load of stride 0), or from
// [32, 32] fp32 at c with row stride ldc floats; store: back to c.
static inline __attribute__((always_inline)) void tiles_start_rows(const float *row) {
    _tile_loadd(0, row, 0);
    _tile_loadd(1, row + 16, 0);
    _tile_loadd(2, row, 0);
    _tile_loadd(3, row + 16, 0);
}

static inline __attribute__((always_inline)) void tiles_load(const float *c, int ldc) {
    _tile_loadd(0, c, ldc * 4);
    _tile_loadd(1, c + 16, ldc * 4);
    _tile_loadd(2, c + 16 * ldc, ldc * 4);
    _tile_loadd(3, c + 16 * ldc + 16, ldc * 4);
}

static inline __attribute__((always_inline)) void tiles_store(float *c, int ldc) {
    _tile_stored(0, c, ldc * 4);
    _tile_stored(1, c + 16, ldc * 4);
    _tile_stored(2, c + 16 * ldc, ldc * 4);
    _tile_stored(3, c + 16 * ldc + 16, ldc * 4);
}

// One K step of 32 into the accumulators: A rows 0-15 at a and 16-31 at a16 (row stride lda bf16 entries) times
// the B tiles b0 (columns n0..) and b1 (n0 + 16..).
static inline __attribute__((always_inline)) void tiles_step(const uint16_t *a, const uint16_t *a16, int lda,
                                                             const uint16_t *b0, const uint16_t *b1) {
    _tile_loadd(4, a, lda * 2);
    _tile_loadd(5, a16, lda * 2);
    _tile_loadd(6, b0, 64);
    _tile_loadd(7, b1, 64);
    _tile_dpbf16ps(0, 4, 6);
    _tile_dpbf16ps(1, 4, 7);
    _tile_dpbf16ps(2, 5, 6);
    _tile_dpbf16ps(3, 5, 7);
}

// A layer's weight [n, k] fp32 (row-major) as the B tiles `layer` reads, bf16 rounded to nearest even as torch's
// .to(torch.bfloat16): tile (column tile j, K tile t) holds columns 16j.. and K entries 32t.. as 16 rows (K pairs
// p) of 16 columns x 2 (VNNI), and lies at ((j * k_pad / 32) + t) * TILE, so that each tile is 1 KB of
// consecutive memory (the layer streams them in order) rather than 16 rows a whole packed row apart.
// Padding (n up to n_pad, k up to k_pad, multiples of 32) is zero. out: n_pad * k_pad bf16.
void qt_pack(const float *w, int n, int k, int n_pad, int k_pad, uint16_t *out) {
    memset(out, 0, (size_t)n_pad * k_pad * 2);
    const int k_tiles = k_pad / 32;
    const __m512i rows = _mm512_mullo_epi32(_mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
                                            _mm512_set1_epi32(16));  // pair p's offset in a tile, in pairs
    for (int i = 0; i < n; ++i)
        for (int k0 = 0; k0 < k; k0 += 32) {
            const int left = k - k0;
            const __mmask16 lo = left >= 16 ? 0xFFFF : (__mmask16)((1u << left) - 1);
            const __mmask16 hi = left >= 32 ? 0xFFFF : (left <= 16 ? 0 : (__mmask16)((1u << (left - 16)) - 1));
            const __m512 a = _mm512_maskz_loadu_ps(lo, w + (int64_t)i * k + k0);
            const __m512 b = _mm512_maskz_loadu_ps(hi, w + (int64_t)i * k + k0 + 16);
            const __m512i pairs = (__m512i)_mm512_cvtne2ps_pbh(b, a);  // 32-bit lane p: entries k0 + 2p, k0 + 2p + 1
            uint16_t *tile = out + ((int64_t)(i / 16) * k_tiles + k0 / 32) * TILE + (i % 16) * 2;
            _mm512_i32scatter_epi32(tile, rows, pairs, 4);
        }
}

// Rows [r0, r1) of column pair n0's epilogue, from the pair's accumulators stored in c [ROWS, 32] fp32: a hidden
// layer writes relu(c) as bf16 into columns n0.. of out [ROWS, n]; the last one (out == NULL) adds
// relu(c) * head[n0..], 16 lanes per row, to acc [ROWS, 16].
static inline void epilogue(const float *c, int n0, int n, uint16_t *out, const float *head, float *acc, int r0, int r1) {
    if (out) {
        const __m512i zero = _mm512_setzero_si512();
        for (int r = r0; r < r1; ++r) {
            __m512i v = (__m512i)_mm512_cvtne2ps_pbh(_mm512_loadu_ps(c + r * 32 + 16), _mm512_loadu_ps(c + r * 32));
            _mm512_storeu_si512((void *)(out + r * n + n0), _mm512_max_epi16(v, zero));  // ReLU on the bf16 bits
        }
    } else {
        const __m512 zero = _mm512_setzero_ps();
        const __m512 h0 = _mm512_loadu_ps(head + n0), h1 = _mm512_loadu_ps(head + n0 + 16);
        for (int r = r0; r < r1; ++r) {
            __m512 a = _mm512_loadu_ps(acc + r * 16);
            a = _mm512_fmadd_ps(_mm512_max_ps(_mm512_loadu_ps(c + r * 32), zero), h0, a);
            a = _mm512_fmadd_ps(_mm512_max_ps(_mm512_loadu_ps(c + r * 32 + 16), zero), h1, a);
            _mm512_storeu_ps(acc + r * 16, a);
        }
    }
}

// One layer over a block: in [ROWS, k] bf16 (k a multiple of 32); packed: the weight's B tiles (`qt_pack`);
// bias [n] fp32 (every row of accumulator tiles 0-3 starts from it: a tile load of stride 0); c: two [ROWS, 32]
// fp32 buffers the accumulators are stored to in turn. The epilogue of column pair n0 is spread over pair
// n0 + 32's K steps, a few rows after each step's tile products: vector work between them runs while the tile
// unit computes, where the whole epilogue after the stores left the tile unit idle (a 256 x 256 layer with the
// head: 1.78 against 2.05 us per block).
static void layer(const uint16_t *in, int k, const uint16_t *packed, const float *bias, int n, uint16_t *out,
                  const float *head, float *acc, float *c) {
    const int64_t k_tiles = k / 32;
    const int per_step = (int)((ROWS + k_tiles - 1) / k_tiles);  // epilogue rows after each K step
    for (int n0 = 0; n0 < n; n0 += 32) {
        float *now = c + (n0 / 32 & 1) * ROWS * 32, *before = c + ((n0 / 32 + 1) & 1) * ROWS * 32;
        tiles_start_rows(bias + n0);
        const uint16_t *b = packed + (int64_t)(n0 / 16) * k_tiles * TILE;  // this column pair's first B tile
        int r = 0;  // the previous pair's epilogue rows done
        for (int k0 = 0; k0 < k; k0 += 32, b += TILE) {
            tiles_step(in + k0, in + 16 * k + k0, k, b, b + k_tiles * TILE);
            if (n0) {
                const int to = r + per_step < ROWS ? r + per_step : ROWS;
                epilogue(before, n0 - 32, n, out, head, acc, r, to);
                r = to;
            }
        }
        tiles_store(now, 32);
    }
    epilogue(c + ((n / 32 - 1) & 1) * ROWS * 32, n - 32, n, out, head, acc, 0, ROWS);
}

// The input layout of a block: which of the 16 lanes of input chunk j hold state values, which action values,
// and where in the action the chunk's action values start (an expand-load fills the masked lanes from
// consecutive floats).
typedef struct {
    int width, obs_dim, act_dim;
    __mmask16 state_lanes[MAX_WIDTH / 16], action_lanes[MAX_WIDTH / 16];
    int action_from[MAX_WIDTH / 16];
} input_layout;

static void make_layout(input_layout *in, int width, int obs_dim, int act_dim) {
    in->width = width, in->obs_dim = obs_dim, in->act_dim = act_dim;
    for (int j = 0; j < width / 16; ++j) {
        uint32_t s = 0, a = 0;
        for (int i = 0; i < 16; ++i) {
            const int col = j * 16 + i;
            if (col < obs_dim)
                s |= 1u << i;
            else if (col < obs_dim + act_dim)
                a |= 1u << i;
        }
        in->state_lanes[j] = (__mmask16)s;
        in->action_lanes[j] = (__mmask16)a;
        in->action_from[j] = j * 16 > obs_dim ? j * 16 - obs_dim : 0;
    }
}

// Row r of a block's input: [state, action] in bf16, zero-padded to the layout's width.
static inline void input_row(const input_layout *in, const float *state, const float *action, uint16_t *x) {
    for (int j = 0; j < in->width / 16; j += 2) {
        __m512 lo = _mm512_maskz_loadu_ps(in->state_lanes[j], state + j * 16);
        lo = _mm512_mask_expandloadu_ps(lo, in->action_lanes[j], action + in->action_from[j]);
        __m512 hi = _mm512_maskz_loadu_ps(in->state_lanes[j + 1], state + j * 16 + 16);
        hi = _mm512_mask_expandloadu_ps(hi, in->action_lanes[j + 1], action + in->action_from[j + 1]);
        _mm512_storeu_si512((void *)(x + j * 16), (__m512i)_mm512_cvtne2ps_pbh(hi, lo));
    }
}

// The critic, in the layouts of `layer`: widths[0] the padded input width (a multiple of 32, >= obs_dim +
// act_dim), widths[1..layers] the padded hidden widths (multiples of 32, <= MAX_WIDTH); head [widths[layers]].
// The first layer is either packed[0], AMX tile products over the bf16 [s, a] rows, or (first != NULL) fp32
// vector arithmetic: first is its weight transposed, [obs_dim + act_dim, widths[1]], the state rows then the
// action rows (see `first_rows`; packed[0] is then unused).
typedef struct {
    int layers, obs_dim, act_dim;
    const int *widths;
    const uint16_t *const *packed;
    const float *const *biases;
    const float *first, *head, *head_bias;
    input_layout in;
} mlp;

#define FIRST_MAX_ACT 4  // the widest action the vector first layer takes (fused.py: _VECTOR_FIRST_MAX_ACT)

typedef struct {  // one thread's buffers
    __attribute__((aligned(64))) uint16_t x[2][ROWS * MAX_WIDTH];
    __attribute__((aligned(64))) float c[2 * ROWS * 32], acc[ROWS * 16], state_half[MAX_WIDTH];
} scratch;

// The state half of the first layer, once per state: t->state_half = bias + W_s s, fp32 [widths[1]].
static void state_half(const mlp *net, const float *state, scratch *t) {
    const int n = net->widths[1];
    for (int c = 0; c < n; c += 16) {
        __m512 v = _mm512_loadu_ps(net->biases[0] + c);
        for (int k = 0; k < net->obs_dim; ++k)
            v = _mm512_fmadd_ps(_mm512_set1_ps(state[k]), _mm512_loadu_ps(net->first + (int64_t)k * n + c), v);
        _mm512_storeu_ps(t->state_half + c, v);
    }
}

// The first layer's bf16 outputs relu(state_half + W_a a) for `rows` rows of one state with actions [rows, A]
// into x [rows, n], fp32 until the rounding: the action's A multiply-adds per output. (On AMX, the [s, a] rows'
// tile products cost as much as 32 inputs' and their epilogue alone took 0.8 us a 32-row block; this takes 0.44
// at A = 2 and 0.62 at A = 4. The targets' CEM: 1.97-2.06 against 2.30-2.34 ms at A = 2, even at A = 4,
// 2.46-2.51 against 2.32 at A = 6, so wider actions keep the tile products.) A is a constant in each case of
// `first_rows`, so that the compiler keeps the action weights of a column pair in registers over the rows.
static inline __attribute__((always_inline)) void first_rows_of(const float *half, const float *wa, const float *actions,
                                                                const int act_dim, int n, int rows, uint16_t *x) {
    const __m512 zero = _mm512_setzero_ps();
    for (int c = 0; c < n; c += 32) {
        __m512 w_lo[FIRST_MAX_ACT], w_hi[FIRST_MAX_ACT];
        for (int j = 0; j < act_dim; ++j)
            w_lo[j] = _mm512_loadu_ps(wa + (int64_t)j * n + c), w_hi[j] = _mm512_loadu_ps(wa + (int64_t)j * n + c + 16);
        const __m512 s_lo = _mm512_loadu_ps(half + c), s_hi = _mm512_loadu_ps(half + c + 16);
        for (int r = 0; r < rows; ++r) {
            __m512 lo = s_lo, hi = s_hi;
            for (int j = 0; j < act_dim; ++j) {
                const __m512 a = _mm512_set1_ps(actions[r * act_dim + j]);
                lo = _mm512_fmadd_ps(a, w_lo[j], lo);
                hi = _mm512_fmadd_ps(a, w_hi[j], hi);
            }
            __m512i v = (__m512i)_mm512_cvtne2ps_pbh(_mm512_max_ps(hi, zero), _mm512_max_ps(lo, zero));
            _mm512_storeu_si512((void *)(x + (int64_t)r * n + c), v);
        }
    }
}

// (the caller takes this path for 1 <= A <= FIRST_MAX_ACT only)
static void first_rows(const mlp *net, const scratch *t, const float *actions, int rows, uint16_t *x) {
    const int n = net->widths[1];
    const float *wa = net->first + (int64_t)net->obs_dim * n;
    switch (net->act_dim) {
    case 1: first_rows_of(t->state_half, wa, actions, 1, n, rows, x); break;
    case 2: first_rows_of(t->state_half, wa, actions, 2, n, rows, x); break;
    case 3: first_rows_of(t->state_half, wa, actions, 3, n, rows, x); break;
    default: first_rows_of(t->state_half, wa, actions, FIRST_MAX_ACT, n, rows, x); break;
    }
}

// Rows [r0, r1) of a block, all of one state (its half in t->state_half on the vector path) with actions
// [r1 - r0, act_dim], as the block's first input: the first layer's outputs (vector path) or the [s, a] rows.
static void block_rows(const mlp *net, scratch *t, const float *state, const float *actions, int r0, int r1) {
    if (net->first) {
        first_rows(net, t, actions, r1 - r0, t->x[0] + (int64_t)r0 * net->widths[1]);
        return;
    }
    for (int r = r0; r < r1; ++r) input_row(&net->in, state, actions + (r - r0) * net->act_dim, t->x[0] + r * net->in.width);
}

// The scores of the block whose first input (`block_rows`) is in t->x[0]: scores[0..valid); rows past valid
// are zeroed first.
static void score_block(const mlp *net, scratch *t, int valid, float *scores) {
    const int from = net->first ? 1 : 0, width = net->widths[from];
    if (valid < ROWS) memset(t->x[0] + (int64_t)valid * width, 0, (size_t)(ROWS - valid) * width * 2);
    memset(t->acc, 0, sizeof t->acc);
    for (int l = from; l < net->layers; ++l)
        layer(t->x[(l - from) & 1], net->widths[l], net->packed[l], net->biases[l], net->widths[l + 1],
              l + 1 < net->layers ? t->x[(l - from + 1) & 1] : NULL, net->head, t->acc, t->c);
    for (int r = 0; r < valid; ++r) scores[r] = _mm512_reduce_add_ps(_mm512_loadu_ps(t->acc + r * 16)) + net->head_bias[0];
}

static mlp make_mlp(int obs_dim, int act_dim, int layers, const int *widths, const uint16_t *const *packed,
                    const float *const *biases, const float *first, const float *head, const float *head_bias) {
    mlp net = {layers, obs_dim, act_dim, widths, packed, biases, first, head, head_bias};
    make_layout(&net.in, widths[0], obs_dim, act_dim);
    return net;
}

// scores[b * samples + s] = Q(states[b], actions[b, s]) for all B x S candidates. Threads: OpenMP's (the
// process's, torch's: libgomp is loaded once).
void qt_score(const float *states, const float *actions, int64_t batch, int64_t samples, int obs_dim, int act_dim,
              int layers, const int *widths, const uint16_t *const *packed, const float *const *biases,
              const float *first, const float *head, const float *head_bias, float *scores) {
    const mlp net = make_mlp(obs_dim, act_dim, layers, widths, packed, biases, first, head, head_bias);
    const int64_t rows = batch * samples, blocks = (rows + ROWS - 1) / ROWS;
#pragma omp parallel
    {
        scratch t;
        int64_t half_of = -1;  // the state whose half is in t.state_half (a thread's blocks are consecutive)
        configure_tiles();
#pragma omp for schedule(static)
        for (int64_t block = 0; block < blocks; ++block) {
            const int64_t start = block * ROWS;
            const int valid = rows - start < ROWS ? (int)(rows - start) : ROWS;
            for (int r = 0; r < valid;) {  // the block's rows, a state at a time
                const int64_t b = (start + r) / samples;
                const int to = (b + 1) * samples - start < valid ? (int)((b + 1) * samples - start) : valid;
                if (first && b != half_of) state_half(&net, states + b * obs_dim, &t), half_of = b;
                block_rows(&net, &t, states + b * obs_dim, actions + (start + r) * act_dim, r, to);
                r = to;
            }
            score_block(&net, &t, valid, scores + start);
        }
        _tile_release();
    }
}

// Standard normals for the CEM, drawn in the kernel (torch.randn of one target's 65,536 draws took 0.17 ms of a 5
// ms update, on one thread). Counter-based: draw i of stream k (one per state and CEM round) is a function of
// (seed, k, i) alone, so the draws do not depend on which thread takes which state. Stream k is SplitMix64
// started from mix(seed ^ mix(k + golden)); normal pair p is one Box-Muller transform of the two 32-bit halves
// of its p-th output (state start + (p + 1) golden, mixed): radius
// sqrt(-2 ln u1) with u1 in (0, 1] from 24 bits, angle phi uniform in [0, pi/2) from 22 bits, and the two
// remaining bits as the signs of cos and sin, which spreads the angle uniformly over the circle. ln, sin and cos
// are polynomials accurate to about 1e-7, in AVX-512, 16 pairs at a time.
#define GOLDEN 0x9E3779B97F4A7C15ull

static inline uint64_t mix64(uint64_t z) {  // SplitMix64's output function
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

static inline __m512i mix64x8(__m512i z) {
    z = _mm512_mullo_epi64(_mm512_xor_si512(z, _mm512_srli_epi64(z, 30)), _mm512_set1_epi64((long long)0xBF58476D1CE4E5B9ull));
    z = _mm512_mullo_epi64(_mm512_xor_si512(z, _mm512_srli_epi64(z, 27)), _mm512_set1_epi64((long long)0x94D049BB133111EBull));
    return _mm512_xor_si512(z, _mm512_srli_epi64(z, 31));
}

static inline __m512 log_unit(__m512 u) {  // ln u for u in (0, 1]: u = m 2^e, m in [sqrt(1/2), sqrt(2))
    __m512 e = _mm512_getexp_ps(u), m = _mm512_getmant_ps(u, _MM_MANT_NORM_1_2, _MM_MANT_SIGN_zero);
    const __mmask16 big = _mm512_cmp_ps_mask(m, _mm512_set1_ps(1.41421356f), _CMP_GT_OQ);
    m = _mm512_mask_mul_ps(m, big, m, _mm512_set1_ps(0.5f));
    e = _mm512_mask_add_ps(e, big, e, _mm512_set1_ps(1.0f));
    const __m512 s = _mm512_div_ps(_mm512_sub_ps(m, _mm512_set1_ps(1.0f)), _mm512_add_ps(m, _mm512_set1_ps(1.0f)));
    const __m512 s2 = _mm512_mul_ps(s, s);  // ln m = 2 atanh s = 2 (s + s^3/3 + ... + s^11/11), |s| < 0.172
    __m512 p = _mm512_set1_ps(1.0f / 11);
    p = _mm512_fmadd_ps(p, s2, _mm512_set1_ps(1.0f / 9));
    p = _mm512_fmadd_ps(p, s2, _mm512_set1_ps(1.0f / 7));
    p = _mm512_fmadd_ps(p, s2, _mm512_set1_ps(1.0f / 5));
    p = _mm512_fmadd_ps(p, s2, _mm512_set1_ps(1.0f / 3));
    p = _mm512_fmadd_ps(p, s2, _mm512_set1_ps(1.0f));
    return _mm512_fmadd_ps(e, _mm512_set1_ps(0.69314718f), _mm512_mul_ps(_mm512_set1_ps(2.0f), _mm512_mul_ps(s, p)));
}

static inline void sincos_quarter(__m512 x, __m512 *sine, __m512 *cosine) {  // x in [0, pi/2): Taylor to x^12
    const __m512 x2 = _mm512_mul_ps(x, x);
    __m512 s = _mm512_set1_ps(-1.0f / 39916800), c = _mm512_set1_ps(1.0f / 479001600);
    s = _mm512_fmadd_ps(s, x2, _mm512_set1_ps(1.0f / 362880));
    c = _mm512_fmadd_ps(c, x2, _mm512_set1_ps(-1.0f / 3628800));
    s = _mm512_fmadd_ps(s, x2, _mm512_set1_ps(-1.0f / 5040));
    c = _mm512_fmadd_ps(c, x2, _mm512_set1_ps(1.0f / 40320));
    s = _mm512_fmadd_ps(s, x2, _mm512_set1_ps(1.0f / 120));
    c = _mm512_fmadd_ps(c, x2, _mm512_set1_ps(-1.0f / 720));
    s = _mm512_fmadd_ps(s, x2, _mm512_set1_ps(-1.0f / 6));
    c = _mm512_fmadd_ps(c, x2, _mm512_set1_ps(1.0f / 24));
    s = _mm512_fmadd_ps(s, x2, _mm512_set1_ps(1.0f));
    c = _mm512_fmadd_ps(c, x2, _mm512_set1_ps(-0.5f));
    *sine = _mm512_mul_ps(s, x);
    *cosine = _mm512_fmadd_ps(c, x2, _mm512_set1_ps(1.0f));
}

// out[0..n) = the first n normals of stream `stream` (n even or odd).
void qt_normals(uint64_t seed, int64_t stream, int n, float *out) {
    const uint64_t start = mix64(seed ^ mix64((uint64_t)stream + GOLDEN));
    const __m512i golden = _mm512_set1_epi64((long long)GOLDEN);
    const __m512i base = _mm512_add_epi64(_mm512_set1_epi64((long long)start),
                                          _mm512_mullo_epi64(_mm512_set_epi64(8, 7, 6, 5, 4, 3, 2, 1), golden));
    const __m512i low24 = _mm512_set1_epi32(0xFFFFFF), low22 = _mm512_set1_epi32(0x3FFFFF);
    for (int i = 0; i < n; i += 32) {  // 16 pairs: two 8-lane batches of 64-bit outputs
        const __m512i at = _mm512_add_epi64(base, _mm512_mullo_epi64(_mm512_set1_epi64(i / 2), golden));
        const __m512i a = mix64x8(at), b = mix64x8(_mm512_add_epi64(at, _mm512_mullo_epi64(_mm512_set1_epi64(8), golden)));
        // the low 32 bits of each output, then the high ones, 16 of each
        const __m512i idx_lo = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
        const __m512i lo = _mm512_permutex2var_epi32(a, idx_lo, b);
        const __m512i hi = _mm512_permutex2var_epi32(a, _mm512_add_epi32(idx_lo, _mm512_set1_epi32(1)), b);
        const __m512 u1 = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_add_epi32(_mm512_and_si512(lo, low24), _mm512_set1_epi32(1))),
                                        _mm512_set1_ps(1.0f / 16777216));
        const __m512 phi = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_and_si512(hi, low22)), _mm512_set1_ps(1.57079633f / 4194304));
        const __m512 r = _mm512_sqrt_ps(_mm512_mul_ps(_mm512_set1_ps(-2.0f), log_unit(u1)));
        __m512 sine, cosine;
        sincos_quarter(phi, &sine, &cosine);
        const __mmask16 neg_c = _mm512_test_epi32_mask(hi, _mm512_set1_epi32(1 << 30));
        const __mmask16 neg_s = _mm512_test_epi32_mask(hi, _mm512_set1_epi32(1u << 31));
        const __m512 z0 = _mm512_mask_sub_ps(_mm512_mul_ps(r, cosine), neg_c, _mm512_setzero_ps(), _mm512_mul_ps(r, cosine));
        const __m512 z1 = _mm512_mask_sub_ps(_mm512_mul_ps(r, sine), neg_s, _mm512_setzero_ps(), _mm512_mul_ps(r, sine));
        // pair j's two normals go to out[i + 2j], out[i + 2j + 1]
        const __m512i even = _mm512_set_epi32(23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0);
        const __m512 first = _mm512_permutex2var_ps(z0, even, z1);
        const __m512 second = _mm512_permutex2var_ps(z0, _mm512_add_epi32(even, _mm512_set1_epi32(8)), z1);
        const int left = n - i;
        _mm512_mask_storeu_ps(out + i, left >= 16 ? 0xFFFF : (__mmask16)((1u << left) - 1), first);
        if (left > 16)
            _mm512_mask_storeu_ps(out + i + 16, left >= 32 ? 0xFFFF : (__mmask16)((1u << (left - 16)) - 1), second);
    }
}

static inline float clampf(float v) { return v < -1.0f ? -1.0f : (v > 1.0f ? 1.0f : v); }

// The whole CEM of cem.cem_maximize for every state, one state at a time on one thread: draw (from the given
// standard normals), clip to the box, score, keep the elites (best first; of equal scores the earlier
// candidate), refit, for `iterations` rounds; the best candidate of any round is the answer. Candidates live
// in box units u (u = 0 the box centre, +-1 its faces), as there.
// noise: [iterations, batch, samples, act_dim], or NULL: the kernel's own draws, stream b * iterations + it of
// `seed` (qt_normals); low, high: [act_dim]; best_action: [batch, act_dim]; best_score: [batch].
void qt_cem(const float *states, const float *noise, uint64_t seed, int64_t batch, int samples, int iterations, int elites,
            float init_std, float std_floor, const float *low, const float *high, int obs_dim, int act_dim,
            int layers, const int *widths, const uint16_t *const *packed, const float *const *biases,
            const float *first, const float *head, const float *head_bias, float *best_action, float *best_score) {
    const mlp net = make_mlp(obs_dim, act_dim, layers, widths, packed, biases, first, head, head_bias);
    const int blocks = (samples + ROWS - 1) / ROWS;
#pragma omp parallel
    {
        scratch t;
        float *u = malloc(sizeof(float) * ((size_t)samples * act_dim * 3 + (size_t)blocks * ROWS + act_dim * 5));
        float *action = u + (size_t)samples * act_dim, *own = action + (size_t)samples * act_dim;
        float *scores = own + (size_t)samples * act_dim;
        float *centre = scores + (size_t)blocks * ROWS, *half = centre + act_dim, *mean = half + act_dim;
        float *std = mean + act_dim, *best_u = std + act_dim;
        int *top = malloc(sizeof(int) * elites);
        for (int j = 0; j < act_dim; ++j) centre[j] = (high[j] + low[j]) / 2, half[j] = (high[j] - low[j]) / 2;
        configure_tiles();
#pragma omp for schedule(static)
        for (int64_t b = 0; b < batch; ++b) {
            const float *state = states + b * obs_dim;
            float best = 0.0f;
            if (first) state_half(&net, state, &t);
            for (int it = 0; it < iterations; ++it) {
                const float *draws = own;
                if (noise)
                    draws = noise + ((int64_t)it * batch + b) * samples * act_dim;
                else
                    qt_normals(seed, b * iterations + it, samples * act_dim, own);
                for (int s = 0; s < samples; ++s)
                    for (int j = 0; j < act_dim; ++j) {
                        const int i = s * act_dim + j;
                        u[i] = clampf(it == 0 ? draws[i] * init_std : mean[j] + std[j] * draws[i]);
                        action[i] = centre[j] + half[j] * u[i];
                    }
                for (int blk = 0; blk < blocks; ++blk) {
                    const int start = blk * ROWS, valid = samples - start < ROWS ? samples - start : ROWS;
                    block_rows(&net, &t, state, action + start * act_dim, 0, valid);
                    score_block(&net, &t, valid, scores + start);
                }
                int kept = 0;  // top[0..kept): the best candidates so far, best first
                for (int s = 0; s < samples; ++s) {
                    if (kept == elites && !(scores[s] > scores[top[kept - 1]])) continue;
                    int pos = kept < elites ? kept++ : elites - 1;
                    while (pos > 0 && scores[s] > scores[top[pos - 1]]) top[pos] = top[pos - 1], --pos;
                    top[pos] = s;
                }
                if (it == 0 || scores[top[0]] > best) {
                    best = scores[top[0]];
                    memcpy(best_u, u + top[0] * act_dim, sizeof(float) * act_dim);
                }
                if (it + 1 == iterations) break;
                for (int j = 0; j < act_dim; ++j) {  // the refit: the elites' mean and (population) std
                    float m = 0.0f, v = 0.0f;
                    for (int e = 0; e < elites; ++e) m += u[top[e] * act_dim + j];
                    m /= elites;
                    for (int e = 0; e < elites; ++e) {
                        const float d = u[top[e] * act_dim + j] - m;
                        v += d * d;
                    }
                    mean[j] = m;
                    std[j] = fmaxf(sqrtf(v / elites), std_floor);
                }
            }
            for (int j = 0; j < act_dim; ++j) best_action[b * act_dim + j] = centre[j] + half[j] * best_u[j];
            best_score[b] = best;
        }
        _tile_release();
        free(top);
        free(u);
    }
}

// The quantile Huber loss of objectives.functional.quantile_huber_loss and its gradient, in one pass over the
// B x N x M pairs u = target[b, j] - pred[b, i] (torch's version makes a dozen [B, N, M] tensors, forward and
// backward): loss[b] = sum_i mean_j w * H(u) / kappa and grad[b, i] = d loss[b] / d pred[b, i]
// = -sum_j w * clamp(u, -kappa, kappa) / (M kappa), with w = |tau_i - 1{u < 0}| and H the Huber loss
// (written c (u - c / 2), c = clamp(u, -kappa, kappa)). taus: [B, N] (per_sample) or [N].
void qt_quantile_huber(const float *pred, const float *target, const float *taus, int per_sample, int64_t batch,
                       int n, int m, float kappa, float *loss, float *grad) {
    const __m512 k = _mm512_set1_ps(kappa), minus_k = _mm512_set1_ps(-kappa), half = _mm512_set1_ps(0.5f);
    const __m512 zero = _mm512_setzero_ps();
    const float scale = 1.0f / ((float)m * kappa);
#pragma omp parallel for schedule(static)
    for (int64_t b = 0; b < batch; ++b) {
        const float *t = target + b * m;
        float total = 0.0f;
        for (int i = 0; i < n; ++i) {
            const float tau = per_sample ? taus[b * n + i] : taus[i];
            const __m512 p = _mm512_set1_ps(pred[b * n + i]), above = _mm512_set1_ps(tau),
                         below = _mm512_set1_ps(1.0f - tau);
            __m512 value = zero, slope = zero;
            for (int j = 0; j < m; j += 16) {
                const __mmask16 lanes = m - j >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << (m - j)) - 1);
                const __m512 u = _mm512_sub_ps(_mm512_maskz_loadu_ps(lanes, t + j), p);
                const __m512 w = _mm512_mask_blend_ps(_mm512_cmp_ps_mask(u, zero, _CMP_LT_OQ), above, below);
                const __m512 c = _mm512_min_ps(_mm512_max_ps(u, minus_k), k);
                const __m512 wc = _mm512_maskz_mul_ps(lanes, w, c);  // (lanes past M: 0)
                value = _mm512_fmadd_ps(wc, _mm512_fnmadd_ps(half, c, u), value);
                slope = _mm512_add_ps(slope, wc);
            }
            total += _mm512_reduce_add_ps(value);
            grad[b * n + i] = -_mm512_reduce_add_ps(slope) * scale;
        }
        loss[b] = total * scale;
    }
}

// IQN's quantile head at the last hidden layer (critic.IQNCritic, embedding_layer=last), forward and backward:
// z[b, t] = sum_j u[b, j] relu(pre[b, t, j]), pre = bias + W c[b, t], c_i = cos(pi i tau[b, t]) (u = h(s, a) * the
// head weight; the caller adds the head bias). torch builds the cosines, the [B, T, H] embedding, its product with
// h and the head's input as separate tensors (8 MB each at paper sizes, [256, 32, 256]), forward and backward;
// here a 32-row block's cosines and pre stay in L1 (the forward writes relu(pre) once where a backward follows).
//
// Near-fp32 accuracy from bf16 tile products (the "3xbf16" of split-precision GEMMs): the cosines and the weight
// are each split into two bf16 parts, x = x0 + x1 (8 significand bits each, 16 together: x1 carries x0's rounding
// error to 2^-17 of x), and c . W is the three part products c0 W0 + c0 W1 + c1 W0 accumulated in fp32 by the tile
// unit; the dropped c1 W1 and the parts' residues are below about 2^-16 of each product, so the kernel is within
// about 3e-5 of the fp32 formula's scale (fp32 itself: 6e-8; the CEM's bf16 scores: 4e-3). Three parts and six
// products would reach fp32's own rounding at twice the tile work: Q2F-Opt's update was 2.3x QT-Opt's with them,
// and gradient noise, the sampled fractions and the bf16 argmax in the target are all far above 3e-5 (issue 21).
// The packed weight holds the parts side by side, K' = 2 np (W0 W1, kernel.py: _iqn_packed), and product m reads
// cosine part IQN_C[m]'s A tiles and weight part IQN_W[m]'s B tiles.
// Layouts: taus [B, t_rows]; t_pad, np, hp: t_rows, n, H padded to multiples of 32 (zeros: a padded row's
// cosines are 0 and its gradient 0, a padded unit's u, bias and weights 0); packed [hp, IQN_PARTS np] as qt_pack's B tiles;
// bias [hp]; u [B, hp] fp32. Each sample's rows are processed in blocks of 32 of its own (so u is one row per block).
#define IQN_PARTS 2
#define IQN_TERMS 3
static const int IQN_C[IQN_TERMS] = {0, 0, 1};  // the cosine part of each product
static const int IQN_W[IQN_TERMS] = {0, 1, 0};  // the weight part it meets (forward)
static const int IQN_D[IQN_TERMS] = {0, 1, 0};  // the part of d z / d pre it meets (backward)

static inline __m512 bf16_to_ps(__m256i x) { return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(x), 16)); }

// The IQN_PARTS bf16 parts of x (x = p[0] + p[1] to 2^-17 of x), 16 bf16 each.
static inline void split_parts(__m512 x, __m256i p[IQN_PARTS]) {
    for (int q = 0; q < IQN_PARTS; ++q) {
        p[q] = (__m256i)_mm512_cvtneps_pbh(x);
        x = _mm512_sub_ps(x, bf16_to_ps(p[q]));
    }
}

// cos(a) for a >= 0 of up to a few hundred (pi i tau: i < 1024, tau in [0, 1]): a = k pi / 2 + r, |r| <= pi / 4, by
// a three-part pi / 2 (Cody-Waite, each step an fma: r's error is far below a's own rounding), then cos r, -sin r,
// -cos r or sin r by the quadrant k mod 4 (sincos_quarter's polynomials, accurate to about 1e-7 there).
static inline __m512 cos_ps(__m512 a) {
    const __m512 k = _mm512_roundscale_ps(_mm512_mul_ps(a, _mm512_set1_ps(0.63661977236758134f)), _MM_FROUND_TO_NEAREST_INT);
    __m512 r = _mm512_fnmadd_ps(k, _mm512_set1_ps(1.5707963705062866f), a);
    r = _mm512_fnmadd_ps(k, _mm512_set1_ps(-4.3711388286737929e-08f), r);
    r = _mm512_fnmadd_ps(k, _mm512_set1_ps(-1.7151245100059206e-15f), r);
    __m512 sine, cosine;
    sincos_quarter(r, &sine, &cosine);
    const __m512i q = _mm512_and_si512(_mm512_cvtps_epi32(k), _mm512_set1_epi32(3));
    const __mmask16 odd = _mm512_test_epi32_mask(q, _mm512_set1_epi32(1));
    const __mmask16 negative = _mm512_test_epi32_mask(_mm512_add_epi32(q, _mm512_set1_epi32(1)), _mm512_set1_epi32(2));
    const __m512 v = _mm512_mask_blend_ps(odd, cosine, sine);  // q = 0: cos, 1: -sin, 2: -cos, 3: sin
    return _mm512_mask_sub_ps(v, negative, _mm512_setzero_ps(), v);
}

// The cosines of block rows [t0, t0 + 32) of a sample (its t_rows fractions tau), fp32 cos [ROWS, np]: zero past
// the sample's rows and past n. The argument is rounded as torch's cos(pi * tau * i) rounds it.
static void iqn_cosines(const float *tau, int t0, int t_rows, int n, int np, float *cos) {
    const __m512 lanes = _mm512_set_ps(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
    for (int r = 0; r < ROWS; ++r) {
        const int valid = t0 + r < t_rows;
        const __m512 pi_tau = _mm512_set1_ps(valid ? (float)M_PI * tau[t0 + r] : 0.0f);
        for (int i = 0; i < np; i += 16) {
            const __mmask16 live = valid ? (n - i >= 16 ? 0xFFFF : (n - i <= 0 ? 0 : (__mmask16)((1u << (n - i)) - 1))) : 0;
            _mm512_store_ps(cos + r * np + i, _mm512_maskz_mov_ps(live, cos_ps(_mm512_mul_ps(pi_tau, _mm512_add_ps(lanes, _mm512_set1_ps((float)i))))));
        }
    }
}

// The forward's A tiles from a block's cosines: parts[p] [32, np] bf16.
static void iqn_row_parts(const float *cos, int np, uint16_t *parts) {
    for (int r = 0; r < ROWS; ++r)
        for (int i = 0; i < np; i += 16) {
            __m256i p[IQN_PARTS];
            split_parts(_mm512_load_ps(cos + r * np + i), p);
            for (int q = 0; q < IQN_PARTS; ++q) _mm256_store_si256((__m256i *)(parts + q * ROWS * np + r * np + i), p[q]);
        }
}

// The backward's A tiles from a block's cosines, each row scaled by its upstream gradient g[r] and transposed (rows:
// the cosine index i, K: the block's rows): parts[p] [np, 32] bf16 of c[r, i] g[r] (gathered from cos [ROWS, np]).
static void iqn_column_parts(const float *cos, const float *g, int np, uint16_t *parts) {
    const __m512i rows = _mm512_mullo_epi32(_mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0), _mm512_set1_epi32(np));
    for (int r = 0; r < ROWS; r += 16) {
        const __m512 gs = _mm512_loadu_ps(g + r);
        for (int i = 0; i < np; ++i) {
            __m256i p[IQN_PARTS];
            split_parts(_mm512_mul_ps(gs, _mm512_i32gather_ps(rows, cos + r * np + i, 4)), p);
            for (int q = 0; q < IQN_PARTS; ++q) _mm256_store_si256((__m256i *)(parts + q * np * ROWS + i * ROWS + r), p[q]);
        }
    }
}

// Epilogue rows [r0, r1) of column pair n0 of a forward block, from its pre in c [ROWS, 32]: acc[r] += relu(pre) u
// (16 lanes a row), and relu(pre) into save [ROWS, hp] where given.
static inline void iqn_epilogue(const float *c, const float *u, int n0, float *acc, float *save, int hp, int r0, int r1) {
    const __m512 zero = _mm512_setzero_ps(), u0 = _mm512_loadu_ps(u + n0), u1 = _mm512_loadu_ps(u + n0 + 16);
    for (int r = r0; r < r1; ++r) {
        const __m512 lo = _mm512_max_ps(_mm512_load_ps(c + r * 32), zero), hi = _mm512_max_ps(_mm512_load_ps(c + r * 32 + 16), zero);
        _mm512_store_ps(acc + r * 16, _mm512_fmadd_ps(hi, u1, _mm512_fmadd_ps(lo, u0, _mm512_load_ps(acc + r * 16))));
        if (save) _mm512_storeu_ps(save + (int64_t)r * hp + n0, lo), _mm512_storeu_ps(save + (int64_t)r * hp + n0 + 16, hi);
    }
}

// One block's forward for one head: acc [ROWS, 16] (each row's 16 partial sums of z) from the block's cosine parts,
// and relu(pre) into saved [ROWS, hp] where given (the backward's recomputation). As `layer`, the epilogue of
// column pair n0 is spread over pair n0 + 32's tile products; c: two [ROWS, 32] fp32 accumulator stores.
static void iqn_block(const uint16_t *parts, const uint16_t *packed, const float *bias, const float *ub, int np, int hp,
                      float *c, float *acc, float *saved) {
    const int64_t k_tiles = IQN_PARTS * np / 32, steps = IQN_TERMS * np / 32;  // (the packed weight's K tiles; K steps)
    const int per_step = (int)((ROWS + steps - 1) / steps);
    memset(acc, 0, sizeof(float) * ROWS * 16);
    for (int n0 = 0; n0 < hp; n0 += 32) {
        float *now = c + (n0 / 32 & 1) * ROWS * 32, *before = c + ((n0 / 32 + 1) & 1) * ROWS * 32;
        tiles_start_rows(bias + n0);
        int r = 0;
        for (int m = 0; m < IQN_TERMS; ++m) {
            const uint16_t *a = parts + IQN_C[m] * ROWS * np;
            const uint16_t *w = packed + ((int64_t)(n0 / 16) * k_tiles + IQN_W[m] * np / 32) * TILE;
            for (int k0 = 0; k0 < np; k0 += 32, w += TILE) {
                tiles_step(a + k0, a + 16 * np + k0, np, w, w + k_tiles * TILE);
                if (n0) {
                    const int to = r + per_step < ROWS ? r + per_step : ROWS;
                    iqn_epilogue(before, ub, n0 - 32, acc, saved, hp, r, to);
                    r = to;
                }
            }
        }
        tiles_store(now, 32);
    }
    iqn_epilogue(c + ((hp / 32 - 1) & 1) * ROWS * 32, ub, hp - 32, acc, saved, hp, 0, ROWS);
}

// z[h] [B, t_rows] of heads h < heads (each its packed[h], bias[h], u[h]) at the same fractions: a block's
// cosines are computed once for all (the Bellman target's theta1 and theta2). Nothing of the [B, T, H] embedding
// is kept: qt_iqn_backward recomputes a block's relu(pre) where it needs it (writing it here, 8 MB at paper sizes,
// cost more than the block's whole forward on these hosts: 3.5 against 1.6 ms).
void qt_iqn_forward(const float *taus, int64_t batch, int t_rows, int t_pad, int n, int np, int hp, int heads,
                    const uint16_t *const *packed_h, const float *const *bias_h, const float *const *u_h,
                    float *const *z_h) {
#pragma omp parallel
    {
        uint16_t *parts = aligned_alloc(64, sizeof(uint16_t) * IQN_PARTS * ROWS * np);
        float *cos = aligned_alloc(64, sizeof(float) * ROWS * np);
        __attribute__((aligned(64))) float c[2 * ROWS * 32], acc[ROWS * 16];
        configure_tiles();
#pragma omp for schedule(static)
        for (int64_t b = 0; b < batch; ++b)
            for (int blk = 0; blk < t_pad; blk += ROWS) {
                iqn_cosines(taus + b * t_rows, blk, t_rows, n, np, cos);
                iqn_row_parts(cos, np, parts);
                const int valid = t_rows - blk < ROWS ? t_rows - blk : ROWS;
                for (int head = 0; head < heads; ++head) {
                    iqn_block(parts, packed_h[head], bias_h[head], u_h[head] + b * hp, np, hp, c, acc, NULL);
                    float *z = z_h[head] + b * t_rows + blk;
                    for (int r = 0; r < valid; ++r) z[r] = _mm512_reduce_add_ps(_mm512_load_ps(acc + r * 16));
                }
            }
        _tile_release();
        free(parts), free(cos);
    }
}

// The gradients of sum_{b,t} g[b, t] z[b, t], each block's relu(pre) recomputed (iqn_block, into phi [ROWS, hp]
// of the thread's, in L1/L2) from packed and bias as the forward made it: grad_u [B, hp] = sum_t g phi,
// grad_wt [np, hp] (d / d W, transposed) = sum_rows c^T d and grad_bias [hp] = sum_rows d, with d = g u 1{pre > 0},
// all written. g: [B, t_pad] fp32, zero past each sample's rows. The products factor d's row and column scales:
// c^T d = (c g)^T (u 1{pre > 0}), so the A tiles are the block's cosines times g, split into parts and transposed
// (iqn_column_parts), and the B tiles are u's parts masked by the ReLU's 1{pre > 0} (consecutive rows' values
// paired): a mask and a permutation per tile row, no fp32 product or split per element. grad_wt is accumulated by
// the IQN_TERMS part products. Each thread sums into its own grad_wt and grad_bias, added in thread order at the end
// (the same numbers every run).
void qt_iqn_backward(const float *taus, int64_t batch, int t_rows, int t_pad, int n, int np, int hp, const float *u,
                     const uint16_t *packed, const float *bias, const float *g, float *grad_u, float *grad_wt,
                     float *grad_bias) {
    const __m512 zero = _mm512_setzero_ps();
    const __m512i pairs = _mm512_set_epi16(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6,
                                           21, 5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0);  // a0 b0 a1 b1 ...
    const int threads = omp_get_max_threads();
    const size_t part = (size_t)np * hp + hp;
    float *partial = aligned_alloc(64, sizeof(float) * part * threads);
    memset(partial, 0, sizeof(float) * part * threads);
#pragma omp parallel num_threads(threads)
    {
        float *gw = partial + part * omp_get_thread_num(), *gb = gw + (size_t)np * hp;
        uint16_t *cols = aligned_alloc(64, sizeof(uint16_t) * IQN_PARTS * np * ROWS);
        uint16_t *rows = aligned_alloc(64, sizeof(uint16_t) * IQN_PARTS * ROWS * np);
        float *phi = aligned_alloc(64, sizeof(float) * ROWS * hp), *cos = aligned_alloc(64, sizeof(float) * ROWS * np);
        __m512i *u_parts = aligned_alloc(64, sizeof(__m512i) * IQN_PARTS * (hp / 16));  // u's parts, each twice (two rows)
        __attribute__((aligned(64))) float c[2 * ROWS * 32], acc[ROWS * 16];
        __attribute__((aligned(64))) uint16_t d[IQN_PARTS][2 * TILE];  // d's parts for a column pair: 2 B tiles each
        configure_tiles();
#pragma omp for schedule(static)
        for (int64_t b = 0; b < batch; ++b) {
            const float *ub = u + b * hp;
            float *gu = grad_u + b * hp;
            memset(gu, 0, sizeof(float) * (size_t)hp);
            for (int j = 0; j < hp; j += 16) {
                __m256i p[IQN_PARTS];
                split_parts(_mm512_loadu_ps(ub + j), p);
                for (int q = 0; q < IQN_PARTS; ++q)
                    u_parts[q * (hp / 16) + j / 16] = _mm512_inserti64x4(_mm512_castsi256_si512(p[q]), p[q], 1);
            }
            for (int blk = 0; blk < t_pad; blk += ROWS) {
                const float *gr = g + b * t_pad + blk, *ph = phi;
                iqn_cosines(taus + b * t_rows, blk, t_rows, n, np, cos);
                iqn_row_parts(cos, np, rows);
                iqn_block(rows, packed, bias, ub, np, hp, c, acc, phi);
                iqn_column_parts(cos, gr, np, cols);
                for (int n0 = 0; n0 < hp; n0 += 32) {
                    __m512 gu0 = _mm512_loadu_ps(gu + n0), gu1 = _mm512_loadu_ps(gu + n0 + 16);
                    __m512 gm0 = zero, gm1 = zero;  // sum_rows g 1{pre > 0} of the block (times u: its bias gradient)
                    for (int r = 0; r < ROWS; r += 2) {
                        __mmask16 live[2][2];  // [row of the pair][column half]: 1{pre > 0}
                        for (int e = 0; e < 2; ++e) {
                            const __m512 lo = _mm512_loadu_ps(ph + (int64_t)(r + e) * hp + n0);
                            const __m512 hi = _mm512_loadu_ps(ph + (int64_t)(r + e) * hp + n0 + 16);
                            const __m512 gs = _mm512_set1_ps(gr[r + e]);
                            gu0 = _mm512_fmadd_ps(gs, lo, gu0);
                            gu1 = _mm512_fmadd_ps(gs, hi, gu1);
                            live[e][0] = _mm512_cmp_ps_mask(lo, zero, _CMP_GT_OQ);
                            live[e][1] = _mm512_cmp_ps_mask(hi, zero, _CMP_GT_OQ);
                            gm0 = _mm512_mask_add_ps(gm0, live[e][0], gm0, gs);
                            gm1 = _mm512_mask_add_ps(gm1, live[e][1], gm1, gs);
                        }
                        for (int h = 0; h < 2; ++h) {  // B tile h, row r / 2: (row r, row r + 1) per column
                            const __mmask32 both = (__mmask32)live[0][h] | ((__mmask32)live[1][h] << 16);
                            for (int q = 0; q < IQN_PARTS; ++q) {
                                const __m512i masked = _mm512_maskz_mov_epi16(both, u_parts[q * (hp / 16) + n0 / 16 + h]);
                                _mm512_store_si512((void *)(d[q] + h * TILE + (r / 2) * 32), _mm512_permutexvar_epi16(pairs, masked));
                            }
                        }
                    }
                    _mm512_storeu_ps(gu + n0, gu0), _mm512_storeu_ps(gu + n0 + 16, gu1);
                    _mm512_storeu_ps(gb + n0, _mm512_fmadd_ps(gm0, _mm512_loadu_ps(ub + n0), _mm512_loadu_ps(gb + n0)));
                    _mm512_storeu_ps(gb + n0 + 16, _mm512_fmadd_ps(gm1, _mm512_loadu_ps(ub + n0 + 16), _mm512_loadu_ps(gb + n0 + 16)));
                    for (int i0 = 0; i0 < np; i0 += 32) {  // grad_wt[i0.., n0..] += (c g)^T (u 1{pre > 0}), 2 x 2 tiles
                        float *acc = gw + (int64_t)i0 * hp + n0;
                        tiles_load(acc, hp);
                        for (int m = 0; m < IQN_TERMS; ++m) {
                            const uint16_t *a = cols + IQN_C[m] * np * ROWS + i0 * ROWS;
                            tiles_step(a, a + 16 * ROWS, 32, d[IQN_D[m]], d[IQN_D[m]] + TILE);
                        }
                        tiles_store(acc, hp);
                    }
                }
            }
        }
        _tile_release();
        free(cols), free(rows), free(phi), free(cos), free(u_parts);
    }
    memcpy(grad_wt, partial, sizeof(float) * (size_t)np * hp);
    memcpy(grad_bias, partial + (size_t)np * hp, sizeof(float) * hp);
    for (int t = 1; t < threads; ++t) {
        const float *from = partial + part * t;
        for (size_t i = 0; i < (size_t)np * hp; ++i) grad_wt[i] += from[i];
        for (int j = 0; j < hp; ++j) grad_bias[j] += from[(size_t)np * hp + j];
    }
    free(partial);
}
