//! Gated-MLP activations (reflex-models' `nn/activation.rs`, op for op): evaluated in f32, cast
//! back once, then multiplied by the up projection in the activation dtype.

use burn::prelude::*;
use burn::tensor::DType;

use crate::GluActivation;

/// `sqrt(2/π)`.
pub(crate) const SQRT_2_OVER_PI: f64 = 0.797_884_560_802_865_4;

/// tanh GELU `0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³)))` in f32, cast back.
pub fn gelu_tanh<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let dtype = x.dtype();
    let x = x.cast(DType::F32);
    let cube = x.clone() * x.clone() * x.clone();
    let inner = (x.clone() + cube * 0.044715) * SQRT_2_OVER_PI;
    (x * 0.5 * (inner.tanh() + 1.0)).cast(dtype)
}

/// SiLU `x · sigmoid(x)` in f32 (burn's), cast back.
pub fn silu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let dtype = x.dtype();
    burn::tensor::activation::silu(x.cast(DType::F32)).cast(dtype)
}

/// `act(x)`: [`gelu_tanh`] or [`silu`].
///
/// # Shapes
/// - `x`: any → same, in its dtype
pub fn activation<const D: usize>(x: Tensor<D>, act: GluActivation) -> Tensor<D> {
    match act {
        GluActivation::GeluTanh => gelu_tanh(x),
        GluActivation::Silu => silu(x),
    }
}

/// `act(gate) · up` (GeGLU with [`GluActivation::GeluTanh`], SwiGLU with
/// [`GluActivation::Silu`]).
///
/// # Shapes
/// - `gate`, `up`: `[..., M]` → `[..., M]` in their dtype
pub fn glu<const D: usize>(gate: Tensor<D>, up: Tensor<D>, act: GluActivation) -> Tensor<D> {
    activation(gate, act) * up
}
