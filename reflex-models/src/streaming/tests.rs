//! Unit tests that need the policy's internals (the E2/E4 matrix lives in `tests/streaming`).

use std::sync::Arc;

use burn::prelude::*;

use super::synthetic::synthetic_stream;
use super::{Strategy, StreamConfig, StreamingModel, StreamingPolicy};
use crate::config::{SmolVlaConfig, SmolVlmConfig};
use crate::pi0::LoadOptions;
use crate::testing::{fixture_dir, load_fixture};

fn smolvla(device: &Device) -> crate::SmolVlaModel {
    let dir = fixture_dir("smolvla");
    let mut c = SmolVlaConfig::from_file(&dir.join("checkpoint/config.json")).unwrap();
    let case: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("case.json")).unwrap()).unwrap();
    c.vlm = Some(
        serde_json::from_value::<SmolVlmConfig>(case["hf_configs"]["smolvlm"].clone()).unwrap(),
    );
    crate::SmolVlaModel::load(
        c,
        &dir.join("checkpoint/model.safetensors"),
        device,
        &LoadOptions::default(),
    )
    .unwrap()
    .model
}

/// Every `D` write of the denoising loop finds the cache's buffers uniquely owned (no view of
/// the merged buffer outlives its attention), so on flex it lands in place: no copy in the loop.
fn writes_in_place<M: StreamingModel>(model: Arc<M>) {
    let g = model.geometry();
    for strategy in [Strategy::Reflex, Strategy::NaiveCache, Strategy::Standard] {
        let f = StreamConfig::frame_len_for(model.as_ref(), 2, 10);
        let p = StreamingPolicy::new(
            Arc::clone(&model),
            StreamConfig::new(2, 3, f).with_strategy(strategy),
        )
        .unwrap();
        p.reset(&[1, 2, 3], &[true, true, false]).unwrap();
        let state_dim = g.max_state_dim.min(8);
        for s in synthetic_stream(&g, 2, 10, state_dim, 4, 3, model.device()) {
            p.observe(s.frame).unwrap();
            p.act(s.state.as_ref(), s.noise).unwrap();
        }
        assert_eq!(p.shared_writes(), 0, "{} {strategy:?}", model.name());
    }
}

#[test]
fn denoising_writes_land_in_place() {
    let device = Device::flex();
    writes_in_place(Arc::new(load_fixture("pi0", &device).model));
    writes_in_place(Arc::new(smolvla(&device)));
}

/// SmolVLA's recordable head (`head_plan` + `chunk_head_planned`) is `chunk_head` bit for bit,
/// for states of every length the plan was made for; bad states are typed errors.
#[test]
fn planned_chunk_head_is_chunk_head() {
    use crate::ModelError;
    use crate::smolvla::test_util::fixture_inputs;

    let device = Device::flex();
    let model = smolvla(&device);
    let (frame, state, _) = fixture_inputs(&device);
    let emb = StreamingModel::embed_frame(&model, &frame).unwrap();
    let positions: Vec<usize> = (0..emb.valid.len()).collect();
    let seg = StreamingModel::encode_segment(&model, emb.embs, &emb.valid, &positions, None);
    let context = model.rotate_segment(&seg.unwrap()).unwrap();
    let position = context.num_valid();
    let bits = |t: &Tensor<3>| {
        let v = t.clone().into_data().try_into_vec::<f32>().unwrap();
        v.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
    };
    for n in [32, 5] {
        let plan = model.head_plan(Some(&state.clone().narrow(0, 0, n)), &context, position);
        let plan = plan.unwrap();
        // One plan, another state of its length (a replay's).
        for s in [
            state.clone().narrow(0, 0, n),
            state.clone().narrow(0, 0, n).neg(),
        ] {
            let old = model.chunk_head(Some(&s), &context, position).unwrap();
            let new = model.chunk_head_planned(Some(&s), &context, &plan).unwrap();
            let (old, new) = (old.unwrap(), new.unwrap());
            assert_eq!(old.len(), new.len());
            for (a, b) in old.iter().zip(&new) {
                assert_eq!(bits(&a.k), bits(&b.k), "{n} values: K");
                assert_eq!(bits(&a.v), bits(&b.v), "{n} values: V");
            }
        }
        // A state the plan was not made for: a typed error, not a panic.
        let other = state.clone().narrow(0, 0, n - 1);
        assert!(matches!(
            model.chunk_head_planned(Some(&other), &context, &plan),
            Err(ModelError::Shape { .. })
        ));
    }
    let long = Tensor::cat(vec![state.clone(), state.clone()], 0);
    assert!(matches!(
        model.head_plan(Some(&long), &context, position),
        Err(ModelError::Shape { .. })
    ));
    assert!(matches!(
        model.head_plan(None, &context, position),
        Err(ModelError::State(_))
    ));
}
