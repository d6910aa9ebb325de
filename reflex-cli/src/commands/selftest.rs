//! `reflex selftest`: the same seeded random-weight model on `--device` and on the CPU f32
//! oracle (flex), fed the same frames, state and noise. Per architecture and device dtype it
//! compares one `sample_actions` chunk with the oracle's, and a Reflex stream (window N = 2,
//! frames pushed past the window so the ring wraps) with a Standard stream on the device, and
//! the same Reflex stream with its loop captured (a CUDA graph on the GPU) with the plain one.
//! Errors are relative to the oracle's largest |action|; exit 1 over the stated tolerance.

use std::sync::Arc;
use std::time::Instant;

use clap::Args;
use reflex_models::Noise;
use reflex_models::streaming::{Frame, Strategy, StreamConfig, StreamingModel, StreamingPolicy};
use serde::Serialize;

use crate::checkpoint::AnyModel;
use crate::device::{DeviceArg, DtypeArg, dtype_name};
use crate::error::{CliError, Result};
use crate::sched::synthetic_prompt;
use crate::stream::{Lockstep, Setup, kernels_label};
use crate::tensors::host;
use crate::{Io, emit, to_json};

/// `reflex selftest`.
#[derive(Debug, Args)]
pub struct SelftestArgs {
    /// The device under test (the oracle is always the CPU in f32).
    #[arg(long, value_enum, default_value_t = DeviceArg::Cuda)]
    pub device: DeviceArg,
    /// Architectures (`bench --random` names; `pi0` is the full-size one).
    #[arg(long, value_delimiter = ',', default_values_t = ["tiny-pi0".to_string(), "tiny-pi05".to_string(), "tiny-smolvla".to_string()])]
    pub archs: Vec<String>,
    /// Compute dtypes on the device.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [DtypeArg::F32, DtypeArg::Bf16])]
    pub dtypes: Vec<DtypeArg>,
    /// Relative tolerance in f32 (GPU matmuls may run on TF32).
    #[arg(long, default_value_t = 5e-3)]
    pub tol_f32: f64,
    /// Relative tolerance in bf16 (8-bit mantissa through every layer and 10 flow steps).
    #[arg(long, default_value_t = 0.1)]
    pub tol_bf16: f64,
    /// Prompt tokens per frame.
    #[arg(long, default_value_t = 8)]
    pub text_tokens: usize,
    /// Seed of the weights, frames and noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Check the plain burn ops on the device instead of reflex-kernels' fused kernels.
    #[arg(long)]
    pub unfused: bool,
    /// Run the third stream plain too (no loop or encode graph), and expect no replays: tells a
    /// failure of the recording apart from one of the kernels.
    #[arg(long)]
    pub no_capture: bool,
    /// The tensor-core GEMM's A/B knobs (as `reflex bench`'s).
    #[command(flatten)]
    pub gemm_args: crate::kernel_args::GemmArgs,
    /// Also write the rows as JSON to this file.
    #[arg(long, value_name = "PATH")]
    pub json: Option<std::path::PathBuf>,
}

/// One checked (architecture, dtype).
#[derive(Debug, Clone, Serialize)]
pub struct SelftestRow {
    /// The architecture.
    pub arch: String,
    /// The device's compute dtype.
    pub dtype: String,
    /// max |device − oracle| of one `sample_actions` chunk.
    pub chunk_max_abs: f64,
    /// `chunk_max_abs` / max |oracle|.
    pub chunk_rel: f64,
    /// max |Reflex − Standard| over the streamed chunks, both on the device, / max |oracle|.
    pub stream_rel: f64,
    /// max |captured − plain| of Reflex's loop over the streamed chunks, / max |oracle|.
    pub capture_rel: f64,
    /// Chunks the captured policy replayed, and whether as a device graph.
    pub capture_replays: u64,
    /// Whether the captured loop was a device graph (`None`: nothing was recorded).
    pub capture_graph: Option<bool>,
    /// Frames whose encode the captured policy replayed from its recorded graph.
    pub encode_replays: u64,
    /// Whether that encode graph is a device graph (`None`: nothing recorded).
    pub encode_graph: Option<bool>,
    /// The tolerance both relative errors are held to.
    pub tolerance: f64,
    /// Both within tolerance (and finite).
    pub pass: bool,
    /// Seconds the device side took (build, chunk, stream).
    pub device_s: f64,
    /// Which library ran the projections by the end of this row (`crate::stream::gemm_library`).
    pub gemm: String,
}

