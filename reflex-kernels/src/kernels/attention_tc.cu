// Tensor-core flash decoding: a few query tokens (the expert's 50-51) over a long merged K/V
// buffer, bf16/f16 in, f32 scores, online softmax and accumulation (mma.sync m16n8k16).
//
// Every query head of one KV head's group attends the same keys, so the kernel treats the
// group's `TQ·G` (token, head) pairs as the rows of one GEMM-like problem: `S = Q·Kᵀ` over the
// head dim, then `O += P·V`. A CTA takes 64 rows (4 warps of 16) and one split of the keys, in
// tiles of 16; with more than one split it writes `(O, max, sum)` partials that
// `reflex_attn_combine` merges. Masked scores take the reference's finite MASKED value (a row
// masked everywhere averages its values, as the reference does); keys past the split end
// weigh 0.
//
// The host (`attention_tc.rs`) prepends the `#define`s: HD (the head dim) and HDP (it padded to a
// multiple of 64: the tiles' width, zero-filled past HD), G, TQ, TK, KVH (KV heads), the
// element strides of q (QS0 QS1 QS2: batch, token, head) and of k and v (KS*, VS*), HAS_MASK,
// MASK_T (its element type), MASK_BS (its batch stride, 0 = one mask for all), PER (keys per
// split), SPLITS, F16 (0 = bf16), PART16 (1: the split partials are stored normalised in the
// operand type, half the bytes of f32), CHAINS4 (1: S in four mma chains, not two), CLANES (the
// combine's lanes per output: 1, 2, 4 or 8), KVPF (1: each CTA first asks L2 for a share of its
// split's K and V past the first tile), MASKLA (1: each tile's mask bytes are loaded during the
// tile before), KVEARLY (1: the double-buffered kernel issues tile t + 1's copies before S(t),
// not after it), VSPLIT (2: the double-buffered kernel's row blocks come in two CTAs, each with
// every score but half of V's columns and of the output: half the accumulators; 1 otherwise).
// Head rows must be 16-byte aligned (the host checks).

#if !defined(HD) || !defined(HDP) || !defined(G) || !defined(TQ) || !defined(TK) || \
    !defined(KVH) || !defined(BATCH) || !defined(QS0) || !defined(QS1) || !defined(QS2) || \
    !defined(KS0) || !defined(KS1) || !defined(KS2) || !defined(VS0) || !defined(VS1) || \
    !defined(VS2) || !defined(HAS_MASK) || !defined(MASK_T) || !defined(MASK_BS) || \
    !defined(PER) || !defined(SPLITS) || !defined(F16) || !defined(PART16) || !defined(CHAINS4) || \
    !defined(CLANES) || !defined(KVPF) || !defined(MASKLA) || !defined(KVEARLY) || !defined(VSPLIT)
#error "attention_tc.cu: the host defines every parameter (tc_plan.rs)"
#endif

#define ROWS (TQ * G)
#define BR 64
#define KT 16
#define HCH (HDP / 8)
#define NTO (HDP / 8)
// V columns (and output columns) of one CTA, and their n8 tiles.
#define VW (HDP / VSPLIT)
#define NTV (VW / 8)
#define START_MAX (-3.0e38f)
#define MASKED (-2.3819763e38f)

static_assert(HD % 8 == 0 && HDP % 64 == 0 && HDP >= HD, "16-byte head rows, 128-byte tile rows");
static_assert(CLANES == 1 || CLANES == 2 || CLANES == 4 || CLANES == 8, "combine lanes divide a warp");
static_assert(VSPLIT == 1 || (VSPLIT == 2 && VW % 64 == 0), "V in halves of whole 128-byte rows");
static_assert(BR * HDP * 2 + 2 * KT * HDP * 2 <= 48 * 1024, "static shared memory");

__device__ __forceinline__ u32 swz(u32 r, u32 c) { return c ^ (r & 7); }

// One K or V tile (keys k0..k0 + KT of KV head kh) into `dst`, swizzled; keys past `kend` and
// columns past HD are zero-filled. CN 16-byte chunks of each row from chunk c0 (all of them, or
// with VSPLIT one CTA's V columns).
template <u32 CN = HCH>
__device__ __forceinline__ void load_kv(u16* dst, const u16* __restrict__ src, size_t s0,
                                        size_t s1, size_t s2, u32 b, u32 kh, u32 k0, u32 kend,
                                        u32 tid, u32 c0 = 0) {
    for (u32 idx = tid; idx < KT * CN; idx += 128) {
        const u32 r = idx / CN, c = c0 + idx % CN, key = k0 + r;
        const bool ok = key < kend && c < HD / 8;
        const size_t base = ok ? b * s0 + key * s1 + kh * s2 + c * 8 : 0;
        cp_async16(smem_addr(&dst[r * HDP + swz(r, c) * 8]), src + base, ok);
    }
}

