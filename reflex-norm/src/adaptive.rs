//! Pi0.5's adaptive RMSNorm (real checkpoints): `Linear(cond) → (scale, shift, gate)`.

use burn::module::Param;
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::DType;

use crate::NormError;
use crate::rms::check_epsilon;
use crate::stats::{batch_shape, check_last_dim, rms_normalize_f32};

/// Configuration of an [`AdaptiveRmsNorm`].
#[derive(Config, Debug)]
pub struct AdaptiveRmsNormConfig {
    /// Width of the normalised (last) axis.
    pub d_model: usize,
    /// Width of the condition vector (Pi0.5: the expert width).
    pub cond_dim: usize,
    /// Added to the mean square before the reciprocal square root.
    #[config(default = 1e-6)]
    pub epsilon: f64,
}

impl AdaptiveRmsNormConfig {
    /// Builds the norm with a zero `dense` weight and bias (as the reference initialises it), so a
    /// fresh norm is the plain RMS normalisation with gate 0.
    pub fn init(&self, device: &Device) -> AdaptiveRmsNorm {
        let mut dense = LinearConfig::new(self.cond_dim, 3 * self.d_model).init(device);
        dense.weight = Param::from_tensor(Tensor::zeros([self.cond_dim, 3 * self.d_model], device));
        dense.bias = Some(Param::from_tensor(Tensor::zeros(
            [3 * self.d_model],
            device,
        )));
        AdaptiveRmsNorm {
            dense,
            epsilon: self.epsilon,
        }
    }
}

/// Pi0.5's adaptive norm: `(scale, shift, gate) = chunk(dense(cond), 3)` (in that order),
/// `out = norm(x)·(1 + scale) + shift`, and `gate` handed back for the gated residual
/// `x + sublayer(out)·gate`. There is no learned gain.
///
/// Precision mirrors LeRobot 0.6.1's `PiGemmaRMSNorm`: `dense` runs in its weight dtype (the model
/// dtype; `cond` is cast to it), the statistics and the modulation `normed·(1 + scale) + shift`
/// run in f32 (scale and shift upcast), then the output and the gate are cast to `x`'s dtype.
///
/// Checkpoint keys: `…layernorm.dense.weight` `[3·d_model, cond_dim]` (PyTorch layout; burn's
/// [`Linear`] stores it transposed, see [`AdaptiveRmsNorm::from_dense`]) and `…dense.bias`.
#[derive(Module, Debug)]
pub struct AdaptiveRmsNorm {
    /// `cond_dim → 3·d_model`, with bias.
    pub dense: Linear,
    /// Added to the mean square.
    pub epsilon: f64,
}

impl AdaptiveRmsNorm {
    /// Builds the norm from a checkpoint's `dense.weight` in PyTorch layout `[3·d_model, cond_dim]`
    /// and `dense.bias` `[3·d_model]`; the weight is transposed into burn's `[d_in, d_out]`.
    ///
    /// # Errors
    /// [`NormError::Shape`] if the first weight axis is not a multiple of 3 or the bias does not
    /// match it; [`NormError::Config`] for a non-positive `epsilon`.
    pub fn from_dense(
        weight_pt: Tensor<2>,
        bias: Tensor<1>,
        epsilon: f64,
    ) -> Result<Self, NormError> {
        check_epsilon(epsilon)?;
        let [out, cond_dim] = weight_pt.dims();
        if out == 0 || !out.is_multiple_of(3) {
            return Err(NormError::Shape {
                what: "dense.weight (rows must be 3·d_model)",
                expected: vec![3 * out.div_ceil(3).max(1), cond_dim],
                got: vec![out, cond_dim],
            });
        }
        if bias.dims() != [out] {
            return Err(NormError::Shape {
                what: "dense.bias",
                expected: vec![out],
                got: bias.dims().to_vec(),
            });
        }
        Ok(Self {
            dense: Linear {
                weight: Param::from_tensor(weight_pt.transpose()),
                bias: Some(Param::from_tensor(bias)),
            },
            epsilon,
        })
    }

    /// Width of the normalised axis.
    pub fn d_model(&self) -> usize {
        self.dense.weight.dims()[1] / 3
    }

    /// Width of the condition.
    pub fn cond_dim(&self) -> usize {
        self.dense.weight.dims()[0]
    }

