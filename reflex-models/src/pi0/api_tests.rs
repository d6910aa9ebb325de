//! Model-API tests on the fixture models: typed input errors, padding, the joint mixture
//! against the cached split, segment composition, seeded noise, and the fixture's masks.

use burn::prelude::*;
use burn::tensor::{DType, TensorData};
use reflex_cache::positions::{count_valid, positions_after};
use reflex_cache::{HistoryPolicy, Mask, Region, Token};

use super::masks::{segment_mask, suffix_mask, suffix_rule};
use super::{Context, FrameInputs, Noise, PiModel, SegmentKv};
use crate::error::ModelError;
use crate::nn::mixture::joint_layer;
use crate::parity::CaseFiles;
use crate::testing::{devices, fixture_dir, fixture_inputs, load_fixture, rel_err, seeded, values};
use reflex_cache::mask_tensor;

fn model(name: &str, device: &Device) -> PiModel {
    load_fixture(name, device).model
}

/// The fixture frame of `name` encoded as `m`'s segment (unrotated keys), with its positions and
/// the fixture's state and noise.
fn fixture_segment(
    m: &PiModel,
    name: &str,
    device: &Device,
) -> (SegmentKv, Vec<usize>, Option<Tensor<1>>, Tensor<2>) {
    let (frame, state, noise) = fixture_inputs(name, device);
    let prefix = m
        .embed_frame(
            &frame.images,
            &frame.image_masks,
            &frame.tokens,
            &frame.token_masks,
        )
        .unwrap();
    let positions = positions_after(0, &prefix.valid);
    let seg = m
        .encode_segment(prefix.embs, &prefix.valid, &positions, None)
        .unwrap();
    (seg, positions, state, noise)
}

/// The fixture frame of `name` encoded and rotated as `m`'s context, with the fixture's state
/// and noise.
fn fixture_context(
    m: &PiModel,
    name: &str,
    device: &Device,
) -> (Context, Option<Tensor<1>>, Tensor<2>) {
    let (seg, _, state, noise) = fixture_segment(m, name, device);
    (m.rotate_segment(&seg).unwrap(), state, noise)
}

#[test]
fn bad_inputs_are_typed_errors() {
    let device = Device::flex();
    let pi0 = model("pi0", &device);
    let (frame, state, noise) = fixture_inputs("pi0", &device);
    let err = |r: crate::Result<Tensor<2>>| r.unwrap_err();
    let bad = FrameInputs {
        images: Tensor::zeros([2, 3, 28, 28], &device),
        ..frame.clone()
    };
    assert!(matches!(
        err(pi0.sample_actions(&bad, state.as_ref(), Noise::Seeded(0))),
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
        err(pi0.sample_actions(&nan, state.as_ref(), Noise::Seeded(0))),
        ModelError::NonFinite(_)
    ));
    let mut oob = frame.clone();
    oob.tokens[3] = 5000;
    assert!(matches!(
        err(pi0.sample_actions(&oob, state.as_ref(), Noise::Seeded(0))),
        ModelError::TokenOutOfRange {
            id: 5000,
            index: 3,
            vocab: 1024
        }
    ));
    let mut masks = frame.clone();
    masks.image_masks.pop();
    assert!(matches!(
        err(pi0.sample_actions(&masks, state.as_ref(), Noise::Seeded(0))),
        ModelError::Shape { .. }
    ));
    assert!(matches!(
        err(pi0.sample_actions(&frame, None, Noise::Seeded(0))),
        ModelError::State(_)
    ));
    let long_state = Tensor::<1>::zeros([33], &device);
    assert!(matches!(
        err(pi0.sample_actions(&frame, Some(&long_state), Noise::Seeded(0))),
        ModelError::Shape { .. }
    ));
    let short_noise = noise.clone().narrow(0, 0, 5);
    assert!(matches!(
        err(pi0.sample_actions(&frame, state.as_ref(), Noise::Given(Box::new(short_noise)))),
        ModelError::Shape { .. }
    ));
    let nan_noise = noise
        .clone()
        .mask_fill(noise.clone().greater_elem(1.0), f32::INFINITY);
    assert!(matches!(
        err(pi0.sample_actions(&frame, state.as_ref(), Noise::Given(Box::new(nan_noise)))),
        ModelError::NonFinite(_)
    ));

    let pi05 = model("pi05", &device);
    let (frame5, _, _) = fixture_inputs("pi05", &device);
    assert!(matches!(
        err(pi05.sample_actions(&frame5, state.as_ref(), Noise::Seeded(0))),
        ModelError::State(_)
    ));

    // Step constants: a non-finite t, a suffix beyond the RoPE table.
    assert!(matches!(
        pi0.step_constants(f32::NAN, 0),
        Err(ModelError::NonFinite(_))
    ));
    assert!(matches!(
        pi0.step_constants(0.5, 9000),
        Err(ModelError::PositionOutOfRange { .. })
    ));

    // Segment-level checks.
    let e = pi0.embed_text(&[1, 2, 3], &[true, true, true]).unwrap();
    assert!(matches!(
        pi0.encode_segment(e.embs.clone(), &[true, true], &[0, 1, 2], None),
        Err(ModelError::Shape { .. })
    ));
    assert!(matches!(
        pi0.encode_segment(e.embs.clone(), &e.valid, &[0, 1, 9000], None),
        Err(ModelError::PositionOutOfRange { position: 9000, .. })
    ));
    let seg = pi0
        .encode_segment(e.embs, &e.valid, &[0, 1, 2], None)
        .unwrap();
    let mut ctx = pi0.rotate_segment(&seg).unwrap();
    ctx.layers.pop();
    assert!(matches!(
        pi0.denoise_step(&noise, 1.0, state.as_ref(), &ctx, 3),
        Err(ModelError::Shape { .. })
    ));
    assert!(matches!(
        Context::new(ctx.layers.clone(), vec![true; 4]),
        Err(ModelError::Shape { .. })
    ));
}