#if KVPF
// Asks L2 for keys [k0, kend) of K and V, one 128-byte line per thread and step; the split's
// row-block CTAs (blockIdx.y) share the lines. The loop's copies then wait on L2 rather than HBM:
// each tile's copy is issued only one tile ahead. A hint only: nothing is read or written.
__device__ __forceinline__ void prefetch_kv(const u16* __restrict__ k, const u16* __restrict__ v,
                                            u32 b, u32 kh, u32 k0, u32 kend, u32 tid) {
    constexpr u32 LPR = (HD * 2 + 127) / 128;  // lines per head row
    const u32 n = (kend > k0 ? kend - k0 : 0) * LPR;
    for (u32 i = blockIdx.y * 128 + tid; i < 2 * n; i += gridDim.y * 128) {
        const bool isv = i >= n;
        const u32 j = isv ? i - n : i, key = k0 + j / LPR, c = j % LPR;
        const u16* p = isv ? v + (size_t)b * VS0 + (size_t)key * VS1 + (size_t)kh * VS2
                           : k + (size_t)b * KS0 + (size_t)key * KS1 + (size_t)kh * KS2;
        asm volatile("prefetch.global.L2 [%0];\n" ::"l"(p + c * 64));
    }
}
#endif

// Where the (max, sum) pairs start in `part`: after SPLITS × bkhs × ROWS × HD accumulators,
// f32, or 16-bit with PART16 (HD is a multiple of 8, so the pairs stay 16-byte aligned).
__device__ __forceinline__ float* part_ml(float* part, size_t bkhs) {
    const size_t n = (size_t)SPLITS * bkhs * ROWS * HD;
#if PART16
    return (float*)((u16*)part + n);
#else
    return part + n;
#endif
}

// Columns [c0, c0 + W) of Q's 64 rows of this CTA into `dst` (rows of W elements, swizzled;
// rows past ROWS and columns past HD zero-filled).
template <u32 W>
__device__ __forceinline__ void load_q_cols(u16* dst, const u16* __restrict__ q, u32 b, u32 kh,
                                            u32 rb, u32 c0, u32 tid) {
    for (u32 idx = tid; idx < BR * (W / 8); idx += 128) {
        const u32 r = idx / (W / 8), c = idx % (W / 8), row = rb + r, col = c0 / 8 + c;
        const bool ok = row < ROWS && col < HD / 8;
        const u32 tq = ok ? row / G : 0, head = kh * G + (ok ? row % G : 0);
        const u16* src =
            q + (ok ? (size_t)b * QS0 + (size_t)tq * QS1 + (size_t)head * QS2 + col * 8 : 0);
        cp_async16(smem_addr(&dst[r * W + swz(r, c) * 8]), src, ok);
    }
}

// This thread's mask bits of the tile at k0: bit j·4 + e for n8 tile j, element e (rows row0
// for e < 2, row0 + 8 above; keys 2·t4 and 2·t4 + 1). One register, not eight.
__device__ __forceinline__ u32 tile_mask(const MASK_T* __restrict__ mask, u32 b, u32 row0, u32 k0,
                                         u32 kend, u32 t4) {
    u32 bits = 0;
#pragma unroll
    for (int j = 0; j < 2; ++j)
#pragma unroll
        for (int e = 0; e < 4; ++e) {
            const u32 key = k0 + j * 8 + 2 * t4 + (e & 1);
            const u32 row = row0 + (e >= 2 ? 8 : 0);
            const bool masked = row < ROWS && key < kend &&
                                mask[(size_t)b * MASK_BS + (size_t)(row / G) * TK + key] != 0;
            bits |= (u32)masked << (j * 4 + e);
        }
    return bits;
}

