//! Generic pre-norm decoder layer pieces (HF Gemma / Llama naming): the norm (plain or
//! adaptive), the Q/K/V/O projections, the gated MLP, a whole layer split at the attention so
//! that callers can run attention over cached keys, and a stack of layers.
//!
//! The split is what lets one layer type serve a prefix encode, a denoising step over a cache
//! and a joint forward of several experts ([`crate::nn::mixture`]): the caller projects Q/K/V
//! with [`DecoderLayer::pre_attention`], rotates and attends however the model needs, then
//! finishes with [`DecoderLayer::post_attention`].

use burn::nn::{Embedding, Linear};
use burn::prelude::*;
use reflex_kernels::{
    GateUpWeights, L2Prefetch, PackedGateUp, PackedQkv, QkvWeights, SeparateGateUp, gated_residual,
    linear,
};
use reflex_norm::{AdaptiveRmsNorm, AdaptiveRmsNormConfig, RmsNorm, RmsNormConfig};

use super::activation::Activation;

use crate::loader::VarBuilder;

/// Shape and flavour of one decoder layer.
#[derive(Config, Debug, PartialEq)]
pub struct DecoderLayerConfig {
    /// Hidden width.
    pub d_model: usize,
    /// MLP inner width.
    pub mlp_dim: usize,
    /// Query heads.
    pub num_heads: usize,
    /// Key/value heads.
    pub num_kv_heads: usize,
    /// Head dimension.
    pub head_dim: usize,
    /// RMSNorm epsilon.
    #[config(default = 1e-6)]
    pub rms_norm_eps: f64,
    /// Gemma's `(1 + w)` norm gain when true, Llama's `w` when false.
    #[config(default = true)]
    pub unit_offset: bool,
    /// MLP activation.
    #[config(default = "Activation::GeluTanh")]
    pub activation: Activation,
    /// `Some(cond_dim)`: every norm is Pi0.5's adaptive norm (`dense: cond → 3·d_model`).
    #[config(default = "None")]
    pub adaptive_cond_dim: Option<usize>,
    /// Biases on q/k/v/o.
    #[config(default = false)]
    pub attention_bias: bool,
}

/// Where a decoder norm computes its statistics (`mean(x²)`, the reciprocal square root and the
/// modulation): the models' f32, or the activation dtype for the BF16 stability study.
///
/// Set on a whole model with [`crate::PiModel::set_norm_statistics`]. Only
/// [`NormStatistics::F32`] is the reference behaviour; [`NormStatistics::ActivationDtype`]
/// exists for studies only and loses precision (reflex-norm's
/// [`reflex_norm::rms_norm_activation_dtype`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NormStatistics {
    /// f32 statistics whatever the activation dtype (reflex-norm's contract; the reference
    /// models' order of operations): through `reflex_kernels::rms_norm` /
    /// `reflex_kernels::fused_adaptive_norm`. The default.
    #[default]
    F32,
    /// Every op of the norm in the activation dtype (bf16 in a bf16 model), no f32 cast:
    /// `x · rsqrt(mean(x²) + eps) · (1 + w)`, and for the adaptive norm
    /// `norm(x)·(1 + scale) + shift` (the modulation `dense(cond)` still in its weight's dtype,
    /// the gate returned as on the f32 path). Plain burn ops (no fused kernel). Studies only.
    ActivationDtype,
}

/// The two kinds of decoder norm.
#[derive(Module, Debug)]
pub enum DecoderNormKind {
    /// `RMSNorm(x)·(1 + w)` (Gemma) or `w·RMSNorm(x)` (Llama).
    Rms(RmsNorm),
    /// `RMSNorm(x)·(1 + scale) + shift`, gate out.
    Adaptive(AdaptiveRmsNorm),
}

/// A decoder norm: Gemma/Llama RMSNorm, or Pi0.5's adaptive norm which also returns a gate for
/// the residual; plus where it computes its statistics ([`NormStatistics`], f32 unless a
/// study sets it).
#[derive(Module, Debug)]
pub struct DecoderNorm {
    /// The norm and its parameters.
    pub kind: DecoderNormKind,
    /// Where the statistics are computed (not a parameter: never loaded or saved).
    #[module(skip)]
    pub statistics: NormStatistics,
}

impl From<DecoderNormKind> for DecoderNorm {
    /// The norm with f32 statistics.
    fn from(kind: DecoderNormKind) -> Self {
        Self {
            kind,
            statistics: NormStatistics::F32,
        }
    }
}

impl DecoderNorm {
    /// Where this norm computes its statistics.
    pub fn statistics(&self) -> NormStatistics {
        self.statistics
    }

    /// Sets where this norm computes its statistics ([`NormStatistics::ActivationDtype`] is for
    /// studies only).
    pub fn set_statistics(&mut self, statistics: NormStatistics) {
        self.statistics = statistics;
    }

