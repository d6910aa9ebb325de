//! Where a call runs: the fused kernel or the reference.

use core::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use burn::prelude::*;
#[cfg(feature = "cuda")]
use burn::tensor::DType;

static FUSED: AtomicBool = AtomicBool::new(true);
static POISON: AtomicBool = AtomicBool::new(false);
static TENSOR_CORES: AtomicBool = AtomicBool::new(true);
static CUBLASLT: AtomicBool = AtomicBool::new(true);
static ATTN_CTAS_PER_SM: AtomicUsize = AtomicUsize::new(crate::tc_plan::ATTN_CTAS_PER_SM);
static CUBLASLT_MIN_ROWS: AtomicUsize = AtomicUsize::new(crate::CUBLASLT_MIN_ROWS);
static ATTN_PART16: AtomicBool = AtomicBool::new(true);
static ATTN_CHAINS4: AtomicBool = AtomicBool::new(false);
static ATTN_COMBINE_LANES: AtomicBool = AtomicBool::new(true);
static ATTN_KV_PREFETCH: AtomicBool = AtomicBool::new(false);
static ATTN_MASK_LOOKAHEAD: AtomicBool = AtomicBool::new(true);
static ATTN_KV_EARLY: AtomicBool = AtomicBool::new(false);
static ATTN_HEAD_SPLIT: AtomicBool = AtomicBool::new(false);
static ATTN_DOUBLE_BUFFER: AtomicBool = AtomicBool::new(true);
static ATTN_MIN_KEYS: AtomicUsize = AtomicUsize::new(crate::tc_plan::ATTN_MIN_KEYS_PER_SPLIT);
static GEMM_CLUSTER: AtomicBool = AtomicBool::new(false);
static GEMM_GLU: AtomicBool = AtomicBool::new(false);
static GEMM_CTAS_PER_SM: AtomicUsize = AtomicUsize::new(1);
static FUSED_MLP: AtomicBool = AtomicBool::new(false);
static MLP_PREFETCH: AtomicUsize = AtomicUsize::new(crate::mlp_plan::MlpPrefetch::DEFAULT.code());
static MLP_CTAS_PER_SM: AtomicUsize = AtomicUsize::new(crate::mlp_plan::MLP_CTAS_PER_SM);

/// Turns the fused kernels on or off for the whole process (on by default). Off, every function
/// runs its [`reference`](crate::reference) on every device: an A/B switch for model-level
/// comparisons and benchmarks. CPU backends always run the reference.
pub fn set_fused(enabled: bool) {
    FUSED.store(enabled, Ordering::Relaxed);
}

/// Whether the fused kernels are enabled (see [`set_fused`]).
pub fn fused_enabled() -> bool {
    FUSED.load(Ordering::Relaxed)
}

/// Whether the hand-written tensor-core kernels run on CUDA in bf16/f16 (on by default; with
/// fused kernels off they never do): [`crate::linear`]'s GEMM and [`crate::dynamic_attention`]'s
/// mma kernel. Off, projections run burn's `Linear` (burn's autotuned matmul) and attention the
/// FFMA flash-decoding kernel (head dims that are multiples of 32; the reference otherwise, e.g.
/// SigLIP's 72): the end-to-end A/B of both.
pub fn set_tensor_cores(enabled: bool) {
    TENSOR_CORES.store(enabled, Ordering::Relaxed);
}

/// Whether the tensor-core kernels may run (see [`set_tensor_cores`]).
pub fn tensor_cores_enabled() -> bool {
    TENSOR_CORES.load(Ordering::Relaxed)
}

/// Whether [`crate::linear`] may run cuBLASLt on CUDA (on by default; only with the tensor-core
/// kernels on, see [`set_tensor_cores`]). On, a bf16/f16 projection runs cuBLASLt on cubecl's
/// stream when the library and CUPTI load, and this crate's tensor-core GEMM otherwise
/// ([`crate::cublaslt_status`] says which and why). Off, always the tensor-core GEMM: the A/B.
pub fn set_cublaslt(enabled: bool) {
    CUBLASLT.store(enabled, Ordering::Relaxed);
}

/// Whether cuBLASLt may run (see [`set_cublaslt`]).
pub fn cublaslt_enabled() -> bool {
    CUBLASLT.load(Ordering::Relaxed)
}

