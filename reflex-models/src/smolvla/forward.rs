//! The prefix side of the API: embedding a frame, encoding a segment through the VLM layers,
//! rotating it into a context, and the per-chunk state-token segment.

use burn::prelude::*;
use burn::tensor::{DType, Int, TensorData};
use reflex_kernels::{linear, rope};

use super::model::SmolVlaModel;
use crate::error::{ModelError, Result};
use crate::pi0::context::{check_segment, encode_layers};
use crate::pi0::forward::{check_finite, shape_err};
use crate::pi0::{Context, Embedded, FrameInputs, LayerKv, PiHead, SegmentKv};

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
        check_finite("images", images)?;
        let vlm = &self.vlm_with_expert.vlm;
        let feats = vlm.vision_model.forward(images.clone().cast(self.dtype))?;
        let scale = (self.arch.text.width as f64).sqrt() as f32;
        Ok(vlm.connector.forward(feats).mul_scalar(scale))
    }

    /// Raw token embeddings `embed_tokens[id]` (unscaled), `[L, text_width]`.
    fn token_rows(&self, tokens: &[u32]) -> Result<Tensor<2>> {
        let vocab = self.arch.vocab_size;
        if let Some((index, &id)) = tokens
            .iter()
            .enumerate()
            .find(|(_, id)| **id as usize >= vocab)
        {
            return Err(ModelError::TokenOutOfRange { id, index, vocab });
        }
        let width = self.arch.text.width;
        if tokens.is_empty() {
            return Ok(Tensor::zeros([0, width], (&self.device, self.dtype)));
        }
        let table = self
            .vlm_with_expert
            .vlm
            .text_model
            .embed_tokens
            .as_ref()
            .ok_or_else(|| ModelError::Config("the VLM has no token embedding".into()))?;
        let ids = Tensor::<1, Int>::from_data(
            TensorData::new(
                tokens.iter().map(|&t| i64::from(t)).collect::<Vec<_>>(),
                [tokens.len()],
            ),
            &self.device,
        );
        Ok(table.weight.val().select(0, ids))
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
        Ok(Embedded {
            embs: self.token_rows(tokens)?.mul_scalar(scale),
            valid: masks.to_vec(),
        })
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
        let ncam = images.dims()[0];
        if img_masks.len() != ncam {
            return Err(shape_err("image masks", ncam, img_masks.len()));
        }
        let img = self.embed_images(images)?;
        let [_, n, w] = img.dims();
        let text = self.embed_text(tokens, token_masks)?;
        let (mut parts, mut valid) = (Vec::new(), Vec::new());
        let special = match self.arch.image_special_tokens {
            Some(s) => {
                let (f, g) = (s.fake_image_token_id, s.global_image_token_id);
                let rows = self.token_rows(&[f, g, f])?;
                Some((rows.clone().narrow(0, 0, 2), rows.narrow(0, 2, 1)))
            }
            None => None,
        };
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
        if !tokens.is_empty() {
            parts.push(text.embs);
        }
        valid.extend_from_slice(&text.valid);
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
        let layers = seg
            .layers
            .iter()
            .map(|l| {
                Ok(LayerKv {
                    k: rope(l.k.clone(), &cos, &sin)?,
                    v: l.v.clone(),
                })
            })
            .collect::<Result<_>>()?;
        Context::new(layers, seg.valid.clone())
    }

    pub(crate) fn check_context(&self, context: &Context) -> Result<()> {
        let (kvh, hd) = self.kv_shape();
        context.check(Some((self.num_layers(), kvh, hd)))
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

    /// The state token's embedding `state_proj(pad(state))`, `[1, text_width]`.
    ///
    /// # Errors
    /// More than `max_state_dim` values; NaN/Inf.
    pub fn embed_state(&self, state: &Tensor<1>) -> Result<Tensor<2>> {
        let n = state.dims()[0];
        let max = self.arch.max_state_dim;
        if n > max {
            return Err(shape_err("state", format!("at most {max} values"), n));
        }
        check_finite("state", state)?;
        let s = state.clone().cast(DType::F32);
        let s = if n < max {
            Tensor::cat(
                vec![s, Tensor::zeros([max - n], (&self.device, DType::F32))],
                0,
            )
        } else {
            s
        };
        let row = s.unsqueeze_dim::<2>(0).cast(self.dtype);
        match &self.head {
            PiHead::Pi0(h) => Ok(linear(&h.state_proj, row)),
            PiHead::Pi05(_) => Err(ModelError::Config("SmolVLA has a state_proj head".into())),
        }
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
