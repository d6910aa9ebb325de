//! The BF16 long-horizon stability study (issue 3, point 6) rerun on the real expert: the tiny
//! LeRobot 0.6.1 PI0.5 / PI0 fixture checkpoints, streamed chunk after chunk through the
//! streaming policy (ring window of `--frames` frames, Reflex strategy: each frame encoded once,
//! merge, 10 Euler steps of the expert) in bf16 on `Device::flex()`, with fresh N(0, I) noise
//! (`Noise::Seeded(k)`) at t = 1 every chunk and a fresh synthetic frame every chunk.
//!
//! Every `--compare-every` chunks the same checkpoint loaded in f32 runs the same chunk on the
//! same inputs (its own policy observes the same frames, so its window holds the same `seq_id`s;
//! PI0 gets the same state). PI0's state for chunk `k + 1` is chunk `k`'s last bf16 action
//! (clamped to ±2): the one channel through which an error could carry over between chunks.
//!
//! A chunk is *unstable* when its bf16 actions contain NaN/Inf (checked every chunk) or, on a
//! compared chunk, when `max|a − a_f32| / max|a_f32|` exceeds `--rel-bound`. "Max stable
//! chunks" counts the chunks before the first unstable one.
//!
//! `--stats` picks the decoder norms' statistics of the bf16 model
//! ([`PiModel::set_norm_statistics`], every norm of the VLM and the expert): `f32` (the
//! models' default: PI0's RMSNorm is then the "f32 norm only" variant, PI0.5's adaptive norm the
//! adaptive one), `bf16` (`NormStatistics::ActivationDtype`: every op of the norm in bf16, the
//! "statistics in bf16" variant, reflex-norm's `rms_norm_activation_dtype`) or `both` (one run
//! each). The f32 reference model always keeps f32 statistics.
//!
//! Before each run a microbenchmark times one norm call in isolation on the model's shapes
//! (the expert's first input norm on the suffix rows `[H (+1 state token for PI0), width]`, and
//! the VLM's first input norm on one frame's rows), bf16 activations, f32 against bf16
//! statistics, rounds interleaved; the median round is reported in µs per call.
//!
//! ```text
//! cargo run --release -p reflex-models --example stability_expert -- --model both --stats both --chunks 2000
//! ```

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use burn::prelude::*;
use burn::tensor::{DType, TensorData};
use reflex_models::nn::decoder::DecoderNorm;
use reflex_models::streaming::synthetic::synthetic_frame;
use reflex_models::streaming::{Frame, StreamConfig, StreamingModel, StreamingPolicy};
use reflex_models::{LeRobotPiConfig, LoadOptions, Noise, NormStatistics, PiArch, PiModel};

const USAGE: &str = "\
stability_expert: bf16 long-horizon stability of the real PI0 / PI0.5 expert (fixture checkpoints)

options:
  --model pi05|pi0|both   which fixture checkpoint(s) (default pi05)
  --stats f32|bf16|both   norm statistics of the bf16 model (default both)
  --chunks N              chunks to stream per model, 1..=1000000 (default 2000)
  --pi0-chunks N          chunks for pi0 when --model both (default: --chunks)
  --compare-every K       compare with the f32 model every K chunks (default 10)
  --frames N              ring window size N (default 2)
  --text T                prompt tokens per frame (default 16)
  --cameras C             cameras per frame (default 2)
  --rel-bound B           rel. error above which a chunk is unstable (default 0.25)
  --seed S                base seed of frames and noise (default 0)
  --bench-iters N         norm calls per microbenchmark round, 9 rounds (default 2000; 0: skip)
  --help                  this text";

struct Args {
    models: Vec<&'static str>,
    stats: Vec<NormStatistics>,
    bench_iters: usize,
    chunks: usize,
    pi0_chunks: Option<usize>,
    every: usize,
    frames: usize,
    text: usize,
    cameras: usize,
    bound: f64,
    seed: u64,
}

