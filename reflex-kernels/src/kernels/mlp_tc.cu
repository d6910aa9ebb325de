// The gated MLP of a few rows (the expert's 50-51 action tokens) in one launch:
// `out = (act(x·Wg)·(x·Wu))·Wd`, bf16/f16, f32 accumulation (mma.sync m16n8k16).
//
// Unfused, this is the gate/up GEMM with its GLU, then the down GEMM split over K and a reduce:
// three launches, each paying its own ramp (the first weight bytes arrive ~1-2 µs after it
// starts) for only a few µs of streaming. Here a grid of resident CTAs takes work units from one
// ticket counter: first the gate/up units (32 hidden units each, `act(gate)·up` into the
// scratch `g` [M, F]), then the down units (one 64-column tile of one K split each). A down unit
// asks L2 for its weights (which do not depend on `g`), then waits until the gate/up units of its
// split have published their part of `g`. Those units hold earlier tickets, so they were taken by
// CTAs that are already running and never wait: the wait cannot deadlock however few CTAs fit.
// The last down unit of a column tile sums the tile's split partials in split order.
//
// Bits: each gate/up unit is `gemm_tc.cu`'s skinny tile with the GLU epilogue and no split, each
// down unit one split of its skinny tile, and the sum that of `reflex_gemm_reduce`; so the
// output is bitwise the unfused tensor-core path under the same plans (`TcMlpPlan::new` checks
// them).
//
// The host (`mlp_tc.rs`) prepends the `#define`s: M (rows, at most 64), D (model width), F
// (hidden width), LDX (x's row stride), F16 (0 = bf16), GLU (1 tanh GELU, 2 SiLU), DKS (K per
// down split, a multiple of 64), DSPLITS, PF (how the kernel asks L2 for its weights: 0 not; each
// unit for its own slice, 1 one bulk prefetch per row, 2 one `prefetch.global.L2` per 32-byte
// sector; at the start, the grid's CTAs share out 4 KiB bulk prefetches of all of gate/up and
// down, 3, or of down alone, 4), SLOTS
// (where the CTAs' slots start in `ctr`).
// Buffers: x [M, LDX], wgu [D, 2F] (`[gate | up]`), wd [F, D], g [M, F] (scratch), ws
// [DSPLITS, M, D] f32 (partials; unused with one split), ctr (u32: counters, zero at launch and
// left zero, the last CTA to leave resets them; from SLOTS one slot per CTA), out [M, D].

#if !defined(M) || !defined(D) || !defined(F) || !defined(LDX) || !defined(F16) || \
    !defined(GLU) || !defined(DKS) || !defined(DSPLITS) || !defined(PF) || !defined(SLOTS)
#error "mlp_tc.cu: the host defines every parameter (mlp_plan.rs)"
#endif

// The skinny tile of `gemm_tc.cu` (TcTile::SKINNY): 4 warps of 32×32, 64-deep stages.
#define BM 64
#define BN 64
#define BK 64
#define WM 32
#define WN 32
#define STAGES 3
#define THREADS 128
#define MT (WM / 16)
#define NT (WN / 8)
#define CH (BK / 8)
// Hidden units one gate/up unit covers (its packed tile holds their gate and up columns).
#define HU (BN / 2)
#define GU_UNITS ((F + HU - 1) / HU)
#define DTILES ((D + BN - 1) / BN)
#define DEP (DKS / HU)
#define UNITS (GU_UNITS + DSPLITS * DTILES)
// Counters: the ticket, CTAs gone, gate/up units done per down split, down splits done per
// column tile.
#define C_TICKET 0
#define C_GONE 1
#define C_READY 2
#define C_COL (C_READY + DSPLITS)
#define COUNTERS (C_COL + DTILES)
static_assert(COUNTERS <= SLOTS, "the counters end before the CTAs' slots");

static_assert(M > 0 && M <= BM, "one row block");
static_assert(D % 8 == 0 && F % 16 == 0 && LDX % 8 == 0 && LDX >= D, "16-byte rows");
static_assert(DKS % BK == 0 && DSPLITS * DKS >= F && (DSPLITS - 1) * DKS < F, "whole splits");
static_assert(GLU == 1 || GLU == 2, "tanh GELU or SiLU");

__device__ __forceinline__ u32 swz(u32 r, u32 c) { return c ^ (r & 7); }