/// Sets the fewest rows [`crate::linear`] hands to cuBLASLt (default
/// [`CUBLASLT_MIN_ROWS`](crate::CUBLASLT_MIN_ROWS)); 0 is taken as 1, i.e. every projection. An
/// A/B knob (`reflex bench --cublaslt-min-rows`).
pub fn set_cublaslt_min_rows(rows: usize) {
    CUBLASLT_MIN_ROWS.store(rows.max(1), Ordering::Relaxed);
}

/// The fewest rows that run cuBLASLt (see [`set_cublaslt_min_rows`]).
pub fn cublaslt_min_rows() -> usize {
    CUBLASLT_MIN_ROWS.load(Ordering::Relaxed)
}

/// Sets how many tensor-core attention CTAs the split planner counts as resident per
/// multiprocessor (default [`ATTN_CTAS_PER_SM`](crate::tc_plan::ATTN_CTAS_PER_SM), what the
/// kernel's registers allow); 0 is taken as 1. An A/B knob for the planner (`reflex bench
/// --attn-ctas-per-sm`): the results do not depend on it beyond f32 summation order.
pub fn set_attention_ctas_per_sm(ctas: usize) {
    ATTN_CTAS_PER_SM.store(ctas.max(1), Ordering::Relaxed);
}

/// The attention planner's resident CTAs per multiprocessor (see [`set_attention_ctas_per_sm`]).
pub fn attention_ctas_per_sm() -> usize {
    ATTN_CTAS_PER_SM.load(Ordering::Relaxed)
}

/// Sets the fewest keys one tensor-core attention split takes (default
/// [`ATTN_MIN_KEYS_PER_SPLIT`](crate::tc_plan::ATTN_MIN_KEYS_PER_SPLIT)); 0 is taken as 1. An A/B
/// knob for the planner (`reflex bench --attn-min-keys`), like [`set_attention_ctas_per_sm`].
pub fn set_attention_min_keys(keys: usize) {
    ATTN_MIN_KEYS.store(keys.max(1), Ordering::Relaxed);
}

/// The attention planner's fewest keys per split (see [`set_attention_min_keys`]).
pub fn attention_min_keys() -> usize {
    ATTN_MIN_KEYS.load(Ordering::Relaxed)
}

/// Whether the tensor-core attention stores its split partials normalised in the operand type
/// (bf16/f16) instead of f32, halving what the combine reads and the splits write (on by
/// default). Each split's output is then rounded to the operand type once before the combine
/// weighs it. An A/B knob (`reflex bench --attn-partials f32` turns it off).
pub fn set_attention_partials_16bit(enabled: bool) {
    ATTN_PART16.store(enabled, Ordering::Relaxed);
}

/// Whether the attention partials are 16-bit (see [`set_attention_partials_16bit`]).
pub fn attention_partials_16bit() -> bool {
    ATTN_PART16.load(Ordering::Relaxed)
}

/// Whether the tensor-core attention accumulates each tile's scores in four independent mma
/// chains instead of two (off by default; more registers, less waiting on mma latency: 0.1-0.3%
/// faster loops at Pi0 N=1 and N=10, H100, 2026-12-22). An A/B knob (`reflex bench
/// --attn-s-chains4`); the scores' f32 sum order changes with it.
pub fn set_attention_s_chains4(enabled: bool) {
    ATTN_CHAINS4.store(enabled, Ordering::Relaxed);
}

/// Whether the attention's scores run in four mma chains (see [`set_attention_s_chains4`]).
pub fn attention_s_chains4() -> bool {
    ATTN_CHAINS4.load(Ordering::Relaxed)
}

/// Whether the tensor-core attention's combine spreads each output's key splits over several
/// adjacent lanes (up to 8, each summing at least 4 splits, then a shuffle butterfly; from 16
/// splits: [`TcAttentionPlan::with_combine_lanes`](crate::tc_plan::TcAttentionPlan::with_combine_lanes))
/// rather than one thread walking every split. On by default: Pi0 N=10's loop (36 splits over
/// 8 lanes) was 1.023× faster with it (H100, 2026-12-22); N=1's 8 splits keep one lane either
/// way. The f32 sum order changes with it. An A/B knob (`reflex bench --attn-combine single`).
pub fn set_attention_combine_lanes(enabled: bool) {
    ATTN_COMBINE_LANES.store(enabled, Ordering::Relaxed);
}

