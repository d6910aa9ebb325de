//! `reflex bench`: the paper's tables on the chosen device.
//!
//! 1. **Inference**: Standard / NaiveCache / Reflex fed the same stream (each chunk: a new
//!    frame, then `act` with the same state and noise), after a warm-up: `act` and `observe`
//!    latency p50/p95, frame encodes per chunk, the policy's persistent cache memory, the
//!    process's peak resident memory, and each strategy's MSE against Standard (the oracle).
//! 2. **Responsiveness**: Sync / AsyncNaive / Reflex scheduling at the control rate, on
//!    reflex-sched's simulated clock with the *measured* latency samples of step 1
//!    (`LatencyDist::Empirical`): stall rate, reaction latency, deadline misses.
//! 3. **Sweeps**: act latency against the window size N (Standard vs Reflex), and the
//!    responsiveness against the executed chunk length C.
//!
//! Markdown on stdout, `--json PATH`, `--plot PATH.svg`.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::Arc;

use clap::Args;
use reflex_models::Noise;
use reflex_models::streaming::{
    ActTiming, Frame, Strategy, StreamConfig, StreamingModel, StreamingPolicy,
};
use reflex_sched::{
    LatencyCase, LatencyDist, Metrics, Mode, Percentiles, ResponsivenessConfig, run_responsiveness,
};
use serde::Serialize;

use crate::checkpoint::{AnyModel, Source};
use crate::device::{DeviceArg, DtypeArg};
use crate::error::{CliError, Result};
use crate::plot::{Line, Panel, check_svg_path, write_svg};
use crate::progress::{Progress, Unit};
use crate::sched::synthetic_prompt;
use crate::stream::{Lockstep, Setup, Workload, p50_p95};
use crate::summary::human_bytes;
use crate::{Io, emit, to_json};

