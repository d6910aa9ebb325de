//! The projection GEMM with an explicit cubecl strategy: the A/B the GEMM benchmark needs.
//!
//! The models call `Tensor::matmul` (burn's `Linear`), which in a `cuda` build runs burn's
//! autotuned cubecl matmul. Without burn's `autotune` feature, burn-cubecl runs cubek's default
//! strategy on every shape, which measured 4-15× slower than cuBLAS on our projection shapes
//! (`bench/gpu/RESULTS.md` §0); this crate's `cuda` feature turns autotune on. [`matmul`] runs
//! either one on purpose, so `kernel-bench` can put both side by side.

use burn::prelude::*;

use crate::KernelError;
use crate::error::{check_device, check_float};

/// Which cubecl matmul runs a [`matmul`] on a CUDA tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GemmStrategy {
    /// burn's autotuned matmul (what `Tensor::matmul` runs in a `cuda` build).
    Autotuned,
    /// cubek's default strategy on every shape (what burn runs without its `autotune` feature).
    Default,
}

/// `x·w`, `[M, K]·[K, N] → [M, N]`, in `x`'s dtype.
///
/// CUDA (fused kernels enabled): burn-cubecl's matmul with `strategy`.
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
        return Ok(crate::cube::matmul(
            x,
            w,
            strategy == GemmStrategy::Autotuned,
        ));
    }
    let _ = strategy;
    Ok(x.matmul(w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{bits, devices, tensor};

    #[test]
    fn matmul_on_cpu_is_burns_matmul_bitwise() {
        let xv: Vec<f32> = (0..35).map(|i| (i as f32 * 0.37).sin()).collect();
        let wv: Vec<f32> = (0..21).map(|i| (i as f32 * 0.91).cos()).collect();
        for device in devices() {
            let x = tensor(&xv, [5, 7], &device);
            let w = tensor(&wv, [7, 3], &device);
            let want = bits(x.clone().matmul(w.clone()));
            for s in [GemmStrategy::Autotuned, GemmStrategy::Default] {
                assert_eq!(bits(matmul(x.clone(), w.clone(), s).unwrap()), want);
            }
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
