//! Projections packed at load: fused QKV and fused gate/up.
//!
//! On a kernel device the weights are concatenated once into one `[d_in, Σ d_out]` matrix, so one
//! matmul replaces two or three and its output is split into zero-copy views. On the CPU backends
//! the separate projections are kept and run as before, so CPU results stay bitwise unchanged.

use burn::module::Param;
use burn::nn::Linear;
use burn::prelude::*;

use crate::{GluActivation, KernelError, glu, switch};

/// Separate Q/K/V projections (what the checkpoint holds).
#[derive(Module, Debug)]
pub struct SeparateQkv {
    /// `d_in → H·hd`.
    pub q: Linear,
    /// `d_in → KV·hd`.
    pub k: Linear,
    /// `d_in → KV·hd`.
    pub v: Linear,
}

/// The weights of a [`PackedQkv`]: separate (CPU) or packed (kernel devices).
// One per layer, built once: the size difference between the variants does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum QkvWeights {
    /// Three projections, run one after the other.
    Separate(SeparateQkv),
    /// One `d_in → (H + 2·KV)·hd` projection, columns `[Q | K | V]`.
    Packed(Linear),
}

impl QkvWeights {
    /// The weight tensors one forward reads, in order (one packed, or Q, K and V).
    pub fn weights(&self) -> Vec<Tensor<2>> {
        match self {
            Self::Separate(s) => vec![s.q.weight.val(), s.k.weight.val(), s.v.weight.val()],
            Self::Packed(l) => vec![l.weight.val()],
        }
    }
}

/// Concatenates linears along their output columns; a missing bias becomes zeros when another
/// one has a bias.
fn pack(linears: &[&Linear]) -> Linear {
    let weight = Tensor::cat(linears.iter().map(|l| l.weight.val()).collect(), 1);
    let bias = if linears.iter().any(|l| l.bias.is_some()) {
        let parts = linears
            .iter()
            .map(|l| match &l.bias {
                Some(b) => b.val(),
                None => {
                    let w = l.weight.val();
                    Tensor::zeros([w.dims()[1]], (&w.device(), w.dtype()))
                }
            })
            .collect();
        Some(Param::from_tensor(Tensor::cat(parts, 0)))
    } else {
        None
    };
    Linear {
        weight: Param::from_tensor(weight),
        bias,
    }
}

fn check_linear(
    what: &'static str,
    l: &Linear,
    d_in: usize,
    d_out: usize,
) -> Result<(), KernelError> {
    let got = l.weight.dims();
    if got != [d_in, d_out] {
        return Err(KernelError::Shape {
            what,
            expected: vec![d_in, d_out],
            got: got.to_vec(),
        });
    }
    Ok(())
}

/// Splits the last axis of `x` `[..., T, heads·hd]` into `[..., T, heads, hd]` (rank `R1 = R+1`).
fn split_heads<const R: usize, const R1: usize>(
    x: Tensor<R>,
    heads: usize,
    hd: usize,
) -> Tensor<R1> {
    let dims = x.dims();
    let mut shape = [0usize; R1];
    shape[..R - 1].copy_from_slice(&dims[..R - 1]);
    shape[R - 1] = heads;
    shape[R] = hd;
    x.reshape(shape)
}

/// Fused QKV: one matmul on kernel devices, the three projections elsewhere.
#[derive(Module, Debug)]
pub struct PackedQkv {
    /// The weights.
    pub weights: QkvWeights,
    /// Query heads.
    pub num_heads: usize,
    /// Key/value heads.
    pub num_kv_heads: usize,
    /// Head dimension.
    pub head_dim: usize,
}

impl PackedQkv {
    /// Packs when the weights live on a kernel device and fused kernels are enabled
    /// ([`crate::set_fused`]); keeps them separate otherwise.
    ///
    /// # Errors
    /// Weights not `[d_in, H·hd]`, `[d_in, KV·hd]`, `[d_in, KV·hd]`.
    pub fn new(
        q: Linear,
        k: Linear,
        v: Linear,
        num_heads: usize,
        num_kv_heads: usize,
        head_dim: usize,
    ) -> Result<Self, KernelError> {
        let packed = switch::fused_enabled() && switch::is_kernel_device(&q.weight.device());
        Self::build(q, k, v, [num_heads, num_kv_heads, head_dim], packed)
    }

    /// Always packs (also on CPU; for tests and benchmarks).
    ///
    /// # Errors
    /// As [`PackedQkv::new`].
    pub fn packed(
        q: Linear,
        k: Linear,
        v: Linear,
        num_heads: usize,
        num_kv_heads: usize,
        head_dim: usize,
    ) -> Result<Self, KernelError> {
        Self::build(q, k, v, [num_heads, num_kv_heads, head_dim], true)
    }

