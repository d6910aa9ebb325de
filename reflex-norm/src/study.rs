//! Activation-dtype ("bf16") statistics: the plain norm of the stability study.
//!
//! **For studies only: loses precision.** Every other item of this crate computes its
//! statistics in f32 whatever the activation dtype; the functions here deliberately do not. They
//! compute `mean(x²)`, the reciprocal square root and every product in `x`'s own dtype (bf16
//! when the model is bf16), with no f32 cast, so that the BF16 long-horizon stability study
//! (`examples/stability.rs`, and `reflex-models`' `examples/stability_expert.rs` on the real
//! expert through `NormStatistics::ActivationDtype`) can compare a plain bf16 norm with the
//! f32-statistics one on the same weights. In f32 they agree with the f32-statistics norms up
//! to rounding (the op order is the same: square, mean, add eps, square root, reciprocal,
//! multiply).
//!
//! The backend still decides how a reduction accumulates: burn-flex's bf16 `mean_dim`
//! accumulates in f32 and rounds only the result (as PyTorch does), so what is lost here is the
//! rounding of `x²`, of the mean, of the reciprocal square root and of each product to 8 bits.

use burn::prelude::*;
use burn::tensor::module::linear;

use crate::stats::{batch_shape, rms_normalize_in_dtype};

/// `x · 1/sqrt(mean(x²) + eps)` over the last axis, every op in `x`'s dtype.
///
/// For studies only: loses precision; use
/// [`crate::rms_normalize_f32`] otherwise.
///
/// # Shapes
/// - `x`: `[..., D]` (rank ≥ 1) → same, same dtype
pub fn rms_normalize_activation_dtype<const R: usize>(x: Tensor<R>, epsilon: f64) -> Tensor<R> {
    rms_normalize_in_dtype(x, epsilon)
}

/// Gemma (`unit_offset`): `x · rsqrt(mean(x²) + eps) · (1 + w)`; Llama: `… · w`; every op in
/// `x`'s dtype (`w` is cast to it first, then `1 +` in that dtype).
///
/// For studies only: loses precision; the models' path is
/// [`crate::RmsNorm`] (f32 statistics and gain, one cast at the end).
///
/// # Shapes
/// - `x`: `[..., D]`, `weight`: `[D]` → `[..., D]` in `x`'s dtype
pub fn rms_norm_activation_dtype<const R: usize>(
    x: Tensor<R>,
    weight: Tensor<1>,
    epsilon: f64,
    unit_offset: bool,
) -> Tensor<R> {
    let dtype = x.dtype();
    let w = weight.cast(dtype);
    let gain = if unit_offset { w + 1.0 } else { w };
    rms_normalize_activation_dtype(x, epsilon) * gain.unsqueeze::<R>()
}

/// Pi0.5's modulation `norm(x)·(1 + scale) + shift` with every op in `x`'s dtype (`scale` and
/// `shift` cast to it), one `scale`/`shift` row per batch element (or one row for all).
///
/// For studies only: loses precision; the models' path is
/// [`crate::AdaptiveRmsNorm`] (normalisation and modulation in f32, one cast at the end).
///
/// # Shapes
/// - `x`: `[B, ..., D]` (rank ≥ 2); `scale`, `shift`: `[B or 1, D]` → `[B, ..., D]`
pub fn adaptive_norm_activation_dtype<const R: usize>(
    x: Tensor<R>,
    scale: Tensor<2>,
    shift: Tensor<2>,
    epsilon: f64,
) -> Tensor<R> {
    let dtype = x.dtype();
    let [cb, d] = scale.dims();
    let bshape = batch_shape::<R>(cb, d);
    let scale = scale.cast(dtype).reshape(bshape);
    let shift = shift.cast(dtype).reshape(bshape);
    rms_normalize_activation_dtype(x, epsilon) * (scale + 1.0) + shift
}

/// The whole adaptive norm with activation-dtype statistics: the modulation
/// `(scale, shift, gate) = dense(cond)` in the dense weight's dtype (`cond` cast to it), as
/// [`crate::AdaptiveRmsNorm`] and `reflex_kernels::fused_adaptive_norm` compute it, then
/// [`adaptive_norm_activation_dtype`]; returns `(out, gate)`, the gate cast to `x`'s dtype and
/// shaped `[B or 1, 1, …, 1, D]` exactly as the f32 path returns it.
///
/// For studies only: loses precision.
///
/// # Shapes
/// - `x`: `[B, ..., D]` (rank ≥ 2); `cond`: `[B or 1, C]`; `weight`: `[C, 3·D]` (burn's
///   `Linear` layout); `bias`: `[3·D]`
pub fn fused_adaptive_norm_activation_dtype<const R: usize>(
    x: Tensor<R>,
    cond: Tensor<2>,
    weight: Tensor<2>,
    bias: Option<Tensor<1>>,
    epsilon: f64,
) -> (Tensor<R>, Tensor<R>) {
    let dtype = x.dtype();
    let cond = cond.cast(weight.dtype());
    let m = linear(cond, weight, bias);
    let [cb, d3] = m.dims();
    let d = d3 / 3;
    let scale = m.clone().narrow(1, 0, d);
    let shift = m.clone().narrow(1, d, d);
    let gate = m
        .narrow(1, 2 * d, d)
        .reshape(batch_shape::<R>(cb, d))
        .cast(dtype);
    (
        adaptive_norm_activation_dtype(x, scale, shift, epsilon),
        gate,
    )
}

