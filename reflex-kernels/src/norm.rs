//! FlashNorm (one-pass RMSNorm), the adaptive norm and FusedAdaLN.

use burn::prelude::*;

use crate::error::{check_device, check_dims, check_epsilon, check_float};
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

/// The gated residual `x + y·gate` followed by [`modulated_norm`] of the sum under `m`: returns
/// (the sum, its norm, the norm's gate), as Pi0.5's expert runs them between sublayers.
///
/// CUDA: one kernel (`y·gate` and the sum rounded as the reference rounds them, then the
/// statistics), where the two ops are two launches; a gate other than one row per batch element
/// (or one for all) runs the two ops. Elsewhere: [`reference::gated_residual`] then
/// [`modulated_norm`], bitwise the two ops.
///
/// # Shapes
/// - `x`, `y`: `[B, ..., D]`; `gate`: `[B or 1, 1, …, 1, D]`; `m`: `[B or 1, 3·D]` → `[B, ..., D]`
///   twice and the norm's gate `[B or 1, 1, …, 1, D]`
///
/// # Errors
/// What [`crate::gated_residual`] and [`modulated_norm`] reject.
pub fn residual_adaptive_norm<const R: usize>(
    x: Tensor<R>,
    y: Tensor<R>,
    gate: Tensor<R>,
    m: &Tensor<2>,
    epsilon: f64,
) -> Result<(Tensor<R>, Tensor<R>, Tensor<R>), KernelError> {
    check_float("x", &x)?;
    check_rank2(&x)?;
    check_float("modulation", m)?;
    let xd = x.dims();
    let d = xd[R - 1];
    let [mb, m3] = m.dims();
    if m3 != 3 * d || (mb != 1 && mb != xd[0]) {
        return Err(KernelError::Shape {
            what: "modulation",
            expected: vec![xd[0], 3 * d],
            got: vec![mb, m3],
        });
    }
    #[cfg(feature = "cuda")]
    if crate::switch::use_kernel(&x)
        && crate::switch::kernel_dtype(m.dtype())
        && y.dims() == xd
        && y.dtype() == x.dtype()
        && gate.dtype() == x.dtype()
        && crate::cube::row_gate(&gate, &xd)
        && gate.dims()[R - 1] == d
        && y.device() == x.device()
        && gate.device() == x.device()
        && m.device() == x.device()
    {
        let (scale, shift, next_gate) = split_modulation::<R>(m.clone(), x.dtype());
        let g0 = gate.dims()[0];
        let (sum, out) =
            crate::cube::residual_adaptive_norm(x, y, gate.reshape([g0, d]), scale, shift, epsilon);
        return Ok((sum, out, next_gate));
    }
    let sum = crate::gated_residual(x, y, Some(gate))?;
    let (out, next_gate) = modulated_norm(sum.clone(), m, epsilon)?;
    Ok((sum, out, next_gate))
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
/// projection. [`modulation`] then [`modulated_norm`], which a caller whose `cond` repeats (a
/// fixed denoising schedule) may run apart, the modulation once.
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
    let d = x.dims()[R - 1];
    if weight.dims()[1] != 3 * d {
        return Err(KernelError::Shape {
            what: "weight",
            expected: vec![weight.dims()[0], 3 * d],
            got: weight.dims().to_vec(),
        });
    }
    let m = modulation(cond, weight, bias)?;
    modulated_norm(x, &m, epsilon)
}