    /// Loads the norm at `vb` (`…norm.weight`, or `…norm.dense.{weight,bias}` when adaptive),
    /// in f32 whatever the compute dtype, as the reference keeps them; f32 statistics.
    pub fn load(
        vb: &VarBuilder,
        d: usize,
        eps: f64,
        unit_offset: bool,
        cond: Option<usize>,
    ) -> Self {
        let kind = match cond {
            None => {
                let w = vb.tensor_f32("weight", [d]);
                match RmsNorm::from_weight(w, eps, unit_offset) {
                    Ok(n) => DecoderNormKind::Rms(n),
                    // Only an invalid epsilon fails, and configs validate it first.
                    Err(_) => DecoderNormKind::Rms(
                        RmsNormConfig::new(d)
                            .with_unit_offset(unit_offset)
                            .init(vb.device()),
                    ),
                }
            }
            Some(c) => {
                let dense = vb.pp("dense");
                let w = dense.tensor_f32("weight", [3 * d, c]);
                let b = dense.tensor_f32("bias", [3 * d]);
                match AdaptiveRmsNorm::from_dense(w, b, eps) {
                    Ok(n) => DecoderNormKind::Adaptive(n),
                    // A placeholder after a recorded load problem: loading fails anyway.
                    Err(_) => DecoderNormKind::Adaptive(
                        AdaptiveRmsNormConfig::new(d, c).init(vb.device()),
                    ),
                }
            }
        };
        kind.into()
    }

    /// Normalises `x` through reflex-kernels (FlashNorm / FusedAdaLN on CUDA, the norm crate's
    /// ops elsewhere); an adaptive norm needs `cond` and returns its gate. With
    /// [`NormStatistics::ActivationDtype`] (studies only), reflex-norm's activation-dtype ops
    /// instead.
    ///
    /// # Shapes
    /// - `x`: `[T, d]`
    /// - `cond`: `[1, cond_dim]` (adaptive only)
    /// - outputs: `[T, d]` and the gate `[1, d]`
    pub fn forward(
        &self,
        x: Tensor<2>,
        cond: Option<&Tensor<2>>,
    ) -> crate::Result<(Tensor<2>, Option<Tensor<2>>)> {
        let f32_stats = self.statistics == NormStatistics::F32;
        match (&self.kind, cond) {
            (DecoderNormKind::Rms(n), _) if f32_stats => Ok((
                reflex_kernels::rms_norm(x, n.weight.val(), n.epsilon, n.unit_offset)?,
                None,
            )),
            (DecoderNormKind::Rms(n), _) => {
                check_width("norm input", &x, n.d_model())?;
                Ok((
                    reflex_norm::rms_norm_activation_dtype(
                        x,
                        n.weight.val(),
                        n.epsilon,
                        n.unit_offset,
                    ),
                    None,
                ))
            }
            (DecoderNormKind::Adaptive(n), Some(c)) => {
                let bias = n.dense.bias.as_ref().map(|b| b.val());
                let (y, g) = if f32_stats {
                    reflex_kernels::fused_adaptive_norm(
                        x,
                        c.clone(),
                        n.dense.weight.val(),
                        bias,
                        n.epsilon,
                    )?
                } else {
                    check_width("norm input", &x, n.d_model())?;
                    check_width("norm condition", c, n.cond_dim())?;
                    reflex_norm::fused_adaptive_norm_activation_dtype(
                        x,
                        c.clone(),
                        n.dense.weight.val(),
                        bias,
                        n.epsilon,
                    )
                };
                Ok((y, Some(g)))
            }
            (DecoderNormKind::Adaptive(_), None) => Err(crate::ModelError::Config(
                "an adaptive norm needs a condition".into(),
            )),
        }
    }

    /// The (gated) residual `x + y·gate` and this norm of the sum: (the sum, the normed sum, the
    /// norm's gate). One fused kernel on CUDA for a plain RMSNorm with f32 statistics after an
    /// ungated residual ([`reflex_kernels::residual_rms_norm`]) and for an adaptive norm with its
    /// `modulation` made beforehand after a gated one ([`reflex_kernels::residual_adaptive_norm`]);
    /// everything else as the two ops. Bitwise the two ops on CPU.
    ///
    /// # Shapes
    /// - `x`, `y`: `[T, d]`; `gate`: `[1, d]`; `cond`: `[1, cond_dim]` (adaptive only)
    pub fn forward_residual(
        &self,
        x: Tensor<2>,
        y: Tensor<2>,
        gate: Option<Tensor<2>>,
        cond: Option<&Tensor<2>>,
        modulation: Option<&Tensor<2>>,
    ) -> crate::Result<(Tensor<2>, Tensor<2>, Option<Tensor<2>>)> {
        if let (DecoderNormKind::Rms(n), None, NormStatistics::F32) =
            (&self.kind, &gate, self.statistics)
        {
            let (sum, h) =
                reflex_kernels::residual_rms_norm(x, y, n.weight.val(), n.epsilon, n.unit_offset)?;
            return Ok((sum, h, None));
        }
        if let (DecoderNormKind::Adaptive(n), NormStatistics::F32, Some(g), Some(m)) =
            (&self.kind, self.statistics, &gate, modulation)
        {
            let (sum, h, next) =
                reflex_kernels::residual_adaptive_norm(x, y, g.clone(), m, n.epsilon)?;
            return Ok((sum, h, Some(next)));
        }
        let sum = gated_residual(x, y, gate)?;
        let (h, g) = self.forward_modulated(sum.clone(), cond, modulation)?;
        Ok((sum, h, g))
    }

    /// An adaptive norm's modulation under `cond` (`[1, 3·d]`: scale, shift, gate), for
    /// [`DecoderNorm::forward_modulated`]: made once where `cond` repeats (the expert's fixed
    /// time schedule). `None` for a plain norm or activation-dtype statistics.
    ///
    /// # Errors
    /// A `cond` of another width than the norm's condition.
    pub fn modulation(&self, cond: &Tensor<2>) -> crate::Result<Option<Tensor<2>>> {
        match (&self.kind, self.statistics) {
            (DecoderNormKind::Adaptive(n), NormStatistics::F32) => {
                let bias = n.dense.bias.as_ref().map(|b| b.val());
                Ok(Some(reflex_kernels::modulation(
                    cond.clone(),
                    n.dense.weight.val(),
                    bias,
                )?))
            }
            _ => Ok(None),
        }
    }