/// `reflex bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Checkpoint directory (default: the shipped tiny PI0, `--preset tiny-pi0`).
    pub checkpoint: Option<PathBuf>,
    /// A checkpoint shipped in the binary (tiny-pi0, tiny-pi05, tiny-smolvla).
    #[arg(long, conflicts_with = "checkpoint")]
    pub preset: Option<String>,
    /// No checkpoint: this architecture with seeded random weights, at full size (pi0, pi05,
    /// smolvla: DESIGN.md §7, 2 cameras) or tiny (tiny-pi0, tiny-pi05, tiny-smolvla).
    #[arg(long, value_name = "ARCH", conflicts_with_all = ["checkpoint", "preset"])]
    pub random: Option<String>,
    /// Seed of `--random`'s weights.
    #[arg(long, default_value_t = 0, requires = "random")]
    pub weights_seed: u64,
    /// Run the plain burn ops instead of reflex-kernels' fused CUDA kernels (a fused vs
    /// unfused comparison on the GPU; the CPU always runs the plain ops).
    #[arg(long)]
    pub unfused: bool,
    /// Turn reflex-kernels' tensor-core kernels off: burn's autotuned matmul for every
    /// projection and the FFMA attention kernel (an end-to-end A/B on the GPU; the CPU never
    /// runs them).
    #[arg(long)]
    pub no_tensor_cores: bool,
    /// Run every bf16/f16 projection on reflex-kernels' tensor-core GEMM (by default every one
    /// runs cuBLASLt where libcublasLt and CUPTI load, see `--cublaslt-min-rows`): the GEMM A/B.
    #[arg(long)]
    pub no_cublaslt: bool,
    /// The fewest rows a projection needs to run cuBLASLt (default `CUBLASLT_MIN_ROWS`, 1: every
    /// projection); 65 keeps the expert's 50-51 rows on the tensor-core GEMM, the earlier rule.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub cublaslt_min_rows: Option<u32>,
    /// Resident tensor-core attention CTAs per multiprocessor that the attention's key-split
    /// planner fills one wave of (default: what the kernel's registers allow, 2). An A/B knob
    /// for the planner; the CPU never runs the kernel.
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..=16))]
    pub attn_ctas_per_sm: Option<u16>,
    /// The fewest keys one tensor-core attention key split takes (default 64): fewer fill more
    /// multiprocessors at short contexts (Pi0 N = 1 runs 8 splits on 132 SMs by default), for
    /// more partials to combine. An A/B knob for the planner, like `--attn-ctas-per-sm`.
    #[arg(long, value_parser = clap::value_parser!(u16).range(16..=4096))]
    pub attn_min_keys: Option<u16>,
    /// The tensor-core attention's key-split partials: `f32`, or `16bit` (normalised in the
    /// operand type, half the bytes between the splits and their combine). Default: the library's
    /// (`reflex_kernels::attention_partials_16bit`). An A/B knob.
    #[arg(long, value_enum)]
    pub attn_partials: Option<AttnPartials>,
    /// Accumulate the tensor-core attention's scores in four mma chains instead of two (more
    /// registers, less waiting on each mma). An A/B knob.
    #[arg(long)]
    pub attn_s_chains4: bool,
    /// The tensor-core attention kernel: `single` buffered (Q in shared memory, one K/V slot,
    /// four barriers per tile) or `double` buffered (half of Q in registers, two K/V slots, one
    /// barrier per tile). Default: the library's (`reflex_kernels::attention_double_buffer`). An
    /// A/B knob.
    #[arg(long, value_enum)]
    pub attn_buffering: Option<AttnBuffering>,
    /// The tensor-core attention's combine: each output's key splits spread over `lanes` (up to
    /// 8 adjacent lanes from 16 splits, then a shuffle sum) or walked by a `single` thread.
    /// Default: the library's (`reflex_kernels::attention_combine_lanes`, lanes). An A/B knob.
    #[arg(long, value_enum)]
    pub attn_combine: Option<AttnCombine>,
    /// Each tensor-core attention CTA first asks L2 for its share of its key split's K and V
    /// (`on`) or not (`off`). Default: the library's (`reflex_kernels::attention_kv_prefetch`,
    /// off). An A/B knob.
    #[arg(long, value_enum)]
    pub attn_kv_prefetch: Option<OnOff>,
    /// The tensor-core attention loads each tile's mask bytes during the tile before (`on`) or
    /// at the tile's start (`off`). Default: the library's
    /// (`reflex_kernels::attention_mask_lookahead`, on). An A/B knob.
    #[arg(long, value_enum)]
    pub attn_mask_lookahead: Option<OnOff>,
    /// The double-buffered attention issues each next tile's K/V copies before the tile's
    /// scores (`on`) or after them (`off`). Default: the library's
    /// (`reflex_kernels::attention_kv_early`, off). An A/B knob.
    #[arg(long, value_enum)]
    pub attn_kv_early: Option<OnOff>,
    /// The double-buffered attention runs each row block as two CTAs, each with every score but
    /// half of V's columns (`on`), or as one (`off`). Default: the library's
    /// (`reflex_kernels::attention_head_split`, off; not yet measured). An A/B knob; pair it
    /// with `--attn-ctas-per-sm 3` (its 160 registers leave room for three CTAs per SM).
    #[arg(long, value_enum)]
    pub attn_head_split: Option<OnOff>,
    /// The tensor-core GEMM's A/B knobs.
    #[command(flatten)]
    pub gemm_args: crate::kernel_args::GemmArgs,
    /// Run every chunk's loop op by op instead of replaying it as a recorded CUDA graph (the
    /// graph is the default on `cuda`; the CPU never records).
    #[arg(long)]
    pub no_capture: bool,
    /// Run every frame encode (`observe`) op by op instead of replaying it as a recorded CUDA
    /// graph (`StreamConfig::capture_observe`, the default on `cuda` unless `--no-capture`:
    /// 1.39× faster observe on an H100, for ~2 GB of device memory that the recording keeps;
    /// `bench/gpu/RESULTS.md`). The CPU never records.
    #[arg(long)]
    pub no_capture_observe: bool,
    /// Write SmolVLA's head rows (the state token) before the loop, outside its recorded graph,
    /// as before 2026-12-22 (`StreamConfig::head_in_loop` off; the default records them with
    /// the loop). Same bits. An A/B knob; Pi0 and Pi0.5 have no head rows.
    #[arg(long)]
    pub head_outside_loop: bool,
    /// After the measured chunks, run one more Reflex chunk (a new frame's `observe`, then
    /// `act` and the read-back) inside a CUDA profiler range, for a profiler started with
    /// `--profile-from-start off` (e.g. `ncu`); the report does not include it. Needs `cuda`.
    #[arg(long)]
    pub profile_chunk: bool,
    /// Where to run.
    #[arg(long, value_enum, default_value_t = DeviceArg::Cpu)]
    pub device: DeviceArg,
    /// Compute dtype (default: the stored dtype of the weights, f32 where the device lacks it).
    #[arg(long, value_enum)]
    pub dtype: Option<DtypeArg>,
    /// Measured chunks per strategy (after the warm-up).
    #[arg(long, default_value_t = 1000)]
    pub chunks: usize,
    /// Warm-up chunks per strategy, not measured.
    #[arg(long, default_value_t = 10)]
    pub warmup: usize,
    /// Window size N of the inference table.
    #[arg(long, default_value_t = 4)]
    pub window: usize,
    /// Window sizes of the N sweep.
    #[arg(long, value_delimiter = ',', default_values_t = [1usize, 2, 4, 8])]
    pub windows: Vec<usize>,
    /// Measured chunks per point of the N sweep.
    #[arg(long, default_value_t = 20)]
    pub sweep_chunks: usize,
    /// Executed chunk lengths C of the chunk-size sweep (simulated scheduling).
    #[arg(long, value_delimiter = ',', default_values_t = [5usize, 10, 25, 50])]
    pub chunk_sizes: Vec<usize>,
    /// Control rate, Hz.
    #[arg(long, default_value_t = 50.0)]
    pub hz: f64,
    /// Simulated seconds per scheduling cell.
    #[arg(long, default_value_t = 60.0)]
    pub sim_seconds: f64,
    /// Prompt tokens per frame (a fixed synthetic prompt).
    #[arg(long, default_value_t = 10)]
    pub text_tokens: usize,
    /// Seed of the simulated scheduling (latency resampling, target path).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write the report as JSON to this file.
    #[arg(long, value_name = "PATH")]
    pub json: Option<PathBuf>,
    /// Also draw the sweeps into this SVG file.
    #[arg(long, value_name = "PATH.svg")]
    pub plot: Option<PathBuf>,
}