    fn build(
        q: Linear,
        k: Linear,
        v: Linear,
        [h, kvh, hd]: [usize; 3],
        packed: bool,
    ) -> Result<Self, KernelError> {
        let d_in = q.weight.dims()[0];
        check_linear("q", &q, d_in, h * hd)?;
        check_linear("k", &k, d_in, kvh * hd)?;
        check_linear("v", &v, d_in, kvh * hd)?;
        let weights = if packed {
            QkvWeights::Packed(pack(&[&q, &k, &v]))
        } else {
            QkvWeights::Separate(SeparateQkv { q, k, v })
        };
        Ok(Self {
            weights,
            num_heads: h,
            num_kv_heads: kvh,
            head_dim: hd,
        })
    }

    /// Whether the weights are packed.
    pub fn is_packed(&self) -> bool {
        matches!(self.weights, QkvWeights::Packed(_))
    }

    /// Projects queries, keys and values (keys not rotated). Packed, the three are views of one
    /// matmul output (`[..., T, H + 2·KV, hd]`, narrowed on the head axis).
    ///
    /// # Shapes
    /// - `h`: `[..., T, d_in]` (rank `R`)
    /// - outputs: `[..., T, H, hd]`, `[..., T, KV, hd]`, `[..., T, KV, hd]` (rank `R1 = R + 1`)
    ///
    /// # Errors
    /// `R1 ≠ R + 1` or the last axis of `h` is not `d_in`.
    pub fn forward<const R: usize, const R1: usize>(
        &self,
        h: Tensor<R>,
    ) -> Result<(Tensor<R1>, Tensor<R1>, Tensor<R1>), KernelError> {
        if R1 != R + 1 {
            return Err(KernelError::Argument(
                "PackedQkv::forward: output rank must be R + 1",
            ));
        }
        let (h_, kvh, hd) = (self.num_heads, self.num_kv_heads, self.head_dim);
        let d_in = match &self.weights {
            QkvWeights::Separate(s) => s.q.weight.dims()[0],
            QkvWeights::Packed(l) => l.weight.dims()[0],
        };
        crate::error::check_last("h", &h, d_in)?;
        Ok(match &self.weights {
            QkvWeights::Separate(s) => (
                split_heads(crate::linear(&s.q, h.clone()), h_, hd),
                split_heads(crate::linear(&s.k, h.clone()), kvh, hd),
                split_heads(crate::linear(&s.v, h), kvh, hd),
            ),
            QkvWeights::Packed(l) => {
                let all: Tensor<R1> = split_heads(crate::linear(l, h), h_ + 2 * kvh, hd);
                (
                    all.clone().narrow(R - 1, 0, h_),
                    all.clone().narrow(R - 1, h_, kvh),
                    all.narrow(R - 1, h_ + kvh, kvh),
                )
            }
        })
    }
}

/// Separate gate and up projections.
#[derive(Module, Debug)]
pub struct SeparateGateUp {
    /// `d_in → M`.
    pub gate: Linear,
    /// `d_in → M`.
    pub up: Linear,
}

/// The weights of a [`PackedGateUp`].
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum GateUpWeights {
    /// Two projections.
    Separate(SeparateGateUp),
    /// One `d_in → 2·M` projection, columns `[gate | up]`.
    Packed(Linear),
}

impl GateUpWeights {
    /// The weight tensors one forward reads, in order (one packed, or gate then up).
    pub fn weights(&self) -> Vec<Tensor<2>> {
        match self {
            Self::Separate(s) => vec![s.gate.weight.val(), s.up.weight.val()],
            Self::Packed(l) => vec![l.weight.val()],
        }
    }
}

/// Fused gate/up with the activation: `act(gate(h)) · up(h)` — one matmul and one elementwise
/// kernel on kernel devices.
#[derive(Module, Debug)]
pub struct PackedGateUp {
    /// The weights.
    pub weights: GateUpWeights,
    /// The gate branch's activation.
    #[module(skip)]
    pub activation: GluActivation,
}

impl PackedGateUp {
    /// Packs on a kernel device with fused kernels enabled, keeps them separate otherwise.
    ///
    /// # Errors
    /// Weights not both `[d_in, M]`.
    pub fn new(gate: Linear, up: Linear, activation: GluActivation) -> Result<Self, KernelError> {
        let packed = switch::fused_enabled() && switch::is_kernel_device(&gate.weight.device());
        Self::build(gate, up, activation, packed)
    }

    /// Always packs (also on CPU; for tests and benchmarks).
    ///
    /// # Errors
    /// As [`PackedGateUp::new`].
    pub fn packed(
        gate: Linear,
        up: Linear,
        activation: GluActivation,
    ) -> Result<Self, KernelError> {
        Self::build(gate, up, activation, true)
    }

