//! Reusable building blocks: the one attention function, activations, the generic decoder
//! layer (Gemma / Llama), the SigLIP vision transformer and the joint mixture layer.

pub mod activation;
pub mod attention;
pub mod decoder;
pub mod mixture;
pub mod siglip;

/// The switch between reflex-kernels' fused CUDA kernels and their reference ops (the CPU
/// backends always run the references): `set_fused(false)` before loading gives the unfused
/// baseline, since gate/up are packed at load only while fused kernels are on.
pub use reflex_kernels::{fused_enabled, set_fused};