/// One row of the inference table.
#[derive(Debug, Clone, Serialize)]
pub struct InferenceRow {
    /// The strategy.
    pub strategy: Strategy,
    /// `act` latency, ms.
    pub act_ms: Option<Percentiles>,
    /// `observe` latency, ms.
    pub observe_ms: Option<Percentiles>,
    /// A whole chunk: the new frame's `observe`, `act` and the actions read back to the host,
    /// ms (what a robot waits for when nothing overlaps).
    pub chunk_ms: Option<Percentiles>,
    /// Where `act`'s time goes (means over the measured chunks).
    pub act_stages_ms: StageMs,
    /// VLM frame encodes per chunk.
    pub encodes_per_chunk: f64,
    /// Chunks whose loop ran as a replay of a recorded graph (warm-up included).
    pub loop_replays: u64,
    /// Whether the recorded loop is a device graph (`None`: nothing recorded).
    pub loop_graph: Option<bool>,
    /// Frames whose encode ran as a replay of a recorded graph (warm-up included).
    pub encode_replays: u64,
    /// Whether the recorded frame encode is a device graph (`None`: nothing recorded).
    pub encode_graph: Option<bool>,
    /// The policy's persistent buffers (ring, pinned prefix, merged buffer, raw frames).
    pub cache_bytes: usize,
    /// Mean squared error of every action value against Standard's.
    pub mse_vs_oracle: f64,
    /// Largest |difference| against Standard's.
    pub max_abs_vs_oracle: f64,
    /// FNV-1a of the last chunk's action bits (hex): compares two runs of one seed, e.g. an
    /// A/B's two forms, which must give the same bits.
    pub last_actions_fnv: String,
}

/// The mean split of an `act` call, ms (each stage waited for on the device).
#[derive(Debug, Clone, Serialize)]
pub struct StageMs {
    /// Frame encodes inside `act` (Standard's window re-encode).
    pub prefill: f64,
    /// The merge of pinned prefix and window into the merged buffer.
    pub merge: f64,
    /// Per-chunk timestep-independent work.
    pub prepare: f64,
    /// The Euler loop.
    pub denoise: f64,
}

impl From<ActTiming> for StageMs {
    fn from(t: ActTiming) -> Self {
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        Self {
            prefill: ms(t.prefill),
            merge: ms(t.merge),
            prepare: ms(t.prepare),
            denoise: ms(t.denoise),
        }
    }
}

/// One point of the window sweep.
#[derive(Debug, Clone, Serialize)]
pub struct WindowPoint {
    /// N.
    pub window: usize,
    /// Standard's `act` latency, ms.
    pub standard_ms: Option<Percentiles>,
    /// Reflex's `act` latency, ms.
    pub reflex_ms: Option<Percentiles>,
    /// Reflex's cache bytes.
    pub cache_bytes: usize,
    /// Device bytes in live allocations (weights, cache, recorded graphs, buffers kept between
    /// chunks), the largest value read right after each measured `act`: Standard, then Reflex,
    /// each policy alone on the device. `None` where the backend has no pool report (CPU).
    pub device_in_use_bytes: [Option<u64>; 2],
}

/// One cell of the chunk-size sweep.
#[derive(Debug, Clone, Serialize)]
pub struct ChunkPoint {
    /// C.
    pub chunk_len: usize,
    /// Scheduling mode.
    pub mode: Mode,
    /// The simulated run.
    pub metrics: Metrics,
}

