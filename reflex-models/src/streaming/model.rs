//! [`StreamingModel`]: what the streaming policy needs from a model, implemented by
//! [`PiModel`] (PI0 and PI0.5) and [`SmolVlaModel`].
//!
//! Every method forwards to the model's own API (the same ops, in the same order, as its
//! `sample_actions`), so that with `N = 1, L = 0` the policy computes exactly what the model
//! computes. The only model-specific parts are the dynamic region's shape (`S` rows, the first
//! [`head_rows`](StreamingModel::head_rows) of them written once per chunk) and the per-chunk,
//! timestep-independent work ([`StreamingModel::chunk_head_planned`],
//! [`StreamingModel::begin_chunk`]).

use burn::prelude::*;
use burn::tensor::{DType, Int};
use reflex_cache::{RopeTable, SuffixRule};

use crate::config::PiVariant;
use crate::error::{ModelError, Result};
use crate::pi0::{
    Context, Embedded, FrameInputs, LayerKv, Noise, PiModel, SegmentKv, SegmentPlan, StepConstants,
    SuffixAttention,
};
use crate::smolvla::{CrossKv, SmolVlaModel, StatePlan};

/// Sizes the policy needs from a model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModelGeometry {
    /// VLM layers (= expert layers): one cached K/V per layer.
    pub layers: usize,
    /// Key/value heads of every cached K/V.
    pub kv_heads: usize,
    /// Head dimension.
    pub head_dim: usize,
    /// Actions per chunk `H`.
    pub chunk: usize,
    /// Action padding width (columns of a chunk).
    pub max_action_dim: usize,
    /// Euler steps the model is configured for.
    pub steps: usize,
    /// State padding width (0 for PI0.5, which takes no state input).
    pub max_state_dim: usize,
    /// Image channels.
    pub image_channels: usize,
    /// Image side length in pixels.
    pub image_size: usize,
    /// Vocabulary size (token ids must be below it).
    pub vocab_size: usize,
}

fn shape_err(what: &str, expected: impl std::fmt::Debug, got: impl std::fmt::Debug) -> ModelError {
    ModelError::Shape {
        what: what.into(),
        expected: format!("{expected:?}"),
        got: format!("{got:?}"),
    }
}

fn check_finite<const D: usize>(what: &str, x: &Tensor<D>) -> Result<()> {
    if x.clone().is_finite().all().into_scalar::<bool>() {
        Ok(())
    } else {
        Err(ModelError::NonFinite(what.into()))
    }
}

/// Shape checks of a frame that need no forward pass: images `[Ncam ≥ 1, channels, size,
/// size]`, one mask per camera, one mask per token, token ids inside the vocabulary, finite
/// pixels.
fn check_frame_inputs(
    frame: &FrameInputs,
    channels: usize,
    size: usize,
    vocab: usize,
) -> Result<()> {
    let d = frame.images.dims();
    if d[0] == 0 || d[1] != channels || d[2] != size || d[3] != size {
        return Err(shape_err(
            "images",
            format!("[Ncam ≥ 1, {channels}, {size}, {size}]"),
            d,
        ));
    }
    if frame.image_masks.len() != d[0] {
        return Err(shape_err("image masks", d[0], frame.image_masks.len()));
    }
    if frame.tokens.len() != frame.token_masks.len() {
        return Err(shape_err(
            "token masks",
            frame.tokens.len(),
            frame.token_masks.len(),
        ));
    }
    if let Some((index, &id)) = frame
        .tokens
        .iter()
        .enumerate()
        .find(|(_, id)| **id as usize >= vocab)
    {
        return Err(ModelError::TokenOutOfRange { id, index, vocab });
    }
    check_finite("images", &frame.images)
}