    /// [`DecoderNorm::forward`] with the adaptive norm's modulation made beforehand
    /// ([`DecoderNorm::modulation`] of the same `cond`): bitwise the same outputs, without the
    /// GEMV. Without a modulation (or for a plain norm), [`DecoderNorm::forward`].
    ///
    /// # Shapes
    /// - `x`: `[T, d]`; `modulation`: `[1, 3·d]`; outputs as [`DecoderNorm::forward`]
    pub fn forward_modulated(
        &self,
        x: Tensor<2>,
        cond: Option<&Tensor<2>>,
        modulation: Option<&Tensor<2>>,
    ) -> crate::Result<(Tensor<2>, Option<Tensor<2>>)> {
        if let (DecoderNormKind::Adaptive(n), NormStatistics::F32, Some(m)) =
            (&self.kind, self.statistics, modulation)
        {
            let (y, g) = reflex_kernels::modulated_norm(x, m, n.epsilon)?;
            return Ok((y, Some(g)));
        }
        self.forward(x, cond)
    }
}

/// The shape check of the activation-dtype path (the f32 path's kernels check their own).
fn check_width(what: &str, x: &Tensor<2>, d: usize) -> crate::Result<()> {
    let dims = x.dims();
    if dims[1] == d {
        Ok(())
    } else {
        Err(crate::ModelError::Shape {
            what: what.into(),
            expected: format!("[_, {d}]"),
            got: format!("{dims:?}"),
        })
    }
}

/// Columns `start..start + len` of `l` as a linear (views of its weight and bias).
fn column_view(l: &Linear, start: usize, len: usize) -> Linear {
    Linear {
        weight: burn::module::Param::from_tensor(l.weight.val().narrow(1, start, len)),
        bias: l
            .bias
            .as_ref()
            .map(|b| burn::module::Param::from_tensor(b.val().narrow(0, start, len))),
    }
}

/// Q/K/V/O projections of one attention block.
#[derive(Module, Debug)]
pub struct AttentionProj {
    /// `d_model → H·hd`.
    pub q_proj: Linear,
    /// `d_kv_in → KV·hd`.
    pub k_proj: Linear,
    /// `d_kv_in → KV·hd`.
    pub v_proj: Linear,
    /// `H·hd → d_model`.
    pub o_proj: Linear,
    /// Q/K/V packed into one `d_model → (H + 2·KV)·hd` matmul (self-attention on a kernel
    /// device, packed at load); `q_proj`/`k_proj`/`v_proj` are then column views of it.
    pub packed_qkv: Option<PackedQkv>,
    /// Query heads.
    pub num_heads: usize,
    /// Key/value heads.
    pub num_kv_heads: usize,
    /// Head dimension.
    pub head_dim: usize,
}

impl AttentionProj {
    /// Loads `q_proj`, `k_proj`, `v_proj`, `o_proj` under `vb`. `d_kv_in` is the input width of
    /// k/v (the hidden width for self-attention; other widths for cross-attention variants).
    #[allow(clippy::too_many_arguments)]
    pub fn load(
        vb: &VarBuilder,
        d_model: usize,
        d_kv_in: usize,
        num_heads: usize,
        num_kv_heads: usize,
        head_dim: usize,
        bias: bool,
        out_name: &str,
    ) -> Self {
        let proj = Self {
            q_proj: vb.linear("q_proj", d_model, num_heads * head_dim, bias),
            k_proj: vb.linear("k_proj", d_kv_in, num_kv_heads * head_dim, bias),
            v_proj: vb.linear("v_proj", d_kv_in, num_kv_heads * head_dim, bias),
            o_proj: vb.linear(out_name, num_heads * head_dim, d_model, bias),
            packed_qkv: None,
            num_heads,
            num_kv_heads,
            head_dim,
        };
        let pack = d_kv_in == d_model
            && reflex_kernels::fused_enabled()
            && reflex_kernels::is_kernel_device(&proj.q_proj.weight.device());
        if pack { proj.into_packed() } else { proj }
    }

    /// Packs Q/K/V into one matmul ([`AttentionProj::packed_qkv`]); `q_proj`/`k_proj`/`v_proj`
    /// become column views of the packed weight, so it is held once. Unchanged when the three
    /// do not share an input width (cross-attention) or a weight is misshaped (a placeholder
    /// after a recorded load problem: loading fails anyway).
    pub fn into_packed(self) -> Self {
        let Ok(packed) = PackedQkv::packed(
            self.q_proj.clone(),
            self.k_proj.clone(),
            self.v_proj.clone(),
            self.num_heads,
            self.num_kv_heads,
            self.head_dim,
        ) else {
            return self;
        };
        let QkvWeights::Packed(l) = &packed.weights else {
            return self;
        };
        let [h, kv] = [self.num_heads, self.num_kv_heads].map(|n| n * self.head_dim);
        Self {
            q_proj: column_view(l, 0, h),
            k_proj: column_view(l, h, kv),
            v_proj: column_view(l, h + kv, kv),
            packed_qkv: Some(packed),
            ..self
        }
    }

