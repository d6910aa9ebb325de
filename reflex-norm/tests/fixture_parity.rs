//! Parity with the LeRobot 0.6.1 fixtures (subset in `tests/fixtures/`, see PROVENANCE.md).
//!
//! The fixtures store no normalised activations, so the norms are checked against an independent
//! f64 computation from the fixture's own weights and inputs; the timestep embedding is checked
//! directly against the stored `out.time_emb_t0` of all three models.

use burn::prelude::*;
use burn::tensor::{DType, TensorData};
use reflex_norm::{AdaptiveRmsNorm, RmsNorm, timestep_embedding, timestep_embedding_host};
use safetensors::{Dtype, SafeTensors};

const SUBSET: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/lerobot-0.6.1-norm-subset.safetensors"
);
const EXPERT: &str = "pi05/checkpoint/model.paligemma_with_expert.gemma_expert.model";
const EPS: f64 = 1e-6;

struct Fixture(Vec<u8>);

impl Fixture {
    fn open() -> Self {
        Self(std::fs::read(SUBSET).expect("fixture subset present"))
    }

    fn get(&self, key: &str) -> (Vec<f32>, Vec<usize>) {
        let st = SafeTensors::deserialize(&self.0).expect("valid safetensors");
        let view = st.tensor(key).unwrap_or_else(|e| panic!("{key}: {e}"));
        assert_eq!(view.dtype(), Dtype::F32, "{key}");
        let values = view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        (values, view.shape().to_vec())
    }

    fn tensor<const R: usize>(&self, key: &str, device: &Device) -> Tensor<R> {
        let (v, shape) = self.get(key);
        Tensor::from_data(TensorData::new(v, shape), device)
    }
}

fn devices() -> Vec<Device> {
    #[allow(deprecated)]
    let nd = Device::ndarray();
    vec![Device::flex(), nd]
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

fn host<const R: usize>(t: Tensor<R>) -> Vec<f64> {
    let v: Vec<f32> = t.cast(DType::F32).into_data().try_to_vec().unwrap();
    f64s(&v)
}

/// `max|a − b| / max|b|`.
fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let num = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    num / b.iter().map(|y| y.abs()).fold(0.0, f64::max)
}

/// `W·x + b` with `W` in PyTorch layout `[out, in]`.
fn linear_pt(x: &[f64], w: &[f64], b: &[f64]) -> Vec<f64> {
    let d_in = x.len();
    b.iter()
        .enumerate()
        .map(|(o, bo)| bo + (0..d_in).map(|i| w[o * d_in + i] * x[i]).sum::<f64>())
        .collect()
}

fn silu(v: f64) -> f64 {
    v / (1.0 + (-v).exp())
}

