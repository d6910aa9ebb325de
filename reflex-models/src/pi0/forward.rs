//! The model API: embedding, segment encode, one denoising step.

use burn::prelude::*;
use burn::tensor::{DType, Int, TensorData};
use reflex_kernels::{dynamic_attention, linear, rope};

use super::context::{
    Context, SegmentKv, SegmentPlan, check_segment, checked_plan, encode_checked_plan,
    encode_layers,
};
use super::head::Suffix;
use super::masks::{suffix_mask, suffix_rule};
use super::model::PiModel;
use crate::config::PiVariant;
use crate::error::{ModelError, Result};
use reflex_cache::mask_tensor;

/// Embedded tokens and their validity.
#[derive(Debug, Clone)]
pub struct Embedded {
    /// `[T, vlm_width]` in the compute dtype.
    pub embs: Tensor<2>,
    /// `[T]`, `false` = padding / masked camera.
    pub valid: Vec<bool>,
}

/// `x_t` must be `[chunk, max_action_dim]`.
pub(crate) fn check_x_t(x_t: &Tensor<2>, chunk: usize, max_action_dim: usize) -> Result<()> {
    if x_t.dims() != [chunk, max_action_dim] {
        return Err(shape_err("x_t", [chunk, max_action_dim], x_t.dims()));
    }
    Ok(())
}

pub(crate) fn shape_err(
    what: &str,
    expected: impl std::fmt::Debug,
    got: impl std::fmt::Debug,
) -> ModelError {
    ModelError::Shape {
        what: what.into(),
        expected: format!("{expected:?}"),
        got: format!("{got:?}"),
    }
}

pub(crate) fn check_finite<const D: usize>(what: &str, x: &Tensor<D>) -> Result<()> {
    if x.clone().is_finite().all().into_scalar::<bool>() {
        Ok(())
    } else {
        Err(ModelError::NonFinite(what.into()))
    }
}

impl PiModel {
    /// SigLIP + projector on every camera.
    ///
    /// # Shapes
    /// - `images`: `[Ncam, 3, S, S]`, float in `[-1, 1]` (any float dtype)
    /// - output: `[Ncam, tokens_per_image, vlm_width]` in the compute dtype
    ///
    /// # Errors
    /// Wrong image shape; NaN/Inf pixels.
    pub fn embed_images(&self, images: &Tensor<4>) -> Result<Tensor<3>> {
        self.check_images(images)?;
        check_finite("images", images)?;
        let pg = &self.paligemma_with_expert.paligemma;
        let feats = pg.vision_tower.forward(images.clone().cast(self.dtype))?;
        Ok(linear(&pg.multi_modal_projector, feats))
    }

    /// `images` is `[Ncam ≥ 1, 3, S, S]`.
    fn check_images(&self, images: &Tensor<4>) -> Result<()> {
        let s = self.config.arch.siglip.image_size;
        let d = images.dims();
        if d[0] == 0 || d[1] != 3 || d[2] != s || d[3] != s {
            return Err(shape_err(
                "images",
                ["Ncam ≥ 1", "3", &s.to_string(), &s.to_string()],
                d,
            ));
        }
        Ok(())
    }

    /// Language-token embeddings, `embed_tokens[id] · √width` (the factor is f32 `√width`, as
    /// transformers' scaled embedding applies it).
    ///
    /// # Errors
    /// Length mismatch; an id outside the vocabulary.
    pub fn embed_text(&self, tokens: &[u32], masks: &[bool]) -> Result<Embedded> {
        if tokens.len() != masks.len() {
            return Err(shape_err("token masks", tokens.len(), masks.len()));
        }
        let ids = self.token_ids(tokens)?;
        Ok(Embedded {
            embs: self.embed_ids(ids.as_ref())?,
            valid: masks.to_vec(),
        })
    }