    /// Projects queries, keys and values (keys not rotated).
    ///
    /// # Shapes
    /// - `h`: `[..., T, d_model]` (rank `R`)
    /// - outputs: `[..., T, H, hd]`, `[..., T, KV, hd]`, `[..., T, KV, hd]` (rank `R + 1`)
    pub fn qkv<const R: usize, const R1: usize>(
        &self,
        h: Tensor<R>,
    ) -> (Tensor<R1>, Tensor<R1>, Tensor<R1>) {
        let split = |x: Tensor<R>, heads: usize| -> Tensor<R1> {
            let dims = x.dims();
            let mut shape = [0usize; R1];
            shape[..R - 1].copy_from_slice(&dims[..R - 1]);
            shape[R - 1] = heads;
            shape[R] = self.head_dim;
            x.reshape(shape)
        };
        if let Some(p) = &self.packed_qkv
            && let Ok(qkv) = p.forward(h.clone())
        {
            return qkv;
        }
        (
            split(linear(&self.q_proj, h.clone()), self.num_heads),
            split(linear(&self.k_proj, h.clone()), self.num_kv_heads),
            split(linear(&self.v_proj, h), self.num_kv_heads),
        )
    }

    /// The weight tensors [`AttentionProj::qkv`] reads: the packed one, or Q, K and V.
    pub fn qkv_weights(&self) -> Vec<Tensor<2>> {
        match &self.packed_qkv {
            Some(p) => p.weights.weights(),
            None => [&self.q_proj, &self.k_proj, &self.v_proj]
                .map(|l| l.weight.val())
                .into(),
        }
    }

    /// Merges heads and applies the output projection.
    ///
    /// # Shapes
    /// - `a`: `[..., T, H, hd]` (rank `R1`)
    /// - output: `[..., T, d_model]` (rank `R`)
    pub fn out<const R1: usize, const R: usize>(&self, a: Tensor<R1>) -> Tensor<R> {
        let dims = a.dims();
        let mut shape = [0usize; R];
        shape[..R - 1].copy_from_slice(&dims[..R - 1]);
        shape[R - 1] = self.num_heads * self.head_dim;
        linear(&self.o_proj, a.reshape(shape))
    }
}

/// The key of a pre-packed gate/up projection (`reflex convert --pack-fused`).
pub const PACKED_GATE_UP: &str = "gate_up_proj";

/// Gated MLP `down(act(gate(h)) ⊙ up(h))` (GeGLU for Gemma, SwiGLU for Llama).
#[derive(Module, Debug)]
pub struct GatedMlp {
    /// `d_model → mlp_dim` gate and up projections with the activation: packed into one matmul
    /// plus one fused kernel on CUDA, the two projections and the reference ops elsewhere.
    pub gate_up: PackedGateUp,
    /// `mlp_dim → d_model`.
    pub down_proj: Linear,
}

impl GatedMlp {
    /// Loads `gate_proj`, `up_proj`, `down_proj` (no biases) under `vb`; gate/up are packed when
    /// `vb`'s device runs fused kernels ([`reflex_kernels::set_fused`] decides, at load).
    ///
    /// A checkpoint that `reflex convert --pack-fused` wrote holds one `gate_up_proj` instead
    /// (`[2·mlp_dim, d_model]`, gate rows first): its two halves are the same strided views of
    /// the same values, so the result is bitwise the unpacked checkpoint's.
    pub fn load(vb: &VarBuilder, d_model: usize, mlp_dim: usize, activation: Activation) -> Self {
        let (gate, up) = if vb.contains(&format!("{PACKED_GATE_UP}.weight")) {
            let w = vb
                .linear(PACKED_GATE_UP, d_model, 2 * mlp_dim, false)
                .weight
                .val();
            // A misshaped tensor came back as a recorded placeholder: loading fails anyway.
            let whole = w.dims() != [d_model, 2 * mlp_dim];
            let half = |i: usize| Linear {
                weight: burn::module::Param::from_tensor(if whole {
                    w.clone()
                } else {
                    w.clone().narrow(1, i * mlp_dim, mlp_dim)
                }),
                bias: None,
            };
            (half(0), half(1))
        } else {
            (
                vb.linear("gate_proj", d_model, mlp_dim, false),
                vb.linear("up_proj", d_model, mlp_dim, false),
            )
        };
        let act = activation.glu();
        let gate_up = PackedGateUp::new(gate.clone(), up.clone(), act).unwrap_or_else(|_| {
            // A placeholder after a recorded load problem (a missing tensor): loading fails anyway.
            PackedGateUp {
                weights: GateUpWeights::Separate(SeparateGateUp { gate, up }),
                activation: act,
            }
        });
        Self {
            gate_up,
            down_proj: vb.linear("down_proj", mlp_dim, d_model, false),
        }
    }

    /// One launch where the fused MLP takes it ([`reflex_kernels::mlp_glu`]: CUDA, packed
    /// weights, the expert's few rows, [`reflex_kernels::set_fused_mlp`] on), otherwise gate/up
    /// with the activation, then down.
    ///
    /// # Shapes
    /// - `h`: `[..., d_model]` → `[..., d_model]`
    pub fn forward<const R: usize>(&self, h: Tensor<R>) -> crate::Result<Tensor<R>> {
        if let GateUpWeights::Packed(gate_up) = &self.gate_up.weights
            && let Some(y) =
                reflex_kernels::mlp_glu(gate_up, &self.down_proj, &h, self.gate_up.activation)
        {
            return Ok(y);
        }
        Ok(linear(&self.down_proj, self.gate_up.forward(h)?))
    }
}

