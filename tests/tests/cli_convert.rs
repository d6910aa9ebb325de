//! `reflex convert` end to end: a converted checkpoint loads back and gives bitwise the
//! source's actions (f32), bf16 keeps the decoder norms f32, nothing is overwritten without
//! --force, and every bad input is refused with one error listing every problem.

mod cli_common;

use burn::prelude::*;
use burn::tensor::DType;
use cli_common::{convert, lerobot_checkpoint, listing, reflex, tensors, write_tensors};
use reflex_cli::Exit;
use reflex_cli::checkpoint::CheckpointDir;
use reflex_cli::inputs::frame;
use safetensors::Dtype;

fn actions(dir: &std::path::Path) -> Vec<f32> {
    let ck = CheckpointDir::open(dir).unwrap();
    let loaded = ck.load(&Device::flex(), Some(DType::F32)).unwrap();
    let m = &loaded.model;
    let size = m.geometry().image_size;
    let px: Vec<f32> = (0..3 * size * size)
        .map(|i| ((i * 37) % 255) as f32 / 127.5 - 1.0)
        .collect();
    let f = frame(
        &[Some(px.clone()), Some(px)],
        size,
        &[3, 17, 42],
        &Device::flex(),
    );
    let state = if m.kind().takes_state() {
        vec![0.25; 8]
    } else {
        vec![]
    };
    m.sample(&f, &state, 7).unwrap()
}

#[test]
fn converted_checkpoints_reload_with_bitwise_equal_actions() {
    let tmp = tempfile::tempdir().unwrap();
    for model in ["pi0", "pi05", "smolvla"] {
        let src = lerobot_checkpoint(model, &tmp.path().join(format!("{model}-src")));
        let dst = tmp.path().join(format!("{model}-reflex"));
        let r = convert(&src, &dst, &["--json"]);
        assert_eq!(r.exit, Exit::Ok, "{}", r.all());
        let report = r.json();
        assert_eq!(report["model"], model);
        assert_eq!(
            listing(&dst),
            ["checksums.sha256", "config.json", "model.safetensors"]
        );
        // Nothing but the output next to it.
        let siblings: Vec<String> = listing(tmp.path())
            .into_iter()
            .filter(|n| n.starts_with(&format!("{model}-reflex")))
            .collect();
        assert_eq!(siblings, [format!("{model}-reflex")]);
        // Canonical keys, every tensor kept, bytes unchanged in f32.
        let before = tensors(&src);
        let after = tensors(&dst);
        assert_eq!(before.len(), after.len());
        for (k, t) in &before {
            let canon = k.strip_prefix("model.").unwrap_or(k);
            assert_eq!(after.get(canon), Some(t), "{k}");
        }
        // Checksums are the files' own.
        let sums = std::fs::read_to_string(dst.join("checksums.sha256")).unwrap();
        for (name, hash) in reflex_cli::writer::parse_checksums(&sums) {
            assert_eq!(
                reflex_cli::writer::sha256_file(&dst.join(&name)).unwrap(),
                hash,
                "{name}"
            );
        }
        // reflex-models' own loaders read the output with nothing to override.
        let cfg: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dst.join("config.json")).unwrap())
                .unwrap();
        assert_eq!(cfg["reflex"]["format"], "reflex-checkpoint");
        assert_eq!(cfg["reflex"]["dtype"], "f32");
        if model == "smolvla" {
            reflex_models::SmolVlaModel::load_dir(&dst, &Device::flex(), &Default::default())
                .unwrap();
        } else {
            let l = reflex_models::PiModel::load_dir(&dst, &Device::flex(), &Default::default())
                .unwrap();
            assert!(l.overrides.is_empty(), "{:?}", l.overrides);
        }
        let (a, b) = (actions(&src), actions(&dst));
        assert_eq!(
            a.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            b.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            "{model}: converted actions differ"
        );
        // And inspect recognises it, checksums verified.
        let i = reflex(&["inspect".as_ref(), dst.as_os_str(), "--verify".as_ref()]);
        assert_eq!(i.exit, Exit::Ok, "{}", i.all());
        assert!(i.out.contains("Reflex checkpoint v1"), "{}", i.out);
        assert!(i.out.contains("sha256 model.safetensors: ok"), "{}", i.out);
    }
}

