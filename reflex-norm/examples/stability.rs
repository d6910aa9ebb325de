//! BF16 long-horizon stability study (issue 3, item 6).
//!
//! Streams `--chunks` action chunks through a bf16 action-expert-like stack (norm + GeGLU MLP
//! blocks, no attention) for three norm variants and reports, per variant, how many chunks stay
//! stable, how many NaN/Inf events occur and what each norm call costs.
//!
//! Each chunk starts from fresh N(0, I) noise at t = 1 and takes `--steps` Euler steps of the
//! flow to t = 0 (the models' schedule: `t_k = 1 + k·dt`, `dt = −1/steps`, `x ← x + dt·v`, x in
//! f32 as in LeRobot). The robot state closes the loop across chunks: the next chunk is
//! conditioned on the last action of this one (DESIGN.md §4's future-conditional state),
//! clamped to `±--state-clip` (joint limits), so any error the bf16 stack makes can feed back
//! over the whole stream. That feedback is the only thing carried from chunk to chunk.
//!
//! Variants (the stack is bf16 in all three; only the norms differ):
//! - `bf16-stats`: plain norm with every op in the activation dtype (bf16 square, mean, rsqrt,
//!   gain) — the "plain norm" of the paper's claim;
//! - `f32-norm`: [`RmsNorm`] (statistics and gain in f32, output cast to bf16);
//! - `adarms`: [`AdaRmsNorm`], `x/rms(x) ⊙ (1 + MLP([time_emb(t) ; state]))`, f32 statistics.
//!
//! Conditioning: every variant adds `time_proj(time_emb(t)) + state_proj(state)` to the input
//! tokens; `adarms` additionally modulates every norm with that condition.
//!
//! Collapse criterion: chunk k is *unstable* if its actions contain NaN/Inf, or if their relative
//! error `max|a − a_f32| / max|a_f32|` exceeds `--threshold` (default 0.25), where `a_f32` comes
//! from the same variant with f32 weights and activations, fed the same noise and the same
//! (bf16-run) state. "Max stable chunks" is the number of chunks before the first unstable one.
//!
//! Realistic activation scales: the input projection puts the residual stream at RMS
//! `--act-scale` with `--outliers` channels held at `--outlier` (Gemma-style massive
//! activations), and every block adds an update of comparable size, so the residual stream grows
//! with depth as in the real expert.
//!
//! Run: `cargo run -p reflex-norm --example stability -- --chunks 2000` (the dev profile builds
//! burn with opt-level 3, so release adds nothing but a second burn build)
//! (`--help` lists every option). Prints a markdown table.

use std::time::Instant;

use burn::module::Param;
use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::activation::gelu;
use burn::tensor::{DType, TensorData};
use reflex_norm::{
    AdaRmsNorm, AdaRmsNormConfig, RmsNorm, rms_norm_activation_dtype, timestep_embedding,
};

#[derive(Clone, Copy, Debug, PartialEq)]
enum Variant {
    Bf16Stats,
    F32Norm,
    AdaRms,
}

impl Variant {
    fn name(self) -> &'static str {
        match self {
            Variant::Bf16Stats => "bf16-stats",
            Variant::F32Norm => "f32-norm",
            Variant::AdaRms => "adarms",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        [Variant::Bf16Stats, Variant::F32Norm, Variant::AdaRms]
            .into_iter()
            .find(|v| v.name() == s)
    }
}

#[derive(Debug, Clone)]
struct Args {
    chunks: usize,
    steps: usize,
    horizon: usize,
    action_dim: usize,
    state_dim: usize,
    width: usize,
    mlp: usize,
    layers: usize,
    time_dim: usize,
    ada_hidden: usize,
    act_scale: f32,
    outlier: f32,
    outliers: usize,
    block_gain: f32,
    ada_scale: f32,
    state_clip: f32,
    threshold: f64,
    shadow_every: usize,
    latency_iters: usize,
    report_every: usize,
    seed: u64,
    variants: Vec<Variant>,
}