    fn build(
        gate: Linear,
        up: Linear,
        activation: GluActivation,
        packed: bool,
    ) -> Result<Self, KernelError> {
        let [d_in, m] = gate.weight.dims();
        check_linear("up", &up, d_in, m)?;
        let weights = if packed {
            GateUpWeights::Packed(pack(&[&gate, &up]))
        } else {
            GateUpWeights::Separate(SeparateGateUp { gate, up })
        };
        Ok(Self {
            weights,
            activation,
        })
    }

    /// Whether the weights are packed.
    pub fn is_packed(&self) -> bool {
        matches!(self.weights, GateUpWeights::Packed(_))
    }

    /// `act(gate(h)) · up(h)`.
    ///
    /// # Shapes
    /// - `h`: `[..., d_in]` → `[..., M]`
    ///
    /// # Errors
    /// The last axis of `h` is not `d_in`.
    pub fn forward<const R: usize>(&self, h: Tensor<R>) -> Result<Tensor<R>, KernelError> {
        match &self.weights {
            GateUpWeights::Separate(s) => {
                crate::error::check_last("h", &h, s.gate.weight.dims()[0])?;
                let g = crate::linear(&s.gate, h.clone());
                glu(g, crate::linear(&s.up, h), self.activation)
            }
            GateUpWeights::Packed(l) => {
                let [d_in, m2] = l.weight.dims();
                crate::error::check_last("h", &h, d_in)?;
                let m = m2 / 2;
                if let Some(y) = crate::gemm::linear_glu(l, &h, self.activation) {
                    return Ok(y);
                }
                let both = crate::linear(l, h);
                glu(
                    both.clone().narrow(R - 1, 0, m),
                    both.narrow(R - 1, m, m),
                    self.activation,
                )
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::nn::LinearConfig;

    use super::*;
    use crate::oracle::{self, Rng};
    use crate::test_util::{devices, host, tensor};

    fn lin(d_in: usize, d_out: usize, bias: bool, device: &Device) -> Linear {
        LinearConfig::new(d_in, d_out).with_bias(bias).init(device)
    }

    #[test]
    fn packed_qkv_equals_the_separate_projections() {
        let (t, d, h, kvh, hd) = (5, 24, 4, 1, 8);
        let mut rng = Rng::new(9);
        let x = rng.normals(t * d, 1.0);
        for device in devices() {
            for bias in [false, true] {
                let (q, k, v) = (
                    lin(d, h * hd, bias, &device),
                    lin(d, kvh * hd, bias, &device),
                    lin(d, kvh * hd, bias, &device),
                );
                let sep = PackedQkv::new(q.clone(), k.clone(), v.clone(), h, kvh, hd).unwrap();
                assert!(!sep.is_packed(), "CPU keeps the projections separate");
                let packed = PackedQkv::packed(q, k, v, h, kvh, hd).unwrap();
                let xt = tensor(&x, [t, d], &device);
                let (a, b, c) = sep.forward::<2, 3>(xt.clone()).unwrap();
                let (pa, pb, pc) = packed.forward::<2, 3>(xt).unwrap();
                assert_eq!(pa.dims(), [t, h, hd]);
                assert_eq!(pb.dims(), [t, kvh, hd]);
                for (s, p) in [(a, pa), (b, pb), (c, pc)] {
                    let (rel, _) = oracle::errors(&host(p), &host(s));
                    assert!(rel < 1e-6, "bias={bias}: rel {rel}");
                }
            }
        }
        let device = Device::flex();
        let (q, k, v) = (
            lin(8, 16, false, &device),
            lin(8, 8, false, &device),
            lin(8, 4, false, &device),
        );
        assert!(PackedQkv::new(q, k, v, 2, 1, 8).is_err());
    }

    #[test]
    fn packed_gate_up_equals_the_separate_projections() {
        let (t, d, m) = (3, 16, 40);
        let mut rng = Rng::new(10);
        let x = rng.normals(2 * t * d, 1.0);
        for device in devices() {
            for act in [GluActivation::GeluTanh, GluActivation::Silu] {
                let (g, u) = (lin(d, m, false, &device), lin(d, m, false, &device));
                let sep = PackedGateUp::new(g.clone(), u.clone(), act).unwrap();
                assert!(!sep.is_packed());
                let packed = PackedGateUp::packed(g, u, act).unwrap();
                let xt = tensor(&x, [2, t, d], &device);
                let want = host(sep.forward(xt.clone()).unwrap());
                let got = packed.forward(xt).unwrap();
                assert_eq!(got.dims(), [2, t, m]);
                let (rel, _) = oracle::errors(&host(got), &want);
                assert!(rel < 1e-6, "{act:?}: rel {rel}");
            }
        }
        let device = Device::flex();
        let sep = PackedGateUp::new(
            lin(8, 4, false, &device),
            lin(8, 4, false, &device),
            GluActivation::Silu,
        )
        .unwrap();
        assert!(sep.forward(Tensor::<2>::ones([2, 7], &device)).is_err());
    }
}