/// Whether the combine spreads splits over lanes (see [`set_attention_combine_lanes`]).
pub fn attention_combine_lanes() -> bool {
    ATTN_COMBINE_LANES.load(Ordering::Relaxed)
}

/// Whether each tensor-core attention CTA first asks L2 for its share of its key split's K and V
/// past the first tile (`prefetch.global.L2`, one line per thread; the split's row-block CTAs
/// share the lines), so that the tiles' copies, each issued one tile ahead, wait on L2 rather
/// than HBM. Off by default: Pi0 N=10's loop was 1.018× slower with it (H100, 2026-12-22). The
/// bits do not change. An A/B knob (`reflex bench --attn-kv-prefetch on`).
pub fn set_attention_kv_prefetch(enabled: bool) {
    ATTN_KV_PREFETCH.store(enabled, Ordering::Relaxed);
}

/// Whether the attention prefetches its K and V into L2 (see [`set_attention_kv_prefetch`]).
pub fn attention_kv_prefetch() -> bool {
    ATTN_KV_PREFETCH.load(Ordering::Relaxed)
}

/// Whether the tensor-core attention loads each tile's mask bytes during the tile before
/// (kept in registers), instead of at the tile's start, where only S hides their latency. On by
/// default: Pi0's loop was 1.024× faster with it at N=10 and 1.014× at N=1 (H100, 2026-12-22).
/// The bits do not change. An A/B knob (`reflex bench --attn-mask-lookahead off`).
pub fn set_attention_mask_lookahead(enabled: bool) {
    ATTN_MASK_LOOKAHEAD.store(enabled, Ordering::Relaxed);
}

/// Whether the attention loads its mask a tile ahead (see [`set_attention_mask_lookahead`]).
pub fn attention_mask_lookahead() -> bool {
    ATTN_MASK_LOOKAHEAD.load(Ordering::Relaxed)
}

/// Whether the double-buffered attention issues each next tile's K/V copies right after the
/// tile's barrier, before S, so that they are in flight through the whole tile's work and not
/// only its softmax and P·V. Off by default: Pi0's loop was 1.041× slower with it at N=10 and
/// 1.006× at N=1 (H100, 2026-12-22). The bits do not change. With the mask lookahead off as well
/// it spills registers (NVRTC 12.9: 92 bytes). An A/B knob (`reflex bench --attn-kv-early on`).
pub fn set_attention_kv_early(enabled: bool) {
    ATTN_KV_EARLY.store(enabled, Ordering::Relaxed);
}

/// Whether the attention issues its next tile's copies before S (see
/// [`set_attention_kv_early`]).
pub fn attention_kv_early() -> bool {
    ATTN_KV_EARLY.load(Ordering::Relaxed)
}

/// Whether the tensor-core attention runs its double-buffered kernel (half of Q in registers, two
/// K/V slots, one barrier per tile) where the head dim pads to 128 or more (on by default; off,
/// the single-buffered kernel). The arithmetic per tile is the same. An A/B knob (`reflex bench
/// --attn-buffering single` turns it off).
pub fn set_attention_double_buffer(enabled: bool) {
    ATTN_DOUBLE_BUFFER.store(enabled, Ordering::Relaxed);
}

/// Whether the attention runs double-buffered (see [`set_attention_double_buffer`]).
pub fn attention_double_buffer() -> bool {
    ATTN_DOUBLE_BUFFER.load(Ordering::Relaxed)
}

/// Whether the tensor-core GEMM sums its K splits inside one thread-block cluster (sm_90;
/// distributed shared memory, no f32 workspace, no reduce kernel) instead of with a second
/// kernel (off by default). The sum runs in the same split order, so the bits do not change.
/// An A/B knob (`reflex bench --gemm-reduce cluster`). With [`set_gemm_glu`] it made Pi0's loop
/// 1.01× slower on an H100 (bench/gpu/RESULTS.md, 2026-12-14), so it stays off.
pub fn set_gemm_cluster_reduce(enabled: bool) {
    GEMM_CLUSTER.store(enabled, Ordering::Relaxed);
}

/// Whether the GEMM's splits sum in a cluster (see [`set_gemm_cluster_reduce`]).
pub fn gemm_cluster_reduce() -> bool {
    GEMM_CLUSTER.load(Ordering::Relaxed)
}