    /// The modulation `dense(cond)` split into `(scale, shift, gate)`, each `[B, d_model]` in the
    /// dense weight's dtype. Exposed so a fused kernel can be checked against the same numbers.
    ///
    /// # Shapes
    /// - `cond`: `[B, cond_dim]`
    /// - outputs: three `[B, d_model]`
    ///
    /// # Errors
    /// [`NormError::Shape`] if `cond` is not `[_, cond_dim]`.
    pub fn modulation(&self, cond: Tensor<2>) -> Result<[Tensor<2>; 3], NormError> {
        check_last_dim("cond", &cond, self.cond_dim())?;
        let cond = cond.cast(self.dense.weight.val().dtype());
        let m = self.dense.forward(cond);
        let d = self.d_model();
        Ok([
            m.clone().narrow(1, 0, d),
            m.clone().narrow(1, d, d),
            m.narrow(1, 2 * d, d),
        ])
    }

    /// Normalises `x` under the condition `cond` and returns `(out, gate)`.
    ///
    /// # Shapes
    /// - `x`: `[B, ..., d_model]` (rank ≥ 2; e.g. `[B, T, D]`)
    /// - `cond`: `[B, cond_dim]` or `[1, cond_dim]`, broadcast over every axis between
    /// - `out`: same as `x`, same dtype
    /// - `gate`: `[B, 1, ..., 1, d_model]` (rank of `x`) in `x`'s dtype, ready to broadcast
    ///
    /// # Panics
    /// On shape mismatch (use [`AdaptiveRmsNorm::try_forward`] for a typed error).
    pub fn forward<const R: usize>(&self, x: Tensor<R>, cond: Tensor<2>) -> (Tensor<R>, Tensor<R>) {
        match self.try_forward(x, cond) {
            Ok(v) => v,
            Err(e) => panic!("AdaptiveRmsNorm::forward: {e}"),
        }
    }

