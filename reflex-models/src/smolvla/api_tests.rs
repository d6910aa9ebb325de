//! Model-API tests on the SmolVLA fixture: E3 parity, typed input errors, the timestep
//! independence of the state token and the cross K/V, padding, special image tokens, empty
//! cameras, and the preallocated suffix-attention hook.

use burn::prelude::*;
use burn::tensor::TensorData;
use reflex_cache::mask_tensor;
use reflex_cache::positions::positions_after;

use super::test_util::{
    fixture_config, fixture_inputs, fixture_tensors, load_fixture, load_tensors,
};
use super::{Context, FrameInputs, Noise, SmolVlaModel};
use crate::config::ExpertLayerKind;
use crate::error::ModelError;
use crate::parity::{DEFAULT_TOLERANCE, run_case};
use crate::pi0::euler_times;
use crate::pi0::masks::suffix_mask;
use crate::testing::{devices, fixture_dir, rel_err, seeded, values};

/// E3 on both CPU backends, every `out.*` key of the case.
#[test]
fn the_fixture_case_matches_lerobot_on_both_backends() {
    for device in devices() {
        let r = run_case(&fixture_dir("smolvla"), &device, DEFAULT_TOLERANCE).unwrap();
        println!("{}", r.table());
        assert!(r.passed(), "{}", r.table());
        assert!(r.skipped.is_empty(), "{:?}", r.skipped);
        for key in [
            "out.actions",
            "out.v_t0",
            "out.prefix_k.3",
            "out.prefix_embs",
        ] {
            assert!(r.checks.iter().any(|c| c.key == key), "{key} not compared");
        }
    }
}

#[test]
fn bad_inputs_are_typed_errors() {
    let device = Device::flex();
    let m = load_fixture(&device);
    let (frame, state, noise) = fixture_inputs(&device);
    let run = |f: &FrameInputs, s: &Tensor<1>, n: Noise| m.sample_actions(f, s, n).unwrap_err();
    let seeded0 = || Noise::Seeded(0);
    let bad = FrameInputs {
        images: Tensor::zeros([2, 3, 56, 56], &device),
        ..frame.clone()
    };
    assert!(matches!(
        run(&bad, &state, seeded0()),
        ModelError::Shape { .. }
    ));
    let nan = FrameInputs {
        images: frame
            .images
            .clone()
            .mask_fill(frame.images.clone().greater_elem(0.9), f32::NAN),
        ..frame.clone()
    };
    assert!(matches!(
        run(&nan, &state, seeded0()),
        ModelError::NonFinite(_)
    ));
    let mut oob = frame.clone();
    oob.tokens[3] = 1024;
    assert!(matches!(
        run(&oob, &state, seeded0()),
        ModelError::TokenOutOfRange {
            id: 1024,
            index: 3,
            vocab: 1024
        }
    ));
    let mut masks = frame.clone();
    masks.image_masks.pop();
    assert!(matches!(
        run(&masks, &state, seeded0()),
        ModelError::Shape { .. }
    ));
    let mut tm = frame.clone();
    tm.token_masks.pop();
    assert!(matches!(
        run(&tm, &state, seeded0()),
        ModelError::Shape { .. }
    ));
    let long_state = Tensor::<1>::zeros([33], &device);
    assert!(matches!(
        run(&frame, &long_state, seeded0()),
        ModelError::Shape { .. }
    ));
    let nan_state = state
        .clone()
        .mask_fill(state.clone().greater_elem(0.5), f32::NAN);
    assert!(matches!(
        run(&frame, &nan_state, seeded0()),
        ModelError::NonFinite(_)
    ));
    let short = noise.clone().narrow(0, 0, 5);
    assert!(matches!(
        run(&frame, &state, Noise::Given(Box::new(short))),
        ModelError::Shape { .. }
    ));
    let inf = noise
        .clone()
        .mask_fill(noise.clone().greater_elem(1.0), f32::INFINITY);
    assert!(matches!(
        run(&frame, &state, Noise::Given(Box::new(inf))),
        ModelError::NonFinite(_)
    ));

    // Segment- and step-level checks.
    let e = m.embed_text(&[1, 2, 3], &[true; 3]).unwrap();
    assert!(matches!(
        m.encode_segment(e.embs.clone(), &[true, true], &[0, 1, 2], None),
        Err(ModelError::Shape { .. })
    ));
    assert!(matches!(
        m.encode_segment(e.embs.clone(), &e.valid, &[0, 1, 9000], None),
        Err(ModelError::PositionOutOfRange { position: 9000, .. })
    ));
    let prefix = m.encode_prefix(&frame, &state).unwrap();
    let ctx = &prefix.context;
    assert!(matches!(
        m.denoise_step(&noise, f32::NAN, ctx, 19),
        Err(ModelError::NonFinite(_))
    ));
    assert!(matches!(
        m.denoise_step(&noise.clone().narrow(1, 0, 7), 1.0, ctx, 19),
        Err(ModelError::Shape { .. })
    ));
    assert!(matches!(
        m.denoise_step(&noise, 1.0, ctx, 8190),
        Err(ModelError::PositionOutOfRange { .. })
    ));
    let mut short_ctx = ctx.clone();
    short_ctx.layers.pop();
    assert!(matches!(
        m.cross_kv(&short_ctx),
        Err(ModelError::Shape { .. })
    ));
    assert!(matches!(
        m.denoise_step(&noise, 1.0, &short_ctx, 19),
        Err(ModelError::Shape { .. })
    ));
    assert!(matches!(
        m.encode_state(&state, &short_ctx, 18),
        Err(ModelError::Shape { .. })
    ));
    // A cross mask made for another context length.
    let other = m.cross_mask(&ctx.valid[..ctx.valid.len() - 1]);
    assert!(matches!(
        m.cross_kv_masked(ctx, other),
        Err(ModelError::Shape { .. })
    ));
    assert!(matches!(
        m.step_constants(f32::INFINITY, 19),
        Err(ModelError::NonFinite(_))
    ));
    let mut cross = m.cross_kv(ctx).unwrap();
    cross.layers.pop();
    let mut attend = crate::pi0::ConcatAttention::new(ctx, &m.suffix_rule(), &device);
    assert!(matches!(
        m.denoise_step_with(&noise, 1.0, 19, &cross, &mut attend),
        Err(ModelError::Shape { .. })
    ));
}