/// Whether a packed gate/up projection on the tensor-core GEMM writes `act(gate)·up` from its
/// epilogue instead of both halves for a separate GLU kernel (off by default; the roundings are
/// the two kernels'). Only where the GEMM needs no split workspace: no split, or
/// [`set_gemm_cluster_reduce`] on. On, skinny gate/ups ([`crate::GLU_EPILOGUE_MAX_ROWS`] rows)
/// take the tensor-core GEMM even where cuBLASLt would run them. An A/B knob (`reflex bench
/// --gemm-glu`): under the earlier 65-row cuBLASLt rule it made Pi0 N=1's loop 1.019× faster
/// (H100, 2026-12-22), cuBLASLt for every row 1.023×; together (the skinny gate/up off cuBLASLt
/// for the epilogue) 1.005× slower than cuBLASLt alone.
pub fn set_gemm_glu(enabled: bool) {
    GEMM_GLU.store(enabled, Ordering::Relaxed);
}

/// Whether the gate/up GEMM fuses the GLU (see [`set_gemm_glu`]).
pub fn gemm_glu() -> bool {
    GEMM_GLU.load(Ordering::Relaxed)
}

/// Sets how many GEMM CTAs per multiprocessor the tensor-core GEMM's split planner aims at
/// (default 1; 0 is taken as 1): more splits keep more weight bytes in flight for the expert's
/// few rows, for more partials to sum. An A/B knob (`reflex bench --gemm-ctas-per-sm`); the
/// results change only in f32 summation order. With the reduce kernel, 2 and 4 made Pi0 N=1's
/// loop 1.025× and 1.048× slower (H100, 2026-12-22, the expert on the tensor-core GEMM).
pub fn set_gemm_ctas_per_sm(ctas: usize) {
    GEMM_CTAS_PER_SM.store(ctas.max(1), Ordering::Relaxed);
}

/// The GEMM planner's CTAs per multiprocessor (see [`set_gemm_ctas_per_sm`]).
pub fn gemm_ctas_per_sm() -> usize {
    GEMM_CTAS_PER_SM.load(Ordering::Relaxed)
}

/// The tensor-core GEMM's plan as the GEMM switches set it: splits for `sms` multiprocessors
/// times [`gemm_ctas_per_sm`], summed in a cluster per [`gemm_cluster_reduce`]. `None` where
/// the kernel cannot take the problem ([`TcGemmPlan::new`](crate::tc_plan::TcGemmPlan::new)).
#[cfg(feature = "cuda")]
pub(crate) fn gemm_plan(
    mnk: [usize; 3],
    lda: usize,
    ldb: usize,
    has_bias: bool,
    f16: bool,
    sms: usize,
) -> Option<crate::tc_plan::TcGemmPlan> {
    crate::tc_plan::TcGemmPlan::new(mnk, lda, ldb, has_bias, f16, sms * gemm_ctas_per_sm())
        .map(|p| p.with_cluster(gemm_cluster_reduce()))
}

/// Runs each row block of the double-buffered attention as two CTAs, each with every score but
/// half of V's columns and of the output (off by default: built on 2026-12-22 after ncu showed
/// the loop's attention latency-bound, one eligible warp per scheduler or fewer, and not yet
/// measured on a GPU). Half the accumulators per thread, twice the CTAs; the planner halves the
/// key splits to keep one wave. The same bits as one CTA per row block under the same splits
/// (kernel-selftest). An A/B switch (`reflex bench --attn-head-split`).
pub fn set_attention_head_split(enabled: bool) {
    ATTN_HEAD_SPLIT.store(enabled, Ordering::Relaxed);
}

/// Whether the attention splits V's columns over two CTAs (see [`set_attention_head_split`]).
pub fn attention_head_split() -> bool {
    ATTN_HEAD_SPLIT.load(Ordering::Relaxed)
}

/// Turns the fused gated MLP on or off (off by default: Pi0 N=1's loop measured 1.141× slower
/// with it, 10.40 vs 9.12 ms, interleaved on one H100, 2026-12-22; its best knobs, the
/// defaults, and the others in [`MlpPrefetch`](crate::mlp_plan::MlpPrefetch)): with it on, an MLP of
/// at most one skinny tile of rows (the expert's 50-51 action tokens) whose two GEMM plans chain
/// ([`TcMlpPlan::new`](crate::mlp_plan::TcMlpPlan::new)) runs gate/up, the GLU, the down GEMM
/// and its split sum in one launch (`kernels/mlp_tc.cu`), bitwise the tensor-core GEMM's
/// unfused path. An A/B switch (`reflex bench --fused-mlp`).
pub fn set_fused_mlp(enabled: bool) {
    FUSED_MLP.store(enabled, Ordering::Relaxed);
}