/// Runs the command.
///
/// # Errors
/// Bad flags (2), a device the build lacks (2), a failed check (1).
pub fn run(args: &SelftestArgs, io: &mut Io<'_>) -> Result<()> {
    if args.archs.is_empty() || args.dtypes.is_empty() {
        return Err(CliError::bad("--archs / --dtypes", "name at least one"));
    }
    let device = args.device.device()?;
    let cpu = DeviceArg::Cpu.device()?;
    reflex_kernels::set_fused(!args.unfused);
    args.gemm_args.apply();
    let mut rows = Vec::new();
    for arch in &args.archs {
        io.note(format!("selftest: {arch} on the CPU oracle (f32)"));
        let (setup, oracle) = Setup::random(arch, args.seed, &cpu, Some(DtypeArg::F32))?;
        let tokens = synthetic_prompt(args.text_tokens, setup.vocab);
        let frame = |dev| setup.camera().frame(0.0, &tokens, dev);
        let state: Vec<f32> = match &oracle {
            AnyModel::Pi(m) => setup.state(m, 0),
            AnyModel::SmolVla(m) => setup.state(m, 0),
        }
        .map(crate::tensors::host)
        .transpose()?
        .unwrap_or_default();
        let want = oracle.sample(&frame(&cpu), &state, args.seed)?;
        let scale = want.iter().fold(0f64, |m, x| m.max(f64::from(x.abs())));
        drop(oracle);
        for &dtype in &args.dtypes {
            io.note(format!(
                "selftest: {arch} on {} ({})",
                args.device.name(),
                dtype.name()
            ));
            let t0 = Instant::now();
            let (_, model) = Setup::random(arch, args.seed, &device, Some(dtype))?;
            let got = model.sample(&frame(&device), &state, args.seed)?;
            io.note(format!(
                "selftest: {arch} ({}): chunk done in {:.1} s; streams next",
                dtype.name(),
                t0.elapsed().as_secs_f64()
            ));
            let chunk_max_abs = got
                .iter()
                .zip(&want)
                .map(|(g, w)| f64::from(*g) - f64::from(*w))
                .fold(
                    0f64,
                    |m, d| if d.is_nan() { f64::NAN } else { m.max(d.abs()) },
                );
            let (stream_max_abs, capture) = match model {
                AnyModel::Pi(m) => stream_diffs(Arc::new(m), &setup, &tokens, args, io)?,
                AnyModel::SmolVla(m) => stream_diffs(Arc::new(m), &setup, &tokens, args, io)?,
            };
            let tolerance = match dtype {
                DtypeArg::F32 => args.tol_f32,
                DtypeArg::Bf16 => args.tol_bf16,
            };
            let (chunk_rel, stream_rel) = (chunk_max_abs / scale, stream_max_abs / scale);
            let capture_rel = capture.max_abs / scale;
            // On a GPU the loop must really be a graph, replayed for the later chunks.
            // burn-ndarray never reports a buffer unique, so every merge counts as a moved
            // buffer there and the loop is never recorded (StreamConfig::capture_loop).
            let (want_replays, want_encodes) =
                if args.device == DeviceArg::Ndarray || args.no_capture {
                    (0, 0)
                } else {
                    (CAPTURE_REPLAYS, ENCODE_REPLAYS)
                };
            let capture_ok = capture_rel <= tolerance
                && capture.replays == want_replays
                && capture.encode_replays == want_encodes
                && (args.device != DeviceArg::Cuda
                    || args.no_capture
                    || (capture.graph == Some(true) && capture.encode_graph == Some(true)));
            rows.push(SelftestRow {
                arch: arch.clone(),
                dtype: dtype_name(dtype.burn()).to_string(),
                chunk_max_abs,
                chunk_rel,
                stream_rel,
                capture_rel,
                capture_replays: capture.replays,
                capture_graph: capture.graph,
                encode_replays: capture.encode_replays,
                encode_graph: capture.encode_graph,
                tolerance,
                // NaN compares false: a NaN anywhere fails.
                pass: chunk_rel <= tolerance && stream_rel <= tolerance && capture_ok,
                device_s: t0.elapsed().as_secs_f64(),
                gemm: crate::stream::gemm_library(),
            });
        }
    }
    emit(io.out, &table(args.device, kernels_label(&device), &rows))?;
    if let Some(path) = &args.json {
        std::fs::write(path, to_json(&rows)?).map_err(|e| CliError::io("cannot write", path, e))?;
    }
    let failed: Vec<String> = rows
        .iter()
        .filter(|r| !r.pass)
        .map(|r| format!("{} {}", r.arch, r.dtype))
        .collect();
    if failed.is_empty() {
        Ok(())
    } else {
        Err(CliError::CheckFailed(format!(
            "over tolerance on {}: {}",
            args.device.name(),
            failed.join(", ")
        )))
    }
}