/// The whole bench.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    /// Checkpoint, model, device, dtype, N of the inference table, F, H.
    #[serde(flatten)]
    pub workload: Workload,
    /// Measured chunks per strategy.
    pub chunks: usize,
    /// Warm-up chunks.
    pub warmup: usize,
    /// Peak resident memory of the process (Linux `VmHWM`), if known.
    pub peak_rss_bytes: Option<u64>,
    /// Bytes the device's allocator holds after the run (`bytes_reserved`), on devices that
    /// report it (CUDA): weights, caches and the pages kept for reuse, close to the run's
    /// high-water mark (the pools keep pages; exact only if nothing was released).
    pub device_reserved_bytes: Option<u64>,
    /// The inference table, one row per strategy (Standard first: the oracle).
    pub inference: Vec<InferenceRow>,
    /// Simulated scheduling with the measured latencies.
    pub responsiveness: Vec<(String, Mode, Metrics)>,
    /// The N sweep.
    pub window_sweep: Vec<WindowPoint>,
    /// The C sweep (Reflex inference latency).
    pub chunk_sweep: Vec<ChunkPoint>,
    /// Control rate, Hz.
    pub hz: f64,
    /// Simulated seconds per scheduling cell.
    pub sim_seconds: f64,
    /// Whether reflex-kernels' tensor-core kernels could run: on `cuda` with fused kernels and
    /// without `--no-tensor-cores` (they also need bf16/f16).
    pub tensor_cores: bool,
    /// Which library ran the projections: cuBLASLt (from `CUBLASLT_MIN_ROWS` rows), or `tensor-core` with the reason
    /// cuBLASLt did not run (`off` when switched off, `untried` when no projection asked).
    pub gemm: String,
    /// The attention planner's resident CTAs per multiprocessor (`--attn-ctas-per-sm`).
    pub attn_ctas_per_sm: usize,
    /// The attention planner's fewest keys per split (`--attn-min-keys`).
    pub attn_min_keys: usize,
    /// Whether the attention's split partials were 16-bit (`--attn-partials`).
    pub attn_partials_16bit: bool,
    /// Whether the attention's scores ran in four mma chains (`--attn-s-chains4`).
    pub attn_s_chains4: bool,
    /// Whether the attention ran double-buffered (`--attn-buffering`).
    pub attn_double_buffer: bool,
    /// Whether the attention's combine spread splits over lanes (`--attn-combine`).
    pub attn_combine_lanes: bool,
    /// Whether the attention prefetched its split's K and V into L2 (`--attn-kv-prefetch`).
    pub attn_kv_prefetch: bool,
    /// Whether the attention loaded its mask a tile ahead (`--attn-mask-lookahead`).
    pub attn_mask_lookahead: bool,
    /// Whether the attention issued its next tile's copies before the scores (`--attn-kv-early`).
    pub attn_kv_early: bool,
    /// Whether the attention split V's columns over two CTAs per row block (`--attn-head-split`).
    pub attn_head_split: bool,
    /// Whether the head rows of `D` were written inside the loop's work (`--head-outside-loop`
    /// off).
    pub head_in_loop: bool,
    /// Whether the GEMM's splits summed in a cluster (`--gemm-reduce`).
    pub gemm_cluster_reduce: bool,
    /// Whether the gate/up GEMM fused the GLU (`--gemm-glu`).
    pub gemm_glu: bool,
    /// The GEMM planner's CTAs per multiprocessor (`--gemm-ctas-per-sm`).
    pub gemm_ctas_per_sm: usize,
    /// Whether the expert's MLP ran as one fused launch where it fits (`--fused-mlp`).
    pub fused_mlp: bool,
    /// The fused MLP's CTAs per multiprocessor (`--mlp-ctas-per-sm`).
    pub mlp_ctas_per_sm: usize,
    /// How the fused MLP's units asked L2 for their weights (`--mlp-prefetch`: `Off`, `Bulk`,
    /// `Lines`).
    pub mlp_prefetch: String,
    /// What the loop warmed in L2 after each QKV projection (`--l2-prefetch`): `Off`,
    /// `Attention`, `Layer` or `LayerKv`.
    pub l2_prefetch: String,
}

/// `--attn-partials`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AttnPartials {
    /// f32 accumulators, max and sum.
    F32,
    /// Each split's output normalised in bf16/f16, then f32 max and sum.
    #[value(name = "16bit")]
    Bits16,
}

/// `--attn-buffering`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AttnBuffering {
    /// `reflex_attn_tc`: Q in shared memory, one K/V slot.
    Single,
    /// `reflex_attn_tc_db`: half of Q in registers, two K/V slots.
    Double,
}

/// `--attn-combine`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AttnCombine {
    /// One thread per output walks every split.
    Single,
    /// Up to 8 adjacent lanes per output, each summing every lanes-th split.
    Lanes,
}

/// `--attn-kv-prefetch`, `--attn-mask-lookahead`, `--attn-kv-early`, `--attn-head-split`,
/// `--fused-mlp`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OnOff {
    /// Switched on.
    On,
    /// Switched off.
    Off,
}

