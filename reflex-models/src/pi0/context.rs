//! The values that flow through the model API: per-layer K/V of an encoded segment and the
//! rotated context the expert attends.

use burn::prelude::*;
use burn::tensor::DType;
use reflex_cache::{RopeTable, mask_tensor};
use reflex_kernels::{dynamic_attention, rope};

use super::masks::segment_mask;
use crate::error::{ModelError, Result};
use crate::nn::decoder::DecoderLayer;

/// One layer's keys and values, `[T, kv_heads, head_dim]` each (the cache's layout).
#[derive(Debug, Clone)]
pub struct LayerKv {
    /// Keys.
    pub k: Tensor<3>,
    /// Values.
    pub v: Tensor<3>,
}

/// What [`super::PiModel::encode_segment`] returns: the segment's per-layer keys **before
/// rotation** and values (what the ring cache stores), with the positions it was encoded at and
/// its validity.
#[derive(Debug, Clone)]
pub struct SegmentKv {
    /// Per VLM layer.
    pub layers: Vec<LayerKv>,
    /// The RoPE positions used inside the encode.
    pub positions: Vec<usize>,
    /// Which tokens are valid (not padding).
    pub valid: Vec<bool>,
}

impl SegmentKv {
    /// The segment's context form: every layer's keys rotated by RoPE's `cos` / `sin` rows at
    /// its positions (`[T, hd/2]`), the values as they are.
    ///
    /// # Errors
    /// Rows that do not match the keys' tokens or head dim.
    pub fn rotated(&self, cos: &Tensor<2>, sin: &Tensor<2>) -> Result<Context> {
        let layers = self
            .layers
            .iter()
            .map(|l| {
                Ok(LayerKv {
                    k: rope(l.k.clone(), cos, sin)?,
                    v: l.v.clone(),
                })
            })
            .collect::<Result<_>>()?;
        Context::new(layers, self.valid.clone())
    }
}

/// Keys (rotated) and values of every VLM layer over a token sequence, and which of those keys
/// are valid: what a segment encode or a denoising step attends.
#[derive(Debug, Clone)]
pub struct Context {
    /// Per VLM layer, `[Tc, kv_heads, head_dim]`, keys already rotated at their positions.
    pub layers: Vec<LayerKv>,
    /// `[Tc]`, `false` = padding (never attended).
    pub valid: Vec<bool>,
}

impl Context {
    /// A context from per-layer rotated keys and values.
    ///
    /// # Errors
    /// [`ModelError::Shape`] if the layers disagree with each other or with `valid`.
    pub fn new(layers: Vec<LayerKv>, valid: Vec<bool>) -> Result<Self> {
        let c = Self { layers, valid };
        c.check(None)?;
        Ok(c)
    }

    /// Number of tokens.
    pub fn len(&self) -> usize {
        self.valid.len()
    }

    /// True when the context holds no token.
    pub fn is_empty(&self) -> bool {
        self.valid.is_empty()
    }

    /// Number of valid tokens (where the next sequence's positions start).
    pub fn num_valid(&self) -> usize {
        self.valid.iter().filter(|v| **v).count()
    }

    /// The contexts one after the other, in order (e.g. `[P; frame]`).
    ///
    /// # Errors
    /// [`ModelError::Shape`] if the parts have different layer counts.
    pub fn concat(parts: &[&Context]) -> Result<Self> {
        let Some(first) = parts.first() else {
            return Err(ModelError::Shape {
                what: "Context::concat".into(),
                expected: "at least one part".into(),
                got: "none".into(),
            });
        };
        let n = first.layers.len();
        if parts.iter().any(|p| p.layers.len() != n) {
            return Err(ModelError::Shape {
                what: "Context::concat layer counts".into(),
                expected: format!("{n}"),
                got: format!(
                    "{:?}",
                    parts.iter().map(|p| p.layers.len()).collect::<Vec<_>>()
                ),
            });
        }
        let layers = (0..n)
            .map(|l| LayerKv {
                k: Tensor::cat(parts.iter().map(|p| p.layers[l].k.clone()).collect(), 0),
                v: Tensor::cat(parts.iter().map(|p| p.layers[l].v.clone()).collect(), 0),
            })
            .collect();
        let valid = parts.iter().flat_map(|p| p.valid.iter().copied()).collect();
        Self::new(layers, valid)
    }