/// What the captured loop check saw.
struct CaptureDiff {
    max_abs: f64,
    replays: u64,
    graph: Option<bool>,
    encode_replays: u64,
    encode_graph: Option<bool>,
}

/// Chunks of the streamed check (window 2: two warm-up layouts, then full).
const STREAM_CHUNKS: usize = 7;
/// Replays the captured policy must make: chunk 0 (one frame) and chunk 1 (the full window's
/// first) run plain, chunk 2 records and replays, and so does every later one.
const CAPTURE_REPLAYS: u64 = (STREAM_CHUNKS - 2) as u64;
/// Frame encodes the captured policy must replay: frame 0 encodes plain, frame 1 (the same
/// layout) records and replays, and so does every later one.
const ENCODE_REPLAYS: u64 = (STREAM_CHUNKS - 1) as u64;

/// On the device, over a wrapping window: max |Reflex − Standard| (plain loops), and Reflex
/// with its loop and frame encodes captured ([`StreamConfig::capture_loop`],
/// [`StreamConfig::capture_observe`]; plain with `--no-capture`) against the same plain Reflex.
/// Notes each chunk's phases, so a run that stops making progress says where.
fn stream_diffs<M: StreamingModel + 'static>(
    model: Arc<M>,
    s: &Setup,
    tokens: &[u32],
    args: &SelftestArgs,
    io: &mut Io<'_>,
) -> Result<(f64, CaptureDiff)> {
    let seed = args.seed;
    let capture = !args.no_capture;
    let frame_len = model.frame_len(s.cameras, tokens.len());
    let config = StreamConfig::new(2, 0, frame_len);
    let mut lock = Lockstep::new(&model, config, &[Strategy::Standard, Strategy::Reflex])?;
    let captured = StreamingPolicy::new(
        Arc::clone(&model),
        config
            .with_capture_loop(capture)
            .with_capture_observe(capture),
    )?;
    let device = model.device().clone();
    let mut max_abs = 0f64;
    for k in 0..STREAM_CHUNKS {
        let inputs = s.camera().frame(0.02 * k as f64, tokens, &device);
        let state = s.state(model.as_ref(), k);
        let noise = Noise::Seeded(seed + k as u64);
        lock.step(&inputs, k as u64, state.as_ref(), &noise, false)?;
        io.note(format!(
            "selftest:   chunk {k}: Reflex and Standard done; third stream (capture {capture})"
        ));
        captured.observe(Frame::new(inputs, k as u64))?;
        io.note(format!("selftest:   chunk {k}: observed"));
        let got = host(captured.act(state.as_ref(), noise.clone())?.actions)?;
        let plain = lock.last_actions(1).unwrap_or_default();
        max_abs = got
            .iter()
            .zip(&plain)
            .map(|(g, p)| f64::from(*g) - f64::from(*p))
            .fold(
                max_abs,
                |m, d| if d.is_nan() { f64::NAN } else { m.max(d.abs()) },
            );
        if got.len() != plain.len() {
            max_abs = f64::NAN;
        }
    }
    let capture = CaptureDiff {
        max_abs,
        replays: captured.stats().loop_replays,
        graph: captured.loop_graph(),
        encode_replays: captured.stats().encode_replays,
        encode_graph: captured.encode_graph(),
    };
    Ok((lock.max_abs_diff(1), capture))
}

fn table(device: DeviceArg, kernels: &str, rows: &[SelftestRow]) -> String {
    let mut t = format!(
        "## selftest: {} ({kernels}) vs the CPU f32 oracle\n\n| arch | dtype | chunk max abs | chunk rel | \
         Reflex vs Standard rel | captured vs plain rel | tolerance | result | device s |\n|---|---|---|---|---|---|---|---|---|\n",
        device.name()
    );
    for r in rows {
        t += &format!(
            "| {} | {} | {:.3e} | {:.3e} | {:.3e} | {:.3e} ({}, {} replays; encode {}, {} replays) | {:.1e} | {} | {:.1} |\n",
            r.arch,
            r.dtype,
            r.chunk_max_abs,
            r.chunk_rel,
            r.stream_rel,
            r.capture_rel,
            match r.capture_graph {
                Some(true) => "graph",
                Some(false) => "re-run",
                None => "none",
            },
            r.capture_replays,
            match r.encode_graph {
                Some(true) => "graph",
                Some(false) => "re-run",
                None => "none",
            },
            r.encode_replays,
            r.tolerance,
            if r.pass { "pass" } else { "FAIL" },
            r.device_s
        );
    }
    if let Some(r) = rows.last() {
        t += &format!("\nprojections (bf16/f16): {}\n", r.gemm);
    }
    t
}
