// Tensor-core GEMM `out = x·w (+ bias)` for bf16/f16, f32 accumulation (mma.sync m16n8k16).
//
// Hand-written CUDA C++ that cubecl 0.11 compiles with NVRTC and launches on its own stream
// (`PrecompiledSource`), so it orders with burn's kernels and records into CUDA graphs. No
// headers: every device-specific step is inline PTX, so the text compiles anywhere NVRTC runs.
//
// The host (`gemm_tc.rs`) prepends the `#define`s: the tile (BM BN BK), the warp tile (WM WN),
// STAGES, the problem (M N K, row strides LDA LDB), KSPLIT (K per split, a multiple of BK),
// SPLITS, HAS_BIAS, F16 (0 = bf16), CLUSTER, GLU. With SPLITS > 1 and CLUSTER 0 the kernel
// writes f32 partials `[SPLITS, M, N]` and `reflex_gemm_reduce` sums them; with CLUSTER 1 the
// SPLITS CTAs of one output tile form a thread-block cluster (sm_90) and sum their partials
// through distributed shared memory, in split order as the reduce kernel does, so the result is
// the same bits without the workspace or the second launch. GLU 1 (tanh GELU) or 2 (SiLU): `w`
// is a packed `[gate | up]` (N = 2·H columns) and the kernel writes `act(gate)·up` `[M, H]`, with
// the roundings of the GEMM then the GLU kernel (each branch rounded with its bias, the
// activation rounded, the product rounded). Shapes need K, N, LDA, LDB multiples of 8 (16 for N
// with GLU) and 16-byte aligned operands (the host checks); rows and columns past M, N, K are
// zero-filled on load and never stored.

#if !defined(BM) || !defined(BN) || !defined(BK) || !defined(WM) || !defined(WN) || \
    !defined(STAGES) || !defined(M) || !defined(N) || !defined(K) || !defined(LDA) || \
    !defined(LDB) || !defined(KSPLIT) || !defined(SPLITS) || !defined(HAS_BIAS) || \
    !defined(F16) || !defined(CLUSTER) || !defined(GLU)
#error "gemm_tc.cu: the host defines every parameter (tc_plan.rs)"
#endif

#define THREADS ((BM / WM) * (BN / WN) * 32)
#define MT (WM / 16)
#define NT (WN / 8)
#define ACH (BK / 8)
#define BCH (BN / 8)
#define KT_TOTAL ((K + BK - 1) / BK)
#define KT_SPLIT (KSPLIT / BK)

static_assert(NT % 2 == 0, "two n8 tiles per ldmatrix.x4.trans");
static_assert(ACH == 4 || ACH >= 8, "A rows of 64 or 128+ bytes");
static_assert(BCH >= 8, "B rows of 128+ bytes");
static_assert((BM * ACH) % THREADS == 0 && (BK * BCH) % THREADS == 0, "whole copy rounds");
// The f32 tile the cluster sums, rows padded by 8 floats (conflict-free float2 stores).
#define CLD (BN + 8)
static_assert(!CLUSTER || (SPLITS > 1 && SPLITS <= 8), "a portable cluster of the splits");
static_assert(!CLUSTER || BM * CLD * 4 <= STAGES * BM * BK * 2, "the f32 tile fits in sA");
static_assert(!GLU || (WN % 16 == 0 && N % 16 == 0), "gate and up halves of whole n8 tiles");
static_assert(!GLU || SPLITS == 1 || CLUSTER, "a GLU sums its splits in the cluster");
// GLU: output columns of the packed `[gate | up]`: the gate half, H; a CTA's output tile, OBN.
#define GLU_H (N / 2)
#define OBN (GLU ? BN / 2 : BN)
#define OUT_N (GLU ? GLU_H : N)

