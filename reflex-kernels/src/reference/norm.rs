//! RMSNorm references (reflex-norm's `rms.rs`, `adaptive.rs`, `stats.rs`, op for op) and
//! LayerNorm with f32 statistics.

use burn::prelude::*;
use burn::tensor::DType;
use burn::tensor::module::linear;

/// `x · 1/sqrt(mean(x²) + eps)` over the last axis in f32 (upcast, square, mean, add eps, square
/// root, reciprocal, multiply: the reference models' order); the result stays f32.
///
/// # Shapes
/// - `x`: `[..., D]` → same, dtype f32
pub fn rms_normalize_f32<const R: usize>(x: Tensor<R>, epsilon: f64) -> Tensor<R> {
    let x = x.cast(DType::F32);
    let var = x.clone().square().mean_dim(R - 1);
    x * (var + epsilon).sqrt().recip()
}

/// Gemma (`unit_offset`): `(norm_f32(x) · (1 + w_f32)).to(x.dtype)`; Llama:
/// `norm_f32(x).to(x.dtype) · w.to(x.dtype)`.
///
/// # Shapes
/// - `x`: `[..., D]`, `weight`: `[D]` → `[..., D]` in `x`'s dtype
pub fn rms_norm<const R: usize>(
    x: Tensor<R>,
    weight: Tensor<1>,
    epsilon: f64,
    unit_offset: bool,
) -> Tensor<R> {
    let dtype = x.dtype();
    let normed = rms_normalize_f32(x, epsilon);
    if unit_offset {
        let gain = (weight.cast(DType::F32) + 1.0).unsqueeze::<R>();
        (normed * gain).cast(dtype)
    } else {
        normed.cast(dtype) * weight.cast(dtype).unsqueeze::<R>()
    }
}

/// LayerNorm as PyTorch computes it on a bf16 tensor: in f32, `mean` over the last axis, the
/// biased variance of `x − mean` (a second pass: `E[x²] − mean²` cancels in f32 when the mean
/// is large against the spread), then `(x − mean) · 1/sqrt(var + eps) · gamma + beta`, cast to
/// `x`'s dtype once.
///
/// # Shapes
/// - `x`: `[..., D]`; `gamma`, `beta`: `[D]` → `[..., D]` in `x`'s dtype
pub fn layer_norm<const R: usize>(
    x: Tensor<R>,
    gamma: Tensor<1>,
    beta: Option<Tensor<1>>,
    epsilon: f64,
) -> Tensor<R> {
    let dtype = x.dtype();
    let x = x.cast(DType::F32);
    let centred = x.clone() - x.mean_dim(R - 1);
    let var = centred.clone().square().mean_dim(R - 1);
    let y = centred * (var + epsilon).sqrt().recip() * gamma.cast(DType::F32).unsqueeze::<R>();
    match beta {
        Some(b) => (y + b.cast(DType::F32).unsqueeze::<R>()).cast(dtype),
        None => y.cast(dtype),
    }
}

/// The `[cb, 1, …, 1, D]` broadcast shape of a per-batch row for an `x` of rank `R`.
pub(crate) fn batch_shape<const R: usize>(cb: usize, d: usize) -> [usize; R] {
    let mut s = [1usize; R];
    s[0] = cb;
    s[R - 1] = d;
    s
}

/// Pi0.5's modulation: `(norm_f32(x) · (1 + scale_f32) + shift_f32).to(x.dtype)`, `scale` and
/// `shift` one row per batch element (or one row for all).
///
/// # Shapes
/// - `x`: `[B, ..., D]` (rank ≥ 2); `scale`, `shift`: `[B or 1, D]` → `[B, ..., D]`
pub fn adaptive_norm<const R: usize>(
    x: Tensor<R>,
    scale: Tensor<2>,
    shift: Tensor<2>,
    epsilon: f64,
) -> Tensor<R> {
    let dtype = x.dtype();
    let [cb, d] = scale.dims();
    let bshape = batch_shape::<R>(cb, d);
    let scale = scale.cast(DType::F32).reshape(bshape);
    let shift = shift.cast(DType::F32).reshape(bshape);
    let normed = rms_normalize_f32(x, epsilon);
    (normed * (scale + 1.0) + shift).cast(dtype)
}

/// FusedAdaLN: the modulation `dense(cond) → (scale, shift, gate)` and [`adaptive_norm`] in one
/// call; returns `(out, gate)` with the gate in `x`'s dtype, shaped `[B or 1, 1, …, 1, D]`.
///
/// `dense` runs in its weight's dtype (`cond` is cast to it), as reflex-norm's
/// `AdaptiveRmsNorm` does.
///
/// # Shapes
/// - `x`: `[B, ..., D]`; `cond`: `[B or 1, C]`; `weight`: `[C, 3·D]` (burn layout);
///   `bias`: `[3·D]`
pub fn fused_adaptive_norm<const R: usize>(
    x: Tensor<R>,
    cond: Tensor<2>,
    weight: Tensor<2>,
    bias: Option<Tensor<1>>,
    epsilon: f64,
) -> (Tensor<R>, Tensor<R>) {
    let dtype = x.dtype();
    let cond = cond.cast(weight.dtype());
    let (scale, shift, gate) = split_modulation::<R>(modulation(cond, weight, bias), dtype);
    (adaptive_norm(x, scale, shift, epsilon), gate)
}

/// The modulation `cond·W + b` (`cond` already in the weight's dtype), burn's `linear` op.
pub fn modulation(cond: Tensor<2>, weight: Tensor<2>, bias: Option<Tensor<1>>) -> Tensor<2> {
    linear(cond, weight, bias)
}

/// The modulation `m` `[B or 1, 3·D]` as `(scale, shift, gate)`: scale and shift `[B or 1, D]`
/// views, the gate shaped `[B or 1, 1, …, 1, D]` (rank `R`) in `dtype`.
pub(crate) fn split_modulation<const R: usize>(
    m: Tensor<2>,
    dtype: DType,
) -> (Tensor<2>, Tensor<2>, Tensor<R>) {
    let [cb, d3] = m.dims();
    let d = d3 / 3;
    let scale = m.clone().narrow(1, 0, d);
    let shift = m.clone().narrow(1, d, d);
    let gate = m
        .narrow(1, 2 * d, d)
        .reshape(batch_shape::<R>(cb, d))
        .cast(dtype);
    (scale, shift, gate)
}