impl Default for Args {
    fn default() -> Self {
        Self {
            chunks: 2000,
            steps: 10,
            horizon: 50,
            action_dim: 32,
            state_dim: 8,
            width: 128,
            mlp: 256,
            layers: 4,
            time_dim: 64,
            ada_hidden: 64,
            act_scale: 30.0,
            outlier: 600.0,
            outliers: 2,
            block_gain: 1.0,
            ada_scale: 0.3,
            state_clip: 2.0,
            threshold: 0.25,
            shadow_every: 2,
            latency_iters: 2000,
            report_every: 500,
            seed: 0,
            variants: vec![Variant::Bf16Stats, Variant::F32Norm, Variant::AdaRms],
        }
    }
}

const HELP: &str =
    "stability [--chunks N] [--steps N] [--horizon H] [--action-dim A] [--state-dim S]
  [--width D] [--mlp M] [--layers L] [--time-dim T] [--ada-hidden N] [--act-scale X]
  [--outlier X] [--outliers N] [--block-gain X] [--ada-scale X] [--state-clip X]
  [--threshold X] [--shadow-every N] [--latency-iters N] [--report-every N] [--seed N]
  [--variants bf16-stats,f32-norm,adarms]";

fn parse_args() -> Result<Args, String> {
    let mut a = Args::default();
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        if flag == "--help" || flag == "-h" {
            println!("{HELP}");
            std::process::exit(0);
        }
        let value = it.next().ok_or(format!("{flag} needs a value"))?;
        let bad = |e: &dyn std::fmt::Display| format!("{flag} {value}: {e}");
        macro_rules! set {
            ($field:ident) => {
                a.$field = value.parse().map_err(|e| bad(&e))?
            };
        }
        match flag.as_str() {
            "--chunks" => set!(chunks),
            "--steps" => set!(steps),
            "--horizon" => set!(horizon),
            "--action-dim" => set!(action_dim),
            "--state-dim" => set!(state_dim),
            "--width" => set!(width),
            "--mlp" => set!(mlp),
            "--layers" => set!(layers),
            "--time-dim" => set!(time_dim),
            "--ada-hidden" => set!(ada_hidden),
            "--act-scale" => set!(act_scale),
            "--outlier" => set!(outlier),
            "--outliers" => set!(outliers),
            "--block-gain" => set!(block_gain),
            "--ada-scale" => set!(ada_scale),
            "--state-clip" => set!(state_clip),
            "--threshold" => set!(threshold),
            "--shadow-every" => set!(shadow_every),
            "--latency-iters" => set!(latency_iters),
            "--report-every" => set!(report_every),
            "--seed" => set!(seed),
            "--variants" => {
                a.variants = value
                    .split(',')
                    .map(|s| Variant::parse(s).ok_or(format!("unknown variant {s}")))
                    .collect::<Result<_, _>>()?
            }
            _ => return Err(format!("unknown flag {flag}\n{HELP}")),
        }
    }
    if a.chunks == 0 || a.steps == 0 || a.shadow_every == 0 || a.state_dim > a.action_dim {
        return Err("chunks, steps, shadow-every must be > 0 and state-dim <= action-dim".into());
    }
    if a.outliers > a.width {
        return Err("outliers must be <= width".into());
    }
    Ok(a)
}

/// SplitMix64 standard normals (Box–Muller): deterministic, seedable, no extra dependency.
struct Normals(u64);

impl Normals {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    fn take(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n)
            .map(|_| {
                let u1 = self.uniform().max(1e-300);
                let u2 = self.uniform();
                let z = (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos();
                z as f32 * scale
            })
            .collect()
    }
}

/// Host master weights (f32), shared by the bf16 run and its f32 shadow.
struct HostBlock {
    norm_w: Vec<f32>,
    gate: Vec<f32>,
    up: Vec<f32>,
    down: Vec<f32>,
    ada: HostAda,
}

struct HostAda {
    w_in: Vec<f32>,
    b_in: Vec<f32>,
    w_out: Vec<f32>,
    b_out: Vec<f32>,
}

struct HostWeights {
    in_proj: Vec<f32>,
    in_bias: Vec<f32>,
    time_proj: Vec<f32>,
    state_proj: Vec<f32>,
    blocks: Vec<HostBlock>,
    final_norm_w: Vec<f32>,
    final_ada: HostAda,
    out_proj: Vec<f32>,
}