/// Whether the fused gated MLP runs where it fits (see [`set_fused_mlp`]).
pub fn fused_mlp() -> bool {
    FUSED_MLP.load(Ordering::Relaxed)
}

/// How the fused MLP asks L2 for its weights (default
/// [`MlpPrefetch::Down`](crate::mlp_plan::MlpPrefetch)); a hint, the same bits in every mode. An
/// A/B knob (`reflex bench --mlp-prefetch`).
pub fn set_mlp_prefetch(mode: crate::mlp_plan::MlpPrefetch) {
    MLP_PREFETCH.store(mode.code(), Ordering::Relaxed);
}

/// How fused-MLP units ask L2 for their weights (see [`set_mlp_prefetch`]).
pub fn mlp_prefetch() -> crate::mlp_plan::MlpPrefetch {
    crate::mlp_plan::MlpPrefetch::from_code(MLP_PREFETCH.load(Ordering::Relaxed))
}

/// Sets the fused MLP's CTAs per multiprocessor (default
/// [`MLP_CTAS_PER_SM`](crate::mlp_plan::MLP_CTAS_PER_SM); 0 is taken as 1). The same bits at any
/// count: it only decides how many units run at once. An A/B knob (`reflex bench
/// --mlp-ctas-per-sm`).
pub fn set_mlp_ctas_per_sm(ctas: usize) {
    MLP_CTAS_PER_SM.store(ctas.max(1), Ordering::Relaxed);
}

/// The fused MLP's CTAs per multiprocessor (see [`set_mlp_ctas_per_sm`]).
pub fn mlp_ctas_per_sm() -> usize {
    MLP_CTAS_PER_SM.load(Ordering::Relaxed)
}

/// The fused MLP's plan as the switches set it: the gate/up and down plans of [`gemm_plan`]
/// (their splits, so the bits are those of the unfused tensor-core path), over `sms` ×
/// [`mlp_ctas_per_sm`] CTAs, with [`mlp_prefetch`]. `None` where the kernel cannot take it.
#[cfg(feature = "cuda")]
pub(crate) fn mlp_plan(
    [m, d, f]: [usize; 3],
    ldx: usize,
    f16: bool,
    act: crate::GluActivation,
    sms: usize,
) -> Option<crate::mlp_plan::TcMlpPlan> {
    let gate_up = gemm_plan([m, 2 * f, d], ldx, 2 * f, false, f16, sms)?;
    let down = gemm_plan([m, d, f], f, d, false, f16, sms)?;
    crate::mlp_plan::TcMlpPlan::new(&gate_up, &down, act, sms * mlp_ctas_per_sm())
        .map(|p| p.with_prefetch(mlp_prefetch()))
}

/// Self-test aid: while on, every output a kernel allocates is filled with NaN before the
/// kernel runs (one extra fill per output), so an element the kernel does not write fails the
/// comparison. Off by default; the merge gather writes into the caller's buffer, which the
/// caller poisons itself.
pub fn poison_outputs(enabled: bool) {
    POISON.store(enabled, Ordering::Relaxed);
}

#[cfg(feature = "cuda")]
pub(crate) fn poisoning() -> bool {
    POISON.load(Ordering::Relaxed)
}

/// Whether `device` is a cubecl device that this build has kernels for.
pub fn is_kernel_device(device: &Device) -> bool {
    #[cfg(feature = "cuda")]
    {
        matches!(device.as_dispatch(), burn::backend::DispatchDevice::Cube(_))
    }
    #[cfg(not(feature = "cuda"))]
    {
        let _ = device;
        false
    }
}

/// Float dtypes the kernels read and write (f64 is not a cubecl CUDA type).
#[cfg(feature = "cuda")]
pub(crate) fn kernel_dtype(dtype: DType) -> bool {
    matches!(dtype, DType::F32 | DType::BF16 | DType::F16)
}

/// Whether a call on `x` should take the fused kernel: enabled, a kernel device, a kernel dtype.
#[cfg(feature = "cuda")]
pub(crate) fn use_kernel<const R: usize, K: burn::tensor::kind::Basic>(x: &Tensor<R, K>) -> bool {
    fused_enabled() && kernel_dtype(x.dtype()) && is_kernel_device(&x.device())
}
