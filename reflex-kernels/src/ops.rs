//! The backend extension: every fused operation as a method on backend primitives, routed by
//! burn's dispatch to the backend that owns the tensors (the burn-signal pattern: this trait, one
//! file per backend under `backends/`).
//!
//! Only the cubecl backend implements it (CUDA devices); calling it on a tensor of an unlisted
//! backend panics, so the public functions of this crate only come here for cubecl tensors and
//! run the [`reference`](crate::reference) otherwise. Shapes are the flattened forms the public
//! functions prepare; see each method.

use burn::backend::tensor::{BoolTensor, FloatTensor, IntTensor};
use burn::backend::{Backend, backend_extension};

use crate::GluActivation;

/// Fused operations of the streaming denoiser.
#[backend_extension(Cube: cfg(feature = "cuda"))]
pub trait FusedOps: Backend {
    /// RMSNorm rows: `x` `[rows, D]`, `weight` `[D]` → `[rows, D]` in `x`'s dtype.
    fn rms_norm(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        epsilon: f64,
        unit_offset: bool,
    ) -> FloatTensor<Self>;

    /// The residual add then RMSNorm, fused: `x`, `y` `[rows, D]`, `weight` `[D]` →
    /// (`x + y` rounded to `x`'s dtype, its [`FusedOps::rms_norm`]).
    fn residual_rms_norm(
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        epsilon: f64,
        unit_offset: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);

    /// The gated residual then the adaptive norm, fused: `x`, `y` `[rows, D]`, `gate`,
    /// `scale`, `shift` `[B or 1, D]` (row `r` uses row `r / rows_per_batch`) → (`x + y·gate`
    /// rounded to `x`'s dtype, its [`FusedOps::adaptive_norm`]).
    fn residual_adaptive_norm(
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        gate: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        rows_per_batch: usize,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);

    /// Adaptive norm rows: `x` `[B·T, D]`, `scale`/`shift` `[B or 1, D]` (row `r` uses row
    /// `r / rows_per_batch`) → `[B·T, D]`.
    fn adaptive_norm(
        x: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        rows_per_batch: usize,
        epsilon: f64,
    ) -> FloatTensor<Self>;

    /// LayerNorm rows: `x` `[rows, D]`, `gamma` `[D]` → `[rows, D]` in `x`'s dtype; f32
    /// statistics (the mean, then the variance of `x − mean`), one rounding at the end.
    fn layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self>;