    /// `tokens` checked against the vocabulary and uploaded as the `[L]` ids that
    /// [`PiModel::embed_frame_ids`] looks up (`None` for no tokens).
    ///
    /// # Errors
    /// An id outside the vocabulary.
    pub fn token_ids(&self, tokens: &[u32]) -> Result<Option<Tensor<1, Int>>> {
        let vocab = self.config.arch.vlm_gemma.vocab_size.unwrap_or(0);
        if let Some((index, &id)) = tokens
            .iter()
            .enumerate()
            .find(|(_, id)| **id as usize >= vocab)
        {
            return Err(ModelError::TokenOutOfRange { id, index, vocab });
        }
        Ok((!tokens.is_empty()).then(|| {
            Tensor::<1, Int>::from_data(
                TensorData::new(
                    tokens.iter().map(|&t| t as i64).collect::<Vec<_>>(),
                    [tokens.len()],
                ),
                &self.device,
            )
        }))
    }

    /// The scaled embedding rows of uploaded ids (`[0, width]` for none).
    fn embed_ids(&self, ids: Option<&Tensor<1, Int>>) -> Result<Tensor<2>> {
        let width = self.config.arch.vlm_gemma.width;
        let lm = &self.paligemma_with_expert.paligemma.language_model;
        let table = lm
            .embed_tokens
            .as_ref()
            .ok_or_else(|| ModelError::Config("the VLM has no token embedding".into()))?;
        Ok(match ids {
            None => Tensor::zeros([0, width], (&self.device, self.dtype)),
            Some(ids) => {
                let scale = (width as f32).sqrt();
                table.weight.val().select(0, ids.clone()).mul_scalar(scale)
            }
        })
    }

    /// One frame's prefix tokens: every camera's image tokens (in camera order), then the
    /// language tokens. Image tokens inherit their camera's mask.
    ///
    /// # Shapes
    /// - `images`: `[Ncam, 3, S, S]`; `img_masks`: `[Ncam]`; `tokens`, `token_masks`: `[L]`
    /// - output: `[Ncam·tokens_per_image + L, vlm_width]`
    pub fn embed_frame(
        &self,
        images: &Tensor<4>,
        img_masks: &[bool],
        tokens: &[u32],
        token_masks: &[bool],
    ) -> Result<Embedded> {
        self.check_images(images)?;
        check_finite("images", images)?;
        if tokens.len() != token_masks.len() {
            return Err(shape_err("token masks", tokens.len(), token_masks.len()));
        }
        let ids = self.token_ids(tokens)?;
        self.embed_frame_ids(images, img_masks, ids.as_ref(), token_masks)
    }

    /// [`PiModel::embed_frame`] with the ids already uploaded ([`PiModel::token_ids`]) and the
    /// pixels already checked: no uploads and no device reads, so a recorded frame encode can
    /// run it over buffers refreshed in place.
    ///
    /// # Errors
    /// Mask lengths that disagree with the images or the ids.
    pub fn embed_frame_ids(
        &self,
        images: &Tensor<4>,
        img_masks: &[bool],
        ids: Option<&Tensor<1, Int>>,
        token_masks: &[bool],
    ) -> Result<Embedded> {
        let ncam = images.dims()[0];
        if img_masks.len() != ncam {
            return Err(shape_err("image masks", ncam, img_masks.len()));
        }
        let n_ids = ids.map_or(0, |t| t.dims()[0]);
        if n_ids != token_masks.len() {
            return Err(shape_err("token masks", n_ids, token_masks.len()));
        }
        self.check_images(images)?;
        let pg = &self.paligemma_with_expert.paligemma;
        let feats = pg.vision_tower.forward(images.clone().cast(self.dtype))?;
        let img = linear(&pg.multi_modal_projector, feats);
        let [_, n, w] = img.dims();
        let mut valid: Vec<bool> = img_masks
            .iter()
            .flat_map(|&m| std::iter::repeat_n(m, n))
            .collect();
        valid.extend_from_slice(token_masks);
        let img = img.reshape([ncam * n, w]);
        let embs = match ids {
            None => img,
            Some(_) => Tensor::cat(vec![img, self.embed_ids(ids)?], 0),
        };
        Ok(Embedded { embs, valid })
    }

    fn check_positions(&self, positions: &[usize]) -> Result<()> {
        let max = self.rope.max_positions();
        match positions.iter().find(|&&p| p >= max) {
            Some(&position) => Err(ModelError::PositionOutOfRange { position, max }),
            None => Ok(()),
        }
    }

    /// Rotates keys `[T, kvh, hd]` (or queries) at `positions`.
    pub fn rotate(&self, x: Tensor<3>, positions: &[usize]) -> Result<Tensor<3>> {
        self.check_positions(positions)?;
        let (cos, sin) = self.rope.cos_sin(positions, &self.device);
        Ok(rope(x, &cos, &sin)?)
    }