/// Padded tokens and masked cameras do not influence valid outputs (bitwise), and take no
/// positions (same result as leaving them out).
#[test]
fn padding_takes_no_position_and_does_not_leak() {
    for device in devices() {
        for name in ["pi0", "pi05"] {
            let m = model(name, &device);
            let (frame, state, noise) = fixture_inputs(name, &device);
            let run = |f: &FrameInputs| {
                values(
                    m.sample_actions(f, state.as_ref(), Noise::Given(Box::new(noise.clone())))
                        .unwrap(),
                )
            };
            let base = run(&frame);
            // A third, masked camera, and pad tokens in the middle and at the end.
            let padded = |img_seed: u64, pad_id: u32| {
                let extra = Tensor::<4>::from_data(
                    TensorData::new(seeded(img_seed, 3 * 56 * 56), [1, 3, 56, 56]),
                    &device,
                );
                let mut tokens = frame.tokens.clone();
                let mut masks = frame.token_masks.clone();
                tokens.insert(4, pad_id);
                masks.insert(4, false);
                tokens.extend([pad_id, pad_id + 1]);
                masks.extend([false, false]);
                FrameInputs {
                    images: Tensor::cat(vec![frame.images.clone(), extra], 0),
                    image_masks: vec![true, true, false],
                    tokens,
                    token_masks: masks,
                }
            };
            let a = run(&padded(1, 7));
            let b = run(&padded(2, 900));
            assert_eq!(a, b, "{name}: pad contents leaked into valid outputs");
            let err = rel_err(&a, &base);
            assert!(err < 1e-5, "{name}: padded vs unpadded rel {err}");
        }
    }
}

