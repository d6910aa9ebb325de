//! The projection GEMM: [`linear`], what the models call for every `Linear`, and [`matmul`]
//! with an explicit strategy, the A/B the GEMM benchmark needs.
//!
//! On CUDA with bf16/f16 operands [`linear`] runs the tensor-core GEMM (and [`matmul`] with
//! [`GemmStrategy::TensorCore`]) (`kernels/gemm_tc.cu`:
//! mma.sync with a cp.async pipeline, split-K for the expert's few rows, the bias added before
//! the one rounding). burn's autotuned cubecl matmul measured 2.3-8.9× cuBLAS's time on our
//! projection shapes (`bench/gpu/RESULTS.md` §0b); cubek's default strategy, what burn runs
//! without its `autotune` feature, 1.5-2.5× slower again.

use burn::nn::Linear;
use burn::prelude::*;

use crate::KernelError;
use crate::error::{check_device, check_float};

/// Which GEMM runs a [`matmul`] on a CUDA tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GemmStrategy {
    /// This crate's tensor-core GEMM (bf16/f16 with `K` and `N` multiples of 8; burn's
    /// autotuned matmul otherwise).
    TensorCore,
    /// cuBLASLt on cubecl's stream (the tensor-core GEMM where it does not load, see
    /// [`crate::cublaslt_status`]).
    CublasLt,
    /// burn's autotuned matmul (what `Tensor::matmul` runs in a `cuda` build).
    Autotuned,
    /// cubek's default strategy on every shape (what burn runs without its `autotune` feature).
    Default,
}

/// `x·w`, `[M, K]·[K, N] → [M, N]`, in `x`'s dtype.
///
/// CUDA (fused kernels enabled): `strategy`.
/// Elsewhere: `x.matmul(w)` (the strategy does not apply).
///
/// # Shapes
/// - `x`: `[M, K]`; `w`: `[K, N]`
///
/// # Errors
/// Inner dimensions that differ; different dtypes or devices.
pub fn matmul(
    x: Tensor<2>,
    w: Tensor<2>,
    strategy: GemmStrategy,
) -> Result<Tensor<2>, KernelError> {
    check_float("x", &x)?;
    check_float("w", &w)?;
    check_device("w", &w, &x.device())?;
    let ([_, k], [kw, n]) = (x.dims(), w.dims());
    if k != kw {
        return Err(KernelError::Shape {
            what: "w (rows must equal x's columns)",
            expected: vec![k, n],
            got: vec![kw, n],
        });
    }
    if w.dtype() != x.dtype() {
        return Err(KernelError::DType {
            what: "w",
            expected: x.dtype(),
            got: w.dtype(),
        });
    }
    #[cfg(feature = "cuda")]
    if crate::switch::use_kernel(&x) {
        return Ok(match strategy {
            GemmStrategy::TensorCore if tensor_core_fits(&x, &w, None) => {
                crate::cube::linear(x, w, None, false)
            }
            GemmStrategy::CublasLt if tensor_core_fits(&x, &w, None) => {
                crate::cube::linear(x, w, None, true)
            }
            GemmStrategy::Default => crate::cube::matmul(x, w, false),
            _ => crate::cube::matmul(x, w, true),
        });
    }
    let _ = strategy;
    Ok(x.matmul(w))
}

/// Fewest rows [`linear`] hands to cuBLASLt by default (with [`crate::set_cublaslt`] on;
/// [`crate::set_cublaslt_min_rows`] sets another): 1, every projection, the expert's 50-51 rows
/// included. Interleaved on one H100 (2026-12-22, bench/gpu/RESULTS.md §0000000000), Pi0 N=1's
/// loop took 9.245 ms with cuBLASLt for every row against 9.454 ms with the tensor-core GEMM
/// below 65 rows (two and three runs, 1.023×); stop 20 had measured 1.02× once. The tensor-core
/// GEMM runs where cuBLASLt does not load, and takes the GLU epilogue ([`linear_glu`]).
pub const CUBLASLT_MIN_ROWS: usize = 1;