/// `Noise` as the `[chunk, max_action_dim]` f32 tensor the Euler loop starts from (the models'
/// own rule: given noise cast to f32, seeded noise drawn on the host), shape- and NaN-checked.
fn resolve_noise(
    noise: Noise,
    seeded: impl FnOnce(u64) -> Tensor<2>,
    shape: [usize; 2],
) -> Result<Tensor<2>> {
    let x = match noise {
        Noise::Given(x) => x.cast(DType::F32),
        Noise::Seeded(seed) => seeded(seed),
    };
    if x.dims() != shape {
        return Err(shape_err("noise", shape, x.dims()));
    }
    check_finite("noise", &x)?;
    Ok(x)
}

fn smolvla_needs_state() -> ModelError {
    ModelError::State("SmolVLA needs a state vector".into())
}

/// A state of at most `max` finite values.
fn check_state_values(state: &Tensor<1>, max: usize) -> Result<()> {
    let n = state.dims()[0];
    if n > max {
        return Err(shape_err("state", format!("at most {max} values"), n));
    }
    check_finite("state", state)
}

/// What the streaming policy needs from a VLA: the cache geometry, the frame and prefix
/// encoders, the dynamic region's shape, the per-chunk work and one denoising step written
/// through a [`SuffixAttention`] hook.
///
/// `Send + Sync`: the perception thread encodes frames while the policy thread denoises, both
/// through `&self`. `'static`: a captured loop holds the model for as long as its graph lives.
pub trait StreamingModel: Send + Sync + 'static {
    /// The per-chunk, timestep-independent work every denoising step of a chunk reuses.
    type ChunkState;

    /// What the per-chunk work reads that depends only on the merged layout.
    type ChunkConstants: Send + 'static;

    /// What [`StreamingModel::chunk_head_planned`] reads besides the state and the context,
    /// depending only on the merged layout and the state's length.
    type HeadPlan: Send + 'static;

    /// A short name (`"pi0"`, `"pi05"`, `"smolvla"`).
    fn name(&self) -> &'static str;

    /// Layer count, K/V geometry, chunk size, action width, configured steps.
    fn geometry(&self) -> ModelGeometry;

    /// The RoPE table every rotation uses (the cache merges with the same one).
    fn rope(&self) -> &RopeTable;

    /// The compute dtype (the cache stores K/V in it).
    fn dtype(&self) -> DType;

    /// The device the weights live on.
    fn device(&self) -> &Device;

    /// `S`, rows of the dynamic region `D`: PI0 `1 + H` (state token and actions), PI0.5 `H`,
    /// SmolVLA `1 + H` (the per-chunk state token, then the actions).
    fn dynamic_len(&self) -> usize;

    /// The block-start rule over `D`'s `S` rows (DESIGN.md §1's `D → D` entry).
    fn dynamic_rule(&self) -> SuffixRule;

    /// Rows at the head of `D` written once per chunk ([`StreamingModel::chunk_head_planned`])
    /// (SmolVLA's state token: 1), before the rows every denoising step writes (0 for PI0 and
    /// PI0.5, whose expert produces all of `D` at each step).
    fn head_rows(&self) -> usize;

    /// Tokens of one frame with `cameras` images and `text` prompt tokens (`F`).
    fn frame_len(&self, cameras: usize, text: usize) -> usize;

    /// Validity of a frame's `F` tokens (cameras in order, then its text), computed from its
    /// masks without running the model, after checking its shapes, token ids and pixels.
    ///
    /// # Errors
    /// Wrong image shape or mask lengths, an id outside the vocabulary, NaN/Inf pixels.
    fn frame_validity(&self, frame: &FrameInputs) -> Result<Vec<bool>>;

    /// The token ids [`StreamingModel::embed_frame_ids`] reads for `frame`, checked and
    /// uploaded (`None`: it reads none). What a recorded frame encode refreshes in place.
    ///
    /// # Errors
    /// An id outside the vocabulary.
    fn frame_ids(&self, frame: &FrameInputs) -> Result<Option<Tensor<1, Int>>>;

    /// The frame's token embeddings (the model's `embed_frame`) from `images` (pixels already
    /// checked, as [`StreamingModel::frame_validity`] does) and `ids` from
    /// [`StreamingModel::frame_ids`], with the frame's masks: no uploads and no device reads, so
    /// it can be recorded. The same ops as the model's `embed_frame`, which runs through it.
    ///
    /// # Errors
    /// Masks that disagree with the images or the ids.
    fn embed_frame_ids(
        &self,
        images: &Tensor<4>,
        image_masks: &[bool],
        ids: Option<&Tensor<1, Int>>,
        token_masks: &[bool],
    ) -> Result<Embedded>;

    /// The mask and RoPE rows a segment encode over `context` reads, on the device.
    ///
    /// # Errors
    /// Lengths that disagree; a position outside the RoPE table; a context of the wrong
    /// geometry.
    fn segment_plan(
        &self,
        valid: &[bool],
        positions: &[usize],
        context: Option<&Context>,
    ) -> Result<SegmentPlan>;

    /// [`StreamingModel::encode_segment`] reading `plan` (no uploads, no device reads): the
    /// same ops.
    ///
    /// # Errors
    /// `embs` or `context` not what `plan` was made for.
    fn encode_segment_planned(
        &self,
        embs: Tensor<2>,
        plan: &SegmentPlan,
        context: Option<&Context>,
    ) -> Result<SegmentKv>;

    /// The frame's token embeddings: [`StreamingModel::frame_ids`], then
    /// [`StreamingModel::embed_frame_ids`]. Its pixels are not read back: the policy checks them
    /// once, in [`StreamingModel::frame_validity`].
    ///
    /// # Errors
    /// As those two.
    fn embed_frame(&self, frame: &FrameInputs) -> Result<Embedded> {
        let ids = self.frame_ids(frame)?;
        self.embed_frame_ids(
            &frame.images,
            &frame.image_masks,
            ids.as_ref(),
            &frame.token_masks,
        )
    }

    /// Embeddings of a text-only segment (the pinned instruction `P`).
    ///
    /// # Errors
    /// As the model's `embed_text`.
    fn embed_text(&self, tokens: &[u32], masks: &[bool]) -> Result<Embedded>;

    /// The model's segment encode: per-layer keys **before rotation** and values.
    ///
    /// # Errors
    /// As the model's `encode_segment`.
    fn encode_segment(
        &self,
        embs: Tensor<2>,
        valid: &[bool],
        positions: &[usize],
        context: Option<&Context>,
    ) -> Result<crate::pi0::SegmentKv>;

    /// Rotates keys `[T, kvh, hd]` at `positions` with the shared table.
    ///
    /// # Errors
    /// A position outside the RoPE table.
    fn rotate(&self, x: Tensor<3>, positions: &[usize]) -> Result<Tensor<3>>;

    /// Checks a chunk's state input: PI0 and SmolVLA need one of at most `max_state_dim` finite
    /// values; PI0.5 takes none (its state is in the prompt tokens).
    ///
    /// # Errors
    /// [`ModelError::State`], [`ModelError::Shape`], [`ModelError::NonFinite`].
    fn check_state(&self, state: Option<&Tensor<1>>) -> Result<()>;

    /// The Euler loop's starting point `[H, max_action_dim]` f32, checked.
    ///
    /// # Errors
    /// Wrong shape; NaN/Inf.
    fn resolve_noise(&self, noise: Noise) -> Result<Tensor<2>>;

    /// The [`head_rows`](StreamingModel::head_rows) rows of `D` for this chunk, per layer (keys
    /// rotated at `position`, the first dynamic position), computed over `context` = the merged
    /// `P` and window; `None` when the model has none.
    ///
    /// # Errors
    /// As the model's encoders.
    fn chunk_head(
        &self,
        state: Option<&Tensor<1>>,
        context: &Context,
        position: usize,
    ) -> Result<Option<Vec<LayerKv>>>;

    /// The plan of [`StreamingModel::chunk_head_planned`] for a state of `state`'s length over
    /// `context` at `position`, checked and on the device (the values are not read:
    /// [`StreamingModel::check_state`] reads them, every chunk).
    ///
    /// # Errors
    /// A missing or too long state; a position outside the RoPE table; a context of the wrong
    /// geometry.
    fn head_plan(
        &self,
        state: Option<&Tensor<1>>,
        context: &Context,
        position: usize,
    ) -> Result<Self::HeadPlan>;

    /// [`StreamingModel::chunk_head`] reading `plan` (no uploads, no device reads, so it can be
    /// recorded): the same ops, bit for bit, for a state that passed
    /// [`StreamingModel::check_state`].
    ///
    /// # Errors
    /// `state` or `context` not what `plan` was made for.
    fn chunk_head_planned(
        &self,
        state: Option<&Tensor<1>>,
        context: &Context,
        plan: &Self::HeadPlan,
    ) -> Result<Option<Vec<LayerKv>>>;

    /// What [`StreamingModel::begin_chunk`] reads that depends only on the context's validity
    /// (SmolVLA: the cross layers' mask; PI0: nothing), made before the loop.
    ///
    /// # Errors
    /// As the model's per-chunk functions.
    fn chunk_constants(&self, context_valid: &[bool]) -> Result<Self::ChunkConstants>;

    /// The per-chunk work over `context` = the merged `P`, window and head rows (SmolVLA: the
    /// cross layers' K/V; PI0: the state), with `constants` from
    /// [`StreamingModel::chunk_constants`] of `context.valid`.
    ///
    /// # Errors
    /// As the model's per-chunk functions.
    fn begin_chunk(
        &self,
        state: Option<&Tensor<1>>,
        context: &Context,
        constants: &Self::ChunkConstants,
    ) -> Result<Self::ChunkState>;

    /// What the step at `t` reads that depends only on `t` and the expert's dynamic positions
    /// `first_position + i` (the time embedding, RoPE's cos/sin): made for every step of the
    /// schedule before the loop runs.
    ///
    /// # Errors
    /// `t` not finite; a position beyond the RoPE table.
    fn step_constants(&self, t: f32, first_position: usize) -> Result<StepConstants>;

    /// One denoising step: the velocity `[H, max_action_dim]` f32 at `x_t`, with the step's
    /// constants from [`StreamingModel::step_constants`] and the expert's per-layer attention
    /// left to `attend`.
    ///
    /// # Errors
    /// As the model's `denoise_step_prepared`.
    fn step(
        &self,
        x_t: &Tensor<2>,
        constants: &StepConstants,
        chunk: &Self::ChunkState,
        attend: &mut dyn SuffixAttention,
    ) -> Result<Tensor<2>>;
}

