//! The mixture-of-experts transformer layer of PaliGemma-with-expert (and SmolVLA's
//! self-attention layers): several token sequences, each with its own expert weights, attend
//! jointly in one attention. In every layer each expert projects its own Q/K/V from its own
//! hidden state; the projections are concatenated along the sequence, rotated at their
//! positions, attend under one mask, and each expert applies its own output projection and MLP
//! to its slice.
//!
//! Inference never runs this joint form: because the prefix never attends the suffix, it splits
//! exactly into a prefix encode that caches K/V and suffix steps over that cache
//! ([`crate::pi0`]). It is kept as the reference the split is tested against.

use burn::prelude::*;
use reflex_kernels::rope;

use super::attention::attention;
use super::decoder::DecoderLayer;
use crate::error::{ModelError, Result};

/// One joint layer over `xs.len()` experts.
///
/// # Shapes
/// - `xs[e]`: `[T_e, d_e]`, `conds[e]`: `[1, cond_dim]` for an adaptive expert
/// - `cos`, `sin`: `[ΣT_e, hd/2]` for the concatenated sequence
/// - `masked`: `[1, 1, ΣT, ΣT]`, burn's convention `true` = masked out
///   (`reflex_cache::mask_tensor`)
/// - output: the new `xs`, same shapes
pub fn joint_layer(
    layers: &[&DecoderLayer],
    xs: Vec<Tensor<2>>,
    conds: &[Option<Tensor<2>>],
    cos: &Tensor<2>,
    sin: &Tensor<2>,
    masked: &Tensor<4, Bool>,
) -> Result<Vec<Tensor<2>>> {
    if layers.len() != xs.len() || conds.len() != xs.len() {
        return Err(ModelError::Config(
            "joint_layer needs one layer and one condition slot per sequence".into(),
        ));
    }
    let mut qs = Vec::new();
    let mut ks = Vec::new();
    let mut vs = Vec::new();
    let mut gates = Vec::new();
    let mut lens = Vec::new();
    for ((layer, x), cond) in layers.iter().zip(&xs).zip(conds) {
        let p = layer.pre_attention(x, cond.as_ref())?;
        lens.push(x.dims()[0]);
        qs.push(p.q);
        ks.push(p.k);
        vs.push(p.v);
        gates.push(p.gate);
    }
    let q = rope(Tensor::cat(qs, 0), cos, sin)?;
    let k = rope(Tensor::cat(ks, 0), cos, sin)?;
    let v = Tensor::cat(vs, 0);
    let a = attention(
        q.unsqueeze_dim(0),
        k.unsqueeze_dim(0),
        v.unsqueeze_dim(0),
        Some(masked),
    )
    .squeeze_dim::<3>(0);
    let mut out = Vec::with_capacity(xs.len());
    let mut start = 0;
    for (((layer, x), gate), (len, cond)) in layers
        .iter()
        .zip(xs)
        .zip(gates)
        .zip(lens.into_iter().zip(conds))
    {
        let slice = a.clone().narrow(0, start, len);
        out.push(layer.post_attention(x, slice, gate, cond.as_ref())?);
        start += len;
    }
    Ok(out)
}
