//! The prefix side of the API: embedding a frame, encoding a segment through the VLM layers,
//! rotating it into a context, and the per-chunk state-token segment.

use burn::prelude::*;
use burn::tensor::{DType, Int, TensorData};
use reflex_kernels::{linear, rope};

use super::model::SmolVlaModel;
use crate::error::{ModelError, Result};
use crate::pi0::context::{
    SegmentPlan, check_segment, checked_plan, encode_checked_plan, encode_layers,
};
use crate::pi0::forward::{check_finite, shape_err};
use crate::pi0::{Context, Embedded, FrameInputs, PiHead, SegmentKv};

/// What [`SmolVlaModel::encode_state_planned`] reads besides the state and the context: the
/// state token's mask and RoPE rows at its position, and the state's zero padding. It depends on
/// the context's validity and the state's length only, so one serves every chunk of a merged
/// layout.
#[derive(Debug, Clone)]
pub struct StatePlan {
    segment: SegmentPlan,
    pad: Option<Tensor<1>>,
}

impl SmolVlaModel {
    /// Vision encoder, pixel-shuffle connector and `× √text_width` on every camera (the factor
    /// is f32 `√width`, as LeRobot's `embed_prefix` applies it).
    ///
    /// # Shapes
    /// - `images`: `[Ncam, 3, S, S]`, float in `[-1, 1]` at the vision resolution (any float
    ///   dtype; LeRobot's resize-with-pad is the caller's)
    /// - output: `[Ncam, tokens_per_image, text_width]` in the compute dtype
    ///
    /// # Errors
    /// Wrong image shape; NaN/Inf pixels.
    pub fn embed_images(&self, images: &Tensor<4>) -> Result<Tensor<3>> {
        self.check_images(images)?;
        check_finite("images", images)?;
        self.embed_checked_images(images)
    }

    /// `images` is `[Ncam ≥ 1, channels, S, S]`.
    fn check_images(&self, images: &Tensor<4>) -> Result<()> {
        let v = &self.arch.vision;
        let (c, s) = (v.num_channels, v.image_size);
        let d = images.dims();
        if d[0] == 0 || d[1] != c || d[2] != s || d[3] != s {
            return Err(shape_err(
                "images",
                [
                    "Ncam ≥ 1".to_string(),
                    c.to_string(),
                    s.to_string(),
                    s.to_string(),
                ],
                d,
            ));
        }
        Ok(())
    }

    fn embed_checked_images(&self, images: &Tensor<4>) -> Result<Tensor<3>> {
        let vlm = &self.vlm_with_expert.vlm;
        let feats = vlm.vision_model.forward(images.clone().cast(self.dtype))?;
        let scale = (self.arch.text.width as f64).sqrt() as f32;
        Ok(vlm.connector.forward(feats).mul_scalar(scale))
    }