impl StreamingModel for PiModel {
    /// The chunk's state (PI0) or nothing (PI0.5): the expert embeds it at every step, as
    /// `sample_actions` does.
    type ChunkState = Option<Tensor<1>>;
    type ChunkConstants = ();
    type HeadPlan = ();

    fn name(&self) -> &'static str {
        match self.variant() {
            PiVariant::Pi0 => "pi0",
            PiVariant::Pi05 => "pi05",
        }
    }

    fn geometry(&self) -> ModelGeometry {
        let a = &self.config().arch;
        let (kv_heads, head_dim) = self.kv_shape();
        ModelGeometry {
            layers: self.num_layers(),
            kv_heads,
            head_dim,
            chunk: a.chunk_size,
            max_action_dim: a.max_action_dim,
            steps: a.num_inference_steps,
            max_state_dim: match self.variant() {
                PiVariant::Pi0 => a.max_state_dim,
                PiVariant::Pi05 => 0,
            },
            image_channels: 3,
            image_size: a.siglip.image_size,
            vocab_size: a.vlm_gemma.vocab_size.unwrap_or(0),
        }
    }

    fn rope(&self) -> &RopeTable {
        PiModel::rope(self)
    }

    fn dtype(&self) -> DType {
        PiModel::dtype(self)
    }

    fn device(&self) -> &Device {
        PiModel::device(self)
    }

    fn dynamic_len(&self) -> usize {
        self.suffix_rule().len()
    }

    fn dynamic_rule(&self) -> SuffixRule {
        self.suffix_rule()
    }

    fn head_rows(&self) -> usize {
        0
    }

    fn frame_len(&self, cameras: usize, text: usize) -> usize {
        cameras * self.config().arch.siglip.tokens_per_image() + text
    }

    fn frame_validity(&self, frame: &FrameInputs) -> Result<Vec<bool>> {
        let a = &self.config().arch;
        let vocab = a.vlm_gemma.vocab_size.unwrap_or(0);
        check_frame_inputs(frame, 3, a.siglip.image_size, vocab)?;
        let n = a.siglip.tokens_per_image();
        let mut valid: Vec<bool> = frame
            .image_masks
            .iter()
            .flat_map(|&m| std::iter::repeat_n(m, n))
            .collect();
        valid.extend_from_slice(&frame.token_masks);
        Ok(valid)
    }

    fn embed_text(&self, tokens: &[u32], masks: &[bool]) -> Result<Embedded> {
        PiModel::embed_text(self, tokens, masks)
    }

    fn frame_ids(&self, frame: &FrameInputs) -> Result<Option<Tensor<1, Int>>> {
        PiModel::token_ids(self, &frame.tokens)
    }

    fn embed_frame_ids(
        &self,
        images: &Tensor<4>,
        image_masks: &[bool],
        ids: Option<&Tensor<1, Int>>,
        token_masks: &[bool],
    ) -> Result<Embedded> {
        PiModel::embed_frame_ids(self, images, image_masks, ids, token_masks)
    }

    fn segment_plan(
        &self,
        valid: &[bool],
        positions: &[usize],
        context: Option<&Context>,
    ) -> Result<SegmentPlan> {
        PiModel::segment_plan(self, valid, positions, context)
    }

    fn encode_segment_planned(
        &self,
        embs: Tensor<2>,
        plan: &SegmentPlan,
        context: Option<&Context>,
    ) -> Result<SegmentKv> {
        PiModel::encode_segment_planned(self, embs, plan, context)
    }

    fn encode_segment(
        &self,
        embs: Tensor<2>,
        valid: &[bool],
        positions: &[usize],
        context: Option<&Context>,
    ) -> Result<crate::pi0::SegmentKv> {
        PiModel::encode_segment(self, embs, valid, positions, context)
    }

    fn rotate(&self, x: Tensor<3>, positions: &[usize]) -> Result<Tensor<3>> {
        PiModel::rotate(self, x, positions)
    }

    fn check_state(&self, state: Option<&Tensor<1>>) -> Result<()> {
        match (self.variant(), state) {
            (PiVariant::Pi0, None) => Err(ModelError::State("PI0 needs a state vector".into())),
            (PiVariant::Pi05, Some(_)) => Err(ModelError::State(
                "PI0.5 takes no state input: put the discretised state into the prompt tokens"
                    .into(),
            )),
            (PiVariant::Pi05, None) => Ok(()),
            (PiVariant::Pi0, Some(s)) => check_state_values(s, self.config().arch.max_state_dim),
        }
    }

    fn resolve_noise(&self, noise: Noise) -> Result<Tensor<2>> {
        let a = &self.config().arch;
        resolve_noise(
            noise,
            |seed| self.seeded_noise(seed),
            [a.chunk_size, a.max_action_dim],
        )
    }

    fn chunk_head(
        &self,
        _state: Option<&Tensor<1>>,
        _context: &Context,
        _position: usize,
    ) -> Result<Option<Vec<LayerKv>>> {
        Ok(None)
    }

    fn head_plan(
        &self,
        _state: Option<&Tensor<1>>,
        _context: &Context,
        _position: usize,
    ) -> Result<Self::HeadPlan> {
        Ok(())
    }

    fn chunk_head_planned(
        &self,
        _state: Option<&Tensor<1>>,
        _context: &Context,
        _plan: &Self::HeadPlan,
    ) -> Result<Option<Vec<LayerKv>>> {
        Ok(None)
    }

    fn chunk_constants(&self, _context_valid: &[bool]) -> Result<Self::ChunkConstants> {
        Ok(())
    }

    fn begin_chunk(
        &self,
        state: Option<&Tensor<1>>,
        _context: &Context,
        _constants: &Self::ChunkConstants,
    ) -> Result<Self::ChunkState> {
        Ok(state.cloned())
    }

    fn step_constants(&self, t: f32, first_position: usize) -> Result<StepConstants> {
        PiModel::step_constants(self, t, first_position)
    }

    fn step(
        &self,
        x_t: &Tensor<2>,
        constants: &StepConstants,
        chunk: &Self::ChunkState,
        attend: &mut dyn SuffixAttention,
    ) -> Result<Tensor<2>> {
        self.denoise_step_prepared(x_t, constants, chunk.as_ref(), attend)
    }
}