impl HostWeights {
    fn new(a: &Args) -> Self {
        let mut g = Normals(a.seed ^ 0x5EED);
        let (d, m) = (a.width, a.mlp);
        let cond = a.time_dim + a.state_dim;
        let fan = |n: usize| 1.0 / (n as f32).sqrt();
        let ada = |g: &mut Normals| HostAda {
            w_in: g.take(cond * a.ada_hidden, fan(cond)),
            b_in: g.take(a.ada_hidden, 0.1),
            w_out: g.take(a.ada_hidden * d, fan(a.ada_hidden) * a.ada_scale),
            b_out: g.take(d, 0.1 * a.ada_scale),
        };
        let mut in_bias = g.take(d, a.act_scale * 0.1);
        for (k, b) in in_bias.iter_mut().take(a.outliers).enumerate() {
            *b = if k % 2 == 0 { a.outlier } else { -a.outlier };
        }
        let blocks = (0..a.layers)
            .map(|_| HostBlock {
                norm_w: g.take(d, 0.2),
                gate: g.take(d * m, fan(d)),
                up: g.take(d * m, fan(d)),
                down: g.take(m * d, fan(m) * a.act_scale * a.block_gain),
                ada: ada(&mut g),
            })
            .collect();
        Self {
            in_proj: g.take(a.action_dim * d, fan(a.action_dim) * a.act_scale),
            in_bias,
            time_proj: g.take(a.time_dim * d, fan(a.time_dim) * a.act_scale * 0.3),
            state_proj: g.take(a.state_dim * d, fan(a.state_dim.max(1)) * a.act_scale * 0.3),
            blocks,
            final_norm_w: g.take(d, 0.2),
            final_ada: ada(&mut g),
            out_proj: g.take(d * a.action_dim, fan(d)),
        }
    }
}

fn tensor<const R: usize>(v: &[f32], shape: [usize; R], dtype: DType, dev: &Device) -> Tensor<R> {
    Tensor::<R>::from_data(TensorData::new(v.to_vec(), shape), dev).cast(dtype)
}

fn linear(w: &[f32], b: &[f32], d_in: usize, d_out: usize, dtype: DType, dev: &Device) -> Linear {
    Linear {
        weight: Param::from_tensor(tensor(w, [d_in, d_out], dtype, dev)),
        bias: Some(Param::from_tensor(tensor(b, [d_out], dtype, dev))),
    }
}

/// One norm of the stack.
/// The tensor and the AdaRMSNorm are boxed: unboxed they are several times the size of
/// [`RmsNorm`] (a bare tensor more so with the `cuda` feature), which clippy rejects.
enum Norm {
    /// Every op in the activation dtype (the "plain" bf16 norm):
    /// [`reflex_norm::rms_norm_activation_dtype`], the same definition the real-expert rerun uses.
    ActivationDtype { weight: Box<Tensor<1>>, eps: f64 },
    /// This crate's f32-statistics Gemma norm.
    F32(RmsNorm),
    /// The paper's AdaRMSNorm.
    Ada(Box<AdaRmsNorm>),
}

impl Norm {
    fn build(
        variant: Variant,
        w: &[f32],
        ada: &HostAda,
        a: &Args,
        dt: DType,
        dev: &Device,
    ) -> Self {
        let d = a.width;
        match variant {
            Variant::Bf16Stats => Norm::ActivationDtype {
                weight: Box::new(tensor(w, [d], dt, dev)),
                eps: 1e-6,
            },
            Variant::F32Norm => {
                Norm::F32(RmsNorm::from_weight(tensor(w, [d], dt, dev), 1e-6, true).expect("eps"))
            }
            Variant::AdaRms => {
                let cfg = AdaRmsNormConfig::new(d, a.time_dim, a.state_dim, a.ada_hidden);
                let mut n = cfg.init(dev).expect("valid AdaRmsNorm config");
                let cond = a.time_dim + a.state_dim;
                n.mlp_in = linear(&ada.w_in, &ada.b_in, cond, a.ada_hidden, dt, dev);
                n.mlp_out = linear(&ada.w_out, &ada.b_out, a.ada_hidden, d, dt, dev);
                Norm::Ada(Box::new(n))
            }
        }
    }