    /// The segment's context form: every layer's keys rotated at the segment's own positions.
    pub fn rotate_segment(&self, seg: &SegmentKv) -> Result<Context> {
        self.check_positions(&seg.positions)?;
        let (cos, sin) = self.rope.cos_sin(&seg.positions, &self.device);
        seg.rotated(&cos, &sin)
    }

    fn check_context(&self, context: &Context) -> Result<()> {
        context.check(Some(self.kv_geometry()))
    }

    /// `(layers, kv_heads, head_dim)` of the VLM's K/V.
    fn kv_geometry(&self) -> (usize, usize, usize) {
        let (kvh, hd) = self.kv_shape();
        (self.num_layers(), kvh, hd)
    }

    /// Runs the VLM layers over a segment whose queries attend bidirectionally to its own valid
    /// tokens and to every valid context token, and returns the segment's per-layer K (before
    /// rotation) and V. Inside, queries and keys are rotated at `positions` with the shared RoPE
    /// table. The last layer's attention output and MLP are skipped: nothing reads them.
    ///
    /// # Shapes
    /// - `embs`: `[T, vlm_width]`; `valid`, `positions`: `[T]`
    /// - `context`: per layer `[Tc, kvh, hd]` (keys rotated), validity `[Tc]`
    pub fn encode_segment(
        &self,
        embs: Tensor<2>,
        valid: &[bool],
        positions: &[usize],
        context: Option<&Context>,
    ) -> Result<SegmentKv> {
        check_segment(&embs, valid, positions, self.config.arch.vlm_gemma.width)?;
        if let Some(c) = context {
            self.check_context(c)?;
        }
        self.check_positions(positions)?;
        encode_layers(
            &self.paligemma_with_expert.paligemma.language_model.layers,
            embs,
            valid,
            positions,
            context,
            &self.rope,
            self.dtype,
        )
    }

    /// The mask and RoPE rows of a segment with `valid` tokens at `positions` over `context`
    /// (checked: positions inside the RoPE table, the context's geometry), for
    /// [`PiModel::encode_segment_planned`].
    ///
    /// # Errors
    /// `valid` and `positions` of different lengths; a position outside the table; a context
    /// of the wrong geometry.
    pub fn segment_plan(
        &self,
        valid: &[bool],
        positions: &[usize],
        context: Option<&Context>,
    ) -> Result<SegmentPlan> {
        checked_plan(
            valid,
            positions,
            context,
            self.kv_geometry(),
            &self.rope,
            &self.device,
        )
    }

    /// [`PiModel::encode_segment`] with its mask and RoPE rows from `plan` (made for a context
    /// of `context`'s validity): no uploads and no device reads, so it can be recorded.
    ///
    /// # Errors
    /// `embs` or `context` not the shape `plan` was made for.
    pub fn encode_segment_planned(
        &self,
        embs: Tensor<2>,
        plan: &SegmentPlan,
        context: Option<&Context>,
    ) -> Result<SegmentKv> {
        encode_checked_plan(
            &self.paligemma_with_expert.paligemma.language_model.layers,
            embs,
            plan,
            context,
            self.config.arch.vlm_gemma.width,
            self.dtype,
        )
    }

    /// The sinusoidal time embedding `[1, expert_width]` in f32 (angle in f64).
    pub fn time_embedding(&self, t: f32) -> Result<Tensor<2>> {
        Ok(reflex_norm::timestep_embedding(
            &[t],
            self.config.arch.expert_gemma.width,
            self.config.min_period,
            self.config.max_period,
            &self.device,
        )?)
    }