impl StreamingModel for SmolVlaModel {
    /// The cross layers' K/V of the chunk's `[P; W; state]`.
    type ChunkState = CrossKv;
    /// The cross layers' mask over the context.
    type ChunkConstants = Tensor<4, Bool>;
    /// The state token's mask, RoPE rows and padding.
    type HeadPlan = StatePlan;

    fn name(&self) -> &'static str {
        "smolvla"
    }

    fn geometry(&self) -> ModelGeometry {
        let a = self.arch();
        let (kv_heads, head_dim) = self.kv_shape();
        ModelGeometry {
            layers: self.num_layers(),
            kv_heads,
            head_dim,
            chunk: a.chunk_size,
            max_action_dim: a.max_action_dim,
            steps: a.num_steps,
            max_state_dim: a.max_state_dim,
            image_channels: a.vision.num_channels,
            image_size: a.vision.image_size,
            vocab_size: a.vocab_size,
        }
    }

    fn rope(&self) -> &RopeTable {
        SmolVlaModel::rope(self)
    }

    fn dtype(&self) -> DType {
        SmolVlaModel::dtype(self)
    }

    fn device(&self) -> &Device {
        SmolVlaModel::device(self)
    }

    fn dynamic_len(&self) -> usize {
        1 + self.arch().chunk_size
    }

    fn dynamic_rule(&self) -> SuffixRule {
        // Causal over [state; actions]: the actions attend the state row and each other
        // causally, as the reference's prefix-then-causal-suffix mask does.
        SuffixRule::smolvla(1 + self.arch().chunk_size)
    }

    fn head_rows(&self) -> usize {
        1
    }

    fn frame_len(&self, cameras: usize, text: usize) -> usize {
        let a = self.arch();
        let special = if a.image_special_tokens.is_some() {
            3
        } else {
            0
        };
        cameras * (a.tokens_per_image() + special) + text
    }

    fn frame_validity(&self, frame: &FrameInputs) -> Result<Vec<bool>> {
        let a = self.arch();
        check_frame_inputs(
            frame,
            a.vision.num_channels,
            a.vision.image_size,
            a.vocab_size,
        )?;
        let n = a.tokens_per_image();
        let special = a.image_special_tokens.is_some();
        let mut valid = Vec::new();
        for &m in &frame.image_masks {
            if special {
                valid.extend([true, true]);
            }
            valid.extend(std::iter::repeat_n(m, n));
            if special {
                valid.push(true);
            }
        }
        valid.extend_from_slice(&frame.token_masks);
        Ok(valid)
    }

    fn embed_text(&self, tokens: &[u32], masks: &[bool]) -> Result<Embedded> {
        SmolVlaModel::embed_text(self, tokens, masks)
    }

    fn frame_ids(&self, frame: &FrameInputs) -> Result<Option<Tensor<1, Int>>> {
        SmolVlaModel::frame_ids(self, &frame.tokens)
    }

    fn embed_frame_ids(
        &self,
        images: &Tensor<4>,
        image_masks: &[bool],
        ids: Option<&Tensor<1, Int>>,
        token_masks: &[bool],
    ) -> Result<Embedded> {
        SmolVlaModel::embed_frame_ids(self, images, image_masks, ids, token_masks)
    }

    fn segment_plan(
        &self,
        valid: &[bool],
        positions: &[usize],
        context: Option<&Context>,
    ) -> Result<SegmentPlan> {
        SmolVlaModel::segment_plan(self, valid, positions, context)
    }

    fn encode_segment_planned(
        &self,
        embs: Tensor<2>,
        plan: &SegmentPlan,
        context: Option<&Context>,
    ) -> Result<SegmentKv> {
        SmolVlaModel::encode_segment_planned(self, embs, plan, context)
    }

    fn encode_segment(
        &self,
        embs: Tensor<2>,
        valid: &[bool],
        positions: &[usize],
        context: Option<&Context>,
    ) -> Result<crate::pi0::SegmentKv> {
        SmolVlaModel::encode_segment(self, embs, valid, positions, context)
    }

    fn rotate(&self, x: Tensor<3>, positions: &[usize]) -> Result<Tensor<3>> {
        SmolVlaModel::rotate(self, x, positions)
    }

    fn check_state(&self, state: Option<&Tensor<1>>) -> Result<()> {
        match state {
            None => Err(smolvla_needs_state()),
            Some(s) => check_state_values(s, self.arch().max_state_dim),
        }
    }

    fn resolve_noise(&self, noise: Noise) -> Result<Tensor<2>> {
        let a = self.arch();
        resolve_noise(
            noise,
            |seed| self.seeded_noise(seed),
            [a.chunk_size, a.max_action_dim],
        )
    }

    fn chunk_head(
        &self,
        state: Option<&Tensor<1>>,
        context: &Context,
        position: usize,
    ) -> Result<Option<Vec<LayerKv>>> {
        let state = state.ok_or_else(smolvla_needs_state)?;
        // The state token, one VLM segment over [P; W], rotated at its position: exactly the
        // rows `encode_prefix` appends to the frame's context.
        let seg = self.encode_state(state, context, position)?;
        Ok(Some(self.rotate_segment(&seg)?.layers))
    }

    fn head_plan(
        &self,
        state: Option<&Tensor<1>>,
        context: &Context,
        position: usize,
    ) -> Result<Self::HeadPlan> {
        let state = state.ok_or_else(smolvla_needs_state)?;
        self.state_plan(state.dims()[0], context, position)
    }

    fn chunk_head_planned(
        &self,
        state: Option<&Tensor<1>>,
        context: &Context,
        plan: &Self::HeadPlan,
    ) -> Result<Option<Vec<LayerKv>>> {
        let state = state.ok_or_else(smolvla_needs_state)?;
        Ok(Some(
            self.encode_state_planned(state, context, plan)?.layers,
        ))
    }

    fn chunk_constants(&self, context_valid: &[bool]) -> Result<Self::ChunkConstants> {
        Ok(self.cross_mask(context_valid))
    }

    fn begin_chunk(
        &self,
        _state: Option<&Tensor<1>>,
        context: &Context,
        constants: &Self::ChunkConstants,
    ) -> Result<Self::ChunkState> {
        self.cross_kv_masked(context, constants.clone())
    }

    fn step_constants(&self, t: f32, first_position: usize) -> Result<StepConstants> {
        SmolVlaModel::step_constants(self, t, first_position)
    }

    fn step(
        &self,
        x_t: &Tensor<2>,
        constants: &StepConstants,
        chunk: &Self::ChunkState,
        attend: &mut dyn SuffixAttention,
    ) -> Result<Tensor<2>> {
        self.denoise_step_prepared(x_t, constants, chunk, attend)
    }
}