fn rms_rows(x: &[f64], d: usize) -> Vec<f64> {
    x.chunks(d)
        .flat_map(|row| {
            let r = 1.0 / (row.iter().map(|v| v * v).sum::<f64>() / d as f64 + EPS).sqrt();
            row.iter().map(move |v| v * r).collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn timestep_embedding_matches_all_three_models() {
    let fx = Fixture::open();
    for model in ["pi0", "pi05", "smolvla"] {
        let (want, shape) = fx.get(&format!("{model}/case/out.time_emb_t0"));
        assert_eq!(shape, [1, 48]);
        let got = timestep_embedding_host(&[1.0], 48, 4e-3, 4.0).unwrap();
        let e = rel_err(&f64s(&got), &f64s(&want));
        let same = got
            .iter()
            .zip(&want)
            .filter(|(a, b)| a.to_bits() == b.to_bits())
            .count();
        eprintln!("{model} time_emb_t0: rel err {e:.2e}, {same}/48 bitwise equal");
        // The crate docs claim bitwise equality with the reference: assert it, bit for bit.
        let got_bits: Vec<u32> = got.iter().map(|x| x.to_bits()).collect();
        let want_bits: Vec<u32> = want.iter().map(|x| x.to_bits()).collect();
        assert_eq!(
            got_bits, want_bits,
            "{model}: not bitwise equal (rel err {e})"
        );
        for device in devices() {
            let t = timestep_embedding(&[1.0], 48, 4e-3, 4.0, &device).unwrap();
            assert_eq!(t.dims(), [1, 48]);
            assert_eq!(host(t), f64s(&got));
        }
    }
}

#[test]
fn adarms_condition_chain_reproduces_the_fixture() {
    // cond = silu(time_mlp_out(silu(time_mlp_in(time_emb(t = 1))))): checks that the embedding
    // feeds Pi0.5's condition exactly as the reference does.
    let fx = Fixture::open();
    let emb = f64s(&timestep_embedding_host(&[1.0], 48, 4e-3, 4.0).unwrap());
    let p = |k: &str| f64s(&fx.get(&format!("pi05/checkpoint/model.{k}")).0);
    let h: Vec<f64> = linear_pt(&emb, &p("time_mlp_in.weight"), &p("time_mlp_in.bias"))
        .into_iter()
        .map(silu)
        .collect();
    let cond: Vec<f64> = linear_pt(&h, &p("time_mlp_out.weight"), &p("time_mlp_out.bias"))
        .into_iter()
        .map(silu)
        .collect();
    let want = f64s(&fx.get("pi05/case/out.adarms_cond_t0").0);
    let e = rel_err(&cond, &want);
    eprintln!("adarms_cond_t0 (f64 chain): rel err {e:.2e}");
    assert!(e <= 1e-6, "rel err {e}");
}

fn check_expert_norm(fx: &Fixture, norm_key: &str) {
    let (x, xs) = fx.get("pi05/case/out.suffix_embs_t0");
    let (cond, cs) = fx.get("pi05/case/out.adarms_cond_t0");
    assert_eq!(
        (xs.as_slice(), cs.as_slice()),
        ([1, 10, 48].as_slice(), [1, 48].as_slice())
    );
    let w = f64s(&fx.get(&format!("{EXPERT}.{norm_key}.dense.weight")).0);
    let b = f64s(&fx.get(&format!("{EXPERT}.{norm_key}.dense.bias")).0);
    let m = linear_pt(&f64s(&cond), &w, &b);
    let (scale, shift, gate) = (&m[..48], &m[48..96], &m[96..]);
    let want: Vec<f64> = rms_rows(&f64s(&x), 48)
        .iter()
        .enumerate()
        .map(|(k, v)| v * (1.0 + scale[k % 48]) + shift[k % 48])
        .collect();

    for device in devices() {
        let norm = AdaptiveRmsNorm::from_dense(
            fx.tensor(&format!("{EXPERT}.{norm_key}.dense.weight"), &device),
            fx.tensor(&format!("{EXPERT}.{norm_key}.dense.bias"), &device),
            EPS,
        )
        .unwrap();
        let (out, g) = norm.forward(
            fx.tensor::<3>("pi05/case/out.suffix_embs_t0", &device),
            fx.tensor::<2>("pi05/case/out.adarms_cond_t0", &device),
        );
        assert_eq!((out.dims(), g.dims()), ([1, 10, 48], [1, 1, 48]));
        let (eo, eg) = (rel_err(&host(out), &want), rel_err(&host(g), gate));
        eprintln!("{norm_key} {device:?}: out rel err {eo:.2e}, gate rel err {eg:.2e}");
        assert!(
            eo <= 1e-6 && eg <= 1e-6,
            "{norm_key} {device:?}: out {eo}, gate {eg}"
        );
    }
}

#[test]
fn pi05_expert_layer0_input_layernorm_matches_f64() {
    check_expert_norm(&Fixture::open(), "layers.0.input_layernorm");
}

#[test]
fn pi05_expert_final_norm_matches_f64() {
    check_expert_norm(&Fixture::open(), "norm");
}

#[test]
fn vlm_layer0_gemma_rms_norm_matches_f64() {
    let fx = Fixture::open();
    let key = "pi05/checkpoint/model.paligemma_with_expert.paligemma.model.language_model.layers.0.input_layernorm.weight";
    let (x, _) = fx.get("pi05/case/out.prefix_embs");
    let w = f64s(&fx.get(key).0);
    let want: Vec<f64> = rms_rows(&f64s(&x), 64)
        .iter()
        .enumerate()
        .map(|(k, v)| v * (1.0 + w[k % 64]))
        .collect();
    for device in devices() {
        let norm = RmsNorm::from_weight(fx.tensor(key, &device), EPS, true).unwrap();
        let y = norm.forward(fx.tensor::<3>("pi05/case/out.prefix_embs", &device));
        let e = rel_err(&host(y), &want);
        eprintln!("VLM layer-0 RmsNorm {device:?}: rel err {e:.2e}");
        assert!(e <= 1e-6, "{device:?}: rel err {e}");
    }
}
