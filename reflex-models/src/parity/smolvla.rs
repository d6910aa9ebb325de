//! Reproducing a SmolVLA case.

use std::collections::BTreeMap;

use burn::prelude::*;
use reflex_cache::positions::{count_valid, positions_after};

use super::case::CaseFiles;
use super::compare::Produced;
use super::pi::{f32_tensor, host_bool, host_f32, host_i64, put_flow};
use crate::config::{SmolVlaConfig, SmolVlmConfig};
use crate::error::Result;
use crate::pi0::masks::suffix_mask;
use crate::pi0::{FrameInputs, LoadOptions, Noise};
use crate::smolvla::SmolVlaModel;
use crate::smolvla::masks::prefix_mask;

/// Loads the case's checkpoint (with `case.json → hf_configs.smolvlm` as the config's `vlm`
/// section when it has none: LeRobot's config names only the backbone) and reproduces every
/// `out.*` tensor it can.
pub fn reproduce(
    case: &CaseFiles,
    device: &Device,
) -> Result<(BTreeMap<String, Produced>, Vec<String>)> {
    let mut notes = Vec::new();
    let mut config: SmolVlaConfig = serde_json::from_value(case.config.clone())
        .map_err(|e| case.error(format!("checkpoint/config.json: {e}")))?;
    if config.vlm.is_none()
        && let Some(vlm) = case.meta.get("hf_configs").and_then(|h| h.get("smolvlm"))
    {
        let vlm: SmolVlmConfig = serde_json::from_value(vlm.clone())
            .map_err(|e| case.error(format!("case.json hf_configs.smolvlm: {e}")))?;
        config.vlm = Some(vlm);
        notes.push("VLM sizes from case.json → hf_configs.smolvlm".into());
    }
    let loaded = SmolVlaModel::load(
        config,
        &case.checkpoint().join("model.safetensors"),
        device,
        &LoadOptions::default(),
    )?;
    notes.extend(loaded.notes.iter().cloned());
    let model = loaded.model;
    let a = model.arch().clone();
    let (h, ad) = (a.chunk_size, a.max_action_dim);

    // Inputs.
    let images = case.input("in.images")?;
    let [ncam, b, c, ih, iw] = <[usize; 5]>::try_from(images.shape.clone())
        .map_err(|_| case.error("in.images must be [Ncam, B, 3, H, W]"))?;
    if b != 1 {
        return Err(case.error("batch size must be 1"));
    }
    let images = f32_tensor(case, "in.images", [ncam, c, ih, iw], device)?;
    let image_masks = case
        .input("in.img_masks")?
        .bool()
        .ok_or_else(|| case.error("in.img_masks is not bool"))?
        .to_vec();
    let tokens: Vec<u32> = case
        .input("in.lang_tokens")?
        .i64()
        .ok_or_else(|| case.error("in.lang_tokens is not int"))?
        .iter()
        .map(|&t| u32::try_from(t).unwrap_or(u32::MAX))
        .collect();
    let token_masks = case
        .input("in.lang_masks")?
        .bool()
        .ok_or_else(|| case.error("in.lang_masks is not bool"))?
        .to_vec();
    let s = case.input("in.state")?;
    let state = f32_tensor(case, "in.state", [s.shape.iter().product()], device)?;
    let noise = f32_tensor(case, "in.noise", [h, ad], device)?;

    let mut out = BTreeMap::new();
    let mut put = |k: &str, p: Produced| {
        out.insert(k.to_string(), p);
    };

    // Prefix: the frame, then the state token.
    let frame = FrameInputs {
        images,
        image_masks,
        tokens,
        token_masks,
    };
    let prefix = model.encode_prefix(&frame, &state)?;
    let mut valid = prefix.frame.valid.clone();
    valid.push(true);
    let t = valid.len();
    let w = a.text.width;
    let embs = Tensor::cat(
        vec![prefix.frame.embs.clone(), model.embed_state(&state)?],
        0,
    );
    put(
        "out.prefix_embs",
        Produced::full(host_f32(embs, vec![1, t, w])),
    );
    put(
        "out.prefix_pad_masks",
        Produced::full(host_bool(valid.clone(), vec![1, t])),
    );
    // The frame is one bidirectional block; the state token starts a new one.
    put(
        "out.prefix_att_masks",
        Produced::full(host_bool((0..t).map(|i| i + 1 == t).collect(), vec![1, t])),
    );
    let pm = prefix_mask(&prefix.frame.valid);
    put(
        "out.prefix_att_2d_masks",
        Produced::at(
            host_bool(pm.as_slice().to_vec(), vec![1, t, t]),
            1,
            valid.clone(),
        ),
    );
    let frame_valid = count_valid(&prefix.frame.valid);
    let mut positions = positions_after(0, &prefix.frame.valid);
    positions.push(frame_valid);
    put(
        "out.prefix_position_ids",
        Produced::at(host_i64(positions, vec![1, t]), 1, valid.clone()),
    );
    let (kvh, hd) = model.kv_shape();
    for (l, kv) in prefix.context.layers.iter().enumerate() {
        let layout = |x: &Tensor<3>| {
            host_f32(
                x.clone().swap_dims(0, 1).unsqueeze_dim::<4>(0),
                vec![1, kvh, t, hd],
            )
        };
        put(
            &format!("out.prefix_k.{l}"),
            Produced::at(layout(&kv.k), 2, valid.clone()),
        );
        put(
            &format!("out.prefix_v.{l}"),
            Produced::at(layout(&kv.v), 2, valid.clone()),
        );
    }

    // Suffix at t = 1 with x_t = noise.
    let first = prefix.context.num_valid();
    let rule = model.suffix_rule();
    let s = rule.len();
    let we = a.expert.width;
    put(
        "out.suffix_embs_t0",
        Produced::full(host_f32(model.embed_suffix(&noise, 1.0)?, vec![1, s, we])),
    );
    put(
        "out.time_emb_t0",
        Produced::full(host_f32(model.time_embedding(1.0)?, vec![1, we])),
    );
    put(
        "out.suffix_pad_masks",
        Produced::full(host_bool(vec![true; s], vec![1, s])),
    );
    put(
        "out.suffix_att_masks",
        Produced::full(host_bool(rule.block_starts().to_vec(), vec![1, s])),
    );
    let sm = suffix_mask(&prefix.context.valid, &rule);
    put(
        "out.suffix_full_att_2d_masks",
        Produced::full(host_bool(sm.as_slice().to_vec(), vec![1, s, t + s])),
    );
    put(
        "out.suffix_position_ids",
        Produced::full(host_i64(model.suffix_positions(first), vec![1, s])),
    );
    let v0 = model.denoise_step(&noise, 1.0, &prefix.context, first)?;
    put("out.v_t0", Produced::full(host_f32(v0, vec![1, h, ad])));

    // The whole flow.
    let sampled = model.euler(
        &prefix.context,
        first,
        Noise::Given(Box::new(noise)),
        None,
        true,
    )?;
    put_flow(&mut put, case, &sampled, h, ad);
    Ok((out, notes))
}