/// Runs the command.
///
/// # Errors
/// Bad flags (2), checkpoint problems (3), runtime failures (1).
pub fn run(args: &BenchArgs, io: &mut Io<'_>) -> Result<()> {
    if args.chunks == 0 || args.sweep_chunks == 0 {
        return Err(CliError::bad("--chunks / --sweep-chunks", "must be >= 1"));
    }
    if args.window == 0 || args.windows.is_empty() || args.windows.contains(&0) {
        return Err(CliError::bad(
            "--window / --windows",
            "window sizes must be >= 1",
        ));
    }
    if args.chunk_sizes.is_empty() || args.chunk_sizes.contains(&0) {
        return Err(CliError::bad("--chunk-sizes", "chunk lengths must be >= 1"));
    }
    let positive = |x: f64| x.is_finite() && x > 0.0;
    // A simulated length no `Duration` holds is refused here, not after the inference runs.
    let representable = std::time::Duration::try_from_secs_f64(args.sim_seconds).is_ok();
    if !positive(args.hz) || !positive(args.sim_seconds) || !representable {
        return Err(CliError::bad(
            "--hz / --sim-seconds",
            "must be finite and > 0",
        ));
    }
    if let Some(p) = &args.plot {
        check_svg_path(p)?;
    }
    if args.profile_chunk && args.device != DeviceArg::Cuda {
        return Err(CliError::bad(
            "--profile-chunk",
            "profiles a CUDA device: needs --device cuda",
        ));
    }
    let device = args.device.device()?;
    // Before loading: fused weights are packed at load.
    reflex_kernels::set_fused(!args.unfused);
    reflex_kernels::set_tensor_cores(!args.no_tensor_cores);
    reflex_kernels::set_cublaslt(!args.no_cublaslt);
    if let Some(n) = args.cublaslt_min_rows {
        reflex_kernels::set_cublaslt_min_rows(n as usize);
    }
    if let Some(n) = args.attn_ctas_per_sm {
        reflex_kernels::set_attention_ctas_per_sm(n.into());
    }
    if let Some(n) = args.attn_min_keys {
        reflex_kernels::set_attention_min_keys(n.into());
    }
    if let Some(p) = args.attn_partials {
        reflex_kernels::set_attention_partials_16bit(p == AttnPartials::Bits16);
    }
    // Set only when asked: the switches are process-wide (the default stays the library's).
    if args.attn_s_chains4 {
        reflex_kernels::set_attention_s_chains4(true);
    }
    if let Some(b) = args.attn_buffering {
        reflex_kernels::set_attention_double_buffer(b == AttnBuffering::Double);
    }
    if let Some(c) = args.attn_combine {
        reflex_kernels::set_attention_combine_lanes(c == AttnCombine::Lanes);
    }
    if let Some(p) = args.attn_kv_prefetch {
        reflex_kernels::set_attention_kv_prefetch(p == OnOff::On);
    }
    if let Some(p) = args.attn_mask_lookahead {
        reflex_kernels::set_attention_mask_lookahead(p == OnOff::On);
    }
    if let Some(p) = args.attn_kv_early {
        reflex_kernels::set_attention_kv_early(p == OnOff::On);
    }
    if let Some(p) = args.attn_head_split {
        reflex_kernels::set_attention_head_split(p == OnOff::On);
    }
    args.gemm_args.apply();
    let (setup, model) = match &args.random {
        Some(name) => Setup::random(name, args.weights_seed, &device, args.dtype)?,
        None => {
            let source = Source::resolve(
                args.checkpoint.as_deref(),
                args.preset.as_deref(),
                Some("tiny-pi0"),
            )?;
            Setup::load(&source, &device, args.dtype)?
        }
    };
    io.note(format!("reflex bench: {}", setup.label));
    let report = match model {
        AnyModel::Pi(m) => go(Arc::new(m), &setup, args, io)?,
        AnyModel::SmolVla(m) => go(Arc::new(m), &setup, args, io)?,
    };
    emit(io.out, &markdown(&report))?;
    if let Some(path) = &args.json {
        std::fs::write(path, to_json(&report)?)
            .map_err(|e| CliError::io("cannot write", path, e))?;
        io.note(format!("wrote {}", path.display()));
    }
    if let Some(path) = &args.plot {
        write_svg(
            path,
            &format!(
                "reflex bench: {} on {}",
                report.workload.model, report.workload.device
            ),
            &panels(&report),
        )?;
        io.note(format!("wrote {}", path.display()));
    }
    Ok(())
}