// 16-byte chunk `c` of smem row `r`, permuted so the 8 rows one ldmatrix reads hit 8 banks.
__device__ __forceinline__ u32 swz_a(u32 r, u32 c) {
    return ACH >= 8 ? (c ^ (r & 7)) : (c ^ ((r >> 1) & 3));
}
__device__ __forceinline__ u32 swz_b(u32 r, u32 c) { return c ^ (r & 7); }

// The four f32 sums at this CTA's shared address `addr` over the cluster's splits, in split
// order, plus `bias[bcol..bcol + 4]` (HAS_BIAS): one quad as `reflex_gemm_reduce` sums it.
__device__ __forceinline__ float4 cluster_sum4(u32 addr, const u16* __restrict__ bias, u32 bcol) {
    float4 s = ld_cluster4(cluster_map(addr, 0));
#pragma unroll
    for (u32 p = 1; p < SPLITS; ++p) {
        const float4 v = ld_cluster4(cluster_map(addr, p));
        s.x += v.x;
        s.y += v.y;
        s.z += v.z;
        s.w += v.w;
    }
#if HAS_BIAS
    s.x += to_f32(bias[bcol]);
    s.y += to_f32(bias[bcol + 1]);
    s.z += to_f32(bias[bcol + 2]);
    s.w += to_f32(bias[bcol + 3]);
#endif
    return s;
}

#if CLUSTER
#define CLUSTER_ATTR __cluster_dims__(1, 1, SPLITS)
#else
#define CLUSTER_ATTR
#endif

