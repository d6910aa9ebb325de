//! `reflex bench` end to end with small counts: every table is produced, Reflex's MSE
//! against the oracle is exactly 0 on the CPU while NaiveCache's is not (E4), JSON and SVG
//! outputs are written, bad flags are refused before any work.

mod cli_common;

use cli_common::reflex;
use reflex_cli::Exit;

#[test]
fn a_small_bench_produces_every_table_json_and_svg() {
    let tmp = tempfile::tempdir().unwrap();
    let json = tmp.path().join("bench.json");
    let svg = tmp.path().join("bench.svg");
    let r = reflex(&[
        "bench".as_ref(),
        "--chunks".as_ref(),
        "4".as_ref(),
        "--warmup".as_ref(),
        "1".as_ref(),
        "--window".as_ref(),
        "2".as_ref(),
        "--windows".as_ref(),
        "1,3".as_ref(),
        "--sweep-chunks".as_ref(),
        "2".as_ref(),
        "--chunk-sizes".as_ref(),
        "5,10".as_ref(),
        "--sim-seconds".as_ref(),
        "2".as_ref(),
        "--json".as_ref(),
        json.as_os_str(),
        "--plot".as_ref(),
        svg.as_os_str(),
        "--attn-ctas-per-sm".as_ref(),
        "3".as_ref(),
        "--attn-buffering".as_ref(),
        "single".as_ref(),
        "--attn-partials".as_ref(),
        "f32".as_ref(),
        "--attn-s-chains4".as_ref(),
        "--attn-combine".as_ref(),
        "single".as_ref(),
        "--attn-kv-prefetch".as_ref(),
        "on".as_ref(),
        "--attn-mask-lookahead".as_ref(),
        "off".as_ref(),
        "--attn-kv-early".as_ref(),
        "on".as_ref(),
        "--attn-head-split".as_ref(),
        "on".as_ref(),
        "--gemm-reduce".as_ref(),
        "cluster".as_ref(),
        "--gemm-glu".as_ref(),
        "fused".as_ref(),
        "--gemm-ctas-per-sm".as_ref(),
        "2".as_ref(),
        "--fused-mlp".as_ref(),
        "on".as_ref(),
        "--mlp-ctas-per-sm".as_ref(),
        "3".as_ref(),
        "--mlp-prefetch".as_ref(),
        "lines".as_ref(),
        "--no-capture-observe".as_ref(),
        "--head-outside-loop".as_ref(),
    ]);
    assert_eq!(r.exit, Exit::Ok, "{}", r.all());
    for needle in [
        "## Inference",
        "| Standard |",
        "| NaiveCache |",
        "| Reflex |",
        "## Responsiveness at 50 Hz",
        "| Sync |",
        "| AsyncNaive |",
        "## Window sweep",
        "## Chunk-size sweep",
        "C = 5",
    ] {
        assert!(r.out.contains(needle), "{needle:?} not in\n{}", r.out);
    }
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = j["inference"].as_array().unwrap();
    let by = |s: &str| rows.iter().find(|r| r["strategy"] == s).unwrap();
    assert_eq!(by("Standard")["mse_vs_oracle"], 0.0);
    assert_eq!(by("Reflex")["mse_vs_oracle"], 0.0);
    assert!(by("NaiveCache")["mse_vs_oracle"].as_f64().unwrap() > 0.0);
    assert_eq!(by("Reflex")["act_ms"]["count"], 4);
    // Reflex's last actions have Standard's bits, NaiveCache's do not.
    let fnv = |s: &str| by(s)["last_actions_fnv"].as_str().unwrap().to_string();
    assert_eq!(fnv("Reflex"), fnv("Standard"));
    assert_ne!(fnv("NaiveCache"), fnv("Standard"));
    assert_eq!(fnv("Reflex").len(), 16);
    assert_eq!(j["window_sweep"].as_array().unwrap().len(), 2);
    // The planner knob is reported as set (the CPU never runs the kernel it plans).
    assert_eq!(j["attn_ctas_per_sm"], 3);
    // So are the attention kernel's variant switches (defaults: double-buffered, 16-bit).
    assert_eq!(j["attn_double_buffer"], false);
    assert_eq!(j["attn_partials_16bit"], false);
    assert_eq!(j["attn_s_chains4"], true);
    assert_eq!(j["attn_combine_lanes"], false);
    assert_eq!(j["attn_kv_prefetch"], true);
    assert_eq!(j["attn_mask_lookahead"], false);
    assert_eq!(j["attn_kv_early"], true);
    assert_eq!(j["attn_head_split"], true);
    assert_eq!(j["head_in_loop"], false);
    // And the GEMM's (defaults: the reduce kernel, a separate GLU, 1 CTA per SM).
    assert_eq!(j["gemm_cluster_reduce"], true);
    assert_eq!(j["gemm_glu"], true);
    assert_eq!(j["gemm_ctas_per_sm"], 2);
    // And the fused MLP's (defaults: off, 1 CTA per SM, down requested at the start).
    assert_eq!(j["fused_mlp"], true);
    assert_eq!(j["mlp_ctas_per_sm"], 3);
    assert_eq!(j["mlp_prefetch"], "Lines");
    assert_eq!(j["tensor_cores"], false);
    // Graphs are recorded on `cuda` only: nothing is recorded on the CPU.
    assert_eq!(by("Reflex")["encode_replays"], 0);
    assert!(by("Reflex")["encode_graph"].is_null());
    // Two latency cases × three modes; two chunk sizes × three modes.
    assert_eq!(j["responsiveness"].as_array().unwrap().len(), 6);
    assert_eq!(j["chunk_sweep"].as_array().unwrap().len(), 6);
    let plot = std::fs::read_to_string(&svg).unwrap();
    assert!(plot.contains("<svg"), "{plot}");
    assert!(plot.contains("Standard") && plot.contains("Reflex"));
}