    /// The state as the `[1, max_state_dim]` row the head takes (zero-padded on the right).
    fn state_row(&self, state: Option<&Tensor<1>>) -> Result<Option<Tensor<2>>> {
        match (self.config.variant, state) {
            (PiVariant::Pi0, None) => Err(ModelError::State("PI0 needs a state vector".into())),
            (PiVariant::Pi05, Some(_)) => Err(ModelError::State(
                "PI0.5 takes no state input: put the discretised state into the prompt tokens"
                    .into(),
            )),
            (PiVariant::Pi05, None) => Ok(None),
            (PiVariant::Pi0, Some(s)) => {
                let n = s.dims()[0];
                let max = self.config.arch.max_state_dim;
                if n > max {
                    return Err(shape_err("state", format!("at most {max} values"), n));
                }
                let s = s.clone().cast(DType::F32);
                let s = if n < max {
                    Tensor::cat(
                        vec![s, Tensor::zeros([max - n], (&self.device, DType::F32))],
                        0,
                    )
                } else {
                    s
                };
                Ok(Some(s.unsqueeze_dim::<2>(0).cast(self.dtype)))
            }
        }
    }

    /// The expert's input at `(x_t, t)`: suffix embeddings and (PI0.5) the adaptive-norm
    /// condition.
    ///
    /// # Shapes
    /// - `x_t`: `[chunk, max_action_dim]`; `state`: `[≤ max_state_dim]` (PI0 only)
    pub fn embed_suffix(
        &self,
        x_t: &Tensor<2>,
        t: f32,
        state: Option<&Tensor<1>>,
    ) -> Result<Suffix> {
        let time = self.time_embedding(t)?.cast(self.dtype);
        Ok(Suffix {
            embs: self.embed_suffix_timed(x_t, time.clone(), state)?,
            cond: self.head.condition(time),
        })
    }

    /// [`PiModel::embed_suffix`]'s embeddings with the time embedding already made
    /// (`[1, expert_width]` in the compute dtype, [`StepConstants::time`]).
    fn embed_suffix_timed(
        &self,
        x_t: &Tensor<2>,
        time: Tensor<2>,
        state: Option<&Tensor<1>>,
    ) -> Result<Tensor<2>> {
        let a = &self.config.arch;
        check_x_t(x_t, a.chunk_size, a.max_action_dim)?;
        let state = self.state_row(state)?;
        Ok(self
            .head
            .embed_tokens(x_t.clone().cast(self.dtype), time, state))
    }

    /// What a denoising step at `t` reads besides `x_t`, the state and the context: the time
    /// embedding and RoPE's cos/sin at the suffix positions `first_position + i`. The streaming
    /// loop makes these once per chunk layout, before its steps, so a recorded loop reads
    /// buffers made outside the recording.
    ///
    /// # Errors
    /// `t` not finite; a suffix position beyond the RoPE table.
    pub fn step_constants(&self, t: f32, first_position: usize) -> Result<StepConstants> {
        if !t.is_finite() {
            return Err(ModelError::NonFinite("t".into()));
        }
        let time = self.time_embedding(t)?.cast(self.dtype);
        let positions = self.suffix_positions(first_position);
        self.check_positions(&positions)?;
        let (cos, sin) = self.rope.cos_sin(&positions, &self.device);
        let modulations = match self.head.condition(time.clone()) {
            Some(cond) => self.paligemma_with_expert.gemma_expert.modulations(&cond)?,
            None => Vec::new(),
        };
        Ok(StepConstants {
            time,
            cos,
            sin,
            rebased: None,
            modulations,
        })
    }

    /// The positions of the suffix tokens: `first_position + i`.
    pub fn suffix_positions(&self, first_position: usize) -> Vec<usize> {
        let s = suffix_rule(self.config.variant, self.config.arch.chunk_size).len();
        (first_position..first_position + s).collect()
    }

    /// The suffix rule of this model (PI0 `[1, 1, 0, …]`, PI0.5 `[1, 0, …]`).
    pub fn suffix_rule(&self) -> reflex_cache::SuffixRule {
        suffix_rule(self.config.variant, self.config.arch.chunk_size)
    }

    /// One denoising step: the expert's suffix tokens attend every valid context token and the
    /// suffix by the model's rule (PI0: state token alone, then a bidirectional action block;
    /// PI0.5: a bidirectional action block), at positions `first_position + i` (pass the number
    /// of valid context tokens to reproduce the reference). Returns the velocity in f32.
    ///
    /// Shapes are validated; values are not scanned for NaN here (the hot loop; `sample_actions`
    /// checks its noise and state once).
    ///
    /// # Shapes
    /// - `x_t`: `[chunk, max_action_dim]`; `state`: `[≤ max_state_dim]` (PI0), `None` (PI0.5)
    /// - output: `[chunk, max_action_dim]`, f32
    pub fn denoise_step(
        &self,
        x_t: &Tensor<2>,
        t: f32,
        state: Option<&Tensor<1>>,
        context: &Context,
        first_position: usize,
    ) -> Result<Tensor<2>> {
        self.check_context(context)?;
        let mut attend = ConcatAttention::new(context, &self.suffix_rule(), &self.device);
        self.denoise_step_with(x_t, t, state, first_position, &mut attend)
    }