/// The state token and the cross-layer K/V depend only on the context: computing them once
/// per chunk (what `sample_actions` does) gives bitwise the actions of recomputing both at
/// every step.
#[test]
fn state_token_and_cross_kv_are_timestep_independent() {
    for device in devices() {
        let m = load_fixture(&device);
        let (frame, state, noise) = fixture_inputs(&device);
        let once = values(
            m.sample_actions(&frame, &state, Noise::Given(Box::new(noise.clone())))
                .unwrap(),
        );
        let embedded = m
            .embed_frame(
                &frame.images,
                &frame.image_masks,
                &frame.tokens,
                &frame.token_masks,
            )
            .unwrap();
        let positions = positions_after(0, &embedded.valid);
        let seg = m
            .encode_segment(embedded.embs, &embedded.valid, &positions, None)
            .unwrap();
        let frame_ctx = m.rotate_segment(&seg).unwrap();
        let (dt, times) = euler_times(m.arch().num_steps);
        let mut x = noise.clone();
        for t in times {
            // Everything t-independent recomputed inside the step.
            let s = m
                .encode_state(&state, &frame_ctx, frame_ctx.num_valid())
                .unwrap();
            let ctx = Context::concat(&[&frame_ctx, &m.rotate_segment(&s).unwrap()]).unwrap();
            let v = m.denoise_step(&x, t, &ctx, ctx.num_valid()).unwrap();
            x = x + v.mul_scalar(dt);
        }
        assert_eq!(values(x), once, "{device:?}");
    }
}

/// The cross layers really read the context (a changed state token changes the velocity), and
/// the action tokens see each other only in self layers (causally): the last action token
/// cannot change the first one's velocity.
#[test]
fn cross_layers_read_the_context_and_self_layers_are_causal() {
    let device = Device::flex();
    let m = load_fixture(&device);
    let (frame, state, noise) = fixture_inputs(&device);
    let p = m.encode_prefix(&frame, &state).unwrap();
    let first = p.context.num_valid();
    let v = values(m.denoise_step(&noise, 0.6, &p.context, first).unwrap());
    let p2 = m
        .encode_prefix(&frame, &state.clone().mul_scalar(0.5))
        .unwrap();
    let v2 = values(m.denoise_step(&noise, 0.6, &p2.context, first).unwrap());
    assert!(rel_err(&v2, &v) > 1e-3);
    let last = noise.clone().slice_assign(
        [9..10, 0..32],
        Tensor::from_data(TensorData::new(seeded(9, 32), [1, 32]), &device),
    );
    let v3 = values(m.denoise_step(&last, 0.6, &p.context, first).unwrap());
    assert_eq!(v3[..32 * 9], v[..32 * 9], "earlier rows saw the last token");
    assert_ne!(v3[32 * 9..], v[32 * 9..]);
}