/// One pre-norm decoder layer: `x + attn(norm(x))`, then `x + mlp(norm(x))` (gated residuals
/// with adaptive norms).
#[derive(Module, Debug)]
pub struct DecoderLayer {
    /// Norm before attention.
    pub input_layernorm: DecoderNorm,
    /// Attention projections.
    pub self_attn: AttentionProj,
    /// Norm before the MLP.
    pub post_attention_layernorm: DecoderNorm,
    /// The MLP.
    pub mlp: GatedMlp,
}

/// What [`DecoderLayer::pre_attention`] hands to the caller's attention.
#[derive(Debug, Clone)]
pub struct Projected {
    /// Queries `[T, H, hd]`, not rotated.
    pub q: Tensor<3>,
    /// Keys `[T, KV, hd]`, not rotated.
    pub k: Tensor<3>,
    /// Values `[T, KV, hd]`.
    pub v: Tensor<3>,
    /// The attention residual gate (adaptive norms only), `[1, d_model]`.
    pub gate: Option<Tensor<2>>,
}

impl DecoderLayer {
    /// Sets the statistics of both norms of the layer.
    pub fn set_norm_statistics(&mut self, statistics: NormStatistics) {
        self.input_layernorm.set_statistics(statistics);
        self.post_attention_layernorm.set_statistics(statistics);
    }

    /// Loads one layer under `vb` (`…layers.{i}`).
    pub fn load(vb: &VarBuilder, c: &DecoderLayerConfig) -> Self {
        Self::load_with_kv_input(vb, c, c.d_model)
    }

    /// [`DecoderLayer::load`] with `k_proj`/`v_proj` taking `d_kv_in` inputs instead of
    /// `d_model`: SmolVLA's cross-attending expert layers project the VLM's cached K/V rows
    /// (`kv_heads · head_dim` wide), not the expert's hidden state.
    pub fn load_with_kv_input(vb: &VarBuilder, c: &DecoderLayerConfig, d_kv_in: usize) -> Self {
        let norm = |name: &str| {
            DecoderNorm::load(
                &vb.pp(name),
                c.d_model,
                c.rms_norm_eps,
                c.unit_offset,
                c.adaptive_cond_dim,
            )
        };
        Self {
            input_layernorm: norm("input_layernorm"),
            self_attn: AttentionProj::load(
                &vb.pp("self_attn"),
                c.d_model,
                d_kv_in,
                c.num_heads,
                c.num_kv_heads,
                c.head_dim,
                c.attention_bias,
                "o_proj",
            ),
            post_attention_layernorm: norm("post_attention_layernorm"),
            mlp: GatedMlp::load(&vb.pp("mlp"), c.d_model, c.mlp_dim, c.activation),
        }
    }

    /// The first half of the layer: input norm and Q/K/V projection.
    ///
    /// # Shapes
    /// - `x`: `[T, d_model]`; `cond`: `[1, cond_dim]` for adaptive norms
    pub fn pre_attention(
        &self,
        x: &Tensor<2>,
        cond: Option<&Tensor<2>>,
    ) -> crate::Result<Projected> {
        self.pre_attention_modulated(x, cond, None)
    }

    /// [`DecoderLayer::pre_attention`] with the input norm's modulation made beforehand
    /// ([`DecoderNorm::modulation`]).
    pub fn pre_attention_modulated(
        &self,
        x: &Tensor<2>,
        cond: Option<&Tensor<2>>,
        modulation: Option<&Tensor<2>>,
    ) -> crate::Result<Projected> {
        let (h, gate) = self
            .input_layernorm
            .forward_modulated(x.clone(), cond, modulation)?;
        Ok(self.project(h, gate))
    }

    /// [`DecoderLayer::pre_attention`] of an input already through the input norm (`h` and its
    /// gate, as [`DecoderLayer::post_attention_into`] hands them on).
    pub fn project(&self, h: Tensor<2>, gate: Option<Tensor<2>>) -> Projected {
        let (q, k, v) = self.self_attn.qkv::<2, 3>(h);
        Projected { q, k, v, gate }
    }

    /// The weights `mode` warms in L2 after this layer's QKV projection
    /// ([`reflex_kernels::prefetch_l2`]), in the order a step reads them: the output
    /// projection, gate/up, down, then `next`'s QKV ([`L2Prefetch::weights`] of those four).
    pub fn prefetch_after_qkv(
        &self,
        next: Option<&DecoderLayer>,
        mode: L2Prefetch,
    ) -> Vec<Tensor<2>> {
        // Made only for the modes that take them: with the prefetch off, the step's hot path
        // clones no tensor and allocates nothing here.
        let groups: [&dyn Fn() -> Vec<Tensor<2>>; 4] = [
            &|| vec![self.self_attn.o_proj.weight.val()],
            &|| self.mlp.gate_up.weights.weights(),
            &|| vec![self.mlp.down_proj.weight.val()],
            &|| next.map(|n| n.self_attn.qkv_weights()).unwrap_or_default(),
        ];
        groups
            .iter()
            .take(mode.weights())
            .flat_map(|g| g())
            .collect()
    }