fn parse() -> Result<Args, String> {
    let mut a = Args {
        models: vec!["pi05"],
        stats: vec![NormStatistics::F32, NormStatistics::ActivationDtype],
        bench_iters: 2000,
        chunks: 2000,
        pi0_chunks: None,
        every: 10,
        frames: 2,
        text: 16,
        cameras: 2,
        bound: 0.25,
        seed: 0,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        if flag == "--help" || flag == "-h" {
            println!("{USAGE}");
            std::process::exit(0);
        }
        let value = it.next().ok_or_else(|| format!("{flag} needs a value"))?;
        let num = |v: &str| v.parse::<usize>().map_err(|e| format!("{flag} {v}: {e}"));
        match flag.as_str() {
            "--model" => {
                a.models = match value.as_str() {
                    "pi05" => vec!["pi05"],
                    "pi0" => vec!["pi0"],
                    "both" => vec!["pi05", "pi0"],
                    other => return Err(format!("--model {other}: pi05, pi0 or both")),
                }
            }
            "--stats" => {
                a.stats = match value.as_str() {
                    "f32" => vec![NormStatistics::F32],
                    "bf16" => vec![NormStatistics::ActivationDtype],
                    "both" => vec![NormStatistics::F32, NormStatistics::ActivationDtype],
                    other => return Err(format!("--stats {other}: f32, bf16 or both")),
                }
            }
            "--bench-iters" => a.bench_iters = num(&value)?,
            "--chunks" => a.chunks = num(&value)?,
            "--pi0-chunks" => a.pi0_chunks = Some(num(&value)?),
            "--compare-every" => a.every = num(&value)?,
            "--frames" => a.frames = num(&value)?,
            "--text" => a.text = num(&value)?,
            "--cameras" => a.cameras = num(&value)?,
            "--rel-bound" => {
                a.bound = value
                    .parse()
                    .map_err(|e| format!("--rel-bound {value}: {e}"))?
            }
            "--seed" => a.seed = value.parse().map_err(|e| format!("--seed {value}: {e}"))?,
            other => return Err(format!("unknown option {other}\n\n{USAGE}")),
        }
    }
    let chunk_range = 1..=1_000_000;
    if !chunk_range.contains(&a.chunks) || a.pi0_chunks.is_some_and(|c| !chunk_range.contains(&c)) {
        return Err("--chunks must be in 1..=1000000".into());
    }
    if a.every == 0 || a.frames == 0 || a.cameras == 0 || a.text == 0 {
        return Err("--compare-every, --frames, --cameras and --text must be ≥ 1".into());
    }
    if a.bound.is_nan() || a.bound <= 0.0 {
        return Err("--rel-bound must be > 0".into());
    }
    Ok(a)
}

fn fixture_dir(model: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures/lerobot-0.6.1")
        .join(model)
}

/// `PiModel::load_dir` on the fixture checkpoint; when its `config.json` cannot pin the
/// architecture (the tiny fixtures' SigLIP head split), the case's `arch` section is added, as
/// the crate's own fixture tests do.
fn load(model: &str, device: &Device, dtype: DType) -> Result<(PiModel, Vec<String>), String> {
    let dir = fixture_dir(model);
    let ckpt = dir.join("checkpoint");
    let options = LoadOptions { dtype: Some(dtype) };
    let loaded = match PiModel::load_dir(&ckpt, device, &options) {
        Ok(l) => l,
        Err(first) => {
            eprintln!("[{model}] load_dir: {first}; retrying with case.json's arch section");
            let mut config =
                LeRobotPiConfig::from_file(&ckpt.join("config.json")).map_err(|e| e.to_string())?;
            config.arch = Some(case_arch(&dir).map_err(|e| format!("{first}; {e}"))?);
            PiModel::load(&config, &ckpt.join("model.safetensors"), device, &options)
                .map_err(|e| e.to_string())?
        }
    };
    Ok((loaded.model, loaded.notes))
}

fn case_arch(dir: &Path) -> Result<PiArch, String> {
    let text = std::fs::read_to_string(dir.join("case.json")).map_err(|e| e.to_string())?;
    let case: serde_json::Value = serde_json::from_str(&text).map_err(|e| e.to_string())?;
    serde_json::from_value(case["arch"].clone()).map_err(|e| e.to_string())
}

fn host(x: Tensor<2>) -> Vec<f32> {
    x.cast(DType::F32)
        .into_data()
        .try_to_vec::<f32>()
        .expect("f32")
}