/// The joint mixture forward (each expert's own Q/K/V, one attention under the full mask) gives
/// the velocity the cached split (prefix encode + denoise step) gives.
#[test]
fn joint_mixture_equals_cached_split() {
    let device = Device::flex();
    for name in ["pi0", "pi05"] {
        let m = model(name, &device);
        let (frame, state, noise) = fixture_inputs(name, &device);
        let prefix = m
            .embed_frame(
                &frame.images,
                &frame.image_masks,
                &frame.tokens,
                &frame.token_masks,
            )
            .unwrap();
        let t = prefix.valid.len();
        let first = count_valid(&prefix.valid);
        let positions = positions_after(0, &prefix.valid);
        let seg = m
            .encode_segment(prefix.embs.clone(), &prefix.valid, &positions, None)
            .unwrap();
        let ctx = m.rotate_segment(&seg).unwrap();
        let cached = values(
            m.denoise_step(&noise, 0.7, state.as_ref(), &ctx, first)
                .unwrap(),
        );

        let suffix = m.embed_suffix(&noise, 0.7, state.as_ref()).unwrap();
        let rule = suffix_rule(m.variant(), m.config().arch.chunk_size);
        let mut tokens: Vec<Token> = prefix
            .valid
            .iter()
            .map(|&valid| Token {
                region: Region::Prefix,
                valid,
            })
            .collect();
        tokens.extend(rule.blocks().into_iter().map(|block| Token {
            region: Region::Dynamic { block },
            valid: true,
        }));
        let mask = mask_tensor(
            &Mask::build(HistoryPolicy::FrameLocal, &tokens, &tokens),
            &device,
        );
        let all_pos: Vec<usize> = positions
            .iter()
            .copied()
            .chain(m.suffix_positions(first))
            .collect();
        let (cos, sin) = m.rope().cos_sin(&all_pos, &device);
        let pg = &m.paligemma_with_expert;
        let mut xs = vec![prefix.embs.clone(), suffix.embs.clone()];
        for (vlm, exp) in pg
            .paligemma
            .language_model
            .layers
            .iter()
            .zip(&pg.gemma_expert.layers)
        {
            xs = joint_layer(
                &[vlm, exp],
                xs,
                &[None, suffix.cond.clone()],
                &cos,
                &sin,
                &mask,
            )
            .unwrap();
        }
        let (h, _) = pg
            .gemma_expert
            .norm
            .forward(xs[1].clone(), suffix.cond.as_ref())
            .unwrap();
        let chunk = m.config().arch.chunk_size;
        let s = h.dims()[0];
        let joint = values(m.head.velocity(h.narrow(0, s - chunk, chunk)));
        let err = rel_err(&joint, &cached);
        assert!(
            err < 1e-5,
            "{name}: joint vs cached rel {err} (prefix len {t})"
        );
    }
}

/// A frame encoded as a segment whose context is a pinned prefix `P` gives the K/V of a joint
/// pass over `[P; frame]` in which `P` attends only itself and the frame attends `P` and itself.
#[test]
fn a_frame_segment_over_a_pinned_prefix_matches_the_joint_pass() {
    let device = Device::flex();
    let m = model("pi0", &device);
    let (frame, _, _) = fixture_inputs("pi0", &device);
    let p = m
        .embed_text(&[11, 12, 13, 14, 15], &[true, true, false, true, true])
        .unwrap();
    let f = m
        .embed_frame(
            &frame.images,
            &frame.image_masks,
            &frame.tokens,
            &frame.token_masks,
        )
        .unwrap();
    let p_pos = positions_after(0, &p.valid);
    let p_seg = m
        .encode_segment(p.embs.clone(), &p.valid, &p_pos, None)
        .unwrap();
    let p_ctx = m.rotate_segment(&p_seg).unwrap();
    let f_pos = positions_after(p_ctx.num_valid(), &f.valid);
    let f_seg = m
        .encode_segment(f.embs.clone(), &f.valid, &f_pos, Some(&p_ctx))
        .unwrap();

    let mut tokens: Vec<Token> = p
        .valid
        .iter()
        .map(|&valid| Token {
            region: Region::Prefix,
            valid,
        })
        .collect();
    tokens.extend(f.valid.iter().map(|&valid| Token {
        region: Region::Frame(0),
        valid,
    }));
    let mask = mask_tensor(
        &Mask::build(HistoryPolicy::FrameLocal, &tokens, &tokens),
        &device,
    );
    let all_pos: Vec<usize> = p_pos.iter().chain(&f_pos).copied().collect();
    let (cos, sin) = m.rope().cos_sin(&all_pos, &device);
    let layers = &m.paligemma_with_expert.paligemma.language_model.layers;
    let mut xs = vec![p.embs.clone(), f.embs.clone()];
    for (l, layer) in layers.iter().enumerate() {
        let proj = layer.pre_attention(&xs[1], None).unwrap();
        for (got, want, what) in [
            (&f_seg.layers[l].k, &proj.k, "k"),
            (&f_seg.layers[l].v, &proj.v, "v"),
        ] {
            let err = rel_err(&values(got.clone()), &values(want.clone()));
            assert!(err < 1e-5, "layer {l} {what}: rel {err}");
        }
        if l + 1 < layers.len() {
            xs = joint_layer(&[layer, layer], xs, &[None, None], &cos, &sin, &mask).unwrap();
        }
    }
    // And the pinned prefix itself is unaffected by the frame.
    let alone = m.encode_segment(p.embs, &p.valid, &p_pos, None).unwrap();
    assert_eq!(
        values(alone.layers[1].k.clone()),
        values(p_seg.layers[1].k.clone())
    );
    // The merged context denoises.
    let ctx = Context::concat(&[&p_ctx, &m.rotate_segment(&f_seg).unwrap()]).unwrap();
    let (_, state, noise) = fixture_inputs("pi0", &device);
    let v = m
        .denoise_step(&noise, 1.0, state.as_ref(), &ctx, ctx.num_valid())
        .unwrap();
    assert_eq!(v.dims(), [10, 32]);
}