    /// `tokens` checked against the vocabulary and uploaded (`None` for no tokens).
    fn upload_ids(&self, tokens: &[u32]) -> Result<Option<Tensor<1, Int>>> {
        let vocab = self.arch.vocab_size;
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
                    tokens.iter().map(|&t| i64::from(t)).collect::<Vec<_>>(),
                    [tokens.len()],
                ),
                &self.device,
            )
        }))
    }

    /// Raw token embeddings `embed_tokens[id]` (unscaled) of uploaded ids, `[L, text_width]`.
    fn id_rows(&self, ids: Option<&Tensor<1, Int>>) -> Result<Tensor<2>> {
        let width = self.arch.text.width;
        let Some(ids) = ids else {
            return Ok(Tensor::zeros([0, width], (&self.device, self.dtype)));
        };
        let table = self
            .vlm_with_expert
            .vlm
            .text_model
            .embed_tokens
            .as_ref()
            .ok_or_else(|| ModelError::Config("the VLM has no token embedding".into()))?;
        Ok(table.weight.val().select(0, ids.clone()))
    }

    /// Language-token embeddings, `embed_tokens[id] · √text_width` (the Llama embedding itself
    /// is unscaled; LeRobot multiplies by `math.sqrt(width)`).
    ///
    /// # Errors
    /// Length mismatch; an id outside the vocabulary.
    pub fn embed_text(&self, tokens: &[u32], masks: &[bool]) -> Result<Embedded> {
        if tokens.len() != masks.len() {
            return Err(shape_err("token masks", tokens.len(), masks.len()));
        }
        let scale = (self.arch.text.width as f64).sqrt() as f32;
        let rows = self.id_rows(self.upload_ids(tokens)?.as_ref())?;
        Ok(Embedded {
            embs: rows.mul_scalar(scale),
            valid: masks.to_vec(),
        })
    }

    /// The ids a frame's embedding looks up, checked and uploaded in one `[3 + L]` (or `[L]`)
    /// tensor: the image special tokens `<fake_token_around_image>`, `<global-img>`,
    /// `<fake_token_around_image>` (with `add_image_special_tokens`), then `tokens`. What
    /// [`SmolVlaModel::embed_frame_ids`] reads.
    ///
    /// # Errors
    /// An id outside the vocabulary.
    pub fn frame_ids(&self, tokens: &[u32]) -> Result<Option<Tensor<1, Int>>> {
        let mut ids = Vec::with_capacity(tokens.len() + 3);
        if let Some(s) = self.arch.image_special_tokens {
            let (f, g) = (s.fake_image_token_id, s.global_image_token_id);
            ids.extend([f, g, f]);
        }
        ids.extend_from_slice(tokens);
        self.upload_ids(&ids)
    }

    /// One frame's tokens: for every camera in order its image tokens (inheriting the camera's
    /// mask), then the language tokens. With `add_image_special_tokens`, each camera's tokens are
    /// framed by `<fake_token_around_image><global-img>` before and `<fake_token_around_image>`
    /// after: unscaled embeddings, valid even for a masked camera (as LeRobot builds them).
    ///
    /// # Shapes
    /// - `images`: `[Ncam, 3, S, S]`; `img_masks`: `[Ncam]`; `tokens`, `token_masks`: `[L]`
    /// - output: `[Ncam·(tokens_per_image (+ 3)) + L, text_width]`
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
        let ids = self.frame_ids(tokens)?;
        self.embed_frame_ids(images, img_masks, ids.as_ref(), token_masks)
    }

    /// [`SmolVlaModel::embed_frame`] with the ids already uploaded
    /// ([`SmolVlaModel::frame_ids`]) and the pixels already checked: no uploads and no device
    /// reads, so a recorded frame encode can run it over buffers refreshed in place.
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
        self.check_images(images)?;
        let specials = usize::from(self.arch.image_special_tokens.is_some()) * 3;
        let n_ids = ids.map_or(0, |t| t.dims()[0]);
        if n_ids != specials + token_masks.len() {
            return Err(shape_err("frame ids", specials + token_masks.len(), n_ids));
        }
        let img = self.embed_checked_images(images)?;
        let [_, n, w] = img.dims();
        let rows = self.id_rows(ids)?;
        let scale = (self.arch.text.width as f64).sqrt() as f32;
        // (burn refuses empty narrows: no text rows when there are no tokens)
        let text = (!token_masks.is_empty()).then(|| {
            rows.clone()
                .narrow(0, specials, token_masks.len())
                .mul_scalar(scale)
        });
        let special = (specials > 0).then(|| (rows.clone().narrow(0, 0, 2), rows.narrow(0, 2, 1)));
        let (mut parts, mut valid) = (Vec::new(), Vec::new());
        for (cam, &mask) in img_masks.iter().enumerate() {
            if let Some((start, _)) = &special {
                parts.push(start.clone());
                valid.extend([true, true]);
            }
            parts.push(img.clone().narrow(0, cam, 1).reshape([n, w]));
            valid.extend(std::iter::repeat_n(mask, n));
            if let Some((_, end)) = &special {
                parts.push(end.clone());
                valid.push(true);
            }
        }
        parts.extend(text);
        valid.extend_from_slice(token_masks);
        Ok(Embedded {
            embs: Tensor::cat(parts, 0),
            valid,
        })
    }

    /// `frame` with `empty_cameras` (config) all-`−1`, masked cameras appended, as LeRobot's
    /// `prepare_images` adds for missing camera keys. Their tokens are invalid, so they change
    /// the frame length, never a valid output.
    pub fn with_empty_cameras(&self, frame: &FrameInputs) -> FrameInputs {
        let e = self.arch.empty_cameras;
        if e == 0 {
            return frame.clone();
        }
        let [_, c, h, w] = frame.images.dims();
        let dtype = frame.images.dtype();
        let empty = Tensor::<4>::full([e, c, h, w], -1.0, (&self.device, dtype));
        let mut image_masks = frame.image_masks.clone();
        image_masks.extend(std::iter::repeat_n(false, e));
        FrameInputs {
            images: Tensor::cat(vec![frame.images.clone(), empty], 0),
            image_masks,
            ..frame.clone()
        }
    }

    pub(crate) fn check_positions(&self, positions: &[usize]) -> Result<()> {
        let max = self.rope.max_positions();
        match positions.iter().find(|&&p| p >= max) {
            Some(&position) => Err(ModelError::PositionOutOfRange { position, max }),
            None => Ok(()),
        }
    }

    /// Rotates keys `[T, kvh, hd]` (or queries `[T, H, hd]`) at `positions`.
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

    pub(crate) fn check_context(&self, context: &Context) -> Result<()> {
        context.check(Some(self.kv_geometry()))
    }

    /// `(layers, kv_heads, head_dim)` of the VLM's K/V.
    fn kv_geometry(&self) -> (usize, usize, usize) {
        let (kvh, hd) = self.kv_shape();
        (self.num_layers(), kvh, hd)
    }

    /// Runs the VLM layers over a segment whose queries attend bidirectionally to its own valid
    /// tokens and to every valid context token, and returns the segment's per-layer K (before
    /// rotation) and V. Queries and keys are rotated at `positions` with the shared RoPE table.
    /// The last layer stops after its K/V projection: nothing reads its output.
    ///
    /// # Shapes
    /// - `embs`: `[T, text_width]`; `valid`, `positions`: `[T]`
    /// - `context`: per layer `[Tc, kvh, hd]` (keys rotated), validity `[Tc]`
    pub fn encode_segment(
        &self,
        embs: Tensor<2>,
        valid: &[bool],
        positions: &[usize],
        context: Option<&Context>,
    ) -> Result<SegmentKv> {
        check_segment(&embs, valid, positions, self.arch.text.width)?;
        if let Some(c) = context {
            self.check_context(c)?;
        }
        self.check_positions(positions)?;
        encode_layers(
            &self.vlm_with_expert.vlm.text_model.layers,
            embs,
            valid,
            positions,
            context,
            &self.rope,
            self.dtype,
        )
    }

    /// The mask and RoPE rows of a segment with `valid` tokens at `positions` over `context`
    /// (checked), for [`SmolVlaModel::encode_segment_planned`].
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

    /// [`SmolVlaModel::encode_segment`] with its mask and RoPE rows from `plan`: no uploads and
    /// no device reads, so it can be recorded.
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
            &self.vlm_with_expert.vlm.text_model.layers,
            embs,
            plan,
            context,
            self.arch.text.width,
            self.dtype,
        )
    }

    /// The state token's embedding `state_proj(pad(state))`, `[1, text_width]`.
    ///
    /// # Errors
    /// More than `max_state_dim` values; NaN/Inf.
    pub fn embed_state(&self, state: &Tensor<1>) -> Result<Tensor<2>> {
        let pad = self.state_padding(state.dims()[0])?;
        check_finite("state", state)?;
        self.embed_padded_state(state, pad.as_ref())
    }

    /// The zeros that pad a state of `n` values to `max_state_dim` (`None` for none).
    fn state_padding(&self, n: usize) -> Result<Option<Tensor<1>>> {
        let max = self.arch.max_state_dim;
        if n > max {
            return Err(shape_err("state", format!("at most {max} values"), n));
        }
        Ok((n < max).then(|| Tensor::zeros([max - n], (&self.device, DType::F32))))
    }

    /// [`SmolVlaModel::embed_state`] with the padding given and the values unchecked: no
    /// uploads and no device reads.
    fn embed_padded_state(&self, state: &Tensor<1>, pad: Option<&Tensor<1>>) -> Result<Tensor<2>> {
        let n = state.dims()[0] + pad.map_or(0, |p| p.dims()[0]);
        let max = self.arch.max_state_dim;
        if n != max {
            return Err(shape_err("padded state", max, n));
        }
        let s = state.clone().cast(DType::F32);
        let s = match pad {
            Some(p) => Tensor::cat(vec![s, p.clone()], 0),
            None => s,
        };
        let row = s.unsqueeze_dim::<2>(0).cast(self.dtype);
        match &self.head {
            PiHead::Pi0(h) => Ok(linear(&h.state_proj, row)),
            PiHead::Pi05(_) => Err(ModelError::Config("SmolVLA has a state_proj head".into())),
        }
    }

    /// The plan of [`SmolVlaModel::encode_state_planned`] for a state of `state_len` values over
    /// `context` at `position` (checked): its mask, RoPE rows and padding, on the device.
    ///
    /// # Errors
    /// More than `max_state_dim` values; a position outside the table; a context of the wrong
    /// geometry.
    pub fn state_plan(
        &self,
        state_len: usize,
        context: &Context,
        position: usize,
    ) -> Result<StatePlan> {
        Ok(StatePlan {
            pad: self.state_padding(state_len)?,
            segment: self.segment_plan(&[true], &[position], Some(context))?,
        })
    }

    /// [`SmolVlaModel::encode_state`] then [`SmolVlaModel::rotate_segment`], reading `plan`: the
    /// same ops, with no uploads and no device reads (the state's values are not checked), so
    /// it can be recorded.
    ///
    /// # Errors
    /// `state` or `context` not what `plan` was made for.
    pub fn encode_state_planned(
        &self,
        state: &Tensor<1>,
        context: &Context,
        plan: &StatePlan,
    ) -> Result<Context> {
        self.check_context(context)?;
        let emb = self.embed_padded_state(state, plan.pad.as_ref())?;
        let seg = self.encode_segment_planned(emb, &plan.segment, Some(context))?;
        let (cos, sin) = plan.segment.cos_sin();
        seg.rotated(cos, sin)
    }

    /// The state token as a one-token VLM segment over `context` (the frames it follows in the
    /// prefix) at `position` (the reference: the number of valid context tokens). It attends
    /// every valid context token and itself; nothing in the context attends it. Returns its
    /// per-layer K (before rotation) and V: rotate it ([`SmolVlaModel::rotate_segment`]) and
    /// append it to the context the expert sees ([`Context::concat`]). It depends on the state
    /// and the context, never on the denoising time: once per chunk.
    ///
    /// # Shapes
    /// - `state`: `[≤ max_state_dim]` (zero-padded); `context`: per layer `[Tc, kvh, hd]`
    pub fn encode_state(
        &self,
        state: &Tensor<1>,
        context: &Context,
        position: usize,
    ) -> Result<SegmentKv> {
        let emb = self.embed_state(state)?;
        self.encode_segment(emb, &[true], &[position], Some(context))
    }
}