    fn forward(&self, x: Tensor<2>, c: &Tensor<2>) -> Tensor<2> {
        match self {
            Norm::ActivationDtype { weight, eps } => {
                rms_norm_activation_dtype(x, (**weight).clone(), *eps, true)
            }
            Norm::F32(n) => n.forward(x),
            Norm::Ada(n) => n.forward(x, c.clone()),
        }
    }
}

struct Block {
    norm: Norm,
    gate: Tensor<2>,
    up: Tensor<2>,
    down: Tensor<2>,
}

/// The action-expert-like stack in one dtype.
struct Stack {
    dtype: DType,
    in_proj: Tensor<2>,
    in_bias: Tensor<2>,
    time_proj: Tensor<2>,
    state_proj: Tensor<2>,
    blocks: Vec<Block>,
    final_norm: Norm,
    out_proj: Tensor<2>,
    time_dim: usize,
}

/// Per-forward diagnostics of the residual stream (f32 values of the model-dtype tensors).
#[derive(Default, Clone, Copy)]
struct StreamStats {
    rms: f32,
    max_abs: f32,
}

impl Stack {
    fn new(variant: Variant, hw: &HostWeights, a: &Args, dtype: DType, dev: &Device) -> Self {
        let (d, m) = (a.width, a.mlp);
        let blocks = hw
            .blocks
            .iter()
            .map(|b| Block {
                norm: Norm::build(variant, &b.norm_w, &b.ada, a, dtype, dev),
                gate: tensor(&b.gate, [d, m], dtype, dev),
                up: tensor(&b.up, [d, m], dtype, dev),
                down: tensor(&b.down, [m, d], dtype, dev),
            })
            .collect();
        Self {
            dtype,
            in_proj: tensor(&hw.in_proj, [a.action_dim, d], dtype, dev),
            in_bias: tensor(&hw.in_bias, [1, d], dtype, dev),
            time_proj: tensor(&hw.time_proj, [a.time_dim, d], dtype, dev),
            state_proj: tensor(&hw.state_proj, [a.state_dim, d], dtype, dev),
            blocks,
            final_norm: Norm::build(variant, &hw.final_norm_w, &hw.final_ada, a, dtype, dev),
            out_proj: tensor(&hw.out_proj, [d, a.action_dim], dtype, dev),
            time_dim: a.time_dim,
        }
    }

    /// Velocity `[H, A]` (f32) at `x_t` `[H, A]` (f32), time `t`, state `[1, S]` (f32).
    fn velocity(
        &self,
        x_t: Tensor<2>,
        t: f32,
        state: &Tensor<2>,
        stats: Option<&mut StreamStats>,
    ) -> Tensor<2> {
        let dev = x_t.device();
        let temb = timestep_embedding(&[t], self.time_dim, 4e-3, 4.0, &dev).expect("finite t");
        let c = Tensor::cat(vec![temb.clone(), state.clone()], 1);
        let cond = temb.cast(self.dtype).matmul(self.time_proj.clone())
            + state
                .clone()
                .cast(self.dtype)
                .matmul(self.state_proj.clone());
        let mut h = x_t.cast(self.dtype).matmul(self.in_proj.clone()) + self.in_bias.clone() + cond;
        for b in &self.blocks {
            let n = b.norm.forward(h.clone(), &c);
            let g = gelu(n.clone().matmul(b.gate.clone()));
            let u = n.matmul(b.up.clone());
            h = h + (g * u).matmul(b.down.clone());
        }
        if let Some(s) = stats {
            let v = host(h.clone());
            s.rms = (v.iter().map(|x| x * x).sum::<f32>() / v.len() as f32).sqrt();
            s.max_abs = v.iter().fold(0.0, |m, x| m.max(x.abs()));
        }
        let n = self.final_norm.forward(h, &c);
        n.matmul(self.out_proj.clone()).cast(DType::F32)
    }

    /// One chunk: Euler from `noise` at t = 1 to t = 0.
    fn chunk(&self, noise: Tensor<2>, state: &Tensor<2>, steps: usize) -> Tensor<2> {
        let dt = -1.0 / steps as f64;
        let mut x = noise;
        for k in 0..steps {
            let t = (1.0 + k as f64 * dt) as f32;
            let v = self.velocity(x.clone(), t, state, None);
            x = x + v * (dt as f32);
        }
        x
    }
}

