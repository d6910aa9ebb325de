//! The MLP activation on its own (SigLIP's `fc1 → gelu_tanh → fc2`), evaluated in f32.

use burn::prelude::*;

use crate::error::check_float;
use crate::{GluActivation, KernelError, reference};

/// `act(x)` (tanh GELU or SiLU) in f32, cast back to `x`'s dtype once: what
/// [`reference::gelu_tanh`] and [`reference::silu`] compute.
///
/// CUDA: one elementwise kernel (one read, one write, vectorised; `x` may be a strided row view).
/// Elsewhere: [`reference::activation`], bitwise those references.
///
/// # Shapes
/// - `x`: `[..., M]` → `[..., M]`
///
/// # Errors
/// A non-float tensor.
pub fn activation<const R: usize>(
    x: Tensor<R>,
    act: GluActivation,
) -> Result<Tensor<R>, KernelError> {
    check_float("x", &x)?;
    #[cfg(feature = "cuda")]
    if crate::switch::use_kernel(&x) {
        return Ok(crate::cube::activation(x, act));
    }
    Ok(reference::activation(x, act))
}

#[cfg(test)]
mod tests {
    use burn::tensor::DType;

    use super::*;
    use crate::oracle::{self, Rng, widen};
    use crate::test_util::{bits, devices, host, tensor};

    #[test]
    fn activation_matches_f64() {
        let mut rng = Rng::new(31);
        for device in devices() {
            for (rows, m) in [(6usize, 36usize), (3, 13), (2, 4304)] {
                let x = rng.normals(rows * m, 2.5);
                for act in [GluActivation::GeluTanh, GluActivation::Silu] {
                    let y = activation(tensor(&x, [rows, m], &device), act).unwrap();
                    let want = oracle::activation(&widen(&x), act);
                    let (rel, _) = oracle::errors(&host(y), &want);
                    assert!(rel < 1e-6, "{act:?} [{rows}, {m}]: rel {rel}");
                }
            }
        }
    }

    #[test]
    fn activation_is_the_references_bitwise() {
        let mut rng = Rng::new(32);
        for device in devices() {
            for dtype in [DType::F32, DType::BF16] {
                if dtype == DType::BF16 && device != Device::flex() {
                    continue;
                }
                let x = tensor(&rng.normals(2 * 5 * 24, 3.0), [2, 5, 24], &device).cast(dtype);
                let gelu = activation(x.clone(), GluActivation::GeluTanh).unwrap();
                assert_eq!(gelu.dtype(), dtype);
                assert_eq!(bits(gelu), bits(reference::gelu_tanh(x.clone())));
                let silu = activation(x.clone(), GluActivation::Silu).unwrap();
                assert_eq!(bits(silu), bits(reference::silu(x)));
            }
        }
    }
}