fn go<M: StreamingModel + 'static>(
    model: Arc<M>,
    s: &Setup,
    args: &BenchArgs,
    io: &mut Io<'_>,
) -> Result<BenchReport> {
    let tokens = synthetic_prompt(args.text_tokens, s.vocab);
    let frame_len = model.frame_len(s.cameras, tokens.len());
    let capture = args.device == DeviceArg::Cuda && !args.no_capture;
    let config = StreamConfig::new(args.window, 0, frame_len)
        .with_capture_loop(capture)
        .with_capture_observe(capture && !args.no_capture_observe)
        .with_head_in_loop(!args.head_outside_loop);
    let chunk_size = model.geometry().chunk;

    // 1. Inference, the three strategies in lockstep on one stream (Standard is the oracle).
    let mut lock = Lockstep::new(&model, config, &Strategy::ALL)?;
    let reflex = Strategy::ALL.len() - 1;
    let total = args.warmup + args.chunks;
    let mut progress = Progress::new(io, "inference", total as u64, Unit::Count);
    let camera = s.camera();
    let device = model.device().clone();
    // Chunk k's frame (at 50 Hz camera time), state and noise.
    let chunk_inputs = |k: usize| {
        (
            camera.frame(0.02 * k as f64, &tokens, &device),
            s.state(model.as_ref(), k),
            Noise::Seeded(k as u64),
        )
    };
    for k in 0..total {
        let (inputs, state, noise) = chunk_inputs(k);
        lock.step(&inputs, k as u64, state.as_ref(), &noise, k >= args.warmup)?;
        let last = lock.act_ms(reflex).last().copied().unwrap_or(0.0);
        progress.set(io, k as u64 + 1, &format!("Reflex act {last:.2} ms"));
    }
    progress.finish(io, "");
    let inference: Vec<InferenceRow> = lock
        .policies
        .iter()
        .enumerate()
        .map(|(i, p)| InferenceRow {
            strategy: p.strategy(),
            act_ms: lock.act_percentiles(i),
            observe_ms: lock.observe_percentiles(i),
            chunk_ms: lock.chunk_percentiles(i),
            act_stages_ms: lock.act_stages(i).into(),
            encodes_per_chunk: lock.encodes_per_chunk(i),
            loop_replays: p.stats().loop_replays,
            loop_graph: p.loop_graph(),
            encode_replays: p.stats().encode_replays,
            encode_graph: p.encode_graph(),
            cache_bytes: p.memory_report().total_bytes,
            mse_vs_oracle: lock.mse(i),
            max_abs_vs_oracle: lock.max_abs_diff(i),
            last_actions_fnv: lock.last_actions_fnv(i),
        })
        .collect();
    if args.profile_chunk {
        // After the rows: this chunk is not in the report.
        let (inputs, state, noise) = chunk_inputs(total);
        lock.profiled_step(reflex, &inputs, total as u64, state.as_ref(), &noise)?;
        io.note("profiled one Reflex chunk (observe + act) inside a CUDA profiler range");
    }
    let reflex_case = measured("Reflex act, measured", lock.act_ms(reflex));
    let standard_case = measured("Standard act, measured", lock.act_ms(0));
    drop(lock);

    // 2. Responsiveness on the simulated clock, with the measured samples.
    let responsiveness_cfg = |chunk_len: usize, latencies: Vec<LatencyCase>| ResponsivenessConfig {
        control_hz: args.hz,
        chunk_len,
        action_dim: s.action_dim,
        duration_s: args.sim_seconds,
        seed: args.seed,
        modes: Mode::ALL.to_vec(),
        latencies,
        ..ResponsivenessConfig::default()
    };
    let r = run_responsiveness(&responsiveness_cfg(
        responsiveness_chunk_len(chunk_size),
        vec![standard_case, reflex_case.clone()],
    ))?;
    let responsiveness = r
        .rows
        .into_iter()
        .map(|row| (row.latency, row.mode, row.metrics))
        .collect();

    // 3a. Window sweep.
    let mut window_sweep = Vec::new();
    let mut progress = Progress::new(io, "N sweep", args.windows.len() as u64, Unit::Count);
    for (wi, &n) in args.windows.iter().enumerate() {
        let cfg = StreamConfig::new(n, 0, frame_len)
            .with_capture_loop(capture)
            .with_capture_observe(capture && !args.no_capture_observe)
            .with_head_in_loop(!args.head_outside_loop);
        let mut lat = [Vec::new(), Vec::new()];
        let mut in_use: [Option<u64>; 2] = [None, None];
        let mut cache_bytes = 0;
        for (i, st) in [Strategy::Standard, Strategy::Reflex]
            .into_iter()
            .enumerate()
        {
            let c = cfg.with_strategy(st).with_timed_stages(true);
            let p = StreamingPolicy::new(Arc::clone(&model), c)?;
            // Fill the window first so every measured chunk sees N frames.
            let warm = n + 2;
            for k in 0..warm + args.sweep_chunks {
                p.observe(Frame::new(
                    camera.frame(0.02 * k as f64, &tokens, &device),
                    k as u64,
                ))?;
                let chunk = p.act(s.state(model.as_ref(), k).as_ref(), Noise::Seeded(k as u64))?;
                if k >= warm {
                    lat[i].push(chunk.timing.total.as_secs_f64() * 1e3);
                    // Timed stages end in a device sync: what is live now is what stays.
                    if let Some(u) = device.memory_pool_usage() {
                        in_use[i] = Some(in_use[i].unwrap_or(0).max(u.bytes_in_use));
                    }
                }
            }
            cache_bytes = p.memory_report().total_bytes;
        }
        window_sweep.push(WindowPoint {
            window: n,
            standard_ms: Percentiles::from_samples(&lat[0]),
            reflex_ms: Percentiles::from_samples(&lat[1]),
            cache_bytes,
            device_in_use_bytes: in_use,
        });
        progress.set(io, wi as u64 + 1, &format!("N = {n}"));
    }
    progress.finish(io, "");

    // 3b. Chunk-size sweep (scheduling only: the simulated policy plans any C).
    let mut chunk_sweep = Vec::new();
    for &c in &args.chunk_sizes {
        let r = run_responsiveness(&responsiveness_cfg(c, vec![reflex_case.clone()]))?;
        chunk_sweep.extend(r.rows.into_iter().map(|row| ChunkPoint {
            chunk_len: c,
            mode: row.mode,
            metrics: row.metrics,
        }));
    }

    Ok(BenchReport {
        workload: s.workload(model.as_ref(), args.device, args.window, frame_len),
        chunks: args.chunks,
        warmup: args.warmup,
        peak_rss_bytes: peak_rss(),
        device_reserved_bytes: model.device().memory_pool_usage().map(|u| u.bytes_reserved),
        inference,
        responsiveness,
        window_sweep,
        chunk_sweep,
        hz: args.hz,
        sim_seconds: args.sim_seconds,
        tensor_cores: args.device == DeviceArg::Cuda && !args.unfused && !args.no_tensor_cores,
        gemm: crate::stream::gemm_library(),
        attn_ctas_per_sm: reflex_kernels::attention_ctas_per_sm(),
        attn_min_keys: reflex_kernels::attention_min_keys(),
        attn_partials_16bit: reflex_kernels::attention_partials_16bit(),
        attn_s_chains4: reflex_kernels::attention_s_chains4(),
        attn_double_buffer: reflex_kernels::attention_double_buffer(),
        attn_combine_lanes: reflex_kernels::attention_combine_lanes(),
        attn_kv_prefetch: reflex_kernels::attention_kv_prefetch(),
        attn_mask_lookahead: reflex_kernels::attention_mask_lookahead(),
        attn_kv_early: reflex_kernels::attention_kv_early(),
        attn_head_split: reflex_kernels::attention_head_split(),
        head_in_loop: !args.head_outside_loop,
        gemm_cluster_reduce: reflex_kernels::gemm_cluster_reduce(),
        gemm_glu: reflex_kernels::gemm_glu(),
        gemm_ctas_per_sm: reflex_kernels::gemm_ctas_per_sm(),
        fused_mlp: reflex_kernels::fused_mlp(),
        mlp_ctas_per_sm: reflex_kernels::mlp_ctas_per_sm(),
        mlp_prefetch: format!("{:?}", reflex_kernels::mlp_prefetch()),
        l2_prefetch: format!("{:?}", reflex_kernels::l2_prefetch()),
    })
}