/// Padded tokens and masked cameras do not influence valid outputs (bitwise), and take no
/// positions (the same actions as leaving them out, to float rounding).
#[test]
fn padding_takes_no_position_and_does_not_leak() {
    for device in devices() {
        let m = load_fixture(&device);
        let (frame, state, noise) = fixture_inputs(&device);
        let run = |f: &FrameInputs| {
            values(
                m.sample_actions(f, &state, Noise::Given(Box::new(noise.clone())))
                    .unwrap(),
            )
        };
        let base = run(&frame);
        let padded = |img_seed: u64, pad_id: u32| {
            let extra = Tensor::<4>::from_data(
                TensorData::new(seeded(img_seed, 3 * 64 * 64), [1, 3, 64, 64]),
                &device,
            );
            let mut tokens = frame.tokens.clone();
            let mut masks = frame.token_masks.clone();
            tokens.insert(4, pad_id);
            masks.insert(4, false);
            tokens.extend([pad_id, pad_id + 1]);
            masks.extend([false, false]);
            FrameInputs {
                images: Tensor::cat(vec![extra, frame.images.clone()], 0),
                image_masks: vec![false, true, true],
                tokens,
                token_masks: masks,
            }
        };
        let a = run(&padded(1, 7));
        let b = run(&padded(2, 900));
        assert_eq!(a, b, "pad contents leaked into valid outputs");
        let err = rel_err(&a, &base);
        assert!(err < 1e-5, "padded vs unpadded rel {err}");
        // `empty_cameras` appends masked cameras: same actions, to float rounding.
        let mut c = fixture_config();
        c.empty_cameras = 2;
        let m2 = load_tensors(c, &fixture_tensors(), &device).unwrap().model;
        let with = m2.with_empty_cameras(&frame);
        assert_eq!(with.images.dims(), [4, 3, 64, 64]);
        assert_eq!(with.image_masks, [true, true, false, false]);
        let e = values(
            m2.sample_actions(&with, &state, Noise::Given(Box::new(noise.clone())))
                .unwrap(),
        );
        let err = rel_err(&e, &base);
        assert!(err < 1e-5, "empty cameras rel {err}");
    }
}

/// `add_image_special_tokens`: every camera is framed by `<fake><global>` … `<fake>`, raw
/// (unscaled) embeddings that stay valid for a masked camera.
#[test]
fn special_image_tokens_frame_every_camera() {
    let device = Device::flex();
    let (fake, global) = (1000u32, 1001u32);
    let mut c = fixture_config();
    c.add_image_special_tokens = true;
    let v = c.vlm.as_mut().unwrap();
    v.fake_image_token_id = Some(fake);
    v.global_image_token_id = Some(global);
    let m = load_tensors(c, &fixture_tensors(), &device).unwrap().model;
    let plain = load_fixture(&device);
    let (mut frame, state, noise) = fixture_inputs(&device);
    frame.image_masks = vec![true, false];
    let e = m
        .embed_frame(
            &frame.images,
            &frame.image_masks,
            &frame.tokens,
            &frame.token_masks,
        )
        .unwrap();
    let n = 4;
    assert_eq!(e.embs.dims(), [2 * (n + 3) + 10, 64]);
    let mut want = vec![true, true];
    want.extend([true; 4]);
    want.extend([true, true, true]);
    want.extend([false; 4]);
    want.push(true);
    want.extend([true; 10]);
    assert_eq!(e.valid, want);
    let table = plain
        .vlm_with_expert
        .vlm
        .text_model
        .embed_tokens
        .as_ref()
        .unwrap();
    let row = |id: u32| values(table.weight.val().narrow(0, id as usize, 1));
    let at = |i: usize| values(e.embs.clone().narrow(0, i, 1));
    for (i, id) in [
        (0, fake),
        (1, global),
        (6, fake),
        (7, fake),
        (8, global),
        (13, fake),
    ] {
        assert_eq!(at(i), row(id), "row {i}");
    }
    // Image and language tokens are the plain model's.
    let p = plain
        .embed_frame(
            &frame.images,
            &frame.image_masks,
            &frame.tokens,
            &frame.token_masks,
        )
        .unwrap();
    assert_eq!(
        values(e.embs.clone().narrow(0, 2, 4)),
        values(p.embs.clone().narrow(0, 0, 4))
    );
    assert_eq!(
        values(e.embs.narrow(0, 14, 10)),
        values(p.embs.narrow(0, 8, 10))
    );
    let a = m
        .sample_actions(&frame, &state, Noise::Given(Box::new(noise)))
        .unwrap();
    assert_eq!(a.dims(), [10, 32]);
}

