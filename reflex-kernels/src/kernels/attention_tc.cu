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
// split), SPLITS, F16 (0 = bf16). Head rows must be 16-byte aligned (the host checks).

#if !defined(HD) || !defined(HDP) || !defined(G) || !defined(TQ) || !defined(TK) || \
    !defined(KVH) || !defined(BATCH) || !defined(QS0) || !defined(QS1) || !defined(QS2) || \
    !defined(KS0) || !defined(KS1) || !defined(KS2) || !defined(VS0) || !defined(VS1) || \
    !defined(VS2) || !defined(HAS_MASK) || !defined(MASK_T) || !defined(MASK_BS) || \
    !defined(PER) || !defined(SPLITS) || !defined(F16)
#error "attention_tc.cu: the host defines every parameter (tc_plan.rs)"
#endif

#define ROWS (TQ * G)
#define BR 64
#define KT 16
#define HCH (HDP / 8)
#define NTO (HDP / 8)
#define START_MAX (-3.0e38f)
#define MASKED (-2.3819763e38f)

static_assert(HD % 8 == 0 && HDP % 64 == 0 && HDP >= HD, "16-byte head rows, 128-byte tile rows");
static_assert(BR * HDP * 2 + 2 * KT * HDP * 2 <= 48 * 1024, "static shared memory");

__device__ __forceinline__ u32 swz(u32 r, u32 c) { return c ^ (r & 7); }

// One K or V tile (keys k0..k0 + KT of KV head kh) into `dst`, swizzled; keys past `kend` and
// columns past HD are zero-filled.
__device__ __forceinline__ void load_kv(u16* dst, const u16* __restrict__ src, size_t s0,
                                        size_t s1, size_t s2, u32 b, u32 kh, u32 k0, u32 kend,
                                        u32 tid) {
    for (u32 idx = tid; idx < KT * HCH; idx += 128) {
        const u32 r = idx / HCH, c = idx % HCH, key = k0 + r;
        const bool ok = key < kend && c < HD / 8;
        const size_t base = ok ? b * s0 + key * s1 + kh * s2 + c * 8 : 0;
        cp_async16(smem_addr(&dst[r * HDP + swz(r, c) * 8]), src + base, ok);
    }
}

