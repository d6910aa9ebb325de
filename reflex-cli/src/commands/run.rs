//! `reflex run`: the README's main job. A checkpoint (by default the tiny PI0 shipped in the
//! binary) drives reflex-sched's 50 Hz control loop for a few seconds on the real clock: a
//! perception thread films a synthetic camera and encodes each frame into the streaming
//! policy's ring, a policy thread merges the window and denoises, the loop executes the
//! actions on a simulated robot with Reflex's adaptive overlap. Then Standard and Reflex run
//! on the same frames and noise and their action bits are compared.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use clap::Args;
use reflex_models::Noise;
use reflex_models::streaming::{Strategy, StreamConfig, StreamingModel, StreamingPolicy};
use reflex_sched::{
    Clock, ControlConfig, ControlLoop, Metrics, Mode, MonotonicClock, Percentiles, Pipeline,
    PipelineConfig, RunOptions, SimRobot, StopReason, run_control_loop,
};
use serde::Serialize;

use crate::checkpoint::{AnyModel, PRESET_CAVEAT, Source};
use crate::device::{DeviceArg, DtypeArg};
use crate::error::{CliError, Result};
use crate::progress::{Progress, Unit};
use crate::sched::{CameraStage, LiveStats, act_policy, synthetic_prompt};
use crate::stream::{Lockstep, Setup, Workload, p50_p95};
use crate::{Io, emit, to_json};

/// `reflex run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// Checkpoint directory (default: the shipped tiny PI0, `--preset tiny-pi0`).
    pub checkpoint: Option<PathBuf>,
    /// A checkpoint shipped in the binary (tiny-pi0, tiny-pi05, tiny-smolvla).
    #[arg(long, conflicts_with = "checkpoint")]
    pub preset: Option<String>,
    /// Seconds of real-time control.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Control rate, Hz (the camera runs at the same rate).
    #[arg(long, default_value_t = 50.0)]
    pub hz: f64,
    /// Frames in the sliding window, N.
    #[arg(long, default_value_t = 4)]
    pub window: usize,
    /// Actions executed per chunk, C (default: the model's chunk size H).
    #[arg(long)]
    pub execute: Option<usize>,
    /// Prompt tokens per frame (a fixed synthetic prompt).
    #[arg(long, default_value_t = 10)]
    pub text_tokens: usize,
    /// Chunks of the Standard-vs-Reflex comparison (raised to at least 2N + 1, so frames are
    /// evicted from the window).
    #[arg(long, default_value_t = 20)]
    pub compare_chunks: usize,
    /// Where to run.
    #[arg(long, value_enum, default_value_t = DeviceArg::Cpu)]
    pub device: DeviceArg,
    /// Compute dtype (default: the stored dtype of the weights, f32 where the device lacks it).
    #[arg(long, value_enum)]
    pub dtype: Option<DtypeArg>,
    /// Run every chunk's loop op by op instead of replaying it as a recorded CUDA graph (the
    /// graph is the default on `cuda`; the CPU never records).
    #[arg(long)]
    pub no_capture: bool,
    /// Run every frame encode (`observe`) op by op instead of replaying it as a recorded CUDA
    /// graph (the default on `cuda` unless `--no-capture`; the recording keeps ~2 GB of device
    /// memory for full-size Pi0; the CPU never records).
    #[arg(long)]
    pub no_capture_observe: bool,
    /// Print the summary as JSON instead of tables.
    #[arg(long)]
    pub json: bool,
}

/// Latency of one strategy over the comparison stream.
#[derive(Debug, Clone, Serialize)]
pub struct StrategyLatency {
    /// `act` latency (ms), the first chunk excluded (warm-up).
    pub act_ms: Option<Percentiles>,
    /// `observe` latency (ms): Reflex encodes the new frame here, Standard only stores it.
    pub observe_ms: Option<Percentiles>,
    /// VLM frame encodes per chunk.
    pub encodes_per_chunk: f64,
}

/// The exactness check.
#[derive(Debug, Clone, Serialize)]
pub struct Exactness {
    /// Chunks compared.
    pub chunks: usize,
    /// Frames evicted from the window during the comparison.
    pub evictions: u64,
    /// Every action bit equal.
    pub bitwise_equal: bool,
    /// Largest |Reflex − Standard| over every action value.
    pub max_abs_diff: f64,
    /// Whether bitwise equality is the contract on this device (the CPU backends, DESIGN.md E2).
    pub bitwise_expected: bool,
}