__device__ __forceinline__ u32 ld_acquire(const u32* p) {
    u32 v;
    asm volatile("ld.acquire.gpu.global.u32 %0, [%1];\n" : "=r"(v) : "l"(p) : "memory");
    return v;
}

// Read through L2 (another CTA wrote it in this launch).
__device__ __forceinline__ float4 ld_cg4(const float* p) {
    float4 v;
    asm volatile("ld.global.cg.v4.f32 {%0,%1,%2,%3}, [%4];\n"
                 : "=f"(v.x), "=f"(v.y), "=f"(v.z), "=f"(v.w)
                 : "l"(p));
    return v;
}

// PF 3 and 4: this CTA's share of `bytes` (a multiple of 16) at `p`, in chunks of 4 KiB, one
// bulk prefetch each, spread over the grid's threads.
__device__ __forceinline__ void warm_share(const u16* p, size_t bytes, u32 tid) {
#if __CUDA_ARCH__ >= 900
    const size_t threads = (size_t)gridDim.x * THREADS;
    for (size_t off = ((size_t)blockIdx.x * THREADS + tid) * 4096; off < bytes;
         off += threads * 4096) {
        const u32 size = (u32)(bytes - off < 4096 ? bytes - off : 4096);
        asm volatile("cp.async.bulk.prefetch.L2.global [%0], %1;\n" ::"l"((const char*)p + off),
                     "r"(size)
                     : "memory");
    }
#else
    (void)p, (void)bytes, (void)tid;
#endif
}

// Asks L2 for `rows` rows of `bytes` bytes (a multiple of 16) at `p`, `stride` bytes apart: PF 1
// one bulk prefetch per row, PF 2 one `prefetch.global.L2` per whole 32-byte sector.
__device__ __forceinline__ void warm_rows(const u16* p, u32 rows, u32 bytes, u32 stride, u32 tid) {
#if PF >= 3
    (void)p, (void)rows, (void)bytes, (void)stride, (void)tid;  // the whole weights, at the start
#elif PF == 1 && __CUDA_ARCH__ >= 900
    for (u32 r = tid; r < rows; r += THREADS) {
        const char* a = (const char*)p + (size_t)r * stride;
        asm volatile("cp.async.bulk.prefetch.L2.global [%0], %1;\n" ::"l"(a), "r"(bytes)
                     : "memory");
    }
#elif PF
    const u32 per = bytes / 32;
    for (u32 i = tid; i < rows * per; i += THREADS) {
        const char* a = (const char*)p + (size_t)(i / per) * stride + (i % per) * 32;
        asm volatile("prefetch.global.L2 [%0];\n" ::"l"(a));
    }
#else
    (void)p, (void)rows, (void)bytes, (void)stride, (void)tid;
#endif
}