// grid (split, row block, batch·KVH), 128 threads. `part` holds SPLITS × [batch·KVH, ROWS, HD]
// f32 accumulators, then SPLITS × [batch·KVH, ROWS, 2] (max, sum); `out` is [B, TQ, H, HD].
extern "C" __global__ void __launch_bounds__(128)
    reflex_attn_tc(const u16* __restrict__ q, const u16* __restrict__ k,
                   const u16* __restrict__ v, const MASK_T* __restrict__ mask,
                   float* __restrict__ part, u16* __restrict__ out) {
    __shared__ __align__(128) u16 sQ[BR * HDP];
    __shared__ __align__(128) u16 sK[KT * HDP];
    __shared__ __align__(128) u16 sV[KT * HDP];

    const u32 tid = threadIdx.x, lane = tid & 31, warp = tid >> 5;
    const u32 g = lane >> 2, t4 = lane & 3;
    const u32 split = blockIdx.x;
    const u32 rb = blockIdx.y * BR;
    const u32 bkh = blockIdx.z;
    const u32 b = bkh / KVH, kh = bkh % KVH;
    const u32 kbeg = split * PER;
    const u32 kend = min((u32)TK, kbeg + (u32)PER);
    const float scale = rsqrtf((float)HD);

    for (u32 idx = tid; idx < BR * HCH; idx += 128) {
        const u32 r = idx / HCH, c = idx % HCH, row = rb + r;
        const bool ok = row < ROWS && c < HD / 8;
        const u32 tq = ok ? row / G : 0, head = kh * G + (ok ? row % G : 0);
        const u16* src =
            q + (ok ? (size_t)b * QS0 + (size_t)tq * QS1 + (size_t)head * QS2 + c * 8 : 0);
        cp_async16(smem_addr(&sQ[r * HDP + swz(r, c) * 8]), src, ok);
    }
    asm volatile("cp.async.commit_group;\n" ::);

    float o[NTO][4];
#pragma unroll
    for (int j = 0; j < NTO; ++j) o[j][0] = o[j][1] = o[j][2] = o[j][3] = 0.f;
    float m[2] = {START_MAX, START_MAX}, l[2] = {0.f, 0.f};
    // This thread's two rows (g and g + 8 of the warp's 16).
    const u32 row0 = rb + warp * 16 + g;

    // K and V of a tile travel as separate cp.async groups into one buffer each, so V(t) lands
    // while S(t) is computed and K(t + 1) while the softmax and P·V(t) are: the groups go
    // Q, K0, V0, K1, V1, ..., and "all but the newest group" is always the one a stage needs.
    load_kv(sK, k, KS0, KS1, KS2, b, kh, kbeg, kend, tid);
    asm volatile("cp.async.commit_group;\n" ::);
    load_kv(sV, v, VS0, VS1, VS2, b, kh, kbeg, kend, tid);
    asm volatile("cp.async.commit_group;\n" ::);

    for (u32 k0 = kbeg; k0 < kend; k0 += KT) {
        const u32 kn = k0 + KT;
#if HAS_MASK
        // This tile's mask bytes, read before the wait so their latency hides behind it.
        bool masked[2][4];
#pragma unroll
        for (int j = 0; j < 2; ++j)
#pragma unroll
            for (int e = 0; e < 4; ++e) {
                const u32 key = k0 + j * 8 + 2 * t4 + (e & 1);
                const u32 row = row0 + (e >= 2 ? 8 : 0);
                masked[j][e] = row < ROWS && key < kend &&
                               mask[(size_t)b * MASK_BS + (size_t)(row / G) * TK + key] != 0;
            }
#endif
        asm volatile("cp.async.wait_group 1;\n" ::);  // Q and K(t) are in; V(t) may not be
        __syncthreads();

        // S = Q·Kᵀ for the warp's 16 rows × 16 keys (two n8 tiles).
        float s[2][4] = {{0.f, 0.f, 0.f, 0.f}, {0.f, 0.f, 0.f, 0.f}};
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
            mma16816(s[0], a, kb[0], kb[1]);
            mma16816(s[1], a, kb[2], kb[3]);
        }
        __syncthreads();  // every warp is done with sK
        if (kn < kend) load_kv(sK, k, KS0, KS1, KS2, b, kh, kn, kend, tid);
        asm volatile("cp.async.commit_group;\n" ::);  // empty on the last tile: the count holds

        // Scale, mask, online softmax (rows g: elements 0,1; g + 8: elements 2,3).
        float mx[2] = {START_MAX, START_MAX};
#pragma unroll
        for (int j = 0; j < 2; ++j)
#pragma unroll
            for (int e = 0; e < 4; ++e) {
                const u32 key = k0 + j * 8 + 2 * t4 + (e & 1);
                float val = s[j][e] * scale;
#if HAS_MASK
                if (masked[j][e]) val = MASKED;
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
        for (int j = 0; j < NTO; ++j) {
            o[j][0] *= corr[0];
            o[j][1] *= corr[0];
            o[j][2] *= corr[1];
            o[j][3] *= corr[1];
        }

        asm volatile("cp.async.wait_group 1;\n" ::);  // V(t) is in; K(t + 1) may not be
        __syncthreads();

        // O += P·V: P's accumulator layout is the A fragment of an m16k16 tile.
        u32 pa[4] = {pack2(s[0][0], s[0][1]), pack2(s[0][2], s[0][3]), pack2(s[1][0], s[1][1]),
                     pack2(s[1][2], s[1][3])};
#pragma unroll
        for (int nj = 0; nj < NTO / 2; ++nj) {
            u32 vb[4];
            const u32 r = lane & 15, c = nj * 2 + (lane >> 4);
            ldsm_x4_t(vb, smem_addr(&sV[r * HDP + swz(r, c) * 8]));
            mma16816(o[2 * nj], pa, vb[0], vb[1]);
            mma16816(o[2 * nj + 1], pa, vb[2], vb[3]);
        }
        __syncthreads();  // every warp is done with sV
        if (kn < kend) load_kv(sV, v, VS0, VS1, VS2, b, kh, kn, kend, tid);
        asm volatile("cp.async.commit_group;\n" ::);
    }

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
        float* po = part + prow * HD;
#pragma unroll
        for (int j = 0; j < NTO; ++j)
            if (j * 8 + 2 * t4 < HD)
                *(float2*)&po[j * 8 + 2 * t4] = make_float2(o[j][2 * h], o[j][2 * h + 1]);
        if (t4 == 0) {
            float* ml = part + (size_t)SPLITS * gridDim.z * ROWS * HD + prow * 2;
            ml[0] = m[h];
            ml[1] = l[h];
        }
#else
        const float inv = 1.f / l[h];
        const u32 tq = row / G, head = kh * G + row % G;
        u32* dst = (u32*)(out + (((size_t)b * TQ + tq) * (KVH * G) + head) * HD);
#pragma unroll
        for (int j = 0; j < NTO; ++j)
            if (j * 8 + 2 * t4 < HD)
                dst[(j * 8 + 2 * t4) / 2] = pack2(o[j][2 * h] * inv, o[j][2 * h + 1] * inv);
#endif
    }
}

// Merges the SPLITS partials: one thread per (batch·KVH, row, 4 head-dim elements).
extern "C" __global__ void __launch_bounds__(256)
    reflex_attn_combine(const float* __restrict__ part, u16* __restrict__ out) {
    const size_t bkhs = (size_t)BATCH * KVH;
    const size_t quad = (size_t)blockIdx.x * 256 + threadIdx.x;
    if (quad >= bkhs * ROWS * (HD / 4)) return;
    const size_t prow = quad / (HD / 4);
    const u32 d = (u32)(quad % (HD / 4)) * 4;
    const float* ml = part + (size_t)SPLITS * bkhs * ROWS * HD;
    // Unrolled so that a thread's loads of several splits are in flight at once: one split at a
    // time, the combine took 4.4 µs for 8 splits on an H100 (load latency, not bandwidth).
    float mmax = START_MAX;
#pragma unroll 8
    for (int s = 0; s < SPLITS; ++s) mmax = fmaxf(mmax, ml[((size_t)s * bkhs * ROWS + prow) * 2]);
    float sum = 0.f, a0 = 0.f, a1 = 0.f, a2 = 0.f, a3 = 0.f;
#pragma unroll 8
    for (int s = 0; s < SPLITS; ++s) {
        const size_t r = (size_t)s * bkhs * ROWS + prow;
        const float w = __expf(ml[r * 2] - mmax);
        sum += ml[r * 2 + 1] * w;
        const float4 o = *(const float4*)&part[r * HD + d];
        a0 += o.x * w;
        a1 += o.y * w;
        a2 += o.z * w;
        a3 += o.w * w;
    }
    const float inv = 1.f / sum;
    const u32 bkh = (u32)(prow / ROWS), row = (u32)(prow % ROWS);
    const u32 b = bkh / KVH, kh = bkh % KVH, tq = row / G, head = kh * G + row % G;
    u32* dst = (u32*)(out + (((size_t)b * TQ + tq) * (KVH * G) + head) * HD + d);
    dst[0] = pack2(a0 * inv, a1 * inv);
    dst[1] = pack2(a2 * inv, a3 * inv);
}
