//! The expert side of the API: the per-chunk cross-layer K/V ([`CrossKv`]), the suffix
//! embedding and one denoising step.

use burn::prelude::*;
use burn::tensor::DType;
use reflex_cache::{SuffixRule, mask_tensor};
use reflex_kernels::{dynamic_attention, linear, rope};

use super::masks::{cross_mask, suffix_rule};
use super::model::SmolVlaModel;
use crate::config::ExpertLayerKind;
use crate::error::{ModelError, Result};
use crate::pi0::forward::{check_x_t, shape_err};
use crate::pi0::{ConcatAttention, Context, LayerKv, StepConstants, SuffixAttention};

/// The cross layers' keys and values for one context: per expert layer `l` that cross-attends,
/// `k_proj(K_l)` and `v_proj(V_l)` of the context's cached VLM keys (already rotated) and
/// values, each row flattened head-major to `kv_heads · head_dim`, projected, and reshaped back
/// to `[Tc, kv_heads, head_dim]` (no further rotation), plus the context-only mask.
///
/// They depend only on the context, never on `(x_t, t)`: compute them once per chunk
/// ([`SmolVlaModel::cross_kv`]) and hand them to every denoising step. This is exactly the kind
/// of timestep-independent work Reflex caches: per chunk, a projection of the merged buffer's
/// `P`/`W` rows (and the state token), instead of once per step.
#[derive(Debug, Clone)]
pub struct CrossKv {
    /// Per expert layer: `Some` for cross layers, `None` for self layers.
    pub layers: Vec<Option<LayerKv>>,
    /// `[Tc]`, `false` = padding (never attended).
    pub valid: Vec<bool>,
    mask: Tensor<4, Bool>,
}

impl CrossKv {
    /// Number of context tokens.
    pub fn len(&self) -> usize {
        self.valid.len()
    }

    /// True when the context is empty.
    pub fn is_empty(&self) -> bool {
        self.valid.is_empty()
    }
}

impl SmolVlaModel {
    /// The cross layers' K/V over `context` (see [`CrossKv`]).
    ///
    /// # Shapes
    /// - `context`: per VLM layer `[Tc, kvh, hd]`, keys rotated
    ///
    /// # Errors
    /// A context whose layer count or K/V shape does not match the model.
    pub fn cross_kv(&self, context: &Context) -> Result<CrossKv> {
        self.cross_kv_masked(context, self.cross_mask(&context.valid))
    }

    /// The cross layers' mask over a context of validity `valid`: `[1, 1, chunk, Tc]`, true =
    /// masked out. Depends only on `valid`, so a loop makes it once per layout.
    pub fn cross_mask(&self, valid: &[bool]) -> Tensor<4, Bool> {
        reflex_kernels::attention_mask(mask_tensor(
            &cross_mask(valid, self.arch.chunk_size),
            &self.device,
        ))
    }

    /// [`SmolVlaModel::cross_kv`] with the mask made beforehand ([`SmolVlaModel::cross_mask`]
    /// of `context.valid`).
    ///
    /// # Errors
    /// As [`SmolVlaModel::cross_kv`]; a mask not `[1, 1, chunk, Tc]`.
    pub fn cross_kv_masked(&self, context: &Context, mask: Tensor<4, Bool>) -> Result<CrossKv> {
        self.check_context(context)?;
        let want = [1, 1, self.arch.chunk_size, context.len()];
        if mask.dims() != want {
            return Err(shape_err("cross mask", want, mask.dims()));
        }
        let (kvh, hd) = self.kv_shape();
        let tc = context.len();
        let experts = &self.vlm_with_expert.lm_expert.layers;
        let layers = self
            .arch
            .expert_layers
            .iter()
            .zip(experts)
            .zip(&context.layers)
            .map(|((kind, layer), kv)| match kind {
                ExpertLayerKind::SelfAttn => None,
                ExpertLayerKind::CrossAttn => {
                    let a = &layer.self_attn;
                    let project = |x: &Tensor<3>, p: &burn::nn::Linear| {
                        linear(p, x.clone().reshape([tc, kvh * hd])).reshape([
                            tc,
                            a.num_kv_heads,
                            a.head_dim,
                        ])
                    };
                    Some(LayerKv {
                        k: project(&kv.k, &a.k_proj),
                        v: project(&kv.v, &a.v_proj),
                    })
                }
            })
            .collect();
        Ok(CrossKv {
            layers,
            valid: context.valid.clone(),
            mask,
        })
    }