/// A latency case resampling the measured `samples_ms`.
fn measured(label: &str, samples_ms: &[f64]) -> LatencyCase {
    LatencyCase::new(
        label,
        LatencyDist::Empirical {
            samples_ms: samples_ms.to_vec(),
        },
    )
}

/// C of the responsiveness table: the model's chunk H, at most 50 (the paper's C).
fn responsiveness_chunk_len(chunk_size: usize) -> usize {
    chunk_size.clamp(1, 50)
}

/// The process's peak resident set (`VmHWM` of `/proc/self/status`), where the OS tells.
fn peak_rss() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// How the row's loops and frame encodes ran: op by op, or replays of a recorded graph (how
/// many).
fn loop_label(row: &InferenceRow) -> String {
    let ran = |graph: Option<bool>, n: u64| match graph {
        None => "op by op".to_string(),
        Some(true) => format!("CUDA graph, {n} replays"),
        Some(false) => format!("recorded, {n} re-runs"),
    };
    let encode = match (row.strategy.encodes_on_observe(), row.encode_graph) {
        (false, _) => String::new(),
        (true, g) => format!("; encode {}", ran(g, row.encode_replays)),
    };
    format!("{}{encode}", ran(row.loop_graph, row.loop_replays))
}

fn p50(p: &Option<Percentiles>) -> f64 {
    p.as_ref().map_or(f64::NAN, |p| p.p50)
}

