//! FlashNorm (one-pass RMSNorm), the adaptive norm and FusedAdaLN.

use burn::prelude::*;

use crate::error::{check_device, check_dims, check_epsilon, check_float};
#[cfg(feature = "cuda")]
use crate::reference::norm::split_modulation;
use crate::{KernelError, reference};

/// RMSNorm over the last axis with f32 statistics, output in `x`'s dtype: Gemma's
/// `(norm_f32(x)·(1 + w_f32)).to(x.dtype)` when `unit_offset`, Llama's
/// `norm_f32(x).to(x.dtype)·w.to(x.dtype)` otherwise.
///
/// CUDA: one kernel reads each row once (the second pass hits L1), f32 accumulation.
/// Elsewhere: [`reference::rms_norm`], bitwise what reflex-norm's `RmsNorm` computes.
///
/// # Shapes
/// - `x`: `[..., D]`, `weight`: `[D]` → `[..., D]`
///
/// # Errors
/// Non-float tensors, a weight that is not `[D]`, tensors on different devices, an epsilon
/// that is not positive and finite.
pub fn rms_norm<const R: usize>(
    x: Tensor<R>,
    weight: Tensor<1>,
    epsilon: f64,
    unit_offset: bool,
) -> Result<Tensor<R>, KernelError> {
    check_float("x", &x)?;
    check_float("weight", &weight)?;
    let d = x.dims()[R - 1];
    check_dims("weight", &weight, &[d])?;
    check_device("weight", &weight, &x.device())?;
    check_epsilon(epsilon)?;
    #[cfg(feature = "cuda")]
    if crate::switch::use_kernel(&x) && crate::switch::kernel_dtype(weight.dtype()) {
        return Ok(crate::cube::rms_norm(x, weight, epsilon, unit_offset));
    }
    Ok(reference::rms_norm(x, weight, epsilon, unit_offset))
}

/// The residual add `x + y` followed by [`rms_norm`] of the sum: returns (the sum, its norm),
/// the next residual stream and the next sublayer's input.
///
/// CUDA: one kernel (the sum rounded to the activation dtype, then its statistics), where the
/// two ops are two launches. Elsewhere: [`reference::gated_residual`] then
/// [`reference::rms_norm`], bitwise the two ops.
///
/// # Shapes
/// - `x`, `y`: `[..., D]`, `weight`: `[D]` → two `[..., D]`
///
/// # Errors
/// What [`rms_norm`] rejects; `y` not shaped like `x`, of another dtype or device.
pub fn residual_rms_norm<const R: usize>(
    x: Tensor<R>,
    y: Tensor<R>,
    weight: Tensor<1>,
    epsilon: f64,
    unit_offset: bool,
) -> Result<(Tensor<R>, Tensor<R>), KernelError> {
    check_float("x", &x)?;
    check_float("y", &y)?;
    check_float("weight", &weight)?;
    let xd = x.dims();
    check_dims("y", &y, &xd)?;
    check_device("y", &y, &x.device())?;
    if y.dtype() != x.dtype() {
        return Err(KernelError::DType {
            what: "y",
            expected: x.dtype(),
            got: y.dtype(),
        });
    }
    check_dims("weight", &weight, &[xd[R - 1]])?;
    check_device("weight", &weight, &x.device())?;
    check_epsilon(epsilon)?;
    #[cfg(feature = "cuda")]
    if crate::switch::use_kernel(&x) && crate::switch::kernel_dtype(weight.dtype()) {
        return Ok(crate::cube::residual_rms_norm(
            x,
            y,
            weight,
            epsilon,
            unit_offset,
        ));
    }
    let sum = reference::gated_residual(x, y, None);
    let normed = reference::rms_norm(sum.clone(), weight, epsilon, unit_offset);
    Ok((sum, normed))
}

/// Checks `scale`/`shift`-like rows `[B or 1, D]` against `x` `[B, ..., D]`.
fn check_rows<const R: usize>(
    what: &'static str,
    t: &Tensor<2>,
    x: &Tensor<R>,
) -> Result<(), KernelError> {
    check_float(what, t)?;
    check_device(what, t, &x.device())?;
    let xd = x.dims();
    let [cb, d] = t.dims();
    if d != xd[R - 1] || (cb != 1 && cb != xd[0]) {
        return Err(KernelError::Shape {
            what,
            expected: vec![xd[0], xd[R - 1]],
            got: vec![cb, d],
        });
    }
    Ok(())
}