/// What `run` prints.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    /// Checkpoint, model, device, dtype, N, F, H.
    #[serde(flatten)]
    pub workload: Workload,
    /// C.
    pub executed_per_chunk: usize,
    /// Control rate.
    pub hz: f64,
    /// Seconds of real-time control asked for (`--seconds`).
    pub seconds: f64,
    /// The live loop's metrics (Reflex scheduling, threaded pipeline, real clock).
    pub control: Metrics,
    /// Ticks that started a full period late.
    pub overruns: u64,
    /// Frames the perception thread encoded during the live loop.
    pub frames_encoded: u64,
    /// Standard's latency on the comparison stream.
    pub standard: StrategyLatency,
    /// Reflex's latency on the comparison stream.
    pub reflex: StrategyLatency,
    /// Reflex vs Standard.
    pub exactness: Exactness,
}

/// Runs the command.
///
/// # Errors
/// Bad flags (2), checkpoint problems (3), a scheduler failure or Reflex ≠ Standard on the
/// CPU (1).
pub fn run(args: &RunArgs, io: &mut Io<'_>) -> Result<()> {
    if !(args.seconds.is_finite() && args.seconds > 0.0 && args.seconds <= 3600.0) {
        return Err(CliError::bad("--seconds", "must be in (0, 3600]"));
    }
    if !(args.hz.is_finite() && args.hz > 0.0 && args.hz <= 1000.0) {
        return Err(CliError::bad("--hz", "must be in (0, 1000]"));
    }
    if args.window == 0 {
        return Err(CliError::bad("--window", "must be >= 1"));
    }
    let device = args.device.device()?;
    let source = Source::resolve(
        args.checkpoint.as_deref(),
        args.preset.as_deref(),
        Some("tiny-pi0"),
    )?;
    io.note(format!("reflex run: {}", source.label()));
    if source.preset().is_some() {
        io.note(format!("  {PRESET_CAVEAT}"));
    }
    let (setup, model) = Setup::load(&source, &device, args.dtype)?;
    let summary = match model {
        AnyModel::Pi(m) => go(Arc::new(m), &setup, args, io)?,
        AnyModel::SmolVla(m) => go(Arc::new(m), &setup, args, io)?,
    };
    if args.json {
        emit(io.out, &to_json(&summary)?)?;
    } else {
        emit(io.out, &render(&summary))?;
    }
    let e = &summary.exactness;
    if e.bitwise_expected && !e.bitwise_equal {
        return Err(CliError::CheckFailed(format!(
            "Reflex and Standard actions are not bitwise equal on {} (max |diff| {:.3e})",
            summary.workload.device, e.max_abs_diff
        )));
    }
    if let Some(f) = &summary.control.fault {
        return Err(CliError::CheckFailed(format!(
            "the control loop faulted: {f}"
        )));
    }
    Ok(())
}