#if HAS_MASK && MASKLA
// tile_mask in two halves, for a load one tile ahead: the raw bytes (0 past ROWS or kend), kept
// in registers through the tile before, then their bits. The loads' latency then hides behind a
// whole tile's work instead of S alone. tile_mask stays as it is, not built from these: built
// from them, NVRTC 12.9 gives the kernel without MASKLA 234 registers instead of 232.
struct MaskBytes {
    u32 v[8];
};
__device__ __forceinline__ void load_mask_bytes(MaskBytes& m, const MASK_T* __restrict__ mask,
                                                u32 b, u32 row0, u32 k0, u32 kend, u32 t4) {
#pragma unroll
    for (int j = 0; j < 2; ++j)
#pragma unroll
        for (int e = 0; e < 4; ++e) {
            const u32 key = k0 + j * 8 + 2 * t4 + (e & 1);
            const u32 row = row0 + (e >= 2 ? 8 : 0);
            m.v[j * 4 + e] = row < ROWS && key < kend
                                 ? (u32)mask[(size_t)b * MASK_BS + (size_t)(row / G) * TK + key]
                                 : 0u;
        }
}
__device__ __forceinline__ u32 mask_bits(const MaskBytes& m) {
    u32 bits = 0;
#pragma unroll
    for (int i = 0; i < 8; ++i) bits |= (u32)(m.v[i] != 0) << i;
    return bits;
}
#endif

// Scale, mask, online softmax of one tile's scores (rows g: elements 0,1; g + 8: 2,3): `s` becomes
// P, and the running max `m`, sum `l` and output `o` are rescaled to the new max.
template <int NT>
__device__ __forceinline__ void online_softmax(float (&s)[2][4], float (&m)[2], float (&l)[2],
                                               float (&o)[NT][4], u32 masked,
                                               u32 k0, u32 kend, u32 t4, float scale) {
    float mx[2] = {START_MAX, START_MAX};
#pragma unroll
    for (int j = 0; j < 2; ++j)
#pragma unroll
        for (int e = 0; e < 4; ++e) {
            const u32 key = k0 + j * 8 + 2 * t4 + (e & 1);
            float val = s[j][e] * scale;
#if HAS_MASK
            if ((masked >> (j * 4 + e)) & 1) val = MASKED;
#endif
            if (key >= kend) val = -__int_as_float(0x7f800000);
            s[j][e] = val;
            mx[e >> 1] = fmaxf(mx[e >> 1], val);
        }
    float corr[2];
#pragma unroll
    for (int h = 0; h < 2; ++h) {
        mx[h] = fmaxf(mx[h], __shfl_xor_sync(0xffffffff, mx[h], 1));
        mx[h] = fmaxf(mx[h], __shfl_xor_sync(0xffffffff, mx[h], 2));
        const float mn = fmaxf(m[h], mx[h]);
        corr[h] = __expf(m[h] - mn);
        m[h] = mn;
        l[h] *= corr[h];
    }
#pragma unroll
    for (int j = 0; j < 2; ++j)
#pragma unroll
        for (int e = 0; e < 4; ++e) {
            const float p = __expf(s[j][e] - m[e >> 1]);
            s[j][e] = p;
            l[e >> 1] += p;
        }
#pragma unroll
    for (int j = 0; j < NT; ++j) {
        o[j][0] *= corr[0];
        o[j][1] *= corr[0];
        o[j][2] *= corr[1];
        o[j][3] *= corr[1];
    }
}

// O += P·V over one tile: P's accumulator layout is the A fragment of an m16k16 tile. NT output
// n8 tiles from V's chunk c0.
template <int NT>
__device__ __forceinline__ void accumulate_pv(float (&o)[NT][4], const float (&s)[2][4],
                                              const u16* sV, u32 lane, u32 c0 = 0) {
    u32 pa[4] = {pack2(s[0][0], s[0][1]), pack2(s[0][2], s[0][3]), pack2(s[1][0], s[1][1]),
                 pack2(s[1][2], s[1][3])};
#pragma unroll
    for (int nj = 0; nj < NT / 2; ++nj) {
        u32 vb[4];
        const u32 r = lane & 15, c = c0 + nj * 2 + (lane >> 4);
        ldsm_x4_t(vb, smem_addr(&sV[r * HDP + swz(r, c) * 8]));
        mma16816(o[2 * nj], pa, vb[0], vb[1]);
        mma16816(o[2 * nj + 1], pa, vb[2], vb[3]);
    }
}

