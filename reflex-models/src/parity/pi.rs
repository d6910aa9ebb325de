//! Reproducing a PI0 / PI0.5 case.

use std::collections::BTreeMap;

use burn::prelude::*;
use burn::tensor::{DType, TensorData};
use reflex_cache::positions::{count_valid, positions_after};

use super::case::{CaseFiles, HostData, HostTensor};
use super::compare::Produced;
use crate::config::{LeRobotPiConfig, PiArch};
use crate::error::Result;
use crate::pi0::masks::{segment_mask, suffix_mask, suffix_rule};
use crate::pi0::{FrameInputs, LoadOptions, Noise, PiModel, Sampled};

pub(super) fn host_f32<const D: usize>(t: Tensor<D>, shape: Vec<usize>) -> HostTensor {
    let data: Vec<f32> = t
        .cast(DType::F32)
        .into_data()
        .try_into_vec_as::<f32>()
        .expect("f32 data");
    HostTensor {
        shape,
        data: HostData::F32(data),
    }
}

pub(super) fn host_bool(v: Vec<bool>, shape: Vec<usize>) -> HostTensor {
    HostTensor {
        shape,
        data: HostData::Bool(v),
    }
}

pub(super) fn host_i64(v: impl IntoIterator<Item = usize>, shape: Vec<usize>) -> HostTensor {
    HostTensor {
        shape,
        data: HostData::I64(v.into_iter().map(|p| p as i64).collect()),
    }
}

pub(super) fn f32_tensor<const D: usize>(
    case: &CaseFiles,
    key: &str,
    shape: [usize; D],
    device: &Device,
) -> Result<Tensor<D>> {
    let t = case.input(key)?;
    let v = t
        .f32()
        .ok_or_else(|| case.error(format!("{key} is not float")))?;
    if v.len() != shape.iter().product::<usize>() {
        return Err(case.error(format!("{key} has shape {:?}, expected {shape:?}", t.shape)));
    }
    Ok(Tensor::from_data(
        TensorData::new(v.to_vec(), shape),
        (device, DType::F32),
    ))
}

