//! Activations, evaluated in f32 whatever the activation dtype (as PyTorch's CPU/CUDA kernels
//! do for bf16/f16 inputs) and cast back once. The bodies are reflex-kernels' references, the
//! one copy the fused gated MLP is checked against.

use burn::prelude::*;
use reflex_kernels::GluActivation;
pub use reflex_kernels::reference::{gelu_tanh, silu};
use serde::{Deserialize, Serialize};

/// The MLP activations the supported checkpoints use (HF `hidden_act` names).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Activation {
    /// `gelu_pytorch_tanh` / `gelu_tanh` / `gelu_fast`-style tanh GELU (Gemma, SigLIP).
    #[default]
    GeluTanh,
    /// `silu` (Llama, SmolVLM).
    Silu,
}

impl Activation {
    /// Parses an HF `hidden_act`/`hidden_activation` string.
    pub fn from_hf(name: &str) -> Option<Self> {
        match name {
            "gelu_pytorch_tanh" | "gelu_tanh" | "gelu_new" => Some(Self::GeluTanh),
            "silu" | "swish" => Some(Self::Silu),
            _ => None,
        }
    }

    /// The gated-MLP kernel's name for this activation.
    pub fn glu(self) -> GluActivation {
        match self {
            Self::GeluTanh => GluActivation::GeluTanh,
            Self::Silu => GluActivation::Silu,
        }
    }

    /// Applies the activation.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        match self {
            Self::GeluTanh => gelu_tanh(x),
            Self::Silu => silu(x),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    /// `sqrt(2/π)`.
    const SQRT_2_OVER_PI: f64 = 0.797_884_560_802_865_4;

    #[test]
    fn gelu_tanh_matches_formula_in_f64() {
        let xs = [-3.0f32, -0.5, 0.0, 0.25, 1.0, 4.0];
        for device in crate::testing::devices() {
            let t = Tensor::<1>::from_data(TensorData::new(xs.to_vec(), [xs.len()]), &device);
            let got: Vec<f32> = gelu_tanh(t).into_data().try_into_vec::<f32>().unwrap();
            for (x, g) in xs.iter().zip(&got) {
                let x = *x as f64;
                let e = 0.5 * x * (1.0 + (SQRT_2_OVER_PI * (x + 0.044715 * x.powi(3))).tanh());
                assert!((*g as f64 - e).abs() < 1e-6, "{g} vs {e}");
            }
        }
    }
}