/// The report as markdown.
pub fn markdown(r: &BenchReport) -> String {
    let mut t = String::new();
    let w = &r.workload;
    let _ = writeln!(
        t,
        "# reflex bench: {} ({}, {} {}, {})\n",
        w.checkpoint, w.model, w.device, w.dtype, w.kernels
    );
    if let Some(c) = &w.caveat {
        let _ = writeln!(t, "_{c}._\n");
    }
    let _ = writeln!(
        t,
        "## Inference (N = {}, F = {} tokens, H = {}; {} chunks after {} warm-up, same frames, state and noise for every strategy)\n",
        w.window, w.frame_tokens, w.chunk_size, r.chunks, r.warmup
    );
    let _ = writeln!(
        t,
        "| strategy | chunk p50 / p95 (ms) | act p50 / p95 (ms) | act split: prefill / merge / prepare / denoise (mean ms) | observe p50 / p95 (ms) | frame encodes / chunk | cache memory | MSE vs oracle | max abs vs oracle | loop |"
    );
    let _ = writeln!(t, "|---|---|---|---|---|---|---|---|---|---|");
    for row in &r.inference {
        let st = &row.act_stages_ms;
        let _ = writeln!(
            t,
            "| {:?} | {} | {} | {:.2} / {:.2} / {:.2} / {:.2} | {} | {:.2} | {} | {:.3e} | {:.3e} | {} |",
            row.strategy,
            p50_p95(&row.chunk_ms),
            p50_p95(&row.act_ms),
            st.prefill,
            st.merge,
            st.prepare,
            st.denoise,
            p50_p95(&row.observe_ms),
            row.encodes_per_chunk,
            human_bytes(row.cache_bytes as u64),
            row.mse_vs_oracle,
            row.max_abs_vs_oracle,
            loop_label(row)
        );
    }
    let _ = writeln!(
        t,
        "\nOracle = Standard. Cache memory: the policy's persistent buffers (ring, pinned prefix, merged buffer, stored raw frames). Peak resident memory of the whole process: {}.\n",
        r.peak_rss_bytes.map_or("unknown".into(), human_bytes)
    );
    if let Some(b) = r.device_reserved_bytes {
        let _ = writeln!(
            t,
            "Device memory held by the allocator after the run (weights, caches, pages kept for reuse): {}.\n",
            human_bytes(b)
        );
    }
    let _ = writeln!(
        t,
        "## Responsiveness at {} Hz (C = {}; simulated clock, {} s per cell, inference latency resampled from the measured act samples above)\n",
        r.hz,
        responsiveness_chunk_len(w.chunk_size),
        r.sim_seconds
    );
    sched_table(
        &mut t,
        r.responsiveness.iter().map(|(l, m, x)| (l.as_str(), *m, x)),
    );
    let _ = writeln!(t, "\n## Window sweep (act latency, p50 / p95 ms)\n");
    let _ = writeln!(
        t,
        "| N | Standard | Reflex | Standard / Reflex | Reflex cache memory | device in use, Standard / Reflex |"
    );
    let _ = writeln!(t, "|---|---|---|---|---|---|");
    let bytes = |b: Option<u64>| b.map_or_else(|| "–".to_string(), human_bytes);
    for w in &r.window_sweep {
        let [st, rx] = w.device_in_use_bytes;
        let _ = writeln!(
            t,
            "| {} | {} | {} | {:.2}× | {} | {} / {} |",
            w.window,
            p50_p95(&w.standard_ms),
            p50_p95(&w.reflex_ms),
            p50(&w.standard_ms) / p50(&w.reflex_ms),
            human_bytes(w.cache_bytes as u64),
            bytes(st),
            bytes(rx)
        );
    }
    let _ = writeln!(
        t,
        "\n## Chunk-size sweep (executed chunk length C; Reflex act latency, simulated clock)\n"
    );
    let labels: Vec<String> = r
        .chunk_sweep
        .iter()
        .map(|c| format!("C = {}", c.chunk_len))
        .collect();
    sched_table(
        &mut t,
        r.chunk_sweep
            .iter()
            .zip(&labels)
            .map(|(c, l)| (l.as_str(), c.mode, &c.metrics)),
    );
    t
}

fn sched_table<'a>(t: &mut String, rows: impl Iterator<Item = (&'a str, Mode, &'a Metrics)>) {
    let _ = writeln!(
        t,
        "| case | mode | stall % | stall events | reaction p50 / p95 (ms) | inference p50 / p95 (ms) | deadline misses / chunks |"
    );
    let _ = writeln!(t, "|---|---|---|---|---|---|---|");
    for (label, mode, m) in rows {
        let _ = writeln!(
            t,
            "| {label} | {mode} | {:.2} | {} | {} | {} | {} / {} |",
            100.0 * m.stall_rate,
            m.stall_events,
            p50_p95(&m.reaction_latency_ms),
            p50_p95(&m.inference_latency_ms),
            m.deadline_misses,
            m.chunks_completed
        );
    }
}

fn panels(r: &BenchReport) -> Vec<Panel> {
    let line = |label: &str, f: &dyn Fn(&WindowPoint) -> f64| Line {
        label: label.to_string(),
        points: r
            .window_sweep
            .iter()
            .map(|w| (w.window as f64, f(w)))
            .collect(),
    };
    let latency = Panel {
        title: "act latency vs window size".into(),
        x: "window N (frames)".into(),
        y: "act p50 (ms)".into(),
        lines: vec![
            line("Standard", &|w| p50(&w.standard_ms)),
            line("Reflex", &|w| p50(&w.reflex_ms)),
        ],
    };
    let stalls = Panel {
        title: "stall rate vs executed chunk length".into(),
        x: "C (actions per chunk)".into(),
        y: "stall rate (%)".into(),
        lines: Mode::ALL
            .iter()
            .map(|&mode| Line {
                label: mode.to_string(),
                points: r
                    .chunk_sweep
                    .iter()
                    .filter(|c| c.mode == mode)
                    .map(|c| (c.chunk_len as f64, 100.0 * c.metrics.stall_rate))
                    .collect(),
            })
            .collect(),
    };
    vec![latency, stalls]
}