    /// The sinusoidal time embedding `[1, expert_width]` in f32 (angle in f64).
    pub fn time_embedding(&self, t: f32) -> Result<Tensor<2>> {
        Ok(reflex_norm::timestep_embedding(
            &[t],
            self.arch.expert.width,
            self.arch.min_period,
            self.arch.max_period,
            &self.device,
        )?)
    }

    /// The expert's input at `(x_t, t)`:
    /// `action_time_mlp_out(silu(action_time_mlp_in([action_in_proj(x_t) ; time_emb])))`.
    ///
    /// # Shapes
    /// - `x_t`: `[chunk, max_action_dim]` → `[chunk, expert_width]`
    pub fn embed_suffix(&self, x_t: &Tensor<2>, t: f32) -> Result<Tensor<2>> {
        let time = self.time_embedding(t)?.cast(self.dtype);
        self.embed_suffix_timed(x_t, time)
    }

    /// [`SmolVlaModel::embed_suffix`] with the time embedding already made (`[1,
    /// expert_width]` in the compute dtype, [`StepConstants::time`]).
    fn embed_suffix_timed(&self, x_t: &Tensor<2>, time: Tensor<2>) -> Result<Tensor<2>> {
        check_x_t(x_t, self.arch.chunk_size, self.arch.max_action_dim)?;
        Ok(self
            .head
            .embed_suffix(x_t.clone().cast(self.dtype), time, None)
            .embs)
    }

    /// What a denoising step at `t` reads besides `x_t` and the context: the time embedding,
    /// RoPE's cos/sin at the self layers' positions `first_position + i` and at the cross
    /// layers' re-based positions `0..chunk`. The streaming loop makes these once per chunk
    /// layout, before its steps, so a recorded loop reads buffers made outside the recording.
    ///
    /// # Errors
    /// `t` not finite; a position beyond the RoPE table.
    pub fn step_constants(&self, t: f32, first_position: usize) -> Result<StepConstants> {
        if !t.is_finite() {
            return Err(ModelError::NonFinite("t".into()));
        }
        let time = self.time_embedding(t)?.cast(self.dtype);
        let positions = self.suffix_positions(first_position);
        self.check_positions(&positions)?;
        let (cos, sin) = self.rope.cos_sin(&positions, &self.device);
        // Cross layers re-base the query positions to start at 0 (LeRobot subtracts the minimum).
        let rebased: Vec<usize> = (0..self.arch.chunk_size).collect();
        Ok(StepConstants {
            time,
            cos,
            sin,
            rebased: Some(self.rope.cos_sin(&rebased, &self.device)),
            modulations: Vec::new(),
        })
    }

    /// The expert's rule for its own tokens: causal ([`SuffixRule::smolvla`]).
    pub fn suffix_rule(&self) -> SuffixRule {
        suffix_rule(self.arch.chunk_size)
    }

    /// The positions of the action tokens in the self layers: `first_position + i`.
    pub fn suffix_positions(&self, first_position: usize) -> Vec<usize> {
        (first_position..first_position + self.arch.chunk_size).collect()
    }

    /// One denoising step over `context` (frames + state token, keys rotated): self layers
    /// attend `[context ; own]` (own tokens causally, at positions `first_position + i`; pass
    /// the number of valid context tokens to reproduce the reference); cross layers attend the
    /// context's projected K/V with queries at positions `0..chunk`. Returns the velocity in
    /// f32. Recomputes the cross K/V: in a loop, compute them once
    /// ([`SmolVlaModel::cross_kv`]) and call [`SmolVlaModel::denoise_step_with`].
    ///
    /// # Shapes
    /// - `x_t`: `[chunk, max_action_dim]`; output: `[chunk, max_action_dim]`, f32
    pub fn denoise_step(
        &self,
        x_t: &Tensor<2>,
        t: f32,
        context: &Context,
        first_position: usize,
    ) -> Result<Tensor<2>> {
        let cross = self.cross_kv(context)?;
        let mut attend = ConcatAttention::new(context, &self.suffix_rule(), &self.device);
        self.denoise_step_with(x_t, t, first_position, &cross, &mut attend)
    }