/// Most rows the GLU epilogue ([`linear_glu`]) takes even where cuBLASLt would run the
/// projection: the tensor-core GEMM's skinny tile (the expert's 50-51 rows), where one launch
/// and one `[M, 2·H]` round trip fewer paid under the earlier 65-row rule (bench/gpu/RESULTS.md
/// §0000000000); against cuBLASLt's gate/up it is 1.005× slower (§00000000000). Wider gate/ups
/// stay on cuBLASLt, which beats the tensor-core GEMM there.
pub const GLU_EPILOGUE_MAX_ROWS: usize = crate::tc_plan::TcTile::SKINNY.bm;

/// `lin.forward(x)`, the models' every projection.
///
/// CUDA (fused kernels and [`crate::set_tensor_cores`] on, bf16/f16, `K` and `N`
/// multiples of 8): cuBLASLt for [`crate::cublaslt_min_rows`] rows or more where it loads, else
/// the tensor-core GEMM, the bias fused either way, `x`'s leading dims flattened to rows.
/// Elsewhere: `lin.forward(x)`, so CPU results are bitwise burn's.
///
/// # Shapes
/// - `x`: `[..., K]` → `[..., N]` for a weight `[K, N]`
pub fn linear<const R: usize>(lin: &Linear, x: Tensor<R>) -> Tensor<R> {
    #[cfg(feature = "cuda")]
    {
        let w = lin.weight.val();
        let bias = lin.bias.as_ref().map(|b| b.val());
        if crate::switch::tensor_cores_enabled()
            && crate::switch::use_kernel(&x)
            && tensor_core_fits(&x, &w, bias.as_ref())
        {
            let dims = x.dims();
            let k = dims[R - 1];
            let rows = dims[..R - 1].iter().product::<usize>();
            let n = w.dims()[1];
            let y = crate::cube::linear(x.reshape([rows, k]), w, bias, cublaslt_takes(rows));
            let mut out = dims;
            out[R - 1] = n;
            return y.reshape(out);
        }
    }
    lin.forward(x)
}

/// `act(gate)·up` of a packed `[gate | up]` projection `lin` (`[K, 2·M]`, no bias) in one GEMM,
/// the GLU in its epilogue, where that runs: CUDA with [`crate::set_gemm_glu`] on, the
/// tensor-core GEMM (at most [`GLU_EPILOGUE_MAX_ROWS`] rows, whatever the cuBLASLt row rule, or
/// any rows below [`crate::cublaslt_min_rows`] or with cuBLASLt off), `2·M` a multiple of 16, and
/// a plan that needs no split workspace (no split, or [`crate::set_gemm_cluster_reduce`] on).
/// `None` elsewhere: the caller runs [`linear`] then [`crate::glu`], which the fused path matches
/// rounding for rounding.
///
/// # Shapes
/// - `x`: `[..., K]` → `[..., M]`
pub fn linear_glu<const R: usize>(
    lin: &Linear,
    x: &Tensor<R>,
    act: crate::GluActivation,
) -> Option<Tensor<R>> {
    #[cfg(feature = "cuda")]
    {
        let w = lin.weight.val();
        let dims = x.dims();
        let k = dims[R - 1];
        let rows = dims[..R - 1].iter().product::<usize>();
        let [_, n] = w.dims();
        let cublas = cublaslt_takes(rows) && rows > GLU_EPILOGUE_MAX_ROWS;
        if crate::switch::gemm_glu()
            && !cublas
            && lin.bias.is_none()
            && crate::switch::tensor_cores_enabled()
            && crate::switch::use_kernel(x)
            && tensor_core_fits(x, &w, None)
            && crate::cube::gemm_plan(&x.device(), [rows, n, k])
                .and_then(|p| p.with_glu(act))
                .is_some()
        {
            let y = crate::cube::linear_glu(x.clone().reshape([rows, k]), w, act);
            let mut out = dims;
            out[R - 1] = n / 2;
            return Some(y.reshape(out));
        }
    }
    let _ = (lin, x, act);
    None
}