fn go<M: StreamingModel + 'static>(
    model: Arc<M>,
    s: &Setup,
    args: &RunArgs,
    io: &mut Io<'_>,
) -> Result<RunSummary> {
    let tokens = synthetic_prompt(args.text_tokens, s.vocab);
    let frame_len = model.frame_len(s.cameras, tokens.len());
    let capture = args.device == DeviceArg::Cuda && !args.no_capture;
    let config = StreamConfig::new(args.window, 0, frame_len)
        .with_capture_loop(capture)
        .with_capture_observe(capture && !args.no_capture_observe);
    let geometry = model.geometry();
    let chunk_size = geometry.chunk;
    let execute = args.execute.unwrap_or(chunk_size);
    if execute == 0 || execute > chunk_size {
        return Err(CliError::bad(
            "--execute",
            format!("must be in 1..={chunk_size} (the model's chunk size)"),
        ));
    }
    let period = Duration::from_secs_f64(1.0 / args.hz);
    let camera = s.camera();
    let device = model.device().clone();

    // Warm-up: the first calls allocate and fill caches; keep them out of every number.
    let warm = StreamingPolicy::new(Arc::clone(&model), config)?;
    for k in 0..2u64 {
        warm.observe(reflex_models::streaming::Frame::new(
            camera.frame(k as f64 * 0.02, &tokens, &device),
            u64::MAX - k,
        ))?;
        warm.act(
            s.state(model.as_ref(), k as usize).as_ref(),
            Noise::Seeded(k),
        )?;
    }
    drop(warm);
    let live = Arc::new(StreamingPolicy::new(Arc::clone(&model), config)?);

    // The live loop.
    let stats = Arc::new(LiveStats::default());
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let mut pipeline = Pipeline::spawn(
        Box::new(CameraStage::new(
            Arc::clone(&live),
            camera.clone(),
            tokens.clone(),
            Arc::clone(&stats),
        )),
        act_policy(
            Arc::clone(&live),
            s.action_dim,
            s.padded_action_dim,
            chunk_size,
            s.takes_state,
            Arc::clone(&stats),
        ),
        Arc::clone(&clock),
        PipelineConfig {
            frame_period: period,
            shutdown_timeout: Duration::from_secs(5),
            ..PipelineConfig::default()
        },
    )?;
    let mut control_cfg = ControlConfig::new(Mode::Reflex, execute, s.action_dim, period);
    control_cfg.hang_timeout = Duration::from_secs(30);
    let mut control = ControlLoop::new(control_cfg)?;
    let mut robot = SimRobot::new(vec![0.0; s.action_dim], period, Duration::from_millis(60));
    let ticks = (args.seconds * args.hz).round().max(1.0) as u64;
    let stop = pipeline.stop_signal();
    let started = Instant::now();
    io.note(format!(
        "  {} Hz control for {:.1} s: window N = {}, F = {frame_len} tokens, chunk H = {chunk_size}, C = {execute}",
        args.hz, args.seconds, args.window
    ));
    let mut progress = Progress::new(io, "control", ticks, Unit::Count);
    let outcome = std::thread::scope(|scope| {
        let worker = scope.spawn(|| {
            run_control_loop(
                clock.as_ref(),
                &mut control,
                &mut pipeline,
                &mut robot,
                None,
                &RunOptions::ticks(ticks),
                Some(&stop),
            )
        });
        while !worker.is_finished() {
            std::thread::sleep(Duration::from_millis(100));
            let elapsed = started.elapsed().as_secs_f64();
            let pos = ((elapsed * args.hz) as u64).min(ticks);
            let detail = format!(
                "{} chunks, {} frames, last act {:.1} ms",
                stats.chunks.load(Ordering::Relaxed),
                stats.frames.load(Ordering::Relaxed),
                stats.last_act_us.load(Ordering::Relaxed) as f64 / 1e3
            );
            progress.set(io, pos, &detail);
        }
        worker.join()
    });
    let outcome = match outcome {
        Ok(r) => r?,
        Err(_) => {
            return Err(CliError::CheckFailed(
                "the control loop thread panicked".into(),
            ));
        }
    };
    let report = pipeline.shutdown();
    progress.finish(
        io,
        &format!(
            "{} chunks, {} frames",
            stats.chunks.load(Ordering::Relaxed),
            stats.frames.load(Ordering::Relaxed)
        ),
    );
    if outcome.stop != StopReason::Completed {
        io.note(format!("  the loop stopped early: {:?}", outcome.stop));
    }
    if !report.all_joined() {
        io.note(format!("  a pipeline thread did not join: {report:?}"));
    }

    // Standard vs Reflex on the same frames and noise.
    let compare = args.compare_chunks.max(2 * args.window + 1);
    let (standard, reflex, exactness) = compare_strategies(
        &model,
        s,
        config,
        &tokens,
        compare,
        args.device.is_cpu(),
        io,
    )?;

    Ok(RunSummary {
        workload: s.workload(model.as_ref(), args.device, args.window, frame_len),
        executed_per_chunk: execute,
        hz: args.hz,
        seconds: args.seconds,
        control: outcome.metrics,
        overruns: outcome.overruns,
        frames_encoded: stats.frames.load(Ordering::Relaxed),
        standard,
        reflex,
        exactness,
    })
}

/// Standard and Reflex fed the same `chunks` frames, states and noise: latencies (the first
/// chunk excluded, warm-up) and the bitwise comparison of every action.
fn compare_strategies<M: StreamingModel + 'static>(
    model: &Arc<M>,
    s: &Setup,
    config: StreamConfig,
    tokens: &[u32],
    chunks: usize,
    bitwise_expected: bool,
    io: &mut Io<'_>,
) -> Result<(StrategyLatency, StrategyLatency, Exactness)> {
    let camera = s.camera();
    let device = model.device().clone();
    let mut lock = Lockstep::new(model, config, &[Strategy::Standard, Strategy::Reflex])?;
    let mut progress = Progress::new(io, "compare", chunks as u64, Unit::Count);
    for k in 0..chunks {
        let inputs = camera.frame(0.137 * k as f64, tokens, &device);
        let state = s.state(model.as_ref(), k);
        let noise = Noise::Seeded(1000 + k as u64);
        lock.step(&inputs, k as u64, state.as_ref(), &noise, k > 0)?;
        progress.set(io, k as u64 + 1, "");
    }
    let equal = lock.bitwise_equal(1);
    progress.finish(io, if equal { "bitwise equal" } else { "DIFFERENT" });
    let latency = |i: usize| StrategyLatency {
        act_ms: lock.act_percentiles(i),
        observe_ms: lock.observe_percentiles(i),
        encodes_per_chunk: lock.encodes_per_chunk(i),
    };
    Ok((
        latency(0),
        latency(1),
        Exactness {
            chunks,
            evictions: lock.policies[1].stats().frames_evicted,
            bitwise_equal: equal,
            max_abs_diff: lock.max_abs_diff(1),
            bitwise_expected,
        },
    ))
}

