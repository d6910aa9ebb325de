// Shared by the tensor-core kernels (`gemm_tc.cu`, `attention_tc.cu`, `mlp_tc.cu`): the host
// prepends this text to each (after the `#define`s, which must set F16: 1 for f16 operands, 0
// for bf16). Inline PTX only, no headers, so the text compiles wherever NVRTC runs.

typedef unsigned short u16;
typedef unsigned int u32;

__device__ __forceinline__ u32 smem_addr(const void* p) {
    return (u32)__cvta_generic_to_shared(p);
}

__device__ __forceinline__ void cp_async16(u32 dst, const void* src, bool valid) {
    u32 n = valid ? 16 : 0;
    asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(dst), "l"(src), "r"(n));
}

__device__ __forceinline__ u32 pack2(float lo, float hi) {
    u32 r;
#if F16
    asm("cvt.rn.f16x2.f32 %0, %1, %2;\n" : "=r"(r) : "f"(hi), "f"(lo));
#else
    asm("cvt.rn.bf16x2.f32 %0, %1, %2;\n" : "=r"(r) : "f"(hi), "f"(lo));
#endif
    return r;
}

__device__ __forceinline__ void mma16816(float* d, const u32* a, u32 b0, u32 b1) {
#if F16
    asm volatile("mma.sync.aligned.m16n8k16.row.col.f32.f16.f16.f32 "
#else
    asm volatile("mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 "
#endif
                 "{%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};\n"
                 : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
                 : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
}

__device__ __forceinline__ void ldsm_x4(u32* r, u32 addr) {
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                 : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
                 : "r"(addr));
}

__device__ __forceinline__ void ldsm_x4_t(u32* r, u32 addr) {
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                 : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
                 : "r"(addr));
}

__device__ __forceinline__ float to_f32(u16 h) {
#if F16
    float f;
    asm("cvt.f32.f16 %0, %1;\n" : "=f"(f) : "h"(h));
    return f;
#else
    return __uint_as_float(((u32)h) << 16);
#endif
}

// Thread-block clusters (sm_90): a barrier over every thread of the cluster (release/acquire, so
// shared-memory writes before it are visible to the cluster's reads after it), a local shared
// address mapped into CTA `rank`'s window, and a 16-byte load through that window.
__device__ __forceinline__ void cluster_sync() {
    asm volatile("barrier.cluster.arrive.release.aligned;\n"
                 "barrier.cluster.wait.acquire.aligned;\n" ::: "memory");
}

__device__ __forceinline__ u32 cluster_map(u32 addr, u32 rank) {
    u32 r;
    asm volatile("mapa.shared::cluster.u32 %0, %1, %2;\n" : "=r"(r) : "r"(addr), "r"(rank));
    return r;
}

__device__ __forceinline__ float4 ld_cluster4(u32 addr) {
    float4 v;
    asm volatile("ld.shared::cluster.v4.f32 {%0,%1,%2,%3}, [%4];\n"
                 : "=f"(v.x), "=f"(v.y), "=f"(v.z), "=f"(v.w)
                 : "r"(addr) : "memory");
    return v;
}

// `v` rounded to the operand type and back.
__device__ __forceinline__ float round16(float v) {
    u16 h;
#if F16
    asm("cvt.rn.f16.f32 %0, %1;\n" : "=h"(h) : "f"(v));
#else
    asm("cvt.rn.bf16.f32 %0, %1;\n" : "=h"(h) : "f"(v));
#endif
    return to_f32(h);
}

// The GLU epilogues (`gemm_tc.cu`, `mlp_tc.cu`; GLU 1: tanh GELU, otherwise SiLU): `act(g)·u`
// of two rounded branch values, as the GLU kernel computes it (the activation in f32, rounded
// before the product).
__device__ __forceinline__ float glu_value(float g, float u) {
#if GLU == 1
    const float inner = (g + g * g * g * 0.044715f) * 0.7978846f;
    const float a = g * 0.5f * (tanhf(inner) + 1.0f);
#else
    const float a = g / (1.0f + expf(-g));
#endif
    return round16(a) * u;
}

// Smem column `s` of a packed `[gate | up]` tile (each warp's W columns: W/2 of gate, then the
// same W/2 of up) as (branch 0 gate / 1 up, output column within the tile).
template <u32 W>
__device__ __forceinline__ u32 glu_branch(u32 s) {
    return (s % W) / (W / 2);
}
template <u32 W>
__device__ __forceinline__ u32 glu_col(u32 s) {
    return (s / W) * (W / 2) + s % (W / 2);
}