#[test]
fn random_weights_need_no_checkpoint_and_stay_exact() {
    let tmp = tempfile::tempdir().unwrap();
    for arch in ["tiny-pi05", "tiny-smolvla"] {
        let json = tmp.path().join(format!("{arch}.json"));
        let r = reflex(&[
            "bench".as_ref(),
            "--random".as_ref(),
            arch.as_ref(),
            "--weights-seed".as_ref(),
            "7".as_ref(),
            "--chunks".as_ref(),
            "2".as_ref(),
            "--warmup".as_ref(),
            "1".as_ref(),
            "--window".as_ref(),
            "2".as_ref(),
            "--windows".as_ref(),
            "1".as_ref(),
            "--sweep-chunks".as_ref(),
            "1".as_ref(),
            "--chunk-sizes".as_ref(),
            "5".as_ref(),
            "--sim-seconds".as_ref(),
            "1".as_ref(),
            "--json".as_ref(),
            json.as_os_str(),
        ]);
        assert_eq!(r.exit, Exit::Ok, "{arch}: {}", r.all());
        let j: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(j["checkpoint"], format!("random {arch} (seed 7)"));
        assert!(j["caveat"].as_str().unwrap().contains("random weights"));
        let rows = j["inference"].as_array().unwrap();
        let reflex_row = rows.iter().find(|r| r["strategy"] == "Reflex").unwrap();
        assert_eq!(reflex_row["mse_vs_oracle"], 0.0, "{arch}");
        assert_eq!(reflex_row["act_ms"]["count"], 2);
    }
    for bad in [
        vec!["bench", "--random", "gemma"],
        vec!["bench", "--random", "pi0", "--preset", "tiny-pi0"],
        vec!["bench", "--weights-seed", "3"],
    ] {
        let r = reflex(&bad);
        assert_eq!(r.exit, Exit::Usage, "{bad:?}: {}", r.all());
        assert!(r.out.is_empty(), "{bad:?}");
    }
}

#[test]
fn bad_bench_flags_are_refused_before_any_work() {
    let tmp = tempfile::tempdir().unwrap();
    let png = tmp.path().join("plot.png");
    for args in [
        vec![
            "bench".into(),
            "--plot".into(),
            png.clone().into_os_string(),
        ],
        vec!["bench".into(), "--chunks".into(), "0".into()],
        vec!["bench".into(), "--windows".into(), "1,0".into()],
        vec!["bench".into(), "--chunk-sizes".into(), "0".into()],
        vec!["bench".into(), "--device".into(), "cuda".into()],
        vec!["bench".into(), "--gemm-reduce".into(), "atomic".into()],
        vec!["bench".into(), "--gemm-ctas-per-sm".into(), "0".into()],
    ] {
        let args: Vec<std::ffi::OsString> = args;
        let r = reflex(&args);
        assert_eq!(r.exit, Exit::Usage, "{args:?}: {}", r.all());
        assert!(r.out.is_empty(), "{args:?}");
    }
    assert!(!png.exists());
}
