//! Encoding the pinned instruction and frames (the prefill), shared by `reset`, `observe`,
//! Standard's `act` and strategy switches.

use reflex_cache::HistoryPolicy;
use reflex_cache::positions::{SequencePositions, encode_positions, prefix_positions};

use super::StreamingModel;
use super::error::StreamError;
use super::window::StoredFrame;
use crate::pi0::{Context, FrameInputs, LayerKv, SegmentKv};

/// The pinned instruction `P`: its context (keys rotated at `P`'s positions; `None` when
/// `L = 0`) and validity.
#[derive(Debug, Clone)]
pub(crate) struct Prefix {
    pub context: Option<Context>,
    pub valid: Vec<bool>,
}

/// A frame's encode: per-layer keys before rotation and values, and the identities of the
/// older frames it attended.
#[derive(Debug)]
pub(crate) struct Encoded {
    pub seg: SegmentKv,
    pub encoded_over: Vec<u64>,
}

impl Encoded {
    pub fn keys(&self) -> Vec<burn::prelude::Tensor<3>> {
        self.seg.layers.iter().map(|l| l.k.clone()).collect()
    }

    pub fn values(&self) -> Vec<burn::prelude::Tensor<3>> {
        self.seg.layers.iter().map(|l| l.v.clone()).collect()
    }
}

/// An older frame a `Causal` encode attends: identity, validity, per-layer keys **before**
/// rotation and values.
pub(crate) struct Older {
    pub index: u64,
    pub valid: Vec<bool>,
    pub layers: Vec<LayerKv>,
}

/// Rotates every layer's keys at `positions` (the model's own rotation, so the same bits as its
/// `rotate_segment`).
fn rotated<M: StreamingModel + ?Sized>(
    model: &M,
    layers: &[LayerKv],
    positions: &[usize],
    valid: &[bool],
) -> Result<Context, StreamError> {
    let layers = layers
        .iter()
        .map(|l| {
            Ok(LayerKv {
                k: model.rotate(l.k.clone(), positions)?,
                v: l.v.clone(),
            })
        })
        .collect::<Result<Vec<_>, StreamError>>()?;
    Ok(Context::new(layers, valid.to_vec())?)
}

/// Encodes the instruction as a segment with no context at `cumsum(valid) − 1`: its raw K/V
/// (for the cache, which rotates them itself) and its rotated context (what frames attend).
pub(crate) fn encode_prefix<M: StreamingModel + ?Sized>(
    model: &M,
    tokens: &[u32],
    masks: &[bool],
) -> Result<(SegmentKv, Prefix), StreamError> {
    let emb = model.embed_text(tokens, masks)?;
    let positions = prefix_positions(masks);
    let seg = model.encode_segment(emb.embs, masks, &positions, None)?;
    let context = rotated(model, &seg.layers, &positions, masks)?;
    Ok((
        seg,
        Prefix {
            context: Some(context),
            valid: masks.to_vec(),
        },
    ))
}

/// Encodes one frame over `[P; older; frame]` (`older` empty under `FrameLocal`), at the
/// positions of that logical sequence (`reflex_cache::positions::encode_positions`). With
/// `L = 0` and no older frame the segment has no context: exactly the model's own prefix.
/// `inputs` passed [`StreamingModel::frame_validity`] when the frame was observed (its pixels
/// are not read back again here).
pub(crate) fn encode_frame<M: StreamingModel + ?Sized>(
    model: &M,
    prefix: &Prefix,
    history: HistoryPolicy,
    older: &[Older],
    inputs: &FrameInputs,
    valid: &[bool],
) -> Result<Encoded, StreamError> {
    let emb = model.embed_frame(inputs)?;
    if emb.valid != valid {
        return Err(StreamError::FrameValidity);
    }
    let older = if history == HistoryPolicy::Causal {
        older
    } else {
        &[]
    };
    let older_valid: Vec<&[bool]> = older.iter().map(|o| o.valid.as_slice()).collect();
    let positions = encode_positions(history, &prefix.valid, &older_valid, valid);
    // Older frames sit at their positions in [P; older]: rotate their raw keys there.
    let seq = SequencePositions::new(&prefix.valid, &older_valid, 0);
    let mut parts: Vec<Context> = prefix.context.iter().cloned().collect();
    for (o, pos) in older.iter().zip(&seq.frames) {
        parts.push(rotated(model, &o.layers, pos, &o.valid)?);
    }
    let context = match parts.len() {
        0 => None,
        1 => parts.pop(),
        _ => Some(Context::concat(&parts.iter().collect::<Vec<_>>())?),
    };
    let seg = model.encode_segment(emb.embs, valid, &positions, context.as_ref())?;
    Ok(Encoded {
        seg,
        encoded_over: older.iter().map(|o| o.index).collect(),
    })
}

/// Encodes a whole window afresh, oldest first (Standard; strategy switches): under `Causal`
/// frame `j` attends the fresh encodes of frames `0..j`, so the result is what an eviction-free
/// stream of exactly these frames would have cached.
pub(crate) fn encode_window<M: StreamingModel + ?Sized>(
    model: &M,
    prefix: &Prefix,
    history: HistoryPolicy,
    frames: &[StoredFrame],
) -> Result<Vec<Encoded>, StreamError> {
    let mut out: Vec<Encoded> = Vec::with_capacity(frames.len());
    let mut older: Vec<Older> = Vec::new();
    for f in frames {
        let e = encode_frame(model, prefix, history, &older, &f.inputs, &f.valid)?;
        if history == HistoryPolicy::Causal {
            older.push(Older {
                index: f.index,
                valid: f.valid.clone(),
                layers: e.seg.layers.clone(),
            });
        }
        out.push(e);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use reflex_cache::{CacheLayout, KvShape, MaskBuilder, Regions};

    use crate::pi0::masks::segment_mask;

    /// A frame encoded over the context `[P; older]` (what `encode_frame` hands the model) gets
    /// exactly the cache's `MaskBuilder::frame` mask, under both history policies.
    #[test]
    fn encode_masks_are_the_cache_rule_table() {
        let layout = CacheLayout::new(
            Regions {
                prefix_len: 2,
                frame_len: 3,
                max_frames: 3,
                dynamic_len: 2,
            },
            KvShape {
                layers: 1,
                kv_heads: 1,
                head_dim: 2,
            },
        )
        .unwrap();
        let p = [true, false];
        let older = [vec![true, false, true], vec![true, true, true]];
        let frame = [true, true, false];
        for (history, older) in [
            (super::HistoryPolicy::FrameLocal, &older[..0]),
            (super::HistoryPolicy::Causal, &older[..]),
        ] {
            let want = MaskBuilder::new(layout, history)
                .frame(&p, older, &frame)
                .unwrap();
            let mut context = p.to_vec();
            for o in older {
                context.extend_from_slice(o);
            }
            assert_eq!(segment_mask(&context, &frame), want, "{history:?}");
        }
    }
}