extern "C" __global__ void CLUSTER_ATTR __launch_bounds__(THREADS, 1)
    reflex_gemm_tc(const u16* __restrict__ A, const u16* __restrict__ B,
                   const u16* __restrict__ bias, void* __restrict__ out) {
    __shared__ __align__(128) u16 sA[STAGES][BM * BK];
    __shared__ __align__(128) u16 sB[STAGES][BK * BN];

    const u32 tid = threadIdx.x;
    const u32 lane = tid & 31;
    const u32 warp = tid >> 5;
    const u32 warp_m = warp / (BN / WN);
    const u32 warp_n = warp % (BN / WN);
    const u32 m0 = blockIdx.y * BM;
    const u32 n0 = blockIdx.x * BN;
    const u32 split = blockIdx.z;
    const u32 kbeg = split * KSPLIT;
    const u32 kend = min((u32)K, kbeg + (u32)KSPLIT);
    const int kt_count = (int)min((u32)KT_SPLIT, (u32)KT_TOTAL - split * KT_SPLIT);

    float acc[MT][NT][4];
#pragma unroll
    for (int i = 0; i < MT; ++i)
#pragma unroll
        for (int j = 0; j < NT; ++j)
#pragma unroll
            for (int e = 0; e < 4; ++e) acc[i][j][e] = 0.f;

    auto load_tile = [&](int stage, int kt) {
        const u32 k0 = kbeg + (u32)kt * BK;
#pragma unroll
        for (int i = 0; i < (BM * ACH) / THREADS; ++i) {
            const u32 idx = tid + i * THREADS;
            const u32 r = idx / ACH, c = idx % ACH;
            const u32 gm = m0 + r, gk = k0 + c * 8;
            const bool ok = gm < M && gk < kend;
            const u16* src = A + (ok ? (size_t)gm * LDA + gk : 0);
            cp_async16(smem_addr(&sA[stage][r * BK + swz_a(r, c) * 8]), src, ok);
        }
#pragma unroll
        for (int i = 0; i < (BK * BCH) / THREADS; ++i) {
            const u32 idx = tid + i * THREADS;
            const u32 r = idx / BCH, c = idx % BCH;
            const u32 gk = k0 + r;
#if GLU
            const u32 oc = n0 / 2 + glu_col<WN>(c * 8);
            const u32 gn = glu_branch<WN>(c * 8) * GLU_H + oc;
            const bool ok = gk < kend && oc < GLU_H;
#else
            const u32 gn = n0 + c * 8;
            const bool ok = gk < kend && gn < N;
#endif
            const u16* src = B + (ok ? (size_t)gk * LDB + gn : 0);
            cp_async16(smem_addr(&sB[stage][r * BN + swz_b(r, c) * 8]), src, ok);
        }
    };

#pragma unroll
    for (int s = 0; s < STAGES - 1; ++s) {
        if (s < kt_count) load_tile(s, s);
        asm volatile("cp.async.commit_group;\n" ::);
    }

    for (int kt = 0; kt < kt_count; ++kt) {
        asm volatile("cp.async.wait_group %0;\n" ::"n"(STAGES - 2));
        __syncthreads();
        {
            const int next = kt + STAGES - 1;
            if (next < kt_count) load_tile(next % STAGES, next);
            asm volatile("cp.async.commit_group;\n" ::);
        }
        const u16* a_s = sA[kt % STAGES];
        const u16* b_s = sB[kt % STAGES];
#pragma unroll
        for (int kk = 0; kk < BK / 16; ++kk) {
            u32 af[MT][4];
            u32 bf[NT][2];
#pragma unroll
            for (int mi = 0; mi < MT; ++mi) {
                const u32 r = warp_m * WM + mi * 16 + (lane & 15);
                const u32 c = kk * 2 + (lane >> 4);
                const u32 addr = smem_addr(&a_s[r * BK + swz_a(r, c) * 8]);
                ldsm_x4(af[mi], addr);
            }
#pragma unroll
            for (int nj = 0; nj < NT / 2; ++nj) {
                const u32 r = kk * 16 + (lane & 15);
                const u32 c = (warp_n * WN + nj * 16) / 8 + (lane >> 4);
                const u32 addr = smem_addr(&b_s[r * BN + swz_b(r, c) * 8]);
                u32 r4[4];
                ldsm_x4_t(r4, addr);
                bf[2 * nj][0] = r4[0];
                bf[2 * nj][1] = r4[1];
                bf[2 * nj + 1][0] = r4[2];
                bf[2 * nj + 1][1] = r4[3];
            }
#pragma unroll
            for (int mi = 0; mi < MT; ++mi)
#pragma unroll
                for (int ni = 0; ni < NT; ++ni) mma16816(acc[mi][ni], af[mi], bf[ni][0], bf[ni][1]);
        }
    }
    asm volatile("cp.async.wait_group 0;\n" ::);

    // Thread (g, t) of each m16n8 tile holds rows g and g + 8, columns 2t and 2t + 1.
    const u32 g = lane >> 2, t = lane & 3;
#if CLUSTER
    // Every split parks its f32 tile in its own shared memory; after the cluster barrier each
    // CTA sums 1/SPLITS of the tile's quads over all splits, in split order.
    __syncthreads();
    float* sC = (float*)&sA[0][0];
#pragma unroll
    for (int mi = 0; mi < MT; ++mi)
#pragma unroll
        for (int ni = 0; ni < NT; ++ni)
#pragma unroll
            for (int half = 0; half < 2; ++half) {
                const u32 r = warp_m * WM + mi * 16 + g + 8 * half;
                const u32 c = warp_n * WN + ni * 8 + 2 * t;
                *(float2*)&sC[r * CLD + c] =
                    make_float2(acc[mi][ni][2 * half], acc[mi][ni][2 * half + 1]);
            }
    cluster_sync();
    const u32 base = smem_addr(sC);
    constexpr u32 QUADS = BM * OBN / 4;
    constexpr u32 QPER = (QUADS + SPLITS - 1) / SPLITS;
    const u32 qend = min(QUADS, (split + 1) * QPER);
    for (u32 q = split * QPER + tid; q < qend; q += THREADS) {
        const u32 r = q / (OBN / 4), c = (q % (OBN / 4)) * 4;
        const u32 row = m0 + r;
        const u32 col = (GLU ? n0 / 2 : n0) + c;
        if (row >= M || col >= OUT_N) continue;
        // GLU: the gate quad's smem column and the up quad's, WN/2 to the right.
        const u32 sc = GLU ? (c / (WN / 2)) * WN + c % (WN / 2) : c;
        const u32 at = base + (r * CLD + sc) * 4;
        float4 s0 = cluster_sum4(at, bias, col);
#if GLU
        const float4 s1 = cluster_sum4(at + (WN / 2) * 4, bias, GLU_H + col);
        s0.x = glu_value(round16(s0.x), round16(s1.x));
        s0.y = glu_value(round16(s0.y), round16(s1.y));
        s0.z = glu_value(round16(s0.z), round16(s1.z));
        s0.w = glu_value(round16(s0.w), round16(s1.w));
#endif
        uint2 packed;
        packed.x = pack2(s0.x, s0.y);
        packed.y = pack2(s0.z, s0.w);
        *(uint2*)((u16*)out + (size_t)row * OUT_N + col) = packed;
    }
    // No CTA leaves (and frees its shared memory) while another still reads it.
    cluster_sync();
#else
#pragma unroll
    for (int mi = 0; mi < MT; ++mi)
#pragma unroll
        for (int ni = 0; ni < (GLU ? NT / 2 : NT); ++ni) {
#if GLU
            const u32 col = n0 / 2 + warp_n * (WN / 2) + ni * 8 + 2 * t;
#else
            const u32 col = n0 + warp_n * WN + ni * 8 + 2 * t;
#endif
            if (col >= OUT_N) continue;
#pragma unroll
            for (int half = 0; half < 2; ++half) {
                const u32 row = m0 + warp_m * WM + mi * 16 + g + 8 * half;
                if (row >= M) continue;
                float v0 = acc[mi][ni][2 * half], v1 = acc[mi][ni][2 * half + 1];
#if SPLITS > 1
                float2* ws = (float2*)out + ((size_t)split * M * N + (size_t)row * N + col) / 2;
                *ws = make_float2(v0, v1);
#else
#if HAS_BIAS
                v0 += to_f32(bias[col]);
                v1 += to_f32(bias[col + 1]);
#endif
#if GLU
                float u0 = acc[mi][ni + NT / 2][2 * half], u1 = acc[mi][ni + NT / 2][2 * half + 1];
#if HAS_BIAS
                u0 += to_f32(bias[GLU_H + col]);
                u1 += to_f32(bias[GLU_H + col + 1]);
#endif
                v0 = glu_value(round16(v0), round16(u0));
                v1 = glu_value(round16(v1), round16(u1));
#endif
                ((u32*)out)[((size_t)row * OUT_N + col) / 2] = pack2(v0, v1);
#endif
            }
        }
#endif
}