fn check_rank2<const R: usize>(x: &Tensor<R>) -> Result<(), KernelError> {
    if R < 2 {
        return Err(KernelError::Shape {
            what: "x (needs a batch axis)",
            expected: vec![0, 0],
            got: x.dims().to_vec(),
        });
    }
    Ok(())
}

/// The adaptive norm (Pi0.5): `(norm_f32(x)·(1 + scale_f32) + shift_f32).to(x.dtype)`, with one
/// `scale`/`shift` row per batch element (or one row for all). The gate of the same modulation
/// is the caller's: it only needs a cast.
///
/// CUDA: one kernel; `scale` and `shift` may be column views of one modulation buffer (no copy).
/// Elsewhere: [`reference::adaptive_norm`], bitwise reflex-norm's `AdaptiveRmsNorm` body.
///
/// # Shapes
/// - `x`: `[B, ..., D]` (rank ≥ 2); `scale`, `shift`: `[B or 1, D]` → `[B, ..., D]`
///
/// # Errors
/// Rank < 2, mismatched rows, non-float tensors, other devices, a bad epsilon.
pub fn adaptive_norm<const R: usize>(
    x: Tensor<R>,
    scale: Tensor<2>,
    shift: Tensor<2>,
    epsilon: f64,
) -> Result<Tensor<R>, KernelError> {
    check_float("x", &x)?;
    check_rank2(&x)?;
    check_rows("scale", &scale, &x)?;
    check_rows("shift", &shift, &x)?;
    check_dims("shift", &shift, &scale.dims())?;
    check_epsilon(epsilon)?;
    #[cfg(feature = "cuda")]
    if crate::switch::use_kernel(&x)
        && crate::switch::kernel_dtype(scale.dtype())
        && scale.dtype() == shift.dtype()
    {
        return Ok(crate::cube::adaptive_norm(x, scale, shift, epsilon));
    }
    Ok(reference::adaptive_norm(x, scale, shift, epsilon))
}

/// FusedAdaLN: the modulation `(scale, shift, gate) = dense(cond)` fused with the adaptive norm;
/// returns `(out, gate)`, both in `x`'s dtype, the gate shaped `[B or 1, 1, …, 1, D]` for
/// [`crate::gated_residual`]. `out` is laid out row-major `[B, ..., D]`, ready for the next
/// projection.
///
/// CUDA: two kernels — a GEMV (`cond·W + b`, f32 accumulation, in the weight's dtype) and the
/// adaptive norm reading `scale`/`shift` straight out of its output — where the separate ops
/// take a matmul, a bias add, three slices, casts and the ten ops of the norm.
/// Elsewhere: [`reference::fused_adaptive_norm`], bitwise reflex-norm's `AdaptiveRmsNorm`.
///
/// # Shapes
/// - `x`: `[B, ..., D]`; `cond`: `[B or 1, C]`; `weight`: `[C, 3·D]` (burn's `Linear` layout);
///   `bias`: `[3·D]`
///
/// # Errors
/// As [`adaptive_norm`], plus a weight that is not `[C, 3·D]` or a bias that is not `[3·D]`.
pub fn fused_adaptive_norm<const R: usize>(
    x: Tensor<R>,
    cond: Tensor<2>,
    weight: Tensor<2>,
    bias: Option<Tensor<1>>,
    epsilon: f64,
) -> Result<(Tensor<R>, Tensor<R>), KernelError> {
    check_float("x", &x)?;
    check_rank2(&x)?;
    check_float("cond", &cond)?;
    check_float("weight", &weight)?;
    let device = x.device();
    let xd = x.dims();
    let d = xd[R - 1];
    let [cb, c] = cond.dims();
    if cb != 1 && cb != xd[0] {
        return Err(KernelError::Shape {
            what: "cond (batch must match x or be 1)",
            expected: vec![xd[0], c],
            got: vec![cb, c],
        });
    }
    check_dims("weight", &weight, &[c, 3 * d])?;
    check_device("cond", &cond, &device)?;
    check_device("weight", &weight, &device)?;
    if let Some(b) = &bias {
        check_float("bias", b)?;
        check_dims("bias", b, &[3 * d])?;
        check_device("bias", b, &device)?;
    }
    check_epsilon(epsilon)?;
    #[cfg(feature = "cuda")]
    if crate::switch::use_kernel(&x)
        && crate::switch::kernel_dtype(weight.dtype())
        && bias.as_ref().is_none_or(|b| b.dtype() == weight.dtype())
    {
        let dtype = x.dtype();
        let m = crate::cube::modulation(cond.cast(weight.dtype()), weight, bias);
        let (scale, shift, gate) = split_modulation::<R>(m, dtype);
        return Ok((crate::cube::adaptive_norm(x, scale, shift, epsilon), gate));
    }
    Ok(reference::fused_adaptive_norm(
        x, cond, weight, bias, epsilon,
    ))
}