    /// [`PiModel::denoise_step`] with the attention over the context left to `attend` (e.g. the
    /// streaming cache, which writes the suffix K/V into its merged buffer and attends there).
    pub fn denoise_step_with(
        &self,
        x_t: &Tensor<2>,
        t: f32,
        state: Option<&Tensor<1>>,
        first_position: usize,
        attend: &mut dyn SuffixAttention,
    ) -> Result<Tensor<2>> {
        let c = self.step_constants(t, first_position)?;
        self.denoise_step_prepared(x_t, &c, state, attend)
    }

    /// [`PiModel::denoise_step_with`] with the step's constants made beforehand
    /// ([`PiModel::step_constants`]).
    ///
    /// # Shapes
    /// - `x_t`: `[chunk, max_action_dim]`; `state`: `[≤ max_state_dim]` (PI0), `None` (PI0.5)
    /// - output: `[chunk, max_action_dim]`, f32
    pub fn denoise_step_prepared(
        &self,
        x_t: &Tensor<2>,
        c: &StepConstants,
        state: Option<&Tensor<1>>,
        attend: &mut dyn SuffixAttention,
    ) -> Result<Tensor<2>> {
        let embs = self.embed_suffix_timed(x_t, c.time.clone(), state)?;
        // PI0.5: the condition only feeds norms whose modulations were not made beforehand
        // (activation-dtype statistics), so a step with them skips the time MLP.
        let cond = if c.modulations.is_empty() {
            self.head.condition(c.time.clone())
        } else {
            None
        };
        let (cos, sin) = (&c.cos, &c.sin);
        let expert = &self.paligemma_with_expert.gemma_expert;
        let layers = &expert.layers;
        let mut x = embs;
        // Each layer's last residual runs with the next norm (fused on CUDA), so the next layer
        // starts from its normed input.
        let mut normed: Option<(Tensor<2>, Option<Tensor<2>>)> = None;
        // PI0.5: every norm's modulation at this `t`, made with the step's constants (the
        // stack's order: input and post-attention norm per layer, then the final norm).
        let m = |i: usize| c.modulations.get(i);
        let prefetch = reflex_kernels::l2_prefetch();
        for (l, layer) in layers.iter().enumerate() {
            let p = match normed.take() {
                Some((h, gate)) => layer.project(h, gate),
                None => layer.pre_attention_modulated(&x, cond.as_ref(), m(2 * l))?,
            };
            // The rest of the layer's weights (and the next layer's QKV; the last layer's is the
            // first's, for the next step) start for L2 while the attention runs. A hint.
            let next = layers.get(l + 1).or(layers.first());
            reflex_kernels::prefetch_l2(&layer.prefetch_after_qkv(next, prefetch));
            let a = attend.attend_unrotated(l, p.q, p.k, p.v, cos, sin)?;
            let next = layers
                .get(l + 1)
                .map_or(&expert.norm, |n| &n.input_layernorm);
            let mods = [m(2 * l + 1), m(2 * l + 2)];
            let (out, h, gate) =
                layer.post_attention_into(x, a, p.gate, cond.as_ref(), next, mods)?;
            x = out;
            normed = Some((h, gate));
        }
        let h = match normed {
            Some((h, _)) => h,
            None => expert.norm.forward_modulated(x, cond.as_ref(), m(0))?.0,
        };
        let chunk = self.config.arch.chunk_size;
        let s = h.dims()[0];
        Ok(self
            .head
            .velocity(h.narrow(0, s - chunk, chunk))
            .cast(DType::F32))
    }
}