/// The adaptive norm's modulation `cond·W + b` (`cond` cast to the weight's dtype first),
/// `[B or 1, 3·D]` in the weight's dtype: scale, shift and gate side by side, as
/// [`modulated_norm`] reads them.
///
/// CUDA: the GEMV of [`fused_adaptive_norm`] (f32 accumulation). Elsewhere: burn's `linear` op,
/// bitwise the reference's.
///
/// # Shapes
/// - `cond`: `[B or 1, C]`; `weight`: `[C, N]`; `bias`: `[N]` → `[B or 1, N]`
///
/// # Errors
/// Non-float tensors, `cond` not `C` wide, a bias that is not `[N]`, other devices.
pub fn modulation(
    cond: Tensor<2>,
    weight: Tensor<2>,
    bias: Option<Tensor<1>>,
) -> Result<Tensor<2>, KernelError> {
    check_float("cond", &cond)?;
    check_float("weight", &weight)?;
    let device = weight.device();
    let [c, n] = weight.dims();
    let [cb, cc] = cond.dims();
    if cc != c {
        return Err(KernelError::Shape {
            what: "cond",
            expected: vec![cb, c],
            got: vec![cb, cc],
        });
    }
    check_device("cond", &cond, &device)?;
    if let Some(b) = &bias {
        check_float("bias", b)?;
        check_dims("bias", b, &[n])?;
        check_device("bias", b, &device)?;
    }
    let cond = cond.cast(weight.dtype());
    #[cfg(feature = "cuda")]
    if crate::switch::use_kernel(&weight)
        && crate::switch::kernel_dtype(weight.dtype())
        && bias.as_ref().is_none_or(|b| b.dtype() == weight.dtype())
    {
        return Ok(crate::cube::modulation(cond, weight, bias));
    }
    Ok(reference::modulation(cond, weight, bias))
}

/// The adaptive norm of `x` under a [`modulation`] `m` `[B or 1, 3·D]` (scale, shift, gate):
/// `(out, gate)` as [`fused_adaptive_norm`] returns them, bitwise.
///
/// # Shapes
/// - `x`: `[B, ..., D]`; `m`: `[B or 1, 3·D]`
///
/// # Errors
/// As [`adaptive_norm`]; `m` not `3·D` wide.
pub fn modulated_norm<const R: usize>(
    x: Tensor<R>,
    m: &Tensor<2>,
    epsilon: f64,
) -> Result<(Tensor<R>, Tensor<R>), KernelError> {
    check_float("x", &x)?;
    check_rank2(&x)?;
    check_float("modulation", m)?;
    let d = x.dims()[R - 1];
    let [mb, m3] = m.dims();
    if m3 != 3 * d {
        return Err(KernelError::Shape {
            what: "modulation",
            expected: vec![mb, 3 * d],
            got: vec![mb, m3],
        });
    }
    let (scale, shift, gate) = split_modulation::<R>(m.clone(), x.dtype());
    Ok((adaptive_norm(x, scale, shift, epsilon)?, gate))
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
    fn residual_adaptive_norm_matches_f64_and_rejects_bad_modulations() {
        let (b, t, d) = (2, 3, 16);
        let mut rng = Rng::new(3);
        let (x, y) = (rng.normals(b * t * d, 2.0), rng.normals(b * t * d, 1.0));
        let (g, m) = (rng.normals(d, 0.5), rng.normals(3 * d, 0.5));
        for device in devices() {
            let (sum, out, gate) = residual_adaptive_norm(
                tensor(&x, [b, t, d], &device),
                tensor(&y, [b, t, d], &device),
                tensor(&g, [1, 1, d], &device),
                &tensor(&m, [1, 3 * d], &device),
                1e-6,
            )
            .unwrap();
            let want_sum = oracle::gated_residual(&widen(&x), &widen(&y), Some(&widen(&g)), d);
            let (rel, _) = oracle::errors(&host(sum), &want_sum);
            assert!(rel < 1e-7, "sum: rel {rel}");
            let (scale, shift) = (widen(&m[..d]), widen(&m[d..2 * d]));
            let want = oracle::adaptive_norm(&want_sum, &scale, &shift, b * t, d, 1e-6);
            let (rel, _) = oracle::errors(&host(out), &want);
            assert!(rel < 1e-6, "norm: rel {rel}");
            assert_eq!(gate.dims(), [1, 1, d]);
            assert_eq!(host(gate), widen(&m[2 * d..]));
        }
        let device = Device::flex();
        let x = Tensor::<2>::ones([2, 4], &device);
        for bad in [[1, 8], [3, 12]] {
            assert!(matches!(
                residual_adaptive_norm(
                    x.clone(),
                    x.clone(),
                    Tensor::ones([1, 4], &device),
                    &Tensor::ones(bad, &device),
                    1e-6
                ),
                Err(KernelError::Shape {
                    what: "modulation",
                    ..
                })
            ));
        }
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