// The warp's rows out: the split's partial (accumulators or, with PART16, the normalised output;
// then max and sum) or, without a split, the normalised output itself. NT n8 tiles of columns
// from col0; only the CTA at col0 = 0 writes max and sum (with VSPLIT both halves hold the same).
template <int NT>
__device__ __forceinline__ void write_rows(float (&o)[NT][4], const float (&m)[2], float (&l)[2],
                                           float* __restrict__ part, u16* __restrict__ out,
                                           u32 split, u32 bkh, u32 b, u32 kh, u32 row0, u32 t4,
                                           u32 col0 = 0) {
#pragma unroll
    for (int h = 0; h < 2; ++h) {
        l[h] += __shfl_xor_sync(0xffffffff, l[h], 1);
        l[h] += __shfl_xor_sync(0xffffffff, l[h], 2);
    }
#pragma unroll
    for (int h = 0; h < 2; ++h) {
        const u32 row = row0 + 8 * h;
        if (row >= ROWS) continue;
#if SPLITS > 1
        const size_t prow = ((size_t)split * gridDim.z + bkh) * ROWS + row;
#if PART16
        // This split's output, normalised (|o / l| ≤ max |v|, so the operand type holds it).
        const float inv = 1.f / l[h];
        u32* po = (u32*)((u16*)part + prow * HD);
#pragma unroll
        for (int j = 0; j < NT; ++j)
            if (col0 + j * 8 + 2 * t4 < HD)
                po[(col0 + j * 8 + 2 * t4) / 2] = pack2(o[j][2 * h] * inv, o[j][2 * h + 1] * inv);
#else
        float* po = part + prow * HD;
#pragma unroll
        for (int j = 0; j < NT; ++j)
            if (col0 + j * 8 + 2 * t4 < HD)
                *(float2*)&po[col0 + j * 8 + 2 * t4] = make_float2(o[j][2 * h], o[j][2 * h + 1]);
#endif
        if (t4 == 0 && col0 == 0) {
            float* ml = part_ml(part, gridDim.z) + prow * 2;
            ml[0] = m[h];
            ml[1] = l[h];
        }
#else
        const float inv = 1.f / l[h];
        const u32 tq = row / G, head = kh * G + row % G;
        u32* dst = (u32*)(out + (((size_t)b * TQ + tq) * (KVH * G) + head) * HD);
#pragma unroll
        for (int j = 0; j < NT; ++j)
            if (col0 + j * 8 + 2 * t4 < HD)
                dst[(col0 + j * 8 + 2 * t4) / 2] = pack2(o[j][2 * h] * inv, o[j][2 * h + 1] * inv);
#endif
    }
}

// Where this thread works: its lane, warp and quad (g = lane / 4, t4 = lane % 4), and its CTA's
// key split [kbeg, kend), row block rb and (batch, KV head).
struct Cta {
    u32 tid, lane, warp, g, t4, split, rb, vh, bkh, b, kh, kbeg, kend;
};
__device__ __forceinline__ Cta this_cta() {
    Cta c;
    c.tid = threadIdx.x;
    c.lane = c.tid & 31;
    c.warp = c.tid >> 5;
    c.g = c.lane >> 2;
    c.t4 = c.lane & 3;
    c.split = blockIdx.x;
    c.rb = (blockIdx.y / VSPLIT) * BR;
    c.vh = VSPLIT > 1 ? blockIdx.y % VSPLIT : 0;
    c.bkh = blockIdx.z;
    c.b = c.bkh / KVH;
    c.kh = c.bkh % KVH;
    c.kbeg = c.split * PER;
    c.kend = min((u32)TK, c.kbeg + (u32)PER);
    return c;
}