/// `max|a − b| / max|b|`.
fn rel_err(a: &[f32], b: &[f32]) -> f64 {
    let diff = a
        .iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .fold(0.0, f64::max);
    let scale = b.iter().map(|y| (*y as f64).abs()).fold(0.0, f64::max);
    diff / scale.max(f64::MIN_POSITIVE)
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn stats_name(s: NormStatistics) -> &'static str {
    match s {
        NormStatistics::F32 => "f32 stats",
        NormStatistics::ActivationDtype => "bf16 stats",
    }
}

/// Median µs per call of each norm over interleaved rounds (round 0 is the warm-up). Each call
/// reads one element back, which forces the computation and costs every variant the same.
fn time_norms(norms: &[DecoderNorm], x: &Tensor<2>, cond: &Tensor<2>, iters: usize) -> Vec<f64> {
    const ROUNDS: usize = 9;
    let mut per_round = vec![Vec::with_capacity(ROUNDS); norms.len()];
    let mut sink = 0.0f32;
    for round in 0..=ROUNDS {
        for (i, n) in norms.iter().enumerate() {
            let t0 = Instant::now();
            for _ in 0..iters {
                let (y, _) = n.forward(x.clone(), Some(cond)).expect("norm");
                sink += host(y.slice([0..1, 0..1]))[0];
            }
            if round > 0 {
                per_round[i].push(t0.elapsed().as_secs_f64() * 1e6 / iters as f64);
            }
        }
    }
    std::hint::black_box(sink);
    per_round
        .into_iter()
        .map(|mut r| {
            r.sort_by(f64::total_cmp);
            quantile(&r, 0.5)
        })
        .collect()
}

/// µs per call of `norm` with f32 and with bf16 statistics, on bf16 `[rows, width]`
/// activations (N(0, 1) · 3) and a bf16 condition when adaptive.
fn bench_norm(norm: &DecoderNorm, rows: usize, iters: usize, device: &Device) -> [f64; 2] {
    let mut f32s = norm.clone();
    f32s.set_statistics(NormStatistics::F32);
    let mut bf16s = norm.clone();
    bf16s.set_statistics(NormStatistics::ActivationDtype);
    let (width, cond_dim) = match &norm.kind {
        reflex_models::nn::decoder::DecoderNormKind::Rms(n) => (n.d_model(), 1),
        reflex_models::nn::decoder::DecoderNormKind::Adaptive(n) => (n.d_model(), n.cond_dim()),
    };
    let x = noise_tensor(7, [rows, width], 3.0, device);
    let cond = noise_tensor(8, [1, cond_dim], 1.0, device);
    let t = time_norms(&[f32s, bf16s], &x, &cond, iters.max(1));
    [t[0], t[1]]
}

fn noise_tensor(seed: u64, shape: [usize; 2], scale: f32, device: &Device) -> Tensor<2> {
    let v: Vec<f32> = reflex_models::noise::gaussian(seed, shape[0] * shape[1])
        .into_iter()
        .map(|x| x * scale)
        .collect();
    let t: Tensor<2> = Tensor::from_data(TensorData::new(v, shape), (device, DType::F32));
    t.cast(DType::BF16)
}

struct Row {
    model: &'static str,
    stats: NormStatistics,
    /// Expert norm µs per call: f32 stats, bf16 stats.
    expert_us: [f64; 2],
    /// VLM norm µs per call: f32 stats, bf16 stats.
    vlm_us: [f64; 2],
    expert_rows: usize,
    vlm_rows: usize,
    chunks: usize,
    stable: usize,
    nonfinite: usize,
    compared: usize,
    over_bound: usize,
    rel: Vec<f64>,
    bf16_ms: f64,
    f32_ms: f64,
    wall: Duration,
}