#[cfg(test)]
mod tests {
    use burn::tensor::DType;

    use super::*;
    use crate::oracle::{self, Rng, widen};
    use crate::test_util::{bits, devices, host, tensor};

    #[test]
    fn rms_norm_matches_f64_and_is_bitwise_reflex_norm() {
        let (rows, d) = (7, 40);
        let mut rng = Rng::new(1);
        let x = rng.normals(rows * d, 3.0);
        let w = rng.normals(d, 0.2);
        for device in devices() {
            for unit_offset in [true, false] {
                let xt = tensor(&x, [rows, d], &device);
                let wt = tensor(&w, [d], &device);
                let y = rms_norm(xt.clone(), wt.clone(), 1e-6, unit_offset).unwrap();
                let want = oracle::rms_norm(&widen(&x), &widen(&w), d, 1e-6, unit_offset);
                let (rel, _) = oracle::errors(&host(y.clone()), &want);
                assert!(rel < 1e-6, "unit_offset={unit_offset}: rel {rel}");
                let norm = reflex_norm::RmsNorm::from_weight(wt, 1e-6, unit_offset).unwrap();
                assert_eq!(bits(y), bits(norm.forward(xt)), "unit_offset={unit_offset}");
            }
        }
        // bf16 activations (flex): still bitwise the norm crate's body.
        let device = Device::flex();
        for unit_offset in [true, false] {
            let xt = tensor(&x, [1, rows, d], &device).cast(DType::BF16);
            let wt = tensor(&w, [d], &device).cast(DType::BF16);
            let y = rms_norm(xt.clone(), wt.clone(), 1e-6, unit_offset).unwrap();
            assert_eq!(y.dtype(), DType::BF16);
            let norm = reflex_norm::RmsNorm::from_weight(wt, 1e-6, unit_offset).unwrap();
            assert_eq!(bits(y), bits(norm.forward(xt)));
        }
    }

    #[test]
    fn residual_rms_norm_is_bitwise_the_two_ops_and_rejects_mismatches() {
        let (rows, d) = (6, 24);
        let mut rng = Rng::new(2);
        let x = rng.normals(rows * d, 3.0);
        let y = rng.normals(rows * d, 1.0);
        let w = rng.normals(d, 0.2);
        for device in devices() {
            // ndarray has no bf16.
            let dtypes = if device == Device::flex() {
                vec![DType::F32, DType::BF16]
            } else {
                vec![DType::F32]
            };
            for dtype in dtypes {
                for unit_offset in [true, false] {
                    let xt = tensor(&x, [2, rows / 2, d], &device).cast(dtype);
                    let yt = tensor(&y, [2, rows / 2, d], &device).cast(dtype);
                    let wt = tensor(&w, [d], &device).cast(dtype);
                    let (sum, normed) =
                        residual_rms_norm(xt.clone(), yt.clone(), wt.clone(), 1e-6, unit_offset)
                            .unwrap();
                    let want_sum = crate::gated_residual(xt, yt, None).unwrap();
                    let want = rms_norm(want_sum.clone(), wt, 1e-6, unit_offset).unwrap();
                    assert_eq!(bits(sum), bits(want_sum), "{dtype:?} {unit_offset}: sum");
                    assert_eq!(bits(normed), bits(want), "{dtype:?} {unit_offset}: norm");
                }
            }
        }
        let device = Device::flex();
        let x = Tensor::<2>::ones([2, 4], &device);
        let w = Tensor::<1>::ones([4], &device);
        assert!(matches!(
            residual_rms_norm(
                x.clone(),
                Tensor::ones([2, 3], &device),
                w.clone(),
                1e-6,
                true
            ),
            Err(KernelError::Shape { what: "y", .. })
        ));
        assert!(matches!(
            residual_rms_norm(
                x.clone(),
                x.clone().cast(DType::BF16),
                w.clone(),
                1e-6,
                true
            ),
            Err(KernelError::DType { what: "y", .. })
        ));
        assert!(matches!(
            residual_rms_norm(x.clone(), x.clone(), Tensor::ones([3], &device), 1e-6, true),
            Err(KernelError::Shape { what: "weight", .. })
        ));
    }