// Sums the SPLITS f32 partials `[SPLITS, M, N]` (plus the bias) into `out` `[M, N]`, four
// columns per thread (N is a multiple of 8).
extern "C" __global__ void __launch_bounds__(256)
    reflex_gemm_reduce(const float* __restrict__ ws, const u16* __restrict__ bias,
                       u16* __restrict__ out) {
    const size_t quad = (size_t)blockIdx.x * 256 + threadIdx.x;
    const size_t total = (size_t)M * N / 4;
    if (quad >= total) return;
    float4 s = ((const float4*)ws)[quad];
#pragma unroll
    for (int p = 1; p < SPLITS; ++p) {
        const float4 v = ((const float4*)ws)[quad + (size_t)p * total];
        s.x += v.x;
        s.y += v.y;
        s.z += v.z;
        s.w += v.w;
    }
#if HAS_BIAS
    const u32 col = (u32)((quad * 4) % N);
    s.x += to_f32(bias[col]);
    s.y += to_f32(bias[col + 1]);
    s.z += to_f32(bias[col + 2]);
    s.w += to_f32(bias[col + 3]);
#endif
    uint2 packed;
    packed.x = pack2(s.x, s.y);
    packed.y = pack2(s.z, s.w);
    ((uint2*)out)[quad] = packed;
}