fn run(
    name: &'static str,
    stats: NormStatistics,
    chunks: usize,
    args: &Args,
) -> Result<Row, String> {
    let device = Device::flex();
    let (mut bf16, notes) = load(name, &device, DType::BF16)?;
    bf16.set_norm_statistics(stats);
    if bf16.norm_statistics() != Some(stats) {
        return Err(format!("{name}: norm statistics not set to {stats:?}"));
    }
    let (f32m, _) = load(name, &device, DType::F32)?;
    for n in &notes {
        eprintln!("[{name}] loader: {n}");
    }
    eprintln!(
        "[{name}] compute dtypes: {:?} / {:?}",
        bf16.dtype(),
        f32m.dtype()
    );
    if bf16.dtype() != DType::BF16 {
        return Err(format!("{name}: bf16 model computes in {:?}", bf16.dtype()));
    }
    let geometry = StreamingModel::geometry(&bf16);
    let f = StreamConfig::frame_len_for(&bf16, args.cameras, args.text);
    // The norm microbenchmark on the model's shapes: the expert's suffix (PI0 adds the state
    // token) and one frame of the VLM.
    let expert_rows = geometry.chunk + usize::from(geometry.max_state_dim > 0);
    let pg = &bf16.paligemma_with_expert;
    let (expert_us, vlm_us) = if args.bench_iters > 0 {
        let e = bench_norm(
            &pg.gemma_expert.layers[0].input_layernorm,
            expert_rows,
            args.bench_iters,
            &device,
        );
        let v = bench_norm(
            &pg.paligemma.language_model.layers[0].input_layernorm,
            f,
            args.bench_iters,
            &device,
        );
        eprintln!(
            "[{name}] norm µs/call f32 / bf16 stats: expert [{expert_rows} rows] {:.2} / {:.2}, vlm [{f} rows] {:.2} / {:.2}",
            e[0], e[1], v[0], v[1]
        );
        (e, v)
    } else {
        ([f64::NAN; 2], [f64::NAN; 2])
    };
    let config = StreamConfig::new(args.frames, 0, f);
    let p16 = StreamingPolicy::new(Arc::new(bf16), config).map_err(|e| e.to_string())?;
    let p32 = StreamingPolicy::new(Arc::new(f32m), config).map_err(|e| e.to_string())?;
    let state_dim = geometry.max_state_dim;
    let mut state: Option<Vec<f32>> = (state_dim > 0).then(|| vec![0.0; state_dim]);

    let (every, n) = (args.every, args.frames);
    let mut row = Row {
        model: name,
        stats,
        expert_us,
        vlm_us,
        expert_rows,
        vlm_rows: f,
        chunks,
        stable: 0,
        nonfinite: 0,
        compared: 0,
        over_bound: 0,
        rel: Vec::new(),
        bf16_ms: 0.0,
        f32_ms: 0.0,
        wall: Duration::ZERO,
    };
    let mut unstable_seen = false;
    let (mut t16, mut t32) = (Duration::ZERO, Duration::ZERO);
    let start = Instant::now();
    for k in 0..chunks {
        let seed = args.seed.wrapping_mul(1_000_003).wrapping_add(k as u64);
        let inputs = synthetic_frame(&geometry, args.cameras, args.text, seed, &device);
        let state_t = state.as_ref().map(|s| {
            Tensor::<1>::from_data(TensorData::new(s.clone(), [s.len()]), (&device, DType::F32))
        });
        let noise_seed = seed ^ 0x0A5E_0000_0000;
        // The f32 policy needs the frames of a compared chunk's window only (FrameLocal: a
        // frame's K/V depends on its own inputs alone, so its window is then the same).
        let compared = k % every == every - 1 || k + 1 == chunks;
        let next_compared = (k / every * every + every - 1).min(chunks - 1);
        let f32_observes = next_compared < k + n;

        let t = Instant::now();
        p16.observe(Frame::new(inputs.clone(), k as u64))
            .map_err(|e| e.to_string())?;
        let c16 = p16
            .act(state_t.as_ref(), Noise::Seeded(noise_seed))
            .map_err(|e| e.to_string())?;
        let a16 = host(c16.actions);
        t16 += t.elapsed();

        let finite = a16.iter().all(|x| x.is_finite());
        let mut ok = finite;
        if !finite {
            row.nonfinite += 1;
        }
        if f32_observes {
            let t = Instant::now();
            p32.observe(Frame::new(inputs, k as u64))
                .map_err(|e| e.to_string())?;
            t32 += t.elapsed();
        }
        if compared {
            let t = Instant::now();
            let c32 = p32
                .act(state_t.as_ref(), Noise::Seeded(noise_seed))
                .map_err(|e| e.to_string())?;
            let a32 = host(c32.actions);
            t32 += t.elapsed();
            if c32.frames != c16.frames {
                return Err(format!(
                    "chunk {k}: windows differ {:?} vs {:?}",
                    c16.frames, c32.frames
                ));
            }
            row.compared += 1;
            let r = rel_err(&a16, &a32);
            if finite {
                row.rel.push(r);
            }
            if r.is_nan() || r > args.bound {
                row.over_bound += 1;
                ok = false;
            }
        }
        if !ok {
            unstable_seen = true;
        }
        if !unstable_seen {
            row.stable = k + 1;
        }
        if let Some(s) = state.as_mut() {
            // The next chunk's state: this chunk's last action, clamped (bf16 trajectory).
            let last = &a16[(geometry.chunk - 1) * geometry.max_action_dim..];
            for (i, v) in s.iter_mut().enumerate() {
                let a = last.get(i).copied().unwrap_or(0.0);
                *v = if a.is_finite() {
                    a.clamp(-2.0, 2.0)
                } else {
                    0.0
                };
            }
        }
        if (k + 1) % 500 == 0 {
            eprintln!(
                "[{name}, {}] {} chunks, {:.1} s, stable {}, last rel {:.3e}",
                stats_name(stats),
                k + 1,
                start.elapsed().as_secs_f64(),
                row.stable,
                row.rel.last().copied().unwrap_or(f64::NAN)
            );
        }
    }
    row.wall = start.elapsed();
    row.bf16_ms = t16.as_secs_f64() * 1e3 / chunks as f64;
    row.f32_ms = t32.as_secs_f64() * 1e3 / row.compared.max(1) as f64;
    row.rel.sort_by(f64::total_cmp);
    Ok(row)
}