// grid (split, row block, batch·KVH), 128 threads. `part` holds SPLITS × [batch·KVH, ROWS, HD]
// accumulators (f32; 16-bit normalised outputs with PART16), then SPLITS × [batch·KVH, ROWS, 2]
// (max, sum); `out` is [B, TQ, H, HD].
// V in halves (VSPLIT 2) only on the double-buffered kernel: the host never launches this one
// with it.
extern "C" __global__ void __launch_bounds__(128)
    reflex_attn_tc(const u16* __restrict__ q, const u16* __restrict__ k,
                   const u16* __restrict__ v, const MASK_T* __restrict__ mask,
                   float* __restrict__ part, u16* __restrict__ out) {
    __shared__ __align__(128) u16 sQ[BR * HDP];
    __shared__ __align__(128) u16 sK[KT * HDP];
    __shared__ __align__(128) u16 sV[KT * HDP];

    const Cta c = this_cta();
    const u32 tid = c.tid, lane = c.lane, warp = c.warp, t4 = c.t4, split = c.split, rb = c.rb;
    const u32 bkh = c.bkh, b = c.b, kh = c.kh, kbeg = c.kbeg, kend = c.kend;
    const float scale = rsqrtf((float)HD);

    load_q_cols<HDP>(sQ, q, b, kh, rb, 0, tid);
    asm volatile("cp.async.commit_group;\n" ::);

    float o[NTO][4];
#pragma unroll
    for (int j = 0; j < NTO; ++j) o[j][0] = o[j][1] = o[j][2] = o[j][3] = 0.f;
    float m[2] = {START_MAX, START_MAX}, l[2] = {0.f, 0.f};
    // This thread's two rows (g and g + 8 of the warp's 16).
    const u32 row0 = rb + warp * 16 + c.g;

    // K and V of a tile travel as separate cp.async groups into one buffer each, so V(t) lands
    // while S(t) is computed and K(t + 1) while the softmax and P·V(t) are: the groups go
    // Q, K0, V0, K1, V1, ..., and "all but the newest group" is always the one a stage needs.
    load_kv(sK, k, KS0, KS1, KS2, b, kh, kbeg, kend, tid);
    asm volatile("cp.async.commit_group;\n" ::);
    load_kv(sV, v, VS0, VS1, VS2, b, kh, kbeg, kend, tid);
    asm volatile("cp.async.commit_group;\n" ::);
#if KVPF
    prefetch_kv(k, v, b, kh, kbeg + KT, kend, tid);
#endif

#if HAS_MASK && MASKLA
    MaskBytes mb;
    load_mask_bytes(mb, mask, b, row0, kbeg, kend, t4);
#endif
    for (u32 k0 = kbeg; k0 < kend; k0 += KT) {
        const u32 kn = k0 + KT;
        // This tile's mask bytes, read before the wait so their latency hides behind it (with
        // MASKLA, read during the tile before, and the next tile's issued here).
#if HAS_MASK && MASKLA
        const u32 masked = mask_bits(mb);
        if (kn < kend) load_mask_bytes(mb, mask, b, row0, kn, kend, t4);
#elif HAS_MASK
        const u32 masked = tile_mask(mask, b, row0, k0, kend, t4);
#else
        const u32 masked = 0;
#endif
        asm volatile("cp.async.wait_group 1;\n" ::);  // Q and K(t) are in; V(t) may not be
        __syncthreads();

        // S = Q·Kᵀ for the warp's 16 rows × 16 keys (two n8 tiles). With CHAINS4 the even and
        // odd head-dim steps go into separate accumulators: four independent mma chains instead
        // of two, so the warp waits less on each mma's latency (the sum order is fixed either way).
        float s[2][4] = {{0.f, 0.f, 0.f, 0.f}, {0.f, 0.f, 0.f, 0.f}};
#if CHAINS4
        float s2[2][4] = {{0.f, 0.f, 0.f, 0.f}, {0.f, 0.f, 0.f, 0.f}};
#endif
#pragma unroll
        for (int kk = 0; kk < HDP / 16; ++kk) {
            u32 a[4], kb[4];
            {
                const u32 r = warp * 16 + (lane & 15), c = kk * 2 + (lane >> 4);
                ldsm_x4(a, smem_addr(&sQ[r * HDP + swz(r, c) * 8]));
            }
            {
                // Matrices: keys 0-7 | hd lo, keys 0-7 | hd hi, keys 8-15 | hd lo, keys 8-15 | hd hi.
                const u32 r = (lane & 7) + ((lane >> 4) << 3), c = kk * 2 + ((lane >> 3) & 1);
                ldsm_x4(kb, smem_addr(&sK[r * HDP + swz(r, c) * 8]));
            }
#if CHAINS4
            float(*acc)[4] = (kk & 1) ? s2 : s;
#else
            float(*acc)[4] = s;
#endif
            mma16816(acc[0], a, kb[0], kb[1]);
            mma16816(acc[1], a, kb[2], kb[3]);
        }
#if CHAINS4
#pragma unroll
        for (int j = 0; j < 2; ++j)
#pragma unroll
            for (int e = 0; e < 4; ++e) s[j][e] += s2[j][e];
#endif
        __syncthreads();  // every warp is done with sK
        if (kn < kend) load_kv(sK, k, KS0, KS1, KS2, b, kh, kn, kend, tid);
        asm volatile("cp.async.commit_group;\n" ::);  // empty on the last tile: the count holds

        online_softmax(s, m, l, o, masked, k0, kend, t4, scale);

        asm volatile("cp.async.wait_group 1;\n" ::);  // V(t) is in; K(t + 1) may not be
        __syncthreads();
        accumulate_pv(o, s, sV, lane);
        __syncthreads();  // every warp is done with sV
        if (kn < kend) load_kv(sV, v, VS0, VS1, VS2, b, kh, kn, kend, tid);
        asm volatile("cp.async.commit_group;\n" ::);
    }
    write_rows(o, m, l, part, out, split, bkh, b, kh, row0, t4);
}