#[test]
fn bf16_keeps_decoder_norms_f32_and_loads() {
    let tmp = tempfile::tempdir().unwrap();
    let src = lerobot_checkpoint("pi05", &tmp.path().join("src"));
    let dst = tmp.path().join("bf16");
    let r = convert(&src, &dst, &["--dtype", "bf16"]);
    assert_eq!(r.exit, Exit::Ok, "{}", r.all());
    let t = tensors(&dst);
    let mut norms = 0;
    for (k, v) in &t {
        if reflex_cli::commands::convert::is_decoder_norm(k) {
            norms += 1;
            assert_eq!(v.dtype, Dtype::F32, "{k}");
        } else {
            assert_eq!(v.dtype, Dtype::BF16, "{k}");
        }
    }
    // PI0.5: 2 VLM layers × 2 norms + final, 2 expert layers × 2 adaptive norms (w, b) + final.
    assert_eq!(norms, 5 + 10);
    // bf16 values are the f32 ones rounded to nearest even.
    let before = tensors(&src);
    let key = "paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.up_proj.weight";
    let f = &before[&format!("model.{key}")];
    let b = &t[key];
    for (i, c) in b.bytes.chunks_exact(2).enumerate().take(64) {
        let x = f32::from_le_bytes(f.bytes[4 * i..4 * i + 4].try_into().unwrap());
        assert_eq!(
            half::bf16::from_le_bytes([c[0], c[1]]),
            half::bf16::from_f32(x)
        );
    }
    let ck = CheckpointDir::open(&dst).unwrap();
    let loaded = ck.load(&Device::flex(), None).unwrap();
    assert_eq!(loaded.model.kind().name(), "pi05");
    assert!(r.out.contains("norm tensors kept f32"), "{}", r.out);
}

#[test]
fn an_existing_output_is_kept_without_force_and_replaced_with_it() {
    let tmp = tempfile::tempdir().unwrap();
    let src = lerobot_checkpoint("pi0", &tmp.path().join("src"));
    let dst = tmp.path().join("out");
    std::fs::create_dir_all(&dst).unwrap();
    std::fs::write(dst.join("keep.txt"), "mine").unwrap();
    let r = convert(&src, &dst, &[]);
    assert_eq!(r.exit, Exit::Usage, "{}", r.all());
    assert!(r.err.contains("already exists"), "{}", r.err);
    assert!(r.err.contains("--force"), "{}", r.err);
    assert_eq!(listing(&dst), ["keep.txt"]);
    let r = convert(&src, &dst, &["--force"]);
    assert_eq!(r.exit, Exit::Ok, "{}", r.all());
    assert_eq!(
        listing(&dst),
        ["checksums.sha256", "config.json", "model.safetensors"]
    );
    assert_eq!(listing(tmp.path()), ["out", "src"], "no temporary left");
}

#[test]
fn every_tensor_problem_is_listed_in_one_error_and_nothing_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let src = lerobot_checkpoint("pi0", &tmp.path().join("src"));
    let mut t = tensors(&src);
    let p = "model.paligemma_with_expert.paligemma.model.language_model.layers.0";
    // Missing.
    t.remove(&format!("{p}.mlp.down_proj.weight")).unwrap();
    // Wrong shape.
    let p1 = p.replace("layers.0", "layers.1");
    let q = t.get_mut(&format!("{p1}.mlp.up_proj.weight")).unwrap();
    q.shape = vec![q.shape[0] / 2, q.shape[1] * 2];
    // NaN.
    let v = t.get_mut("model.state_proj.weight").unwrap();
    v.bytes[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
    // Unknown.
    t.insert(
        "model.some_extra_head.weight".into(),
        reflex_models::loader::RawTensor {
            dtype: Dtype::F32,
            shape: vec![2],
            bytes: vec![0; 8],
        },
    );
    write_tensors(&src, &t);
    let dst = tmp.path().join("out");
    let r = convert(&src, &dst, &[]);
    assert_eq!(r.exit, Exit::Checkpoint, "{}", r.all());
    for needle in [
        "4 problems",
        "missing tensor paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.down_proj.weight",
        "wrong shape: paligemma_with_expert.paligemma.model.language_model.layers.1.mlp.up_proj.weight",
        "NaN or Inf in state_proj.weight",
        "unexpected tensor model.some_extra_head.weight",
    ] {
        assert!(r.err.contains(needle), "{needle:?} not in:\n{}", r.err);
    }
    assert!(!dst.exists());
    assert_eq!(listing(tmp.path()), ["src"]);
}

#[test]
fn truncated_and_missing_files_are_checkpoint_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let src = lerobot_checkpoint("pi0", &tmp.path().join("src"));
    let w = src.join("model.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() - 1000]).unwrap();
    let dst = tmp.path().join("out");
    let r = convert(&src, &dst, &[]);
    assert_eq!(r.exit, Exit::Checkpoint, "{}", r.all());
    assert!(r.err.contains("truncated"), "{}", r.err);
    assert!(!dst.exists());

    std::fs::remove_file(&w).unwrap();
    let r = convert(&src, &dst, &[]);
    assert_eq!(r.exit, Exit::Checkpoint, "{}", r.all());
    assert!(r.err.contains("model.safetensors is missing"), "{}", r.err);

    let r = convert(&tmp.path().join("nope"), &dst, &[]);
    assert_eq!(r.exit, Exit::Checkpoint, "{}", r.all());
    assert!(r.err.contains("not a directory"), "{}", r.err);
}