    /// The second half: output projection and (gated) residual, then norm, MLP and residual.
    ///
    /// # Shapes
    /// - `x`: the layer input `[T, d_model]`; `attn`: attention output `[T, H, hd]`
    /// - output: `[T, d_model]`
    pub fn post_attention(
        &self,
        x: Tensor<2>,
        attn: Tensor<3>,
        gate: Option<Tensor<2>>,
        cond: Option<&Tensor<2>>,
    ) -> crate::Result<Tensor<2>> {
        let (x, h, gate) = self.post_attention_layernorm.forward_residual(
            x,
            self.self_attn.out::<3, 2>(attn),
            gate,
            cond,
            None,
        )?;
        Ok(gated_residual(x, self.mlp.forward(h)?, gate)?)
    }

    /// [`DecoderLayer::post_attention`] with the next norm (the next layer's input norm, or the
    /// stack's final norm) applied to the output in the same step: (the output, the normed
    /// output, that norm's gate), so the last residual and the next norm can fuse.
    /// `modulations`: this layer's post-attention norm's and the next norm's, made beforehand
    /// ([`DecoderNorm::modulation`]; `None` computes them from `cond`).
    ///
    /// # Shapes
    /// - as [`DecoderLayer::post_attention`]; the normed output `[T, d_model]`
    pub fn post_attention_into(
        &self,
        x: Tensor<2>,
        attn: Tensor<3>,
        gate: Option<Tensor<2>>,
        cond: Option<&Tensor<2>>,
        next: &DecoderNorm,
        [post, after]: [Option<&Tensor<2>>; 2],
    ) -> crate::Result<(Tensor<2>, Tensor<2>, Option<Tensor<2>>)> {
        let (x, h, gate) = self.post_attention_layernorm.forward_residual(
            x,
            self.self_attn.out::<3, 2>(attn),
            gate,
            cond,
            post,
        )?;
        next.forward_residual(x, self.mlp.forward(h)?, gate, cond, after)
    }
}

/// A decoder stack in HF layout (`embed_tokens`, `layers.{i}`, `norm`).
#[derive(Module, Debug)]
pub struct Decoder {
    /// Token embedding table `[vocab, d_model]` (absent for action experts).
    pub embed_tokens: Option<Embedding>,
    /// The layers.
    pub layers: Vec<DecoderLayer>,
    /// Final norm.
    pub norm: DecoderNorm,
}

impl Decoder {
    /// Every norm's modulation under `cond` ([`DecoderNorm::modulation`]), in the order the
    /// stack runs them: each layer's input then post-attention norm, then the final norm. Empty
    /// unless every norm is adaptive with f32 statistics (Pi0.5's expert).
    ///
    /// # Errors
    /// A `cond` of another width than the norms' condition.
    pub fn modulations(&self, cond: &Tensor<2>) -> crate::Result<Vec<Tensor<2>>> {
        let norms = self
            .layers
            .iter()
            .flat_map(|l| [&l.input_layernorm, &l.post_attention_layernorm])
            .chain([&self.norm]);
        let mut out = Vec::new();
        for n in norms {
            match n.modulation(cond)? {
                Some(m) => out.push(m),
                None => return Ok(Vec::new()),
            }
        }
        Ok(out)
    }

    /// Sets the statistics of every norm of the stack: both norms of every layer and the final
    /// norm ([`NormStatistics::ActivationDtype`] is for studies only).
    pub fn set_norm_statistics(&mut self, statistics: NormStatistics) {
        for layer in &mut self.layers {
            layer.set_norm_statistics(statistics);
        }
        self.norm.set_statistics(statistics);
    }

    /// The norms of the stack, layer by layer (input, post-attention), then the final norm.
    pub fn norms(&self) -> impl Iterator<Item = &DecoderNorm> {
        self.layers
            .iter()
            .flat_map(|l| [&l.input_layernorm, &l.post_attention_layernorm])
            .chain(std::iter::once(&self.norm))
    }