// One skinny tile `acc = A[0..M, kbeg..kend]·B[kbeg..kend, cols]` through the cp.async pipeline,
// in `gemm_tc.cu`'s order. `GLU_`: B is the packed `[gate | up]` (columns `n0/2 + glu_col<WN>(s)`
// of branch `glu_branch<WN>(s)`), else columns `n0..n0 + BN` of `ncols`.
template <u32 LDA_, u32 LDB_, bool GLU_>
__device__ __forceinline__ void tile_mma(const u16* __restrict__ A, const u16* __restrict__ B,
                                         u16 (*sA)[BM * BK], u16 (*sB)[BK * BN], u32 n0,
                                         u32 kbeg, u32 kend, u32 ncols, u32 tid,
                                         float (&acc)[MT][NT][4]) {
    const u32 lane = tid & 31, warp = tid >> 5;
    const u32 warp_m = warp / (BN / WN), warp_n = warp % (BN / WN);
    const int kt_count = (int)((kend - kbeg + BK - 1) / BK);
#pragma unroll
    for (int i = 0; i < MT; ++i)
#pragma unroll
        for (int j = 0; j < NT; ++j)
#pragma unroll
            for (int e = 0; e < 4; ++e) acc[i][j][e] = 0.f;

    auto load_tile = [&](int stage, int kt) {
        const u32 k0 = kbeg + (u32)kt * BK;
#pragma unroll
        for (int i = 0; i < (BM * CH) / THREADS; ++i) {
            const u32 idx = tid + i * THREADS;
            const u32 r = idx / CH, c = idx % CH;
            const u32 gk = k0 + c * 8;
            const bool ok = r < M && gk < kend;
            const u16* src = A + (ok ? (size_t)r * LDA_ + gk : 0);
            cp_async16(smem_addr(&sA[stage][r * BK + swz(r, c) * 8]), src, ok);
        }
#pragma unroll
        for (int i = 0; i < (BK * CH) / THREADS; ++i) {
            const u32 idx = tid + i * THREADS;
            const u32 r = idx / CH, c = idx % CH;
            const u32 gk = k0 + r;
            u32 gn;
            bool ok;
            if (GLU_) {
                const u32 oc = n0 / 2 + glu_col<WN>(c * 8);
                gn = glu_branch<WN>(c * 8) * F + oc;
                ok = gk < kend && oc < F;
            } else {
                gn = n0 + c * 8;
                ok = gk < kend && gn < ncols;
            }
            const u16* src = B + (ok ? (size_t)gk * LDB_ + gn : 0);
            cp_async16(smem_addr(&sB[stage][r * BN + swz(r, c) * 8]), src, ok);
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
                ldsm_x4(af[mi], smem_addr(&a_s[r * BK + swz(r, c) * 8]));
            }
#pragma unroll
            for (int nj = 0; nj < NT / 2; ++nj) {
                const u32 r = kk * 16 + (lane & 15);
                const u32 c = (warp_n * WN + nj * 16) / 8 + (lane >> 4);
                u32 r4[4];
                ldsm_x4_t(r4, smem_addr(&b_s[r * BN + swz(r, c) * 8]));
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
}

// `v` from thread 0 to the whole CTA through its own slot in `ctr` (the stages fill all 48 KiB
// of static shared memory).
__device__ __forceinline__ u32 broadcast(u32* slot, u32 v, u32 tid) {
    if (tid == 0) *(volatile u32*)slot = v;
    __syncthreads();
    return *(volatile u32*)slot;
}

// Every thread's stores of this unit are visible device-wide before thread 0 counts it; the
// count before it, to every thread.
__device__ __forceinline__ u32 publish(u32* counter, u32* slot, u32 tid) {
    __threadfence();
    __syncthreads();
    u32 prev = 0;
    if (tid == 0) prev = atomicAdd(counter, 1u);
    return broadcast(slot, prev, tid);
}

extern "C" __global__ void __launch_bounds__(THREADS)
    reflex_mlp_tc(const u16* __restrict__ x, const u16* __restrict__ wgu,
                  const u16* __restrict__ wd, u16* __restrict__ g, float* __restrict__ ws,
                  u32* __restrict__ ctr, u16* __restrict__ out) {
    __shared__ __align__(128) u16 sA[STAGES][BM * BK];
    __shared__ __align__(128) u16 sB[STAGES][BK * BN];

    const u32 tid = threadIdx.x;
    const u32 lane = tid & 31, warp = tid >> 5;
    const u32 warp_m = warp / (BN / WN), warp_n = warp % (BN / WN);
    // Thread (gr, t) of each m16n8 tile holds rows gr and gr + 8, columns 2t and 2t + 1.
    const u32 gr = lane >> 2, t = lane & 3;
    float acc[MT][NT][4];

    u32* slot = &ctr[SLOTS + blockIdx.x];
#if PF == 3
    warm_share(wgu, (size_t)D * 2 * F * 2, tid);
#endif
#if PF >= 3
    warm_share(wd, (size_t)F * D * 2, tid);
#endif
    for (;;) {
        __syncthreads();  // the last unit's shared memory and slot are read
        u32 ticket = 0;
        if (tid == 0) ticket = atomicAdd(&ctr[C_TICKET], 1u);
        const u32 unit = broadcast(slot, ticket, tid);
        if (unit >= UNITS) break;

        if (unit < GU_UNITS) {
            // act(gate)·up of hidden units [unit·HU, unit·HU + HU) into g.
            const u32 h0 = unit * HU;
            const u32 hb = min((u32)HU, (u32)F - h0) * 2;
            warm_rows(wgu + h0, D, hb, 2 * F * 2, tid);
            warm_rows(wgu + F + h0, D, hb, 2 * F * 2, tid);
            tile_mma<LDX, 2 * F, true>(x, wgu, sA, sB, unit * BN, 0, D, 0, tid, acc);
#pragma unroll
            for (int mi = 0; mi < MT; ++mi)
#pragma unroll
                for (int ni = 0; ni < NT / 2; ++ni) {
                    const u32 col = h0 + warp_n * (WN / 2) + ni * 8 + 2 * t;
                    if (col >= F) continue;
#pragma unroll
                    for (int half = 0; half < 2; ++half) {
                        const u32 row = warp_m * WM + mi * 16 + gr + 8 * half;
                        if (row >= M) continue;
                        const float v0 = glu_value(round16(acc[mi][ni][2 * half]),
                                                   round16(acc[mi][ni + NT / 2][2 * half]));
                        const float v1 = glu_value(round16(acc[mi][ni][2 * half + 1]),
                                                   round16(acc[mi][ni + NT / 2][2 * half + 1]));
                        ((u32*)g)[((size_t)row * F + col) / 2] = pack2(v0, v1);
                    }
                }
            publish(&ctr[C_READY + unit / DEP], slot, tid);
            continue;
        }

        // One K split of one down column tile.
        const u32 d = unit - GU_UNITS;
        const u32 split = d / DTILES, tile = d % DTILES;
        const u32 n0 = tile * BN;
        const u32 kbeg = split * DKS, kend = min((u32)F, kbeg + DKS);
        warm_rows(wd + (size_t)kbeg * D + n0, kend - kbeg, min((u32)BN, (u32)D - n0) * 2, D * 2,
                  tid);
        {
            const u32 first = kbeg / HU;
            const u32 need = min((u32)GU_UNITS, first + DEP) - first;
            if (tid == 0)
                while (ld_acquire(&ctr[C_READY + split]) < need) __nanosleep(100);
            __syncthreads();
        }
        tile_mma<F, D, false>(g, wd, sA, sB, n0, kbeg, kend, D, tid, acc);
#pragma unroll
        for (int mi = 0; mi < MT; ++mi)
#pragma unroll
            for (int ni = 0; ni < NT; ++ni) {
                const u32 col = n0 + warp_n * WN + ni * 8 + 2 * t;
                if (col >= D) continue;
#pragma unroll
                for (int half = 0; half < 2; ++half) {
                    const u32 row = warp_m * WM + mi * 16 + gr + 8 * half;
                    if (row >= M) continue;
                    const float v0 = acc[mi][ni][2 * half], v1 = acc[mi][ni][2 * half + 1];
#if DSPLITS > 1
                    *(float2*)&ws[(size_t)split * M * D + (size_t)row * D + col] =
                        make_float2(v0, v1);
#else
                    ((u32*)out)[((size_t)row * D + col) / 2] = pack2(v0, v1);
#endif
                }
            }
#if DSPLITS > 1
        if (publish(&ctr[C_COL + tile], slot, tid) == DSPLITS - 1) {
            // The tile's last split: sum the partials in split order, as the reduce kernel does.
            // Every split of two quads is loaded before either is summed, so the loads wait
            // on L2 together rather than one after another.
            __threadfence();
            constexpr u32 QUADS = BM * BN / 4;
            for (u32 q0 = tid; q0 < QUADS; q0 += 2 * THREADS) {
                float4 v[2][DSPLITS];
                size_t at[2];
                bool ok[2];
#pragma unroll
                for (u32 h = 0; h < 2; ++h) {
                    const u32 q = q0 + h * THREADS;
                    const u32 row = q / (BN / 4), col = n0 + (q % (BN / 4)) * 4;
                    ok[h] = q < QUADS && row < M && col < D;
                    at[h] = ok[h] ? (size_t)row * D + col : 0;
#pragma unroll
                    for (u32 p = 0; p < DSPLITS; ++p)
                        v[h][p] = ld_cg4(ws + (size_t)p * M * D + at[h]);
                }
#pragma unroll
                for (u32 h = 0; h < 2; ++h) {
                    float4 s = v[h][0];
#pragma unroll
                    for (u32 p = 1; p < DSPLITS; ++p) {
                        s.x += v[h][p].x;
                        s.y += v[h][p].y;
                        s.z += v[h][p].z;
                        s.w += v[h][p].w;
                    }
                    if (!ok[h]) continue;
                    uint2 packed;
                    packed.x = pack2(s.x, s.y);
                    packed.y = pack2(s.z, s.w);
                    *(uint2*)(out + at[h]) = packed;
                }
            }
        }
#endif
    }

    // Each CTA leaves after its one failed ticket; the last one out resets every counter for
    // the next launch (nothing reads them any more).
    if (tid == 0) {
        __threadfence();
        if (atomicAdd(&ctr[C_GONE], 1u) == gridDim.x - 1) {
            for (u32 i = 0; i < COUNTERS; ++i) atomicExch(&ctr[i], 0u);
            __threadfence();
        }
    }
}