#[test]
fn seeded_noise_is_backend_independent_and_sampling_deterministic() {
    let mut per_backend = Vec::new();
    for device in devices() {
        let m = load_fixture(&device);
        let (frame, state, _) = fixture_inputs(&device);
        assert_eq!(values(m.seeded_noise(42)), crate::noise::gaussian(42, 320));
        let a = values(m.sample_actions(&frame, &state, Noise::Seeded(42)).unwrap());
        let b = values(m.sample_actions(&frame, &state, Noise::Seeded(42)).unwrap());
        assert_eq!(a, b, "same seed, same device: bitwise");
        let c = values(m.sample_actions(&frame, &state, Noise::Seeded(43)).unwrap());
        assert_ne!(a, c);
        per_backend.push(a);
    }
    let err = rel_err(&per_backend[0], &per_backend[1]);
    assert!(err < 1e-5, "flex vs ndarray rel {err}");
    let m = load_fixture(&Device::flex());
    assert_eq!(m.kv_shape(), (2, 16));
    assert_eq!(m.num_layers(), 4);
    assert_eq!(m.dtype(), burn::tensor::DType::F32);
    assert_eq!(
        m.layer_kinds(),
        [
            ExpertLayerKind::SelfAttn,
            ExpertLayerKind::CrossAttn,
            ExpertLayerKind::SelfAttn,
            ExpertLayerKind::CrossAttn
        ]
    );
}

/// A [`crate::pi0::SuffixAttention`] that writes the self layers' suffix K/V into
/// preallocated per-layer buffers (as the streaming cache's merged buffer does) gives bitwise
/// the reference step's velocity, and is only called for the self layers.
#[test]
fn preallocated_suffix_attention_is_bitwise_the_reference() {
    struct Preallocated {
        k: Vec<Tensor<3>>,
        v: Vec<Tensor<3>>,
        tc: usize,
        mask: Tensor<4, Bool>,
        called: Vec<usize>,
    }
    impl crate::pi0::SuffixAttention for Preallocated {
        fn attend(
            &mut self,
            l: usize,
            q: Tensor<3>,
            k: Tensor<3>,
            v: Tensor<3>,
        ) -> crate::Result<Tensor<3>> {
            self.called.push(l);
            let s = k.dims()[0];
            self.k[l] = self.k[l].clone().slice_assign(self.tc..self.tc + s, k);
            self.v[l] = self.v[l].clone().slice_assign(self.tc..self.tc + s, v);
            Ok(crate::nn::attention::attention(
                q.unsqueeze_dim(0),
                self.k[l].clone().unsqueeze_dim(0),
                self.v[l].clone().unsqueeze_dim(0),
                Some(&self.mask),
            )
            .squeeze_dim(0))
        }
    }
    for device in devices() {
        let m: SmolVlaModel = load_fixture(&device);
        let (frame, state, noise) = fixture_inputs(&device);
        let ctx = m.encode_prefix(&frame, &state).unwrap().context;
        let first = ctx.num_valid();
        let reference = values(m.denoise_step(&noise, 0.4, &ctx, first).unwrap());
        let rule = m.suffix_rule();
        let (tc, s) = (ctx.len(), rule.len());
        let (kvh, hd) = m.kv_shape();
        let buf = |src: &Tensor<3>| {
            Tensor::cat(vec![src.clone(), Tensor::zeros([s, kvh, hd], &device)], 0)
        };
        let mut pre = Preallocated {
            k: ctx.layers.iter().map(|l| buf(&l.k)).collect(),
            v: ctx.layers.iter().map(|l| buf(&l.v)).collect(),
            tc,
            mask: mask_tensor(&suffix_mask(&ctx.valid, &rule), &device),
            called: Vec::new(),
        };
        let cross = m.cross_kv(&ctx).unwrap();
        let got = values(
            m.denoise_step_with(&noise, 0.4, first, &cross, &mut pre)
                .unwrap(),
        );
        assert_eq!(got, reference, "{device:?}");
        assert_eq!(pre.called, [0, 2]);
    }
}
