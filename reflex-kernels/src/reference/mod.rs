//! Plain-ops references: every fused kernel's computation written as the burn ops the models ran
//! before this crate existed, **in the same order**, so a model that calls
//! [`crate::rms_norm`] & co. on a CPU backend produces bitwise what it produced with its own body.
//!
//! These run on every backend (they are ordinary tensor code); the CPU backends always take them,
//! CUDA takes the fused kernels instead. The self-test and the benchmarks also run them on the GPU
//! as the "separate burn ops" baseline.

mod attention;
mod glu;
mod merge;
pub(crate) mod norm;
mod residual;
mod rope;

pub use attention::{MASK_VALUE, attention};
pub use glu::{activation, gelu_tanh, glu, silu};
pub use merge::merge_gather;
pub use norm::{
    adaptive_norm, fused_adaptive_norm, layer_norm, modulation, rms_norm, rms_normalize_f32,
};
pub use residual::gated_residual;
pub use rope::rotate_half;