#[test]
fn a_nan_in_the_weights_is_caught_after_bf16_conversion_too() {
    // An f32 value beyond bf16's range rounds to Inf: refused when converting to bf16.
    let tmp = tempfile::tempdir().unwrap();
    let src = lerobot_checkpoint("pi0", &tmp.path().join("src"));
    let mut t = tensors(&src);
    let v = t.get_mut("model.action_in_proj.weight").unwrap();
    v.bytes[0..4].copy_from_slice(&f32::MAX.to_le_bytes());
    write_tensors(&src, &t);
    let ok = convert(&src, &tmp.path().join("f32"), &[]);
    assert_eq!(ok.exit, Exit::Ok, "{}", ok.all());
    let bad = convert(&src, &tmp.path().join("bf16"), &["--dtype", "bf16"]);
    if Device::flex().supports_dtype(DType::BF16) {
        assert_eq!(bad.exit, Exit::Checkpoint, "{}", bad.all());
        assert!(
            bad.err.contains("NaN or Inf in action_in_proj.weight"),
            "{}",
            bad.err
        );
    }
}

#[test]
fn an_openpi_export_directory_converts_and_gives_the_lerobot_actions() {
    let tmp = tempfile::tempdir().unwrap();
    for model in ["pi0", "pi05"] {
        let lerobot = lerobot_checkpoint(model, &tmp.path().join(format!("{model}-lerobot")));
        // openpi's export: keys without the leading `model.`, and the five config fields its
        // convert script writes (plus the sizes the tiny tensors cannot tell, as `arch`).
        let openpi = tmp.path().join(format!("{model}-openpi"));
        std::fs::create_dir_all(&openpi).unwrap();
        let renamed = tensors(&lerobot)
            .into_iter()
            .map(|(k, t)| (k.strip_prefix("model.").unwrap_or(&k).to_string(), t))
            .collect();
        write_tensors(&openpi, &renamed);
        let lerobot_config: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(lerobot.join("config.json")).unwrap())
                .unwrap();
        let config = serde_json::json!({
            "action_dim": lerobot_config["max_action_dim"],
            "action_horizon": lerobot_config["chunk_size"],
            "paligemma_variant": "gemma_2b",
            "action_expert_variant": "gemma_300m",
            "precision": "float32",
            "arch": lerobot_config["arch"],
        });
        std::fs::write(openpi.join("config.json"), config.to_string()).unwrap();
        let ck = CheckpointDir::open(&openpi).unwrap();
        assert_eq!(ck.kind.name(), model, "the tensors name the model");
        let dst = tmp.path().join(format!("{model}-from-openpi"));
        let r = convert(&openpi, &dst, &["--json"]);
        assert_eq!(r.exit, Exit::Ok, "{model}: {}", r.all());
        assert_eq!(r.json()["model"], model);
        assert_eq!(actions(&dst), actions(&lerobot), "{model}");
        assert_eq!(actions(&openpi), actions(&lerobot), "{model}");
    }
}

#[test]
fn pack_fused_writes_one_gate_up_per_mlp_and_reloads_bitwise() {
    let tmp = tempfile::tempdir().unwrap();
    for model in ["pi0", "pi05", "smolvla"] {
        let src = lerobot_checkpoint(model, &tmp.path().join(format!("{model}-src")));
        let dst = tmp.path().join(format!("{model}-packed"));
        let r = convert(&src, &dst, &["--pack-fused", "--json"]);
        assert_eq!(r.exit, Exit::Ok, "{model}: {}", r.all());
        let before = tensors(&src);
        let after = tensors(&dst);
        let gates: Vec<&String> = before
            .keys()
            .filter(|k| k.ends_with("mlp.gate_proj.weight"))
            .collect();
        assert!(!gates.is_empty(), "{model}");
        assert!(
            after
                .keys()
                .all(|k| !k.ends_with("mlp.gate_proj.weight") && !k.ends_with("mlp.up_proj.weight")),
            "{model}: unpacked projections left"
        );
        let packed: Vec<&String> = after
            .keys()
            .filter(|k| k.ends_with("mlp.gate_up_proj.weight"))
            .collect();
        assert_eq!(
            packed.len(),
            gates.len(),
            "{model}: one packed tensor per MLP"
        );
        // Gate rows first, then up, unchanged (f32).
        let gate = &before[gates[0]];
        let up = &before[&gates[0].replace("gate_proj", "up_proj")];
        let both = &after[&gates[0]
            .strip_prefix("model.")
            .unwrap_or(gates[0])
            .replace("gate_proj", "gate_up_proj")];
        assert_eq!(both.shape, [2 * gate.shape[0], gate.shape[1]]);
        assert_eq!(both.bytes, [gate.bytes.clone(), up.bytes.clone()].concat());
        assert_eq!(
            actions(&dst),
            actions(&src),
            "{model}: bitwise after packing"
        );
    }
}