fn host<const R: usize>(t: Tensor<R>) -> Vec<f32> {
    t.cast(DType::F32)
        .into_data()
        .try_to_vec()
        .expect("f32 data")
}

struct Outcome {
    variant: Variant,
    chunks: usize,
    first_unstable: Option<usize>,
    nonfinite: usize,
    over_threshold: usize,
    errs: Vec<f64>,
    chunk_ms: f64,
    norm_us: f64,
    stream: StreamStats,
}

fn run_variant(variant: Variant, hw: &HostWeights, a: &Args, dev: &Device) -> Outcome {
    let bf = Stack::new(variant, hw, a, DType::BF16, dev);
    let f32s = Stack::new(variant, hw, a, DType::F32, dev);
    let (h, ad, sd) = (a.horizon, a.action_dim, a.state_dim);
    let mut noise_gen = Normals(a.seed.wrapping_mul(0x9E37_79B9).wrapping_add(1));
    let mut state = vec![0.0f32; sd];
    let mut out = Outcome {
        variant,
        chunks: a.chunks,
        first_unstable: None,
        nonfinite: 0,
        over_threshold: 0,
        errs: Vec::new(),
        chunk_ms: 0.0,
        norm_us: 0.0,
        stream: StreamStats::default(),
    };
    // Residual-stream scale at t = 1, first chunk (for the report).
    let mut stats = StreamStats::default();
    let s0 = tensor(&state, [1, sd], DType::F32, dev);
    let _ = bf.velocity(
        tensor(&noise_gen.take(h * ad, 1.0), [h, ad], DType::F32, dev),
        1.0,
        &s0,
        Some(&mut stats),
    );
    out.stream = stats;

    let mut bf_time = 0.0f64;
    for k in 0..a.chunks {
        let noise = noise_gen.take(h * ad, 1.0);
        let noise_t = tensor(&noise, [h, ad], DType::F32, dev);
        let state_t = tensor(&state, [1, sd], DType::F32, dev);
        let t0 = Instant::now();
        let actions = host(bf.chunk(noise_t.clone(), &state_t, a.steps));
        bf_time += t0.elapsed().as_secs_f64();
        let finite = actions.iter().all(|v| v.is_finite());
        let mut unstable = !finite;
        if !finite {
            out.nonfinite += 1;
        }
        if finite && k % a.shadow_every == 0 {
            let reference = host(f32s.chunk(noise_t, &state_t, a.steps));
            let num = actions
                .iter()
                .zip(&reference)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            let den = reference.iter().map(|y| y.abs()).fold(0.0f32, f32::max);
            let e = f64::from(num) / f64::from(den).max(1e-30);
            out.errs.push(e);
            if e > a.threshold {
                out.over_threshold += 1;
                unstable = true;
            }
        }
        if unstable && out.first_unstable.is_none() {
            out.first_unstable = Some(k);
        }
        // Close the loop: the next chunk is conditioned on this chunk's last action (clamped to
        // the joint limits); a non-finite action leaves the state as it was.
        if finite {
            let last = &actions[(h - 1) * ad..(h - 1) * ad + sd];
            for (s, v) in state.iter_mut().zip(last) {
                *s = v.clamp(-a.state_clip, a.state_clip);
            }
        }
        if a.report_every > 0 && (k + 1) % a.report_every == 0 {
            let last_err = out.errs.last().copied().unwrap_or(f64::NAN);
            eprintln!(
                "  {:>10} chunk {:>8}/{}: rel err {:.3e}, nan/inf {}, over threshold {}",
                variant.name(),
                k + 1,
                a.chunks,
                last_err,
                out.nonfinite,
                out.over_threshold
            );
        }
    }
    out.chunk_ms = bf_time * 1e3 / a.chunks as f64;
    out
}