fn main() {
    let args = match parse() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    };
    let total = Instant::now();
    let mut rows = Vec::new();
    for &m in &args.models {
        let chunks = match m {
            "pi0" => args.pi0_chunks.unwrap_or(args.chunks),
            _ => args.chunks,
        };
        for &stats in &args.stats {
            match run(m, stats, chunks, &args) {
                Ok(r) => rows.push(r),
                Err(e) => {
                    eprintln!("{m} ({}): {e}", stats_name(stats));
                    std::process::exit(1);
                }
            }
        }
    }
    println!(
        "N = {} frames, {} cameras, {} text tokens, f32 comparison every {} chunks, rel. bound {}, total wall {:.0} s\n",
        args.frames,
        args.cameras,
        args.text,
        args.every,
        args.bound,
        total.elapsed().as_secs_f64()
    );
    println!(
        "| model (norm statistics) | max stable chunks | NaN/Inf events | compared chunks over bound | rel. err median / p99 / max | bf16 ms per chunk | f32 ms per compared chunk | wall (s) |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for r in &rows {
        let verdict = if r.stable == r.chunks {
            " (no collapse observed)"
        } else {
            ""
        };
        let kind = match (r.model, r.stats) {
            ("pi0", NormStatistics::F32) => "f32 stats: f32 norm only",
            ("pi0", _) => "bf16 stats: plain norm",
            (_, NormStatistics::F32) => "f32 stats, adaptive norms",
            _ => "bf16 stats, adaptive norms",
        };
        println!(
            "| {} ({kind}) | {} of {}{} | {} | {} of {} | {:.2e} / {:.2e} / {:.2e} | {:.2} | {:.2} | {:.0} |",
            r.model,
            r.stable,
            r.chunks,
            verdict,
            r.nonfinite,
            r.over_bound,
            r.compared,
            quantile(&r.rel, 0.5),
            quantile(&r.rel, 0.99),
            r.rel.last().copied().unwrap_or(f64::NAN),
            r.bf16_ms,
            r.f32_ms,
            r.wall.as_secs_f64()
        );
    }
    println!(
        "\nNorm call in isolation (bf16 activations, median of 9 rounds of {} calls), µs per call:\n",
        args.bench_iters
    );
    println!(
        "| model (run) | expert norm rows | expert f32 stats | expert bf16 stats | added by f32 stats | VLM norm rows | VLM f32 stats | VLM bf16 stats | added by f32 stats |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} ({}) | {} | {:.2} | {:.2} | {:+.2} | {} | {:.2} | {:.2} | {:+.2} |",
            r.model,
            stats_name(r.stats),
            r.expert_rows,
            r.expert_us[0],
            r.expert_us[1],
            r.expert_us[0] - r.expert_us[1],
            r.vlm_rows,
            r.vlm_us[0],
            r.vlm_us[1],
            r.vlm_us[0] - r.vlm_us[1]
        );
    }
}