/// Loads the case's checkpoint (with `case.json → arch` as the config's `arch` section, since
/// LeRobot's config names only the variants) and reproduces every `out.*` tensor it can.
pub fn reproduce(
    case: &CaseFiles,
    device: &Device,
) -> Result<(BTreeMap<String, Produced>, Vec<String>)> {
    let mut notes = Vec::new();
    let mut config: LeRobotPiConfig = serde_json::from_value(case.config.clone())
        .map_err(|e| case.error(format!("checkpoint/config.json: {e}")))?;
    if config.arch.is_none()
        && let Some(arch) = case.meta.get("arch")
    {
        let arch: PiArch = serde_json::from_value(arch.clone())
            .map_err(|e| case.error(format!("case.json arch: {e}")))?;
        config.arch = Some(arch);
        notes.push("sizes from case.json → arch".into());
    }
    let loaded = PiModel::load(
        &config,
        &case.checkpoint().join("model.safetensors"),
        device,
        &LoadOptions::default(),
    )?;
    notes.extend(loaded.overrides.iter().map(|o| format!("override: {o}")));
    notes.extend(loaded.notes.iter().cloned());
    let model = loaded.model;
    let a = model.config().arch.clone();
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
    let state = match case.tensors.get("in.state") {
        Some(s) => Some(f32_tensor(
            case,
            "in.state",
            [s.shape.iter().product()],
            device,
        )?),
        None => None,
    };
    let noise = f32_tensor(case, "in.noise", [h, ad], device)?;

    let mut out = BTreeMap::new();
    let mut put = |k: &str, p: Produced| {
        out.insert(k.to_string(), p);
    };

    // Prefix.
    let frame = FrameInputs {
        images,
        image_masks,
        tokens,
        token_masks,
    };
    let prefix = model.embed_frame(
        &frame.images,
        &frame.image_masks,
        &frame.tokens,
        &frame.token_masks,
    )?;
    let t = prefix.valid.len();
    let valid = prefix.valid.clone();
    let w = a.vlm_gemma.width;
    put(
        "out.prefix_embs",
        Produced::full(host_f32(prefix.embs.clone(), vec![1, t, w])),
    );
    put(
        "out.prefix_pad_masks",
        Produced::full(host_bool(valid.clone(), vec![1, t])),
    );
    // One bidirectional block: no token starts a new one.
    put(
        "out.prefix_att_masks",
        Produced::full(host_bool(vec![false; t], vec![1, t])),
    );
    let pm = segment_mask(&[], &valid);
    put(
        "out.prefix_att_2d_masks",
        Produced::at(
            host_bool(pm.as_slice().to_vec(), vec![1, t, t]),
            1,
            valid.clone(),
        ),
    );
    let positions = positions_after(0, &valid);
    put(
        "out.prefix_position_ids",
        Produced::at(host_i64(positions.clone(), vec![1, t]), 1, valid.clone()),
    );

    let seg = model.encode_segment(prefix.embs.clone(), &valid, &positions, None)?;
    let context = model.rotate_segment(&seg)?;
    let (kvh, hd) = model.kv_shape();
    for (l, kv) in context.layers.iter().enumerate() {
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
    let first = count_valid(&valid);
    let suffix = model.embed_suffix(&noise, 1.0, state.as_ref())?;
    let rule = suffix_rule(model.variant(), h);
    let s = rule.len();
    let we = a.expert_gemma.width;
    put(
        "out.suffix_embs_t0",
        Produced::full(host_f32(suffix.embs.clone(), vec![1, s, we])),
    );
    if let Some(cond) = &suffix.cond {
        put(
            "out.adarms_cond_t0",
            Produced::full(host_f32(cond.clone(), vec![1, we])),
        );
    }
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
    let sm = suffix_mask(&valid, &rule);
    put(
        "out.suffix_full_att_2d_masks",
        Produced::full(host_bool(sm.as_slice().to_vec(), vec![1, s, t + s])),
    );
    put(
        "out.suffix_position_ids",
        Produced::full(host_i64(model.suffix_positions(first), vec![1, s])),
    );
    let v0 = model.denoise_step(&noise, 1.0, state.as_ref(), &context, first)?;
    put("out.v_t0", Produced::full(host_f32(v0, vec![1, h, ad])));

    // The whole flow.
    let sampled = model.euler(
        &context,
        first,
        state.as_ref(),
        Noise::Given(Box::new(noise)),
        None,
        true,
    )?;
    put_flow(&mut put, case, &sampled, h, ad);
    Ok((out, notes))
}

/// The flow's outputs of a traced `sampled` run: every step's `x_t` / `v_t`, the timesteps,
/// the actions `[1, h, ad]` and, when the case names an `action_dim`, the unpadded actions.
pub(super) fn put_flow(
    put: &mut impl FnMut(&str, Produced),
    case: &CaseFiles,
    sampled: &Sampled,
    h: usize,
    ad: usize,
) {
    let n = sampled.steps.len();
    let stack = |f: &dyn Fn(&crate::pi0::StepTrace) -> Tensor<2>| {
        Tensor::stack::<3>(sampled.steps.iter().map(f).collect(), 0).unsqueeze_dim::<4>(1)
    };
    put(
        "out.x_t_all",
        Produced::full(host_f32(stack(&|s| s.x_t.clone()), vec![n, 1, h, ad])),
    );
    put(
        "out.v_t_all",
        Produced::full(host_f32(stack(&|s| s.v_t.clone()), vec![n, 1, h, ad])),
    );
    put(
        "out.timesteps",
        Produced::full(HostTensor {
            shape: vec![n],
            data: HostData::F32(sampled.steps.iter().map(|s| s.t).collect()),
        }),
    );
    put(
        "out.actions",
        Produced::full(host_f32(sampled.actions.clone(), vec![1, h, ad])),
    );
    if let Ok(action_dim) = case.meta_usize("action_dim")
        && action_dim <= ad
    {
        let unpadded = sampled.actions.clone().narrow(1, 0, action_dim);
        put(
            "out.actions_unpadded",
            Produced::full(host_f32(unpadded, vec![1, h, action_dim])),
        );
    }
}