/// Mean wall time of one norm call per variant on a bf16 `[H, D]` activation (block 0's norm of
/// each variant's bf16 stack), measured round-robin over `ROUNDS` rounds so that clock and cache
/// effects hit every variant alike; the median round is reported. Each call reads one element
/// back, which forces the computation on any backend and costs every variant the same.
fn norm_latency_us(variants: &[Variant], hw: &HostWeights, a: &Args, dev: &Device) -> Vec<f64> {
    const ROUNDS: usize = 9;
    let stacks: Vec<Stack> = variants
        .iter()
        .map(|&v| Stack::new(v, hw, a, DType::BF16, dev))
        .collect();
    let mut g = Normals(77);
    let x = tensor(
        &g.take(a.horizon * a.width, a.act_scale),
        [a.horizon, a.width],
        DType::BF16,
        dev,
    );
    let temb = timestep_embedding(&[0.5], a.time_dim, 4e-3, 4.0, dev).expect("finite t");
    let c = Tensor::cat(vec![temb, Tensor::zeros([1, a.state_dim], dev)], 1);
    let iters = (a.latency_iters / ROUNDS).max(1);
    let mut per_round = vec![Vec::with_capacity(ROUNDS); stacks.len()];
    let mut sink = 0.0f32;
    for round in 0..=ROUNDS {
        for (i, s) in stacks.iter().enumerate() {
            let norm = &s.blocks[0].norm;
            let t0 = Instant::now();
            for _ in 0..iters {
                sink += host(norm.forward(x.clone(), &c).slice([0..1, 0..1]))[0];
            }
            // Round 0 is the warm-up.
            if round > 0 {
                per_round[i].push(t0.elapsed().as_secs_f64() * 1e6 / iters as f64);
            }
        }
    }
    std::hint::black_box(sink);
    per_round.iter().map(|r| percentile(r, 0.5)).collect()
}

fn percentile(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * p).round() as usize]
}

fn main() {
    let a = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    };
    let dev = Device::flex();
    eprintln!("config: {a:?}");
    let hw = HostWeights::new(&a);
    let t0 = Instant::now();
    let mut outcomes: Vec<Outcome> = a
        .variants
        .iter()
        .map(|&v| run_variant(v, &hw, &a, &dev))
        .collect();
    let latencies = norm_latency_us(&a.variants, &hw, &a, &dev);
    for (o, us) in outcomes.iter_mut().zip(latencies) {
        o.norm_us = us;
    }
    let base = outcomes
        .iter()
        .find(|o| o.variant == Variant::Bf16Stats)
        .map(|o| o.norm_us);

    println!(
        "Stream: {} chunks × {} flow steps, H = {}, action dim {}, state dim {}, width {}, MLP {}, {} blocks (+ final norm), \
         residual scale {} with {} outlier channels at ±{}; device flex (CPU), bf16; collapse = NaN/Inf or rel. error vs the f32 \
         run > {}; f32 shadow every {} chunk(s). Wall time {:.0} s.\n",
        a.chunks,
        a.steps,
        a.horizon,
        a.action_dim,
        a.state_dim,
        a.width,
        a.mlp,
        a.layers,
        a.act_scale,
        a.outliers,
        a.outlier,
        a.threshold,
        a.shadow_every,
        t0.elapsed().as_secs_f64()
    );
    println!(
        "| variant | max stable chunks | NaN/Inf events | chunks over threshold | rel. err median / p99 / max | residual RMS / max abs (t=1) | norm call (µs) | added vs bf16-stats (µs) | ms per chunk |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for o in &outcomes {
        let stable = match o.first_unstable {
            None => format!("{} of {} (no collapse observed)", o.chunks, o.chunks),
            Some(k) => format!("{k} (first unstable chunk {k})"),
        };
        let added = base.map_or("n/a".into(), |b| format!("{:+.1}", o.norm_us - b));
        println!(
            "| {} | {} | {} | {} | {:.2e} / {:.2e} / {:.2e} | {:.0} / {:.0} | {:.1} | {} | {:.2} |",
            o.variant.name(),
            stable,
            o.nonfinite,
            o.over_threshold,
            percentile(&o.errs, 0.5),
            percentile(&o.errs, 0.99),
            percentile(&o.errs, 1.0),
            o.stream.rms,
            o.stream.max_abs,
            o.norm_us,
            added,
            o.chunk_ms
        );
    }
}