#[test]
fn seeded_noise_is_backend_independent_and_sampling_deterministic() {
    let mut per_backend = Vec::new();
    for device in devices() {
        let m = model("pi05", &device);
        let (frame, _, _) = fixture_inputs("pi05", &device);
        let noise = values(m.seeded_noise(42));
        assert_eq!(noise, crate::noise::gaussian(42, 320));
        let a = values(m.sample_actions(&frame, None, Noise::Seeded(42)).unwrap());
        let b = values(m.sample_actions(&frame, None, Noise::Seeded(42)).unwrap());
        assert_eq!(a, b, "same seed, same device: bitwise");
        let c = values(m.sample_actions(&frame, None, Noise::Seeded(43)).unwrap());
        assert_ne!(a, c);
        per_backend.push(a);
    }
    let err = rel_err(&per_backend[0], &per_backend[1]);
    assert!(err < 1e-5, "flex vs ndarray rel {err}");
}

/// The masks and positions the forward builds equal the fixture's, exactly.
#[test]
fn masks_and_positions_match_the_fixture() {
    for name in ["pi0", "pi05"] {
        let case = CaseFiles::read(&fixture_dir(name)).unwrap();
        let b = |k: &str| case.tensors[k].bool().unwrap().to_vec();
        let valid = b("out.prefix_pad_masks");
        assert_eq!(
            segment_mask(&[], &valid).as_slice(),
            b("out.prefix_att_2d_masks").as_slice()
        );
        let pos: Vec<i64> = positions_after(0, &valid)
            .into_iter()
            .map(|p| p as i64)
            .collect();
        assert_eq!(pos, case.tensors["out.prefix_position_ids"].i64().unwrap());
        let variant = crate::PiVariant::from_type(name).unwrap();
        let rule = suffix_rule(variant, 10);
        assert_eq!(rule.block_starts(), b("out.suffix_att_masks").as_slice());
        assert_eq!(
            suffix_mask(&valid, &rule).as_slice(),
            b("out.suffix_full_att_2d_masks").as_slice()
        );
        let first = count_valid(&valid);
        let spos: Vec<i64> = (first..first + rule.len()).map(|p| p as i64).collect();
        assert_eq!(spos, case.tensors["out.suffix_position_ids"].i64().unwrap());
    }
}

#[test]
fn compute_dtype_follows_the_weights() {
    let m = model("pi0", &Device::flex());
    assert_eq!(m.dtype(), DType::F32);
    assert_eq!(m.kv_shape(), (1, 16));
    assert_eq!(m.num_layers(), 2);
}