/// What one denoising step reads that depends only on `t` and the suffix positions
/// ([`PiModel::step_constants`]; SmolVLA's `step_constants` fills `rebased` too).
#[derive(Debug, Clone)]
pub struct StepConstants {
    /// The sinusoidal time embedding `[1, expert_width]` in the compute dtype.
    pub time: Tensor<2>,
    /// RoPE's cos at the suffix positions `[S, hd/2]`, f32.
    pub cos: Tensor<2>,
    /// RoPE's sin at the suffix positions `[S, hd/2]`, f32.
    pub sin: Tensor<2>,
    /// SmolVLA's cross layers: cos/sin at the query positions re-based to `0..chunk`.
    pub rebased: Option<(Tensor<2>, Tensor<2>)>,
    /// PI0.5: the expert's adaptive-norm modulations at `t` ([`Decoder::modulations`]: the
    /// condition depends on `t` alone, so the GEMVs run here once instead of in every step);
    /// empty otherwise, and a step then computes them itself.
    ///
    /// [`Decoder::modulations`]: crate::nn::decoder::Decoder::modulations
    pub modulations: Vec<Tensor<2>>,
}

/// The attention of the expert's suffix in layer `layer`, given its rotated queries
/// `[S, H, hd]`, rotated keys and values `[S, kvh, hd]`; returns `[S, H, hd]`. Implementations
/// attend the valid context keys and the suffix by the model's [`reflex_cache::SuffixRule`],
/// through [`dynamic_attention`] ([`reflex_kernels::reference::attention`]'s ops on CPU, the
/// fused kernel on CUDA).
pub trait SuffixAttention {
    /// Attends for one layer.
    fn attend(
        &mut self,
        layer: usize,
        q: Tensor<3>,
        k: Tensor<3>,
        v: Tensor<3>,
    ) -> Result<Tensor<3>>;

    /// [`SuffixAttention::attend`] with queries and keys not yet rotated (`cos`/`sin`
    /// `[S, hd/2]` f32 at the suffix positions): rotates them, then attends. An implementation
    /// that stores the keys may rotate both in the same launch as the copy instead (the
    /// streaming cache on CUDA).
    fn attend_unrotated(
        &mut self,
        layer: usize,
        q: Tensor<3>,
        k: Tensor<3>,
        v: Tensor<3>,
        cos: &Tensor<2>,
        sin: &Tensor<2>,
    ) -> Result<Tensor<3>> {
        let q = rope(q, cos, sin)?;
        let k = rope(k, cos, sin)?;
        self.attend(layer, q, k, v)
    }
}

/// The reference [`SuffixAttention`]: keys and values `cat(context, suffix)` per layer, under
/// [`suffix_mask`].
pub struct ConcatAttention<'a> {
    context: &'a Context,
    mask: Tensor<4, Bool>,
}

impl<'a> ConcatAttention<'a> {
    /// Attention over `context` with the mask of `rule`.
    pub fn new(context: &'a Context, rule: &reflex_cache::SuffixRule, device: &Device) -> Self {
        Self {
            context,
            mask: reflex_kernels::attention_mask(mask_tensor(
                &suffix_mask(&context.valid, rule),
                device,
            )),
        }
    }
}

impl SuffixAttention for ConcatAttention<'_> {
    fn attend(
        &mut self,
        layer: usize,
        q: Tensor<3>,
        k: Tensor<3>,
        v: Tensor<3>,
    ) -> Result<Tensor<3>> {
        let ctx = self
            .context
            .layers
            .get(layer)
            .ok_or_else(|| ModelError::Shape {
                what: "context layers".into(),
                expected: format!("more than {layer}"),
                got: format!("{}", self.context.layers.len()),
            })?;
        let k = Tensor::cat(vec![ctx.k.clone(), k], 0);
        let v = Tensor::cat(vec![ctx.v.clone(), v], 0);
        attend_rows(q, k, v, &self.mask)
    }
}

/// The suffix's queries `[S, H, hd]` over keys and values `[T, kvh, hd]` under `mask`
/// `[1, 1, S, T]` (one batch element), through [`dynamic_attention`]; `[S, H, hd]`.
pub(crate) fn attend_rows(
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
    mask: &Tensor<4, Bool>,
) -> Result<Tensor<3>> {
    Ok(dynamic_attention(
        q.unsqueeze_dim(0),
        k.unsqueeze_dim(0),
        v.unsqueeze_dim(0),
        Some(mask),
    )?
    .squeeze_dim::<3>(0))
}