    /// [`FusedOps::layer_norm`] plus a bias `beta` `[D]` (gamma's dtype), added in f32.
    fn layer_norm_bias(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self>;

    /// The modulation GEMV `cond·W`: `cond` `[B, C]`, `weight` `[C, N]` → `[B, N]` in the
    /// weight's dtype, f32 accumulation.
    fn modulation(cond: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self>;

    /// [`FusedOps::modulation`] plus a bias `[N]`.
    fn modulation_bias(
        cond: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self>;

    /// `act(gate)·up`: `[rows, M]` each → `[rows, M]`.
    fn glu(gate: FloatTensor<Self>, up: FloatTensor<Self>, act: GluActivation)
    -> FloatTensor<Self>;

    /// `act(x)` in f32, cast back: `[rows, M]` → `[rows, M]`.
    fn activation(x: FloatTensor<Self>, act: GluActivation) -> FloatTensor<Self>;

    /// `x + y`: `[rows, D]` each → `[rows, D]`.
    fn residual(x: FloatTensor<Self>, y: FloatTensor<Self>) -> FloatTensor<Self>;

    /// `x + y·gate`: `x`, `y` `[rows, D]`, `gate` `[G, D]` (row `r` uses gate row
    /// `r / rows_per_batch` when `G > 1`) → `[rows, D]`.
    fn gated_residual(
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        gate: FloatTensor<Self>,
        rows_per_batch: usize,
    ) -> FloatTensor<Self>;

    /// Rotate-half RoPE: `x` `[L, S, H, D]`, `cos`/`sin` `[S, D/2]` f32 → `[L, S, H, D]`.
    fn rope(
        x: FloatTensor<Self>,
        cos: FloatTensor<Self>,
        sin: FloatTensor<Self>,
    ) -> FloatTensor<Self>;

    /// The merge gather, in place: `merged_{k,v}` `[M, KV, hd]` get rows
    /// `dst_start..dst_start + R` from `ring_{k,v}` `[Rr, KV, hd]` at `rows` `[R]`, keys rotated
    /// with `cos`/`sin` `[R, hd/2]`, and rows `zeroed` (disjoint) set to zero, in one launch.
    #[allow(clippy::too_many_arguments)]
    fn merge_gather(
        merged_k: FloatTensor<Self>,
        merged_v: FloatTensor<Self>,
        ring_k: FloatTensor<Self>,
        ring_v: FloatTensor<Self>,
        rows: IntTensor<Self>,
        cos: FloatTensor<Self>,
        sin: FloatTensor<Self>,
        dst_start: usize,
        zeroed: core::ops::Range<usize>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);

    /// [`FusedOps::merge_gather`] plus RoPE of the same rows' queries `q` `[R, H, hd]` (row `r`
    /// at `cos[r]`, `sin[r]`), in one launch → (merged K, merged V, rotated `q`).
    #[allow(clippy::too_many_arguments)]
    fn merge_gather_query(
        merged_k: FloatTensor<Self>,
        merged_v: FloatTensor<Self>,
        ring_k: FloatTensor<Self>,
        ring_v: FloatTensor<Self>,
        q: FloatTensor<Self>,
        rows: IntTensor<Self>,
        cos: FloatTensor<Self>,
        sin: FloatTensor<Self>,
        dst_start: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

    /// GEMM `x·w`: `x` `[M, K]`, `w` `[K, N]` → `[M, N]`, burn-cubecl's matmul, autotuned
    /// (`tuned`) or with cubek's default strategy.
    fn matmul(x: FloatTensor<Self>, w: FloatTensor<Self>, tuned: bool) -> FloatTensor<Self>;

    /// `x` (any rank) laid out contiguously (row-major), copied only when it is not.
    fn contiguous(x: FloatTensor<Self>) -> FloatTensor<Self>;

    /// A bool mask (any rank) laid out contiguously (row-major, rows not padded), copied only
    /// when it is not: the layout the attention kernels read in place.
    fn contiguous_mask(mask: BoolTensor<Self>) -> BoolTensor<Self>;

    /// Tensor-core GEMM `x·w`: `x` `[M, K]`, `w` `[K, N]`, both bf16 or both f16, `K` and `N`
    /// multiples of 8 (the caller checks) → `[M, N]`; f32 accumulation, one rounding at the end.
    /// `cublas`: cuBLASLt on cubecl's stream where it loads (the crate's GEMM otherwise).
    fn linear(x: FloatTensor<Self>, w: FloatTensor<Self>, cublas: bool) -> FloatTensor<Self>;

    /// [`FusedOps::linear`] plus a bias `[N]` (same dtype), added before the rounding.
    fn linear_bias(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        cublas: bool,
    ) -> FloatTensor<Self>;

    /// [`FusedOps::linear`] of a packed `[gate | up]` weight `w` `[K, 2·H]` with `act(gate)·up`
    /// in the epilogue → `[M, H]` (the roundings of the GEMM, then [`FusedOps::glu`]). The caller
    /// checks that the plan takes it (`TcGemmPlan::with_glu`).
    fn linear_glu(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        act: GluActivation,
    ) -> FloatTensor<Self>;

    /// The gated MLP `(act(x·gate)·(x·up))·down` in one launch: `x` `[M, D]`, `wgu` the packed
    /// `[gate | up]` `[D, 2·F]`, `wd` `[F, D]`, all bf16 or all f16 → `[M, D]`, bitwise the
    /// tensor-core GEMM's unfused path. The caller checks that the plan takes it
    /// (`TcMlpPlan::new`).
    fn mlp_glu(
        x: FloatTensor<Self>,
        wgu: FloatTensor<Self>,
        wd: FloatTensor<Self>,
        act: GluActivation,
    ) -> FloatTensor<Self>;

    /// Warms L2 with the first `used` of `a`, `b`, `c`, `d` (contiguous 16-bit weights a later
    /// kernel reads) and returns `a`; a hint that changes no value.
    fn prefetch_l2(
        a: FloatTensor<Self>,
        b: FloatTensor<Self>,
        c: FloatTensor<Self>,
        d: FloatTensor<Self>,
        used: usize,
    ) -> FloatTensor<Self>;

    /// Attention over every key: `q` `[B, Tq, H, hd]`, `k`/`v` `[B, Tk, KV, hd]`, scale
    /// `hd^-0.5` → `[B, Tq, H, hd]`.
    fn attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
    ) -> FloatTensor<Self>;

    /// [`FusedOps::attention`] under a mask `masked` `[B or 1, 1, Tq, Tk]` (true = masked out).
    fn attention_masked(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        masked: BoolTensor<Self>,
    ) -> FloatTensor<Self>;
}
