//! LayerNorm with f32 statistics (SigLIP's pre-attention, pre-MLP and post norms), and the same
//! kernel behind a `burn::nn::LayerNorm` module.

use burn::nn::LayerNorm;
use burn::prelude::*;

use crate::error::{check_device, check_dims, check_epsilon, check_float, check_last};
use crate::{KernelError, reference};

/// Float tensors, `gamma`/`beta` `[D]` for `x` `[..., D]`, one device.
fn check_inputs<const R: usize>(
    x: &Tensor<R>,
    gamma: &Tensor<1>,
    beta: Option<&Tensor<1>>,
) -> Result<(), KernelError> {
    check_float("x", x)?;
    check_float("gamma", gamma)?;
    let d = x.dims()[R - 1];
    check_dims("gamma", gamma, &[d])?;
    check_device("gamma", gamma, &x.device())?;
    if let Some(b) = beta {
        check_float("beta", b)?;
        check_dims("beta", b, &[d])?;
        check_device("beta", b, &x.device())?;
    }
    Ok(())
}

/// Whether the kernel takes these operands: a cubecl tensor and kernel dtypes, `beta` in
/// `gamma`'s dtype (the kernel reads both as one type).
#[cfg(feature = "cuda")]
fn kernel_operands<const R: usize>(
    x: &Tensor<R>,
    gamma: &Tensor<1>,
    beta: Option<&Tensor<1>>,
) -> bool {
    crate::switch::use_kernel(x)
        && crate::switch::kernel_dtype(gamma.dtype())
        && beta.is_none_or(|b| b.dtype() == gamma.dtype())
}

/// LayerNorm over the last axis, PyTorch's on a bf16 tensor: in f32, the mean, then the biased
/// variance of `x − mean` (two passes over the row), `(x − mean)·rsqrt(var + eps)·gamma + beta`,
/// one cast to `x`'s dtype at the end.
///
/// CUDA: one kernel, one cube per row (the second and third reads of the row hit L1); `x` may be
/// a strided row view (inner stride 1). Elsewhere: [`reference::layer_norm`].
///
/// # Shapes
/// - `x`: `[..., D]`; `gamma`, `beta`: `[D]` → `[..., D]` in `x`'s dtype
///
/// # Errors
/// Non-float tensors, a `gamma` or `beta` that is not `[D]`, tensors on different devices, an
/// epsilon that is not positive and finite.
pub fn layer_norm<const R: usize>(
    x: Tensor<R>,
    gamma: Tensor<1>,
    beta: Option<Tensor<1>>,
    epsilon: f64,
) -> Result<Tensor<R>, KernelError> {
    check_inputs(&x, &gamma, beta.as_ref())?;
    check_epsilon(epsilon)?;
    #[cfg(feature = "cuda")]
    if kernel_operands(&x, &gamma, beta.as_ref()) {
        return Ok(crate::cube::layer_norm(x, gamma, beta, epsilon));
    }
    Ok(reference::layer_norm(x, gamma, beta, epsilon))
}

/// A `burn::nn::LayerNorm` through the fused kernel: on CUDA [`layer_norm`]'s kernel with the
/// module's `gamma`, `beta` and epsilon; everywhere else exactly `ln.forward(x)`, so CPU results
/// stay bitwise what the module computes (burn's own LayerNorm op, not the reference).
///
/// # Shapes
/// - `x`: `[..., D]` with `D` the module's width → `[..., D]` in `x`'s dtype
///
/// # Errors
/// An `x` whose last axis is not the module's width, non-float tensors, parameters on another
/// device than `x`.
pub fn layer_norm_module<const R: usize>(
    ln: &LayerNorm,
    x: Tensor<R>,
) -> Result<Tensor<R>, KernelError> {
    let gamma = ln.gamma.val();
    let beta = ln.beta.as_ref().map(|b| b.val());
    check_last("x", &x, gamma.dims()[0])?;
    check_inputs(&x, &gamma, beta.as_ref())?;
    #[cfg(feature = "cuda")]
    if kernel_operands(&x, &gamma, beta.as_ref())
        && let Some(epsilon) = module_epsilon(ln).filter(|e| check_epsilon(*e).is_ok())
    {
        return Ok(crate::cube::layer_norm(x, gamma, beta, epsilon));
    }
    Ok(ln.forward(x))
}