    /// [`AdaptiveRmsNorm::forward`] with typed errors.
    ///
    /// # Errors
    /// [`NormError::Shape`] if `x`'s last axis is not `d_model`, `x` has rank < 2, `cond` is not
    /// `[_, cond_dim]`, or the batch sizes neither match nor are 1 for `cond`.
    pub fn try_forward<const R: usize>(
        &self,
        x: Tensor<R>,
        cond: Tensor<2>,
    ) -> Result<(Tensor<R>, Tensor<R>), NormError> {
        let d = self.d_model();
        check_last_dim("x", &x, d)?;
        let xd = x.dims();
        if R < 2 {
            return Err(NormError::Shape {
                what: "x (needs a batch axis)",
                expected: vec![0, d],
                got: xd.to_vec(),
            });
        }
        let [cb, _] = cond.dims();
        if cb != xd[0] && cb != 1 {
            return Err(NormError::Shape {
                what: "cond (batch must match x or be 1)",
                expected: vec![xd[0], self.cond_dim()],
                got: cond.dims().to_vec(),
            });
        }
        let dtype = x.dtype();
        let [scale, shift, gate] = self.modulation(cond)?;
        let bshape = batch_shape::<R>(cb, d);
        let scale = scale.cast(DType::F32).reshape(bshape);
        let shift = shift.cast(DType::F32).reshape(bshape);
        let gate = gate.reshape(bshape).cast(dtype);
        let normed = rms_normalize_f32(x, self.epsilon);
        let out = (normed * (scale + 1.0) + shift).cast(dtype);
        Ok((out, gate))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::RmsNormConfig;
    use crate::test_util::{devices, host, linear_f64, normals, rel_err, rms_rows_f64, tensor};

    /// f64 reference: `(out, gate)` for `x` `[rows·t, d]` with one cond row per batch element.
    fn reference(
        x: &[f64],
        cond: &[f64],
        w_pt: &[f64],
        bias: &[f64],
        (b, t, d, c): (usize, usize, usize, usize),
    ) -> (Vec<f64>, Vec<f64>) {
        // PyTorch layout [3d, c] -> burn layout [c, 3d] for the helper.
        let w: Vec<f64> = (0..c * 3 * d)
            .map(|k| w_pt[(k % (3 * d)) * c + k / (3 * d)])
            .collect();
        let m = linear_f64(cond, &w, bias, c, 3 * d);
        let n = rms_rows_f64(x, d, 1e-6);
        let cb = cond.len() / c;
        let mut out = Vec::with_capacity(n.len());
        let mut gate = Vec::with_capacity(cb * d);
        for bi in 0..b {
            let mr = &m[(bi % cb) * 3 * d..(bi % cb + 1) * 3 * d];
            for ti in 0..t {
                for j in 0..d {
                    out.push(n[(bi * t + ti) * d + j] * (1.0 + mr[j]) + mr[d + j]);
                }
            }
        }
        for bi in 0..cb {
            gate.extend_from_slice(&m[bi * 3 * d + 2 * d..(bi + 1) * 3 * d]);
        }
        (out, gate)
    }

    fn f64s(v: &[f32]) -> Vec<f64> {
        v.iter().map(|&x| f64::from(x)).collect()
    }

    #[test]
    fn matches_f64_reference_rank3_rank2_and_broadcast_cond() {
        let (d, c) = (48, 16);
        let w = normals(10, 3 * d * c, 0.25);
        let bias = normals(11, 3 * d, 0.1);
        for device in devices() {
            let norm = AdaptiveRmsNorm::from_dense(
                tensor(w.clone(), [3 * d, c], &device),
                tensor(bias.clone(), [3 * d], &device),
                1e-6,
            )
            .unwrap();
            assert_eq!((norm.d_model(), norm.cond_dim()), (d, c));
            for (b, t, cb) in [(2, 5, 2), (3, 4, 1), (2, 1, 2)] {
                let x = normals(12 + b as u64, b * t * d, 2.0);
                let cond = normals(20 + cb as u64, cb * c, 1.0);
                let (want_out, want_gate) = reference(
                    &f64s(&x),
                    &f64s(&cond),
                    &f64s(&w),
                    &f64s(&bias),
                    (b, t, d, c),
                );
                let cond_t = tensor(cond.clone(), [cb, c], &device);
                let (out, gate) = if t == 1 {
                    let (o, g) = norm.forward(tensor(x.clone(), [b, d], &device), cond_t);
                    assert_eq!(g.dims(), [cb, d]);
                    (host(o), host(g))
                } else {
                    let (o, g) = norm.forward(tensor(x.clone(), [b, t, d], &device), cond_t);
                    assert_eq!(g.dims(), [cb, 1, d]);
                    (host(o), host(g))
                };
                let (eo, eg) = (rel_err(&out, &want_out), rel_err(&gate, &want_gate));
                assert!(
                    eo < 2e-6 && eg < 2e-6,
                    "b={b} t={t} cb={cb}: out {eo}, gate {eg}"
                );
            }
        }
    }

    #[test]
    fn zero_dense_is_plain_rms_normalisation_with_zero_gate() {
        let device = Device::flex();
        let d = 32;
        let norm = AdaptiveRmsNormConfig::new(d, 8).init(&device);
        let plain = RmsNormConfig::new(d).init(&device);
        let x = tensor(normals(3, 3 * 7 * d, 5.0), [3, 7, d], &device);
        let cond = tensor(normals(4, 3 * 8, 1.0), [3, 8], &device);
        let (out, gate) = norm.forward(x.clone(), cond);
        assert_eq!(host(out), host(plain.forward(x)));
        assert!(host(gate).iter().all(|g| *g == 0.0));
    }

    #[test]
    fn bad_shapes_are_typed_errors() {
        let device = Device::flex();
        let norm = AdaptiveRmsNormConfig::new(16, 8).init(&device);
        let x = Tensor::<3>::zeros([2, 3, 16], &device);
        let bad_cond_width = norm.try_forward(x.clone(), Tensor::zeros([2, 7], &device));
        let bad_cond_batch = norm.try_forward(x.clone(), Tensor::zeros([3, 8], &device));
        let bad_x = norm.try_forward(
            Tensor::<3>::zeros([2, 3, 15], &device),
            Tensor::zeros([2, 8], &device),
        );
        for r in [bad_cond_width, bad_cond_batch, bad_x] {
            assert!(matches!(r, Err(NormError::Shape { .. })));
        }
        let w = Tensor::<2>::zeros([47, 8], &device);
        assert!(AdaptiveRmsNorm::from_dense(w, Tensor::zeros([47], &device), 1e-6).is_err());
        let w = Tensor::<2>::zeros([48, 8], &device);
        assert!(AdaptiveRmsNorm::from_dense(w, Tensor::zeros([47], &device), 1e-6).is_err());
    }
}