    /// Loads `depth` layers and the final norm under `vb` (the HF `…model` node), and the
    /// embedding table when `embed` is `Some(table)` (loaded by the caller, which knows about
    /// tied weights).
    pub fn load(
        vb: &VarBuilder,
        c: &DecoderLayerConfig,
        depth: usize,
        embed: Option<Embedding>,
    ) -> Self {
        let layers = (0..depth)
            .map(|i| DecoderLayer::load(&vb.pp("layers").pp(i), c))
            .collect();
        let norm = DecoderNorm::load(
            &vb.pp("norm"),
            c.d_model,
            c.rms_norm_eps,
            c.unit_offset,
            c.adaptive_cond_dim,
        );
        Self {
            embed_tokens: embed,
            layers,
            norm,
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::{DType, TensorData};

    use super::*;
    use crate::Noise;
    use crate::pi0::{LoadOptions, PiModel};
    use crate::testing::{fixture_config, fixture_dir, fixture_inputs, rel_err, seeded, values};

    fn tensor<const R: usize>(v: Vec<f32>, shape: [usize; R], dtype: DType) -> Tensor<R> {
        let t: Tensor<R> =
            Tensor::from_data(TensorData::new(v, shape), (&Device::flex(), DType::F32));
        t.cast(dtype)
    }

    fn bits(t: Tensor<2>) -> Vec<u32> {
        values(t).iter().map(|v| v.to_bits()).collect()
    }

    /// A Gemma RMSNorm and a Pi0.5 adaptive norm of width `d` (condition width `c`), f32 params.
    fn norms(d: usize, c: usize) -> [DecoderNorm; 2] {
        let w = tensor(
            seeded(1, d).iter().map(|v| v * 0.2).collect(),
            [d],
            DType::F32,
        );
        let rms = RmsNorm::from_weight(w, 1e-6, true).unwrap();
        let w_pt = tensor(
            seeded(2, 3 * d * c).iter().map(|v| v * 0.1).collect(),
            [3 * d, c],
            DType::F32,
        );
        let b = tensor(
            seeded(3, 3 * d).iter().map(|v| v * 0.1).collect(),
            [3 * d],
            DType::F32,
        );
        let ada = AdaptiveRmsNorm::from_dense(w_pt, b, 1e-6).unwrap();
        [
            DecoderNormKind::Rms(rms).into(),
            DecoderNormKind::Adaptive(ada).into(),
        ]
    }

    fn linear(seed: u64, d_in: usize, d_out: usize) -> Linear {
        let w = tensor(seeded(seed, d_in * d_out), [d_in, d_out], DType::F32);
        let b = tensor(seeded(seed + 1, d_out), [d_out], DType::F32);
        Linear {
            weight: burn::module::Param::from_tensor(w),
            bias: Some(burn::module::Param::from_tensor(b)),
        }
    }

    fn attention_proj(d: usize, d_kv_in: usize) -> AttentionProj {
        let (h, kvh, hd) = (4, 1, 8);
        AttentionProj {
            q_proj: linear(10, d, h * hd),
            k_proj: linear(12, d_kv_in, kvh * hd),
            v_proj: linear(14, d_kv_in, kvh * hd),
            o_proj: linear(16, h * hd, d),
            packed_qkv: None,
            num_heads: h,
            num_kv_heads: kvh,
            head_dim: hd,
        }
    }

    /// Packed, one matmul gives Q/K/V equal to the three projections (to f32 rounding), and the
    /// views left in `q_proj`/`k_proj`/`v_proj` are the original weights bit for bit.
    #[test]
    fn packed_qkv_matches_the_separate_projections() {
        let (t, d) = (5, 24);
        let plain = attention_proj(d, d);
        let packed = attention_proj(d, d).into_packed();
        assert!(packed.packed_qkv.as_ref().is_some_and(|p| p.is_packed()));
        let x = tensor(seeded(20, t * d), [t, d], DType::F32);
        let (q0, k0, v0) = plain.qkv::<2, 3>(x.clone());
        let (q1, k1, v1) = packed.qkv::<2, 3>(x);
        for (a, b) in [(q0, q1), (k0, k1), (v0, v1)] {
            assert_eq!(a.dims(), b.dims());
            let e = rel_err(&values(b.flatten::<1>(0, 2)), &values(a.flatten::<1>(0, 2)));
            assert!(e < 1e-6, "rel {e}");
        }
        for (a, b) in [
            (&plain.q_proj, &packed.q_proj),
            (&plain.k_proj, &packed.k_proj),
            (&plain.v_proj, &packed.v_proj),
        ] {
            assert_eq!(bits(a.weight.val()), bits(b.weight.val()));
        }
    }

    /// K/V with another input width (SmolVLA's cross layers) stay separate.
    #[test]
    fn cross_attention_projections_do_not_pack() {
        let p = attention_proj(24, 8).into_packed();
        assert!(p.packed_qkv.is_none());
    }

    fn run(n: &DecoderNorm, x: &Tensor<2>, c: &Tensor<2>) -> (Tensor<2>, Option<Tensor<2>>) {
        n.forward(x.clone(), Some(c)).unwrap()
    }

    #[test]
    fn activation_dtype_statistics_equal_f32_in_f32() {
        let (t, d, c) = (7, 48, 16);
        let x = tensor(
            seeded(4, t * d).iter().map(|v| v * 3.0).collect(),
            [t, d],
            DType::F32,
        );
        let cond = tensor(seeded(5, c), [1, c], DType::F32);
        for mut n in norms(d, c) {
            assert_eq!(n.statistics(), NormStatistics::F32, "the default");
            let (y32, g32) = run(&n, &x, &cond);
            n.set_statistics(NormStatistics::ActivationDtype);
            let (y, g) = run(&n, &x, &cond);
            let e = rel_err(&values(y), &values(y32));
            assert!(e < 1e-6, "{:?}: rel {e}", n.kind);
            assert_eq!(g.map(values), g32.map(values), "the gate is the f32 path's");
        }
    }

    /// bf16 activations around ±300 (x² ≈ 9e4): the f32-statistics mode stays within one bf16
    /// rounding of the f64 reference; the activation-dtype mode rounds every op and differs.
    #[test]
    fn bf16_activation_dtype_statistics_differ_at_large_magnitude() {
        let (t, d, c) = (8, 256, 16);
        let x: Vec<f32> = seeded(6, t * d)
            .iter()
            .enumerate()
            .map(|(i, v)| v * 40.0 + if i % 2 == 0 { 300.0 } else { -300.0 })
            .collect();
        let x = tensor(x, [t, d], DType::BF16);
        let cond = tensor(seeded(7, c), [1, c], DType::BF16);
        let xs: Vec<f64> = values(x.clone()).iter().map(|&v| f64::from(v)).collect();
        let [mut rms, mut ada] = norms(d, c);
        // f64 references on the values the bf16 tensors hold (params are f32).
        let DecoderNormKind::Rms(r) = &rms.kind else {
            unreachable!()
        };
        let w = values(r.weight.val());
        let DecoderNormKind::Adaptive(a) = &ada.kind else {
            unreachable!()
        };
        let m = values(a.dense.forward(cond.clone().cast(DType::F32)));
        let normed: Vec<f64> = xs
            .chunks(d)
            .flat_map(|row| {
                let ms = row.iter().map(|v| v * v).sum::<f64>() / d as f64;
                let r = 1.0 / (ms + 1e-6).sqrt();
                row.iter().map(move |v| v * r).collect::<Vec<_>>()
            })
            .collect();
        let want_rms: Vec<f32> = normed
            .iter()
            .enumerate()
            .map(|(i, v)| (v * (1.0 + f64::from(w[i % d]))) as f32)
            .collect();
        let want_ada: Vec<f32> = normed
            .iter()
            .enumerate()
            .map(|(i, v)| {
                let j = i % d;
                (v * (1.0 + f64::from(m[j])) + f64::from(m[d + j])) as f32
            })
            .collect();
        for (n, want) in [(&mut rms, want_rms), (&mut ada, want_ada)] {
            let (y32, _) = run(n, &x, &cond);
            n.set_statistics(NormStatistics::ActivationDtype);
            let (y16, _) = run(n, &x, &cond);
            let (y32, y16) = (values(y32), values(y16));
            let (e32, e16) = (rel_err(&y32, &want), rel_err(&y16, &want));
            assert!(
                e32 <= 2f64.powi(-8),
                "{:?}: f32 statistics vs f64 {e32}",
                n.kind
            );
            let differing = y16.iter().zip(&y32).filter(|(a, b)| a != b).count();
            assert!(
                differing > t * d / 10,
                "{:?}: only {differing} of {} values differ",
                n.kind,
                t * d
            );
            assert!(
                e16 > e32,
                "{:?}: bf16 statistics {e16} vs f32 {e32}",
                n.kind
            );
        }
    }

    fn load(model: &str, dtype: DType) -> PiModel {
        PiModel::load(
            &fixture_config(model),
            &fixture_dir(model).join("checkpoint/model.safetensors"),
            &Device::flex(),
            &LoadOptions { dtype: Some(dtype) },
        )
        .unwrap()
        .model
    }

    /// `set_norm_statistics` reaches the model's norms (bf16 actions change), and setting `F32`
    /// back gives bitwise the loaded model's actions, for PI0 (RMSNorm) and PI0.5 (adaptive).
    #[test]
    fn set_norm_statistics_round_trips_bitwise_on_the_fixtures() {
        let device = Device::flex();
        for model in ["pi0", "pi05"] {
            let (frame, state, _) = fixture_inputs(model, &device);
            let act = |m: &PiModel| {
                m.sample_actions(&frame, state.as_ref(), Noise::Seeded(3))
                    .unwrap()
            };
            for dtype in [DType::BF16, DType::F32] {
                let mut m = load(model, dtype);
                assert_eq!(m.norm_statistics(), Some(NormStatistics::F32));
                let default = act(&m);
                m.set_norm_statistics(NormStatistics::ActivationDtype);
                assert_eq!(m.norm_statistics(), Some(NormStatistics::ActivationDtype));
                let study = values(act(&m));
                assert!(study.iter().all(|v| v.is_finite()), "{model} {dtype:?}");
                let e = rel_err(&study, &values(default.clone()));
                if dtype == DType::BF16 {
                    assert!(e > 0.0, "{model}: bf16 statistics changed nothing");
                    assert!(e < 0.1, "{model}: bf16 statistics rel {e}");
                } else {
                    assert!(e < 1e-4, "{model}: f32 activation-dtype statistics rel {e}");
                }
                m.set_norm_statistics(NormStatistics::F32);
                assert_eq!(bits(act(&m)), bits(default), "{model} {dtype:?}");
            }
        }
    }

    /// The prefetch list names the weights a step reads after the QKV projection, in order, and
    /// each mode takes the first of them (CPU: Q/K/V and gate/up separate).
    #[test]
    fn prefetch_lists_the_weights_a_step_reads_next() {
        let m = load("pi0", DType::F32);
        let layers = &m.paligemma_with_expert.gemma_expert.layers;
        let (l0, l1) = (&layers[0], &layers[1]);
        let dims = |ts: Vec<Tensor<2>>| ts.iter().map(|t| t.dims()).collect::<Vec<_>>();
        let w = |l: &Linear| l.weight.val().dims();
        let o = w(&l0.self_attn.o_proj);
        let gate_up = dims(l0.mlp.gate_up.weights.weights());
        let down = w(&l0.mlp.down_proj);
        let qkv1 = [
            &l1.self_attn.q_proj,
            &l1.self_attn.k_proj,
            &l1.self_attn.v_proj,
        ]
        .map(w);
        assert_eq!(gate_up.len(), 2);
        assert!(dims(l0.prefetch_after_qkv(Some(l1), L2Prefetch::Off)).is_empty());
        let mut want = vec![o];
        want.extend(gate_up);
        assert_eq!(
            dims(l0.prefetch_after_qkv(Some(l1), L2Prefetch::Attention)),
            want
        );
        want.push(down);
        assert_eq!(dims(l0.prefetch_after_qkv(None, L2Prefetch::Layer)), want);
        want.extend(qkv1);
        assert_eq!(
            dims(l0.prefetch_after_qkv(Some(l1), L2Prefetch::Layer)),
            want
        );
        // Every tensor is one of the layer's own (the same values, not a copy).
        let first = l0.prefetch_after_qkv(Some(l1), L2Prefetch::Layer).remove(0);
        assert_eq!(bits(first), bits(l0.self_attn.o_proj.weight.val()));
    }
}