    /// Checks the per-layer shapes against `valid` and, when given, `(layers, kv_heads, head_dim)`.
    pub(crate) fn check(&self, expect: Option<(usize, usize, usize)>) -> Result<()> {
        let t = self.valid.len();
        if let Some((n, _, _)) = expect
            && self.layers.len() != n
        {
            return Err(ModelError::Shape {
                what: "context layers".into(),
                expected: format!("{n}"),
                got: format!("{}", self.layers.len()),
            });
        }
        let first = self.layers.first().map(|l| l.k.dims());
        for (i, l) in self.layers.iter().enumerate() {
            let (kd, vd) = (l.k.dims(), l.v.dims());
            let want = match expect {
                Some((_, kvh, hd)) => [t, kvh, hd],
                None => {
                    let f = first.unwrap_or(kd);
                    [t, f[1], f[2]]
                }
            };
            if kd != want || vd != want {
                return Err(ModelError::Shape {
                    what: format!("context layer {i} K/V"),
                    expected: format!("{want:?}"),
                    got: format!("{kd:?} / {vd:?}"),
                });
            }
        }
        Ok(())
    }
}

/// A segment's inputs agree: `embs` is `[T, width]`, `valid` and `positions` have `T` entries.
pub(crate) fn check_segment(
    embs: &Tensor<2>,
    valid: &[bool],
    positions: &[usize],
    width: usize,
) -> Result<()> {
    let [t, w] = embs.dims();
    if w != width || valid.len() != t || positions.len() != t {
        return Err(super::forward::shape_err(
            "segment (embs, valid, positions)",
            format!("[{t}, {width}], {t}, {t}"),
            format!("{:?}, {}, {}", [t, w], valid.len(), positions.len()),
        ));
    }
    Ok(())
}

/// What a segment encode reads besides its embeddings and context that depends only on the
/// validity and positions: the attention mask over `[context; segment]` and RoPE's cos/sin at the
/// segment's positions, on the device. Made once, outside a recording, so a recorded frame
/// encode reads these buffers instead of uploading them.
#[derive(Debug, Clone)]
pub struct SegmentPlan {
    mask: Tensor<4, Bool>,
    cos: Tensor<2>,
    sin: Tensor<2>,
    context_valid: Vec<bool>,
    valid: Vec<bool>,
    positions: Vec<usize>,
}

impl SegmentPlan {
    /// The plan of a segment with `valid` tokens at `positions` over a context of
    /// `context_valid` tokens (positions already checked against `rope_table`).
    pub(crate) fn new(
        context_valid: &[bool],
        valid: &[bool],
        positions: &[usize],
        rope_table: &RopeTable,
        device: &Device,
    ) -> Self {
        let (cos, sin) = rope_table.cos_sin(positions, device);
        Self {
            mask: reflex_kernels::attention_mask(mask_tensor(
                &segment_mask(context_valid, valid),
                device,
            )),
            cos,
            sin,
            context_valid: context_valid.to_vec(),
            valid: valid.to_vec(),
            positions: positions.to_vec(),
        }
    }

    /// Validity of the segment's tokens.
    pub fn valid(&self) -> &[bool] {
        &self.valid
    }

    /// The segment's RoPE positions.
    pub fn positions(&self) -> &[usize] {
        &self.positions
    }

    /// RoPE's cos/sin rows at the segment's positions (what rotating its keys reads).
    pub(crate) fn cos_sin(&self) -> (&Tensor<2>, &Tensor<2>) {
        (&self.cos, &self.sin)
    }

    /// Whether `context` is the one this plan's mask was made for (same validity).
    pub(crate) fn fits(&self, context: Option<&Context>) -> bool {
        let cv: &[bool] = context.map(|c| c.valid.as_slice()).unwrap_or(&[]);
        cv == self.context_valid.as_slice()
    }
}