// The same attention, double-buffered: the first half of Q's head dim lives in registers for the
// whole split (the other half stays in shared memory: all of it in registers spills), which frees
// the shared memory for two (K, V) slots. Tile t + 1 loads while tile t's softmax and P·V run,
// with one barrier per tile instead of four, and half of Q's per-tile shared-memory reads gone.
// Q's first half is staged once through slot 0. Same grid, same partials, same arithmetic per
// tile as reflex_attn_tc (NVRTC 12.9 at Pi0's shapes: 232 registers, 237 with MASKLA, no spills).
// Only for padded head dims of 128 and up (the host checks): Q's halves need rows of at least 64
// elements (8 swizzled chunks).
#if HDP >= 128
#define QH (HDP / 2)
#define KREG (QH / 16)
static_assert(BR * QH + 2 * 2 * KT * HDP <= 24 * 1024, "static shared memory (u16)");
static_assert(BR * QH <= 2 * KT * HDP, "Q's first half stages in slot 0");
// Tile (K, V) at kn into the slot `next`, when there is one, and its cp.async group (empty past
// the split's end: the group count holds).
__device__ __forceinline__ void issue_next(u16* next, const u16* __restrict__ k,
                                           const u16* __restrict__ v, u32 b, u32 kh, u32 kn,
                                           u32 kend, u32 tid, u32 vc0) {
    if (kn < kend) {
        load_kv(next, k, KS0, KS1, KS2, b, kh, kn, kend, tid);
        load_kv<VW / 8>(next + KT * HDP, v, VS0, VS1, VS2, b, kh, kn, kend, tid, vc0);
    }
    asm volatile("cp.async.commit_group;\n" ::);
}
extern "C" __global__ void __launch_bounds__(128)
    reflex_attn_tc_db(const u16* __restrict__ q, const u16* __restrict__ k,
                      const u16* __restrict__ v, const MASK_T* __restrict__ mask,
                      float* __restrict__ part, u16* __restrict__ out) {
    __shared__ __align__(128) u16 sQh[BR * QH];
    __shared__ __align__(128) u16 slots[2 * 2 * KT * HDP];

    const Cta c = this_cta();
    const u32 tid = c.tid, lane = c.lane, warp = c.warp, t4 = c.t4, split = c.split, rb = c.rb;
    const u32 bkh = c.bkh, b = c.b, kh = c.kh, kbeg = c.kbeg, kend = c.kend;
    const float scale = rsqrtf((float)HD);
    // This CTA's V (and output) columns: all of them, or with VSPLIT its half.
    const u32 vc0 = c.vh * (VW / 8);

    // Q's first half into slot 0 (then registers), its second half into sQh, tile 0 into slot 1.
    load_q_cols<QH>(slots, q, b, kh, rb, 0, tid);
    load_q_cols<QH>(sQh, q, b, kh, rb, QH, tid);
    asm volatile("cp.async.commit_group;\n" ::);
    load_kv(slots + 2 * KT * HDP, k, KS0, KS1, KS2, b, kh, kbeg, kend, tid);
    load_kv<VW / 8>(slots + 3 * KT * HDP, v, VS0, VS1, VS2, b, kh, kbeg, kend, tid, vc0);
    asm volatile("cp.async.commit_group;\n" ::);
#if KVPF
    prefetch_kv(k, v, b, kh, kbeg + KT, kend, tid);
#endif
    asm volatile("cp.async.wait_group 1;\n" ::);  // Q is in; tile 0 may not be
    __syncthreads();
    u32 qa[KREG][4];
#pragma unroll
    for (int kk = 0; kk < KREG; ++kk) {
        const u32 r = warp * 16 + (lane & 15), c = kk * 2 + (lane >> 4);
        ldsm_x4(qa[kk], smem_addr(&slots[r * QH + swz(r, c) * 8]));
    }
    // Slot 0 is free once every warp has its Q: the loop's first barrier says so.

    float o[NTV][4];
#pragma unroll
    for (int j = 0; j < NTV; ++j) o[j][0] = o[j][1] = o[j][2] = o[j][3] = 0.f;
    float m[2] = {START_MAX, START_MAX}, l[2] = {0.f, 0.f};
    const u32 row0 = rb + warp * 16 + c.g;

    u32 cur = 1;
#if HAS_MASK && MASKLA
    MaskBytes mb;
    load_mask_bytes(mb, mask, b, row0, kbeg, kend, t4);
#endif
    for (u32 k0 = kbeg; k0 < kend; k0 += KT) {
#if HAS_MASK && MASKLA
        const u32 masked = mask_bits(mb);
        if (k0 + KT < kend) load_mask_bytes(mb, mask, b, row0, k0 + KT, kend, t4);
#elif HAS_MASK
        const u32 masked = tile_mask(mask, b, row0, k0, kend, t4);
#else
        const u32 masked = 0;
#endif
        // Only this tile's group is pending. After the barrier every warp is done with the
        // other slot (the previous tile, or Q's staging), so the next tile may load into it.
        asm volatile("cp.async.wait_group 0;\n" ::);
        __syncthreads();
        const u16* sK = slots + cur * 2 * KT * HDP;
#if KVEARLY
        // The next tile's copies in flight through S too, not only the softmax and P·V: per tile
        // the wait is then the copy's latency less the whole tile's work.
        issue_next(slots + (cur ^ 1) * 2 * KT * HDP, k, v, b, kh, k0 + KT, kend, tid, vc0);
#endif

        float s[2][4] = {{0.f, 0.f, 0.f, 0.f}, {0.f, 0.f, 0.f, 0.f}};
#if CHAINS4
        float s2[2][4] = {{0.f, 0.f, 0.f, 0.f}, {0.f, 0.f, 0.f, 0.f}};
#endif
#pragma unroll
        for (int kk = 0; kk < HDP / 16; ++kk) {
            u32 a[4], kb[4];
            if (kk < KREG) {
#pragma unroll
                for (int i = 0; i < 4; ++i) a[i] = qa[kk < KREG ? kk : 0][i];
            } else {
                const u32 r = warp * 16 + (lane & 15), c = (kk - KREG) * 2 + (lane >> 4);
                ldsm_x4(a, smem_addr(&sQh[r * QH + swz(r, c) * 8]));
            }
            const u32 r = (lane & 7) + ((lane >> 4) << 3), c = kk * 2 + ((lane >> 3) & 1);
            ldsm_x4(kb, smem_addr(&sK[r * HDP + swz(r, c) * 8]));
#if CHAINS4
            float(*acc)[4] = (kk & 1) ? s2 : s;
#else
            float(*acc)[4] = s;
#endif
            mma16816(acc[0], a, kb[0], kb[1]);
            mma16816(acc[1], a, kb[2], kb[3]);
        }
#if CHAINS4
#pragma unroll
        for (int j = 0; j < 2; ++j)
#pragma unroll
            for (int e = 0; e < 4; ++e) s[j][e] += s2[j][e];
#endif
#if !KVEARLY
        // The next tile loads during this one's softmax and P·V. Issued right after the barrier
        // (KVEARLY), ptxas keeps the copies' addresses live across S: without MASKLA it spills,
        // with it 234 registers (and 1.041x slower at N=10). Written out, not through
        // issue_next: through it, the kernel without MASKLA takes 234 registers, not 232.
        if (k0 + KT < kend) {
            u16* next = slots + (cur ^ 1) * 2 * KT * HDP;
            load_kv(next, k, KS0, KS1, KS2, b, kh, k0 + KT, kend, tid);
            load_kv<VW / 8>(next + KT * HDP, v, VS0, VS1, VS2, b, kh, k0 + KT, kend, tid, vc0);
        }
        asm volatile("cp.async.commit_group;\n" ::);
#endif
        online_softmax(s, m, l, o, masked, k0, kend, t4, scale);
        accumulate_pv(o, s, sK + KT * HDP, lane, vc0);
        cur ^= 1;
    }
    write_rows(o, m, l, part, out, split, bkh, b, kh, row0, t4, c.vh * VW);
}
#endif  // HDP >= 128