    /// [`SmolVlaModel::denoise_step`] with precomputed cross K/V and the self layers' attention
    /// over the context left to `attend` (called for self layers only, with that layer's index;
    /// e.g. the streaming cache, which writes the suffix K/V into its merged buffer's `D` region
    /// and attends there; the default [`ConcatAttention`] concatenates). Shapes are validated;
    /// values are not scanned for NaN here (the hot loop).
    pub fn denoise_step_with(
        &self,
        x_t: &Tensor<2>,
        t: f32,
        first_position: usize,
        cross: &CrossKv,
        attend: &mut dyn SuffixAttention,
    ) -> Result<Tensor<2>> {
        let c = self.step_constants(t, first_position)?;
        self.denoise_step_prepared(x_t, &c, cross, attend)
    }

    /// [`SmolVlaModel::denoise_step_with`] with the step's constants made beforehand
    /// ([`SmolVlaModel::step_constants`]).
    ///
    /// # Shapes
    /// - `x_t`: `[chunk, max_action_dim]`; output: `[chunk, max_action_dim]`, f32
    pub fn denoise_step_prepared(
        &self,
        x_t: &Tensor<2>,
        c: &StepConstants,
        cross: &CrossKv,
        attend: &mut dyn SuffixAttention,
    ) -> Result<Tensor<2>> {
        let n = self.num_layers();
        if cross.layers.len() != n {
            return Err(shape_err("cross K/V layers", n, cross.layers.len()));
        }
        let mut x = self.embed_suffix_timed(x_t, c.time.clone())?;
        let chunk = self.arch.chunk_size;
        let (cos, sin) = (&c.cos, &c.sin);
        let (cos0, sin0) = c.rebased.as_ref().ok_or_else(|| {
            ModelError::Config("SmolVLA's step constants lack the cross layers' cos/sin".into())
        })?;
        let (heads, hd) = (self.arch.expert.num_heads, self.arch.expert.head_dim);
        let expert = &self.vlm_with_expert.lm_expert;
        let prefetch = reflex_kernels::l2_prefetch();
        for (l, (layer, kind)) in expert
            .layers
            .iter()
            .zip(&self.arch.expert_layers)
            .enumerate()
        {
            // The layer's weights after its Q/K/V (and the next layer's Q/K/V) start for L2
            // while this layer projects and attends. A hint.
            let next = expert.layers.get(l + 1).or(expert.layers.first());
            reflex_kernels::prefetch_l2(&layer.prefetch_after_qkv(next, prefetch));
            let a = match kind {
                ExpertLayerKind::SelfAttn => {
                    let p = layer.pre_attention(&x, None)?;
                    // Rotated by the attention: in the streaming cache's `D` write on CUDA.
                    attend.attend_unrotated(l, p.q, p.k, p.v, cos, sin)?
                }
                ExpertLayerKind::CrossAttn => {
                    let kv = cross.layers[l].as_ref().ok_or_else(|| {
                        ModelError::Config(format!("cross K/V missing for cross layer {l}"))
                    })?;
                    let (h, _) = layer.input_layernorm.forward(x.clone(), None)?;
                    let q = linear(&layer.self_attn.q_proj, h).reshape([chunk, heads, hd]);
                    let q = rope(q, cos0, sin0)?;
                    dynamic_attention(
                        q.unsqueeze_dim(0),
                        kv.k.clone().unsqueeze_dim(0),
                        kv.v.clone().unsqueeze_dim(0),
                        Some(&cross.mask),
                    )?
                    .squeeze_dim::<3>(0)
                }
            };
            x = layer.post_attention(x, a, None, None)?;
        }
        let (h, _) = expert.norm.forward(x, None)?;
        Ok(self.head.velocity(h).cast(DType::F32))
    }
}