#[cfg(test)]
mod tests {
    use burn::tensor::{DType, TensorData};

    use super::*;
    use crate::test_util::{devices, host, normals, rel_err, rms_rows_f64, tensor};
    use crate::{AdaptiveRmsNorm, RmsNorm};

    fn bf16(v: &[f32], shape: [usize; 2], device: &Device) -> Tensor<2> {
        let t: Tensor<2> =
            Tensor::from_data(TensorData::new(v.to_vec(), shape), (device, DType::F32));
        t.cast(DType::BF16)
    }

    #[test]
    fn f32_activation_dtype_equals_f32_statistics() {
        let (rows, d) = (6, 48);
        let x = normals(11, rows * d, 3.0);
        let w = normals(12, d, 0.2);
        for device in devices() {
            for unit_offset in [true, false] {
                let xt = tensor(x.clone(), [rows, d], &device);
                let wt = tensor(w.clone(), [d], &device);
                let f32_stats = RmsNorm::from_weight(wt.clone(), 1e-6, unit_offset)
                    .unwrap()
                    .forward(xt.clone());
                let act = rms_norm_activation_dtype(xt, wt, 1e-6, unit_offset);
                let e = rel_err(&host(act), &host(f32_stats));
                assert!(e < 1e-6, "unit_offset={unit_offset}: rel {e}");
            }
        }
    }

    #[test]
    fn f32_adaptive_activation_dtype_equals_f32_statistics() {
        let (rows, d, c) = (5, 24, 16);
        let device = Device::flex();
        let x = tensor(normals(21, rows * d, 2.0), [rows, d], &device);
        let cond = tensor(normals(22, c, 1.0), [1, c], &device);
        let w_pt = tensor(normals(23, 3 * d * c, 0.1), [3 * d, c], &device);
        let b = tensor(normals(24, 3 * d, 0.1), [3 * d], &device);
        let norm = AdaptiveRmsNorm::from_dense(w_pt, b, 1e-6).unwrap();
        let (y32, g32) = norm.forward(x.clone(), cond.clone());
        let bias = norm.dense.bias.as_ref().map(|b| b.val());
        let (y, g) =
            fused_adaptive_norm_activation_dtype(x, cond, norm.dense.weight.val(), bias, 1e-6);
        let e = rel_err(&host(y), &host(y32));
        assert!(e < 1e-6, "rel {e}");
        assert_eq!(host(g), host(g32), "the gate is the f32 path's");
    }

    /// Values around ±300 (x² ≈ 9e4, rounded to 8 bits in bf16): f32 statistics stay within
    /// bf16's one final rounding of the f64 reference, bf16 statistics round five times more and
    /// differ from them.
    #[test]
    fn bf16_statistics_lose_precision_at_large_magnitude() {
        let (rows, d) = (8, 256);
        let device = Device::flex();
        let x: Vec<f32> = normals(31, rows * d, 40.0)
            .iter()
            .enumerate()
            .map(|(i, v)| if i % 2 == 0 { 300.0 + v } else { -300.0 + v })
            .collect();
        let w = normals(32, d, 0.2);
        // The f64 reference on the values the bf16 tensors hold.
        let x64 = host(bf16(&x, [rows, d], &device));
        let w64 = host(bf16(&w, [1, d], &device));
        let want: Vec<f64> = rms_rows_f64(&x64, d, 1e-6)
            .iter()
            .enumerate()
            .map(|(i, v)| v * (1.0 + w64[i % d]))
            .collect();
        let xt = bf16(&x, [rows, d], &device);
        let wt = bf16(&w, [1, d], &device).reshape([d]);
        let f32_stats = host(
            RmsNorm::from_weight(wt.clone(), 1e-6, true)
                .unwrap()
                .forward(xt.clone()),
        );
        let act = host(rms_norm_activation_dtype(xt, wt, 1e-6, true));
        let (e32, e16) = (rel_err(&f32_stats, &want), rel_err(&act, &want));
        // One bf16 rounding of the output: 2^-9 relative, of the row's max at worst.
        assert!(e32 <= 2f64.powi(-8), "f32 statistics vs f64: {e32}");
        let differing = act.iter().zip(&f32_stats).filter(|(a, b)| a != b).count();
        assert!(
            differing > rows * d / 10,
            "bf16 statistics should differ from f32 statistics: {differing} of {}",
            rows * d
        );
        assert!(e16 > e32, "bf16 statistics {e16} vs f32 statistics {e32}");
    }
}