    #[test]
    fn adaptive_and_fused_adaln_match_f64_and_reflex_norm_bitwise() {
        let (b, t, d, c) = (2, 5, 24, 16);
        let mut rng = Rng::new(2);
        let x = rng.normals(b * t * d, 2.0);
        let w_pt = rng.normals(3 * d * c, 0.25);
        let bias = rng.normals(3 * d, 0.1);
        for device in devices() {
            for cb in [1, b] {
                let cond = rng.normals(cb * c, 1.0);
                let xt = tensor(&x, [b, t, d], &device);
                let wt = tensor(&w_pt, [3 * d, c], &device);
                let bt = tensor(&bias, [3 * d], &device);
                let ct = tensor(&cond, [cb, c], &device);
                let (out, gate) = fused_adaptive_norm(
                    xt.clone(),
                    ct.clone(),
                    wt.clone().transpose(),
                    Some(bt.clone()),
                    1e-6,
                )
                .unwrap();
                assert_eq!(gate.dims(), [cb, 1, d]);
                let norm = reflex_norm::AdaptiveRmsNorm::from_dense(wt.clone(), bt, 1e-6).unwrap();
                let (want_out, want_gate) = norm.forward(xt.clone(), ct.clone());
                assert_eq!(bits(out.clone()), bits(want_out), "cb={cb}");
                assert_eq!(bits(gate), bits(want_gate), "cb={cb}");
                // f64: modulation, then the norm.
                let w_burn: Vec<f64> = (0..c * 3 * d)
                    .map(|k| f64::from(w_pt[(k % (3 * d)) * c + k / (3 * d)]))
                    .collect();
                let m = oracle::linear(&widen(&cond), &w_burn, Some(&widen(&bias)), c, 3 * d);
                let pick = |part: usize| -> Vec<f64> {
                    m.chunks(3 * d)
                        .flat_map(|r| r[part * d..(part + 1) * d].to_vec())
                        .collect()
                };
                let want = oracle::adaptive_norm(&widen(&x), &pick(0), &pick(1), t, d, 1e-6);
                let (rel, _) = oracle::errors(&host(out), &want);
                assert!(rel < 1e-6, "cb={cb}: rel {rel}");
                // The plain adaptive norm on the same modulation rows.
                let mt = Tensor::<2>::from_data(
                    burn::tensor::TensorData::new(
                        m.iter().map(|v| *v as f32).collect::<Vec<_>>(),
                        [cb, 3 * d],
                    ),
                    &device,
                );
                let y = adaptive_norm(xt, mt.clone().narrow(1, 0, d), mt.narrow(1, d, d), 1e-6)
                    .unwrap();
                let (rel, _) = oracle::errors(&host(y), &want);
                assert!(rel < 1e-6, "adaptive cb={cb}: rel {rel}");
            }
        }
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        let device = Device::flex();
        let x = Tensor::<2>::ones([2, 8], &device);
        assert!(matches!(
            rms_norm(x.clone(), Tensor::ones([7], &device), 1e-6, true),
            Err(KernelError::Shape { what: "weight", .. })
        ));
        assert!(matches!(
            rms_norm(x.clone(), Tensor::ones([8], &device), 0.0, true),
            Err(KernelError::Argument(_))
        ));
        let rows = Tensor::<2>::ones([3, 8], &device);
        assert!(matches!(
            adaptive_norm(x.clone(), rows.clone(), rows, 1e-6),
            Err(KernelError::Shape { what: "scale", .. })
        ));
        let v = Tensor::<1>::ones([8], &device);
        assert!(matches!(
            adaptive_norm(
                v,
                Tensor::ones([1, 8], &device),
                Tensor::ones([1, 8], &device),
                1e-6
            ),
            Err(KernelError::Shape { .. })
        ));
        assert!(matches!(
            fused_adaptive_norm(
                x,
                Tensor::ones([1, 4], &device),
                Tensor::ones([4, 23], &device),
                None,
                1e-6
            ),
            Err(KernelError::Shape { what: "weight", .. })
        ));
    }
}