fn render(s: &RunSummary) -> String {
    use std::fmt::Write as _;
    let mut t = String::new();
    let w = &s.workload;
    let _ = writeln!(
        t,
        "reflex run: {} ({}, {} {})",
        w.checkpoint, w.model, w.device, w.dtype
    );
    if let Some(c) = &w.caveat {
        let _ = writeln!(t, "  {c}");
    }
    let _ = writeln!(
        t,
        "  window N = {} frames of F = {} tokens, chunk H = {} actions, C = {} executed per chunk\n",
        w.window, w.frame_tokens, w.chunk_size, s.executed_per_chunk
    );
    let _ = writeln!(
        t,
        "Inference: Standard re-encodes the whole window in every act, Reflex encodes each new\n\
         frame once, in observe. Both got the same {} frames, states and noise (first chunk not\n\
         timed):\n",
        s.exactness.chunks
    );
    let _ = writeln!(t, "| | Standard | Reflex |");
    let _ = writeln!(t, "|---|---|---|");
    let _ = writeln!(
        t,
        "| act latency p50 / p95 (ms) | {} | {} |",
        p50_p95(&s.standard.act_ms),
        p50_p95(&s.reflex.act_ms)
    );
    let _ = writeln!(
        t,
        "| observe latency p50 / p95 (ms) | {} | {} |",
        p50_p95(&s.standard.observe_ms),
        p50_p95(&s.reflex.observe_ms)
    );
    let _ = writeln!(
        t,
        "| VLM frame encodes per chunk | {:.1} (in act) | {:.1} (in observe) |",
        s.standard.encodes_per_chunk, s.reflex.encodes_per_chunk
    );
    let m = &s.control;
    let _ = writeln!(
        t,
        "\nControl loop: {:.1} s at {} Hz on the real clock. A synthetic camera feeds the perception\n\
         thread (Reflex encodes each frame there), the policy thread denoises chunks, a simulated\n\
         robot executes one action per tick; Reflex scheduling (adaptive overlap):\n",
        s.seconds, s.hz
    );
    let _ = writeln!(
        t,
        "| ticks | chunks | stall rate | stall events | reaction p50 / p95 (ms) | inference p50 / p95 (ms) | deadline misses | overruns |"
    );
    let _ = writeln!(t, "|---|---|---|---|---|---|---|---|");
    let _ = writeln!(
        t,
        "| {} | {} | {:.2} % | {} | {} | {} | {} | {} |",
        m.ticks,
        m.chunks_executed,
        100.0 * m.stall_rate,
        m.stall_events,
        p50_p95(&m.reaction_latency_ms),
        p50_p95(&m.inference_latency_ms),
        m.deadline_misses,
        s.overruns
    );
    let _ = writeln!(
        t,
        "\nticks: counted from the first action; stall: a tick with no action ready; reaction:\n\
         camera capture to the first action conditioned on that frame; inference: launch to chunk\n\
         ready; deadline miss: a chunk ready after the queue ran dry; overrun: a tick that started\n\
         a full period late."
    );
    let e = &s.exactness;
    let verdict = if e.bitwise_equal { "yes" } else { "no" };
    let _ = writeln!(
        t,
        "\nExactness: Reflex vs Standard actions over {} chunks ({} frames evicted from the window), {} {}:\n  bitwise equal: {verdict} (max |diff| {:.1e}){}",
        e.chunks,
        e.evictions,
        w.device,
        w.dtype,
        e.max_abs_diff,
        if e.bitwise_expected {
            ""
        } else {
            " — bitwise equality is the CPU contract; on CUDA a tolerance applies"
        }
    );
    t
}
