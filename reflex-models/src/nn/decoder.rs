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
use reflex_kernels::{GateUpWeights, PackedGateUp, SeparateGateUp, gated_residual};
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

/// A decoder norm: Gemma/Llama RMSNorm, or Pi0.5's adaptive norm which also returns a gate for
/// the residual.
#[derive(Module, Debug)]
pub enum DecoderNorm {
    /// `RMSNorm(x)·(1 + w)` (Gemma) or `w·RMSNorm(x)` (Llama).
    Rms(RmsNorm),
    /// `RMSNorm(x)·(1 + scale) + shift`, gate out.
    Adaptive(AdaptiveRmsNorm),
}

impl DecoderNorm {
    /// Loads the norm at `vb` (`…norm.weight`, or `…norm.dense.{weight,bias}` when adaptive),
    /// in f32 whatever the compute dtype, as the reference keeps them.
    pub fn load(
        vb: &VarBuilder,
        d: usize,
        eps: f64,
        unit_offset: bool,
        cond: Option<usize>,
    ) -> Self {
        match cond {
            None => {
                let w = vb.tensor_f32("weight", [d]);
                match RmsNorm::from_weight(w, eps, unit_offset) {
                    Ok(n) => Self::Rms(n),
                    // Only an invalid epsilon fails, and configs validate it first.
                    Err(_) => Self::Rms(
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
                    Ok(n) => Self::Adaptive(n),
                    // A placeholder after a recorded load problem: loading fails anyway.
                    Err(_) => Self::Adaptive(AdaptiveRmsNormConfig::new(d, c).init(vb.device())),
                }
            }
        }
    }

    /// Normalises `x` through reflex-kernels (FlashNorm / FusedAdaLN on CUDA, the norm crate's
    /// ops elsewhere); an adaptive norm needs `cond` and returns its gate.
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
        match (self, cond) {
            (Self::Rms(n), _) => Ok((
                reflex_kernels::rms_norm(x, n.weight.val(), n.epsilon, n.unit_offset)?,
                None,
            )),
            (Self::Adaptive(n), Some(c)) => {
                let bias = n.dense.bias.as_ref().map(|b| b.val());
                let (y, g) = reflex_kernels::fused_adaptive_norm(
                    x,
                    c.clone(),
                    n.dense.weight.val(),
                    bias,
                    n.epsilon,
                )?;
                Ok((y, Some(g)))
            }
            (Self::Adaptive(_), None) => Err(crate::ModelError::Config(
                "an adaptive norm needs a condition".into(),
            )),
        }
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
        Self {
            q_proj: vb.linear("q_proj", d_model, num_heads * head_dim, bias),
            k_proj: vb.linear("k_proj", d_kv_in, num_kv_heads * head_dim, bias),
            v_proj: vb.linear("v_proj", d_kv_in, num_kv_heads * head_dim, bias),
            o_proj: vb.linear(out_name, num_heads * head_dim, d_model, bias),
            num_heads,
            num_kv_heads,
            head_dim,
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
        (
            split(self.q_proj.forward(h.clone()), self.num_heads),
            split(self.k_proj.forward(h.clone()), self.num_kv_heads),
            split(self.v_proj.forward(h), self.num_kv_heads),
        )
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
        self.o_proj.forward(a.reshape(shape))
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

    /// # Shapes
    /// - `h`: `[..., d_model]` → `[..., d_model]`
    pub fn forward<const R: usize>(&self, h: Tensor<R>) -> crate::Result<Tensor<R>> {
        Ok(self.down_proj.forward(self.gate_up.forward(h)?))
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
        let (h, gate) = self.input_layernorm.forward(x.clone(), cond)?;
        let (q, k, v) = self.self_attn.qkv::<2, 3>(h);
        Ok(Projected { q, k, v, gate })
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
        let x = gated_residual(x, self.self_attn.out::<3, 2>(attn), gate)?;
        let (h, gate) = self.post_attention_layernorm.forward(x.clone(), cond)?;
        Ok(gated_residual(x, self.mlp.forward(h)?, gate)?)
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