/// A [`super::SuffixAttention`] that writes the suffix K/V into preallocated per-layer buffers
/// (as the streaming cache's merged buffer does) gives bitwise the reference step's velocity.
#[test]
fn preallocated_suffix_attention_is_bitwise_the_reference() {
    struct Preallocated {
        k: Vec<Tensor<3>>,
        v: Vec<Tensor<3>>,
        tc: usize,
        mask: Tensor<4, Bool>,
    }
    impl super::SuffixAttention for Preallocated {
        fn attend(
            &mut self,
            l: usize,
            q: Tensor<3>,
            k: Tensor<3>,
            v: Tensor<3>,
        ) -> crate::Result<Tensor<3>> {
            let s = k.dims()[0];
            self.k[l] = self.k[l].clone().slice_assign(self.tc..self.tc + s, k);
            self.v[l] = self.v[l].clone().slice_assign(self.tc..self.tc + s, v);
            let (kk, vv) = (
                self.k[l].clone().unsqueeze_dim(0),
                self.v[l].clone().unsqueeze_dim(0),
            );
            Ok(
                crate::nn::attention::attention(q.unsqueeze_dim(0), kk, vv, Some(&self.mask))
                    .squeeze_dim(0),
            )
        }
    }
    for device in devices() {
        for name in ["pi0", "pi05"] {
            let m = model(name, &device);
            let (ctx, state, noise) = fixture_context(&m, name, &device);
            let first = ctx.num_valid();
            let reference = values(
                m.denoise_step(&noise, 0.4, state.as_ref(), &ctx, first)
                    .unwrap(),
            );
            let rule = m.suffix_rule();
            let (tc, s) = (ctx.len(), rule.len());
            let (kvh, hd) = m.kv_shape();
            let buf = |l: usize, v: bool| {
                let src = if v {
                    &ctx.layers[l].v
                } else {
                    &ctx.layers[l].k
                };
                Tensor::cat(vec![src.clone(), Tensor::zeros([s, kvh, hd], &device)], 0)
            };
            let mut pre = Preallocated {
                k: (0..m.num_layers()).map(|l| buf(l, false)).collect(),
                v: (0..m.num_layers()).map(|l| buf(l, true)).collect(),
                tc,
                mask: mask_tensor(&suffix_mask(&ctx.valid, &rule), &device),
            };
            let got = values(
                m.denoise_step_with(&noise, 0.4, state.as_ref(), first, &mut pre)
                    .unwrap(),
            );
            assert_eq!(got, reference, "{name} on {device:?}");
        }
    }
}

/// Layer-0 keys rotated with the shared RoPE table equal the fixture's post-RoPE cache keys.
#[test]
fn rotated_layer0_keys_match_the_fixture() {
    for device in devices() {
        let m = model("pi0", &device);
        let (seg, positions, _, _) = fixture_segment(&m, "pi0", &device);
        let k = m.rotate(seg.layers[0].k.clone(), &positions).unwrap();
        let case = CaseFiles::read(&fixture_dir("pi0")).unwrap();
        // Fixture layout [B, kvh, T, hd]; ours [T, kvh, hd] (kvh = 1 here).
        let want = case.tensors["out.prefix_k.0"].f32().unwrap();
        let err = rel_err(&values(k.swap_dims(0, 1)), want);
        assert!(err < 1e-5, "rel {err}");
        // Unrotated keys are not the fixture's (the rotation matters).
        assert!(rel_err(&values(seg.layers[0].k.clone().swap_dims(0, 1)), want) > 1e-2);
    }
}

/// PI0.5's modulations made once with the step's constants give bitwise the step that makes
/// them itself (one per norm: input and post-attention per layer, then the final norm); PI0 has
/// none.
#[test]
fn precomputed_modulations_are_bitwise_the_step_that_makes_them() {
    let device = Device::flex();
    for name in ["pi0", "pi05"] {
        let m = model(name, &device);
        let (ctx, state, noise) = fixture_context(&m, name, &device);
        let made = m.step_constants(0.3, ctx.num_valid()).unwrap();
        let layers = m.config().arch.expert_gemma.depth;
        let want = if name == "pi05" { 2 * layers + 1 } else { 0 };
        assert_eq!(made.modulations.len(), want, "{name}");
        let mut bare = made.clone();
        bare.modulations.clear();
        let rule = m.suffix_rule();
        let run = |c: &super::StepConstants| {
            let mut attend = super::ConcatAttention::new(&ctx, &rule, &device);
            let v = m
                .denoise_step_prepared(&noise, c, state.as_ref(), &mut attend)
                .unwrap();
            values(v).iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(run(&made), run(&bare), "{name}");
    }
}