/// `down(act(gate)·up)` of a packed `[gate | up]` projection `gate_up` (`[K, 2·H]`) and `down`
/// (`[H, K]`), no biases, in one launch (`kernels/mlp_tc.cu`), where that runs: CUDA with
/// [`crate::set_fused_mlp`] and the tensor cores on, bf16/f16, at most one skinny tile of rows
/// (the expert's 50-51 action tokens), and GEMM plans that chain
/// ([`crate::mlp_plan::TcMlpPlan::new`]). The result is bitwise the tensor-core GEMM's unfused
/// path ([`linear_glu`] with [`crate::set_gemm_glu`] on, then the down projection on the
/// tensor-core GEMM), not cuBLASLt's. `None` elsewhere: the caller runs the unfused path.
///
/// # Shapes
/// - `x`: `[..., K]` → `[..., K]`
pub fn mlp_glu<const R: usize>(
    gate_up: &Linear,
    down: &Linear,
    x: &Tensor<R>,
    act: crate::GluActivation,
) -> Option<Tensor<R>> {
    #[cfg(feature = "cuda")]
    {
        let (wgu, wd) = (gate_up.weight.val(), down.weight.val());
        let dims = x.dims();
        let k = dims[R - 1];
        let rows = dims[..R - 1].iter().product::<usize>();
        let [_, n2] = wgu.dims();
        if crate::switch::fused_mlp()
            && gate_up.bias.is_none()
            && down.bias.is_none()
            && crate::switch::tensor_cores_enabled()
            && crate::switch::use_kernel(x)
            && tensor_core_fits(x, &wgu, None)
            && wd.dims() == [n2 / 2, k]
            && wd.dtype() == x.dtype()
            && wd.device() == x.device()
            && crate::cube::mlp_plan(&x.device(), [rows, k, n2 / 2], act).is_some()
        {
            let y = crate::cube::mlp_glu(x.clone().reshape([rows, k]), wgu, wd, act);
            return Some(y.reshape(dims));
        }
    }
    let _ = (gate_up, down, x, act);
    None
}

/// `w` stored row-major: on a kernel device with fused kernels on, a contiguous copy when `w` is
/// a view, once, where later kernels would otherwise read the view strided or copy it on every
/// call (the loader's transposed checkpoint matrices; SigLIP's transposed patch grid, which
/// every in-place residual add would keep). Elsewhere `w` as it is, so CPU layouts (and bits)
/// do not change.
pub fn row_major<const R: usize>(w: Tensor<R>) -> Tensor<R> {
    #[cfg(feature = "cuda")]
    if crate::switch::use_kernel(&w) {
        return crate::cube::contiguous(w);
    }
    w
}

/// Whether cuBLASLt runs a projection of `rows` rows: switched on, and the row rule.
#[cfg(feature = "cuda")]
fn cublaslt_takes(rows: usize) -> bool {
    crate::switch::cublaslt_enabled() && rows >= crate::cublaslt_min_rows()
}