/// The module's epsilon. burn-nn 0.22 keeps the field private and shows it only in the module's
/// display, as `f64`'s `Display` (the shortest text that parses back to the same value), so it
/// is read from there; `None` if a later burn shows it otherwise (the caller then runs
/// `ln.forward`).
#[cfg(any(feature = "cuda", test))]
fn module_epsilon(ln: &LayerNorm) -> Option<f64> {
    use burn::module::{Content, DisplaySettings, ModuleDisplay};
    let content = ln.custom_content(Content::new(DisplaySettings::new()))?;
    let attr = content.attributes.iter().find(|a| a.name == "epsilon")?;
    attr.value.parse().ok()
}

#[cfg(test)]
mod tests {
    use burn::module::Param;
    use burn::nn::LayerNormConfig;
    use burn::tensor::DType;

    use super::*;
    use crate::oracle::{self, Rng, widen};
    use crate::test_util::{bits, devices, host, tensor};

    #[test]
    fn layer_norm_matches_f64() {
        let mut rng = Rng::new(21);
        for device in devices() {
            for (rows, d) in [(7usize, 40usize), (3, 13), (4, 1152), (2, 768)] {
                let x: Vec<f32> = rng.normals(rows * d, 3.0).iter().map(|v| v + 0.7).collect();
                let g: Vec<f32> = rng.normals(d, 0.3).iter().map(|v| v + 1.0).collect();
                let b = rng.normals(d, 0.5);
                for with_beta in [true, false] {
                    let y = layer_norm(
                        tensor(&x, [rows, d], &device),
                        tensor(&g, [d], &device),
                        with_beta.then(|| tensor(&b, [d], &device)),
                        1e-6,
                    )
                    .unwrap();
                    let bw = widen(&b);
                    let want = oracle::layer_norm(
                        &widen(&x),
                        &widen(&g),
                        with_beta.then_some(&bw[..]),
                        d,
                        1e-6,
                    );
                    let (rel, _) = oracle::errors(&host(y), &want);
                    assert!(rel < 1e-6, "[{rows}, {d}] beta {with_beta}: rel {rel}");
                }
            }
        }
    }

    /// `E[x²] − mean²` in f32, the formula the two-pass variance avoids.
    fn one_pass(x: Tensor<2>, gamma: Tensor<1>, beta: Tensor<1>, eps: f64) -> Tensor<2> {
        let mean = x.clone().mean_dim(1);
        let var = x.clone().square().mean_dim(1) - mean.clone().square();
        (x - mean) * (var + eps).sqrt().recip() * gamma.unsqueeze::<2>() + beta.unsqueeze::<2>()
    }

    #[test]
    fn layer_norm_keeps_its_accuracy_when_the_mean_dwarfs_the_spread() {
        // SigLIP's widths, rows 100 + N(0, 1). Two passes measure 4e-6 (ndarray) to 4e-5 (flex's
        // sequential sums); `E[x²] − mean²` 5e-4 to 4e-3.
        const TOL: f64 = 1.5e-4;
        let mut rng = Rng::new(22);
        for device in devices() {
            for (rows, d) in [(8usize, 1152usize), (8, 768)] {
                let x: Vec<f32> = rng
                    .normals(rows * d, 1.0)
                    .iter()
                    .map(|v| v + 100.0)
                    .collect();
                let g: Vec<f32> = rng.normals(d, 0.3).iter().map(|v| v + 1.0).collect();
                let b = rng.normals(d, 0.5);
                let (xt, gt, bt) = (
                    tensor(&x, [rows, d], &device),
                    tensor(&g, [d], &device),
                    tensor(&b, [d], &device),
                );
                let want = oracle::layer_norm(&widen(&x), &widen(&g), Some(&widen(&b)), d, 1e-6);
                let y = layer_norm(xt.clone(), gt.clone(), Some(bt.clone()), 1e-6).unwrap();
                let (rel, _) = oracle::errors(&host(y), &want);
                assert!(rel < TOL, "[{rows}, {d}]: rel {rel}");
                // The tolerance is tight enough to tell the two formulas apart.
                let (rel1, _) = oracle::errors(&host(one_pass(xt, gt, bt, 1e-6)), &want);
                assert!(rel1 > TOL, "[{rows}, {d}]: one-pass rel {rel1} passes too");
            }
        }
    }

    #[test]
    fn bf16_layer_norm_casts_once_at_the_end() {
        let device = Device::flex();
        let (rows, d) = (5, 48);
        let mut rng = Rng::new(23);
        let x = rng.normals(rows * d, 2.0);
        let g = rng.normals(d, 1.0);
        let b = rng.normals(d, 0.5);
        let xt = tensor(&x, [1, rows, d], &device).cast(DType::BF16);
        let gt = tensor(&g, [d], &device).cast(DType::BF16);
        let bt = tensor(&b, [d], &device).cast(DType::BF16);
        let y = layer_norm(xt.clone(), gt.clone(), Some(bt.clone()), 1e-6).unwrap();
        assert_eq!(y.dtype(), DType::BF16);
        // The same f32 computation on the widened inputs, rounded once.
        let want = layer_norm(
            xt.cast(DType::F32),
            gt.cast(DType::F32),
            Some(bt.cast(DType::F32)),
            1e-6,
        )
        .unwrap()
        .cast(DType::BF16);
        assert_eq!(bits(y), bits(want));
    }