/// [`SegmentPlan::new`] after the checks both models make: `valid` and `positions` of one
/// length, every position inside `rope_table`, a context of `(layers, kv_heads, head_dim)`.
pub(crate) fn checked_plan(
    valid: &[bool],
    positions: &[usize],
    context: Option<&Context>,
    geometry: (usize, usize, usize),
    rope_table: &RopeTable,
    device: &Device,
) -> Result<SegmentPlan> {
    if valid.len() != positions.len() {
        return Err(super::forward::shape_err(
            "segment positions",
            valid.len(),
            positions.len(),
        ));
    }
    if let Some(c) = context {
        c.check(Some(geometry))?;
    }
    let max = rope_table.max_positions();
    if let Some(&position) = positions.iter().find(|&&p| p >= max) {
        return Err(ModelError::PositionOutOfRange { position, max });
    }
    let cv: &[bool] = context.map(|c| c.valid.as_slice()).unwrap_or(&[]);
    Ok(SegmentPlan::new(cv, valid, positions, rope_table, device))
}

/// [`encode_layers_planned`] after checking `embs` (`[T, width]`) and `context` against what
/// `plan` was made for.
pub(crate) fn encode_checked_plan(
    layers: &[DecoderLayer],
    embs: Tensor<2>,
    plan: &SegmentPlan,
    context: Option<&Context>,
    width: usize,
    dtype: DType,
) -> Result<SegmentKv> {
    check_segment(&embs, plan.valid(), plan.positions(), width)?;
    if !plan.fits(context) {
        return Err(super::forward::shape_err(
            "segment plan context",
            "the context the plan was made for",
            context.map_or(0, Context::len),
        ));
    }
    encode_layers_planned(layers, embs, plan, context, dtype)
}

/// Runs a checked segment through the VLM decoder `layers` over an optional `context` (rows
/// before it, keys rotated), keeping each layer's K (before rotation) and V: the encode shared
/// by PI0 / PI0.5 and SmolVLA. The last layer's output is not needed, so its attention and MLP
/// are skipped.
///
/// # Shapes
/// - `embs`: `[T, width]`; `valid`, `positions`: `[T]`
/// - `context`: per layer `[Tc, kvh, hd]`
pub(crate) fn encode_layers(
    layers: &[DecoderLayer],
    embs: Tensor<2>,
    valid: &[bool],
    positions: &[usize],
    context: Option<&Context>,
    rope_table: &RopeTable,
    dtype: DType,
) -> Result<SegmentKv> {
    let ctx_valid: &[bool] = context.map(|c| c.valid.as_slice()).unwrap_or(&[]);
    let plan = SegmentPlan::new(ctx_valid, valid, positions, rope_table, &embs.device());
    encode_layers_planned(layers, embs, &plan, context, dtype)
}

/// [`encode_layers`] with the mask and RoPE rows of `plan` (made for `context`'s validity):
/// no uploads and no device reads, so it can run inside a recording.
pub(crate) fn encode_layers_planned(
    layers: &[DecoderLayer],
    embs: Tensor<2>,
    plan: &SegmentPlan,
    context: Option<&Context>,
    dtype: DType,
) -> Result<SegmentKv> {
    let (mask, cos, sin) = (&plan.mask, &plan.cos, &plan.sin);
    let mut x = embs.cast(dtype);
    let mut out = Vec::with_capacity(layers.len());
    // Each layer's last residual runs with the next layer's input norm (fused on CUDA).
    let mut normed: Option<(Tensor<2>, Option<Tensor<2>>)> = None;
    for (l, layer) in layers.iter().enumerate() {
        let p = match normed.take() {
            Some((h, gate)) => layer.project(h, gate),
            None => layer.pre_attention(&x, None)?,
        };
        out.push(LayerKv {
            k: p.k.clone(),
            v: p.v.clone(),
        });
        if l + 1 == layers.len() {
            break;
        }
        let q = rope(p.q, cos, sin)?;
        let k = rope(p.k, cos, sin)?;
        let (k, v) = match context {
            Some(c) => (
                Tensor::cat(vec![c.layers[l].k.clone(), k], 0),
                Tensor::cat(vec![c.layers[l].v.clone(), p.v], 0),
            ),
            None => (k, p.v),
        };
        let a = dynamic_attention(
            q.unsqueeze_dim(0),
            k.unsqueeze_dim(0),
            v.unsqueeze_dim(0),
            Some(mask),
        )?
        .squeeze_dim::<3>(0);
        let next = &layers[l + 1].input_layernorm;
        let (out, h, gate) = layer.post_attention_into(x, a, p.gate, None, next, [None, None])?;
        x = out;
        normed = Some((h, gate));
    }
    Ok(SegmentKv {
        layers: out,
        positions: plan.positions.clone(),
        valid: plan.valid.clone(),
    })
}