/// Whether the tensor-core GEMM takes `x·w (+ bias)`: one 16-bit dtype for all, same device,
/// matching inner dims, `K` and `N` multiples of 8 (16-byte row copies).
#[cfg(feature = "cuda")]
fn tensor_core_fits<const R: usize>(
    x: &Tensor<R>,
    w: &Tensor<2>,
    bias: Option<&Tensor<1>>,
) -> bool {
    use burn::tensor::DType;
    let dt = x.dtype();
    let [k, n] = w.dims();
    matches!(dt, DType::BF16 | DType::F16)
        && w.dtype() == dt
        && bias.is_none_or(|b| b.dtype() == dt && b.dims() == [n])
        && x.dims()[R - 1] == k
        && k > 0
        && n > 0
        && k.is_multiple_of(8)
        && n.is_multiple_of(8)
        && x.dims().iter().all(|&d| d > 0)
        && w.device() == x.device()
        && crate::cube::tensor_core_device(&x.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{bits, devices, tensor};

    #[test]
    fn the_glu_epilogue_rows_are_one_skinny_tile() {
        // The rule hands the epilogue exactly the rows one skinny tile covers: the expert's
        // 50-51, never the prefix's wide gate/ups.
        let skinny = crate::tc_plan::TcTile::SKINNY.bm;
        assert_eq!(GLU_EPILOGUE_MAX_ROWS, skinny);
        let plan =
            |m| crate::tc_plan::TcGemmPlan::new([m, 8192, 1024], 1024, 8192, false, false, 132);
        assert_eq!(plan(51).unwrap().tile, crate::tc_plan::TcTile::SKINNY);
        assert!(plan(GLU_EPILOGUE_MAX_ROWS + 1).unwrap().tile != crate::tc_plan::TcTile::SKINNY);
        assert!(
            plan(51)
                .unwrap()
                .with_glu(crate::GluActivation::GeluTanh)
                .is_some()
        );
    }

    #[test]
    fn the_fused_mlp_declines_off_cuda() {
        // Switched on, a CPU MLP of the expert's rows still takes the caller's unfused path.
        use burn::nn::LinearConfig;
        let was = crate::fused_mlp();
        crate::set_fused_mlp(true);
        for device in devices() {
            let gate_up = LinearConfig::new(16, 32).with_bias(false).init(&device);
            let down = LinearConfig::new(16, 16).with_bias(false).init(&device);
            let x = Tensor::<2>::zeros([5, 16], &device);
            assert!(mlp_glu(&gate_up, &down, &x, crate::GluActivation::GeluTanh).is_none());
        }
        crate::set_fused_mlp(was);
    }

    #[test]
    fn matmul_on_cpu_is_burns_matmul_bitwise() {
        let xv: Vec<f32> = (0..35).map(|i| (i as f32 * 0.37).sin()).collect();
        let wv: Vec<f32> = (0..21).map(|i| (i as f32 * 0.91).cos()).collect();
        for device in devices() {
            let x = tensor(&xv, [5, 7], &device);
            let w = tensor(&wv, [7, 3], &device);
            let want = bits(x.clone().matmul(w.clone()));
            for s in [
                GemmStrategy::TensorCore,
                GemmStrategy::Autotuned,
                GemmStrategy::Default,
            ] {
                assert_eq!(bits(matmul(x.clone(), w.clone(), s).unwrap()), want);
            }
        }
    }

    #[test]
    fn linear_on_cpu_is_burns_linear_bitwise() {
        use burn::nn::LinearConfig;
        use burn::tensor::DType;
        let xv: Vec<f32> = (0..2 * 5 * 16).map(|i| (i as f32 * 0.37).sin()).collect();
        for device in devices() {
            for bias in [false, true] {
                let lin = LinearConfig::new(16, 8).with_bias(bias).init(&device);
                let x = tensor(&xv, [2, 5, 16], &device);
                let y = linear(&lin, x.clone());
                assert_eq!(y.dims(), [2, 5, 8]);
                assert_eq!(bits(y), bits(lin.forward(x)));
            }
        }
        // bf16 (flex; ndarray has none): still burn's Linear, bit for bit.
        let device = Device::flex();
        let lin = LinearConfig::new(16, 8).init(&device);
        let lin = Linear {
            weight: burn::module::Param::from_tensor(lin.weight.val().cast(DType::BF16)),
            bias: lin
                .bias
                .map(|b| burn::module::Param::from_tensor(b.val().cast(DType::BF16))),
        };
        let x = tensor(&xv, [2, 5, 16], &device).cast(DType::BF16);
        let y = linear(&lin, x.clone());
        assert_eq!(y.dtype(), DType::BF16);
        assert_eq!(bits(y), bits(lin.forward(x)));
    }

    #[test]
    fn row_major_on_cpu_keeps_the_values() {
        let wv: Vec<f32> = (0..12).map(|i| i as f32).collect();
        for device in devices() {
            let w = tensor(&wv, [3, 4], &device).swap_dims(0, 1);
            let kept = row_major(w.clone());
            assert_eq!(kept.dims(), [4, 3]);
            assert_eq!(bits(kept), bits(w));
        }
    }

    #[test]
    fn matmul_rejects_mismatched_inner_dims_and_dtypes() {
        for device in devices() {
            let x = Tensor::<2>::zeros([5, 7], &device);
            let err = matmul(
                x.clone(),
                Tensor::zeros([6, 3], &device),
                GemmStrategy::Default,
            );
            assert!(matches!(err, Err(KernelError::Shape { .. })), "{err:?}");
        }
        // ndarray has no bf16: the dtype check on flex.
        let device = Device::flex();
        let x = Tensor::<2>::zeros([5, 7], &device);
        let w = Tensor::<2>::zeros([7, 3], &device).cast(burn::tensor::DType::BF16);
        let err = matmul(x, w, GemmStrategy::Default);
        assert!(matches!(err, Err(KernelError::DType { .. })), "{err:?}");
    }
}
