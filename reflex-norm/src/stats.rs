//! The f32 RMS statistics every norm in this crate shares.

use burn::prelude::*;
use burn::tensor::DType;

/// `x · 1/sqrt(mean(x²) + eps)` over the last axis, computed in f32 whatever `x`'s dtype; the
/// result stays in f32 so callers apply their modulation in f32 before the final cast.
///
/// This is the reference models' order of operations (LeRobot's `PiGemmaRMSNorm._norm` and
/// transformers' Gemma/Llama norms): upcast, square, mean, add eps, reciprocal square root,
/// multiply. PyTorch's CPU `rsqrt` is `1 / sqrt(v)`, which is what `sqrt().recip()` computes, so
/// the f32 values agree with the reference up to the summation order of the mean.
///
/// # Shapes
/// - `x`: `[..., D]` (rank ≥ 1)
/// - output: same as `x`, dtype f32
pub fn rms_normalize_f32<const R: usize>(x: Tensor<R>, epsilon: f64) -> Tensor<R> {
    rms_normalize_in_dtype(x.cast(DType::F32), epsilon)
}

/// `x · 1/sqrt(mean(x²) + eps)` over the last axis in `x`'s own dtype: the op order every norm
/// here shares ([`rms_normalize_f32`] runs it after the f32 cast, the study's norms without).
pub(crate) fn rms_normalize_in_dtype<const R: usize>(x: Tensor<R>, epsilon: f64) -> Tensor<R> {
    let var = x.clone().square().mean_dim(R - 1);
    x * (var + epsilon).sqrt().recip()
}

/// The `[cb, 1, …, 1, D]` broadcast shape of a per-batch modulation row for an `x` of rank `R`.
pub(crate) fn batch_shape<const R: usize>(cb: usize, d: usize) -> [usize; R] {
    let mut s = [1usize; R];
    s[0] = cb;
    s[R - 1] = d;
    s
}

/// Checks that `x` has rank ≥ 1 and last axis `d_model`.
pub(crate) fn check_last_dim<const R: usize>(
    what: &'static str,
    x: &Tensor<R>,
    d_model: usize,
) -> Result<(), crate::NormError> {
    let dims = x.dims();
    if R == 0 || dims[R - 1] != d_model {
        let mut expected = vec![0; R.max(1)];
        expected[R.max(1) - 1] = d_model;
        return Err(crate::NormError::Shape {
            what,
            expected,
            got: dims.to_vec(),
        });
    }
    Ok(())
}
