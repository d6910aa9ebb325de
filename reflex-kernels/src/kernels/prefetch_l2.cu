// Warms L2 with up to four byte ranges (weights a later kernel of the same stream will read),
// then exits: a prefetch is a hint with no completion, so the copies from HBM go on while the
// kernels after this one run. Nothing is written and nothing read into registers, so no result
// can change. The denoising loop reads each layer's weights once per step from HBM with only a
// few rows to multiply; issued ahead of the GEMMs, the fill overlaps the latency-bound kernels
// between them (attention, norms) instead of stalling the GEMMs' pipelines.
//
// The host (`prefetch_l2.rs`) prepends the `#define`s: B0..B3 (bytes of each range, multiples of
// 16; 0 = unused) and CHUNK (bytes one prefetch instruction covers, a multiple of 16). Each
// thread of the grid takes the chunks `tid, tid + threads, ...` of every range. Ranges must start
// 16-byte aligned (the host checks).

#if !defined(B0) || !defined(B1) || !defined(B2) || !defined(B3) || !defined(CHUNK)
#error "prefetch_l2.cu: the host defines every parameter (prefetch_l2.rs)"
#endif

static_assert(B0 % 16 == 0 && B1 % 16 == 0 && B2 % 16 == 0 && B3 % 16 == 0, "16-byte ranges");
static_assert(CHUNK % 16 == 0 && CHUNK > 0, "16-byte chunks");

typedef unsigned int u32;
typedef unsigned long long u64;

__device__ __forceinline__ void warm(const char* p, u64 bytes, u64 tid, u64 threads) {
    for (u64 off = tid * CHUNK; off < bytes; off += threads * CHUNK) {
        const u64 left = bytes - off;
        const u32 size = (u32)(left < CHUNK ? left : CHUNK);
#if __CUDA_ARCH__ >= 900
        // Hopper's bulk prefetch: one instruction for the whole chunk, through the copy engine.
        asm volatile("cp.async.bulk.prefetch.L2.global [%0], %1;\n" ::"l"(p + off), "r"(size)
                     : "memory");
#else
        for (u32 line = 0; line < size; line += 128)
            asm volatile("prefetch.global.L2 [%0];\n" ::"l"(p + off + line));
#endif
    }
}

extern "C" __global__ void __launch_bounds__(32)
    reflex_prefetch_l2(const char* __restrict__ a, const char* __restrict__ b,
                       const char* __restrict__ c, const char* __restrict__ d) {
    const u64 tid = (u64)blockIdx.x * 32 + threadIdx.x;
    const u64 threads = (u64)gridDim.x * 32;
    warm(a, B0, tid, threads);
    warm(b, B1, tid, threads);
    warm(c, B2, tid, threads);
    warm(d, B3, tid, threads);
}