    fn module(d: usize, eps: f64, bias: bool, rng: &mut Rng, device: &Device) -> LayerNorm {
        let mut ln = LayerNormConfig::new(d)
            .with_epsilon(eps)
            .with_bias(bias)
            .init(device);
        let g: Vec<f32> = rng.normals(d, 0.3).iter().map(|v| v + 1.0).collect();
        ln.gamma = Param::from_tensor(tensor(&g, [d], device));
        if bias {
            ln.beta = Some(Param::from_tensor(tensor(
                &rng.normals(d, 0.5),
                [d],
                device,
            )));
        }
        ln
    }

    #[test]
    fn layer_norm_module_is_ln_forward_bitwise_off_cuda() {
        let mut rng = Rng::new(24);
        let (rows, d) = (6, 72);
        for device in devices() {
            for bias in [true, false] {
                let ln = module(d, 1e-6, bias, &mut rng, &device);
                let x = tensor(&rng.normals(rows * d, 2.0), [2, rows / 2, d], &device);
                let y = layer_norm_module(&ln, x.clone()).unwrap();
                let want = ln.forward(x.clone());
                assert_eq!(bits(y.clone()), bits(want), "bias {bias}");
                // burn's module and this crate's reference compute the same function.
                let beta = ln.beta.as_ref().map(|b| b.val());
                let r = reference::layer_norm(x, ln.gamma.val(), beta, 1e-6);
                let (rel, _) = oracle::errors(&host(y), &host(r));
                assert!(rel < 1e-6, "bias {bias}: rel {rel}");
            }
        }
        // bf16 activations and parameters (flex).
        let device = Device::flex();
        let mut ln = module(d, 1e-6, true, &mut rng, &device);
        ln.gamma = Param::from_tensor(ln.gamma.val().cast(DType::BF16));
        ln.beta = ln
            .beta
            .map(|b| Param::from_tensor(b.val().cast(DType::BF16)));
        let x = tensor(&rng.normals(rows * d, 2.0), [rows, d], &device).cast(DType::BF16);
        let y = layer_norm_module(&ln, x.clone()).unwrap();
        assert_eq!(y.dtype(), DType::BF16);
        assert_eq!(bits(y), bits(ln.forward(x)));
    }

    #[test]
    fn module_epsilon_is_the_configured_one() {
        let device = Device::flex();
        let mut rng = Rng::new(25);
        for eps in [1e-6, 1e-5, 0.1, 3.7e-7, 1.0 / 3.0, 1e-12] {
            let ln = module(8, eps, eps > 1e-6, &mut rng, &device);
            assert_eq!(module_epsilon(&ln), Some(eps));
        }
    }

    #[test]
    fn bad_layer_norm_inputs_are_typed_errors() {
        let device = Device::flex();
        let x = Tensor::<2>::ones([2, 8], &device);
        let g = Tensor::<1>::ones([8], &device);
        assert!(matches!(
            layer_norm(x.clone(), Tensor::ones([7], &device), None, 1e-6),
            Err(KernelError::Shape { what: "gamma", .. })
        ));
        assert!(matches!(
            layer_norm(x.clone(), g.clone(), Some(Tensor::ones([9], &device)), 1e-6),
            Err(KernelError::Shape { what: "beta", .. })
        ));
        for eps in [0.0, -1e-6, f64::NAN, f64::INFINITY] {
            assert!(matches!(
                layer_norm(x.clone(), g.clone(), None, eps),
                Err(KernelError::Argument(_))
            ));
        }
        #[allow(deprecated)]
        let other = Device::ndarray();
        assert!(matches!(
            layer_norm(x.clone(), Tensor::ones([8], &other), None, 1e-6),
            Err(KernelError::Device { what: "gamma" })
        ));
        let ln = LayerNormConfig::new(8).init(&device);
        assert!(matches!(
            layer_norm_module(&ln, Tensor::<2>::ones([2, 7], &device)),
            Err(KernelError::Shape { what: "x", .. })
        ));
        assert!(layer_norm_module(&ln, x).is_ok());
    }
}
