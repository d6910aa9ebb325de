//! Random-weight models: the same tree as a loaded checkpoint, deterministic per seed, the same
//! weights on every backend.

use burn::module::Module;
use burn::prelude::*;
use burn::tensor::DType;

use crate::loader::RandomWeights;
use crate::pi0::{Noise, PiModel};
use crate::smolvla::SmolVlaModel;
use crate::smolvla::test_util as smol;
use crate::streaming::StreamingModel;
use crate::testing::{fixture_inputs, load_fixture, rel_err, values};

fn pi_params(m: &PiModel) -> usize {
    m.paligemma_with_expert.num_params() + m.head.num_params()
}

fn pi_actions(m: &PiModel, name: &str, device: &Device) -> Vec<f32> {
    let (frame, state, noise) = fixture_inputs(name, device);
    values(
        m.sample_actions(&frame, state.as_ref(), Noise::Given(Box::new(noise)))
            .unwrap(),
    )
}

#[test]
fn random_pi_models_have_the_checkpoint_tree_and_are_seeded() {
    let flex = Device::flex();
    for name in ["pi0", "pi05"] {
        let loaded = load_fixture(name, &flex).model;
        let config = loaded.config().clone();
        let random = |seed, device: &Device| {
            PiModel::random(config.clone(), RandomWeights::new(seed), device, DType::F32).unwrap()
        };
        let a = random(1, &flex);
        assert_eq!(pi_params(&a), pi_params(&loaded), "{name}: parameter count");
        assert_eq!(a.geometry(), loaded.geometry(), "{name}");
        let out = pi_actions(&a, name, &flex);
        assert!(out.iter().all(|v| v.is_finite()), "{name}");
        assert_eq!(
            out,
            pi_actions(&random(1, &flex), name, &flex),
            "{name}: same seed"
        );
        assert_ne!(
            out,
            pi_actions(&random(2, &flex), name, &flex),
            "{name}: other seed"
        );
        #[allow(deprecated)]
        let nd = Device::ndarray();
        let other = pi_actions(&random(1, &nd), name, &nd);
        assert!(
            rel_err(&other, &out) < 1e-4,
            "{name}: same weights on ndarray"
        );
    }
}

#[test]
fn random_smolvla_has_the_checkpoint_tree_and_is_seeded() {
    let flex = Device::flex();
    let loaded = smol::load_fixture(&flex);
    let params = |m: &SmolVlaModel| m.vlm_with_expert.num_params() + m.head.num_params();
    let random = |seed| {
        SmolVlaModel::random(
            smol::fixture_config(),
            RandomWeights::new(seed),
            &flex,
            DType::F32,
        )
        .unwrap()
    };
    let actions = |m: &SmolVlaModel| {
        let (frame, state, noise) = smol::fixture_inputs(&flex);
        values(
            m.sample_actions(&frame, &state, Noise::Given(Box::new(noise)))
                .unwrap(),
        )
    };
    let a = random(1);
    assert_eq!(params(&a), params(&loaded));
    let out = actions(&a);
    assert!(out.iter().all(|v| v.is_finite()));
    assert_eq!(out, actions(&random(1)));
    assert_ne!(out, actions(&random(2)));
}

#[test]
fn random_models_refuse_a_dtype_the_device_lacks() {
    #[allow(deprecated)]
    let nd = Device::ndarray();
    let config = load_fixture("pi0", &Device::flex()).model.config().clone();
    let err = PiModel::random(config, RandomWeights::new(0), &nd, DType::I32).unwrap_err();
    assert!(err.to_string().contains("not available"), "{err}");
}