// Merges the SPLITS partials: CLANES adjacent lanes per (batch·KVH, row, 4 head-dim elements),
// lane l taking splits l, l + CLANES, ..., then a butterfly over the lanes. With one lane per
// output (CLANES = 1, the earlier combine, bit for bit) the grid holds a tenth of an H100's
// threads and each walks every split: 6.9 µs for Pi0 N=10's 36.
extern "C" __global__ void __launch_bounds__(256)
    reflex_attn_combine(float* __restrict__ part, u16* __restrict__ out) {
    const size_t bkhs = (size_t)BATCH * KVH;
    const size_t gid = (size_t)blockIdx.x * 256 + threadIdx.x;
    const size_t quads = bkhs * ROWS * (HD / 4);
    // Lanes past the last output still join the shuffles (full-warp masks), on output 0's data.
    const bool live = gid / CLANES < quads;
    const size_t quad = live ? gid / CLANES : 0;
    const int lane = (int)(gid % CLANES);
    const size_t prow = quad / (HD / 4);
    const u32 d = (u32)(quad % (HD / 4)) * 4;
    const float* ml = part_ml(part, bkhs);
    // Unrolled so that a thread's loads of several splits are in flight at once: one split at a
    // time, the combine took 4.4 µs for 8 splits on an H100 (load latency, not bandwidth). Hence a
    // trip count known at compile time: a loop from `lane` in steps of CLANES took 3.2 µs with 2
    // lanes for Pi0 N=1's 8 splits against 1.9 µs with one (H100), likely for want of unrolling.
    // This form, 8 lanes over N=10's 36 splits, made that loop 1.023× faster (H100).
    constexpr int PER_LANE = (SPLITS + CLANES - 1) / CLANES;
    float mmax = START_MAX;
#pragma unroll 8
    for (int i = 0; i < PER_LANE; ++i) {
        const int s = i * CLANES + lane;
        if (s < SPLITS) mmax = fmaxf(mmax, ml[((size_t)s * bkhs * ROWS + prow) * 2]);
    }
#pragma unroll
    for (int o = CLANES / 2; o > 0; o >>= 1) mmax = fmaxf(mmax, __shfl_xor_sync(0xffffffffu, mmax, o));
    float sum = 0.f, a0 = 0.f, a1 = 0.f, a2 = 0.f, a3 = 0.f;
#pragma unroll 8
    for (int i = 0; i < PER_LANE; ++i) {
        const int s = i * CLANES + lane;
        if (s >= SPLITS) continue;
        const size_t r = (size_t)s * bkhs * ROWS + prow;
        const float e = __expf(ml[r * 2] - mmax);
#if PART16
        // Normalised partials: each weighs its own sum.
        const float w = e * ml[r * 2 + 1];
        sum += w;
        const uint2 h = *(const uint2*)((const u16*)part + r * HD + d);
        const float o0 = to_f32((u16)(h.x & 0xffff)), o1 = to_f32((u16)(h.x >> 16));
        const float o2 = to_f32((u16)(h.y & 0xffff)), o3 = to_f32((u16)(h.y >> 16));
        a0 += o0 * w;
        a1 += o1 * w;
        a2 += o2 * w;
        a3 += o3 * w;
#else
        const float w = e;
        sum += ml[r * 2 + 1] * w;
        const float4 o = *(const float4*)&part[r * HD + d];
        a0 += o.x * w;
        a1 += o.y * w;
        a2 += o.z * w;
        a3 += o.w * w;
#endif
    }
#pragma unroll
    for (int o = CLANES / 2; o > 0; o >>= 1) {
        sum += __shfl_xor_sync(0xffffffffu, sum, o);
        a0 += __shfl_xor_sync(0xffffffffu, a0, o);
        a1 += __shfl_xor_sync(0xffffffffu, a1, o);
        a2 += __shfl_xor_sync(0xffffffffu, a2, o);
        a3 += __shfl_xor_sync(0xffffffffu, a3, o);
    }
    if (!live || lane != 0) return;
    const float inv = 1.f / sum;
    const u32 bkh = (u32)(prow / ROWS), row = (u32)(prow % ROWS);
    const u32 b = bkh / KVH, kh = bkh % KVH, tq = row / G, head = kh * G + row % G;
    u32* dst = (u32*)(out + (((size_t)b * TQ + tq) * (KVH * G) + head) * HD + d);
    dst[0] = pack2(a0 * inv, a1 * inv);
    dst[1] = pack2(a2 * inv, a3 * inv);
}
