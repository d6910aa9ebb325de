//! What `reflex run` and `reflex bench` share: the loaded checkpoint's facts (`Setup`) and
//! several strategies fed one stream in lockstep (`Lockstep`).

use std::sync::Arc;

use burn::prelude::*;
use burn::tensor::DType;
use reflex_models::config::SmolVlaConfig;
use reflex_models::pi0::FrameInputs;
use reflex_models::streaming::{
    ActTiming, Frame, Strategy, StreamConfig, StreamingModel, StreamingPolicy,
};
use reflex_models::{Noise, PiConfig, PiModel, RandomWeights, SmolVlaModel};
use reflex_sched::Percentiles;
use serde::Serialize;

use crate::checkpoint::{AnyModel, PRESET_CAVEAT, Source};
use crate::device::{DeviceArg, DtypeArg, dtype_name};
use crate::error::{CliError, Result};
use crate::sched::SyntheticCamera;
use crate::tensors::{host, state_tensor};

/// The architectures `--random` builds: full size (DESIGN.md §7) and tiny.
pub(crate) const RANDOM_ARCHS: [&str; 6] = [
    "pi0",
    "pi05",
    "smolvla",
    "tiny-pi0",
    "tiny-pi05",
    "tiny-smolvla",
];

/// What every number computed with `--random` means.
const RANDOM_CAVEAT: &str =
    "random weights: latency and memory are the architecture's, the actions mean nothing";

/// Which model ran where, in which window geometry: the head of `run`'s and `bench`'s
/// reports (flattened into their JSON).
#[derive(Debug, Clone, Serialize)]
pub struct Workload {
    /// The checkpoint (a path or `preset NAME`).
    pub checkpoint: String,
    /// The caveat for shipped checkpoints.
    pub caveat: Option<String>,
    /// Model kind.
    pub model: String,
    /// Device.
    pub device: String,
    /// Compute dtype.
    pub dtype: String,
    /// N, frames in the window.
    pub window: usize,
    /// F, tokens per frame.
    pub frame_tokens: usize,
    /// H, actions per chunk.
    pub chunk_size: usize,
    /// `fused` (reflex-kernels' CUDA kernels) or `plain ops`.
    pub kernels: String,
}

/// Which implementation the model's fused ops take on `device`.
pub(crate) fn kernels_label(device: &Device) -> &'static str {
    if reflex_kernels::fused_enabled() && reflex_kernels::is_kernel_device(device) {
        "fused"
    } else {
        "plain ops"
    }
}

/// Which library ran the bf16/f16 projections so far: cuBLASLt (for every row by default, or
/// from `--cublaslt-min-rows` rows with the tensor-core GEMM below), or `tensor-core` with the
/// reason cuBLASLt did not run, or `untried` (no projection asked, e.g. on the CPU).
pub(crate) fn gemm_library() -> String {
    match reflex_kernels::cublaslt_status() {
        reflex_kernels::CublasStatus::Active => match reflex_kernels::cublaslt_min_rows() {
            1 => "cublaslt for every row".into(),
            rows => format!("cublaslt from {rows} rows, tensor-core below"),
        },
        reflex_kernels::CublasStatus::Off => "tensor-core (cuBLASLt off)".into(),
        reflex_kernels::CublasStatus::Untried => "untried".into(),
        reflex_kernels::CublasStatus::Failed(why) => format!("tensor-core (cuBLASLt: {why})"),
    }
}

/// What the model-generic part of a streaming command needs to know about the checkpoint.
pub(crate) struct Setup {
    pub label: String,
    pub caveat: Option<String>,
    pub action_dim: usize,
    pub padded_action_dim: usize,
    pub takes_state: bool,
    pub kind: &'static str,
    pub cameras: usize,
    pub size: usize,
    pub vocab: usize,
}

impl Setup {
    /// Loads `source`'s model on `device` (in `dtype`, default the stored one) and reads off
    /// the facts the streaming commands need.
    pub(crate) fn load(
        source: &Source,
        device: &Device,
        dtype: Option<DtypeArg>,
    ) -> Result<(Self, AnyModel)> {
        let ck = source.checkpoint();
        let cameras = ck.camera_keys()?.len().max(1);
        let loaded = ck.load(device, dtype.map(DtypeArg::burn))?;
        let geometry = loaded.model.geometry();
        let kind = loaded.model.kind();
        let setup = Setup {
            label: source.label(),
            caveat: source.preset().map(|_| PRESET_CAVEAT.to_string()),
            action_dim: loaded.kept_action_dim(),
            padded_action_dim: geometry.max_action_dim,
            takes_state: kind.takes_state(),
            kind: kind.name(),
            cameras,
            size: geometry.image_size,
            vocab: geometry.vocab_size,
        };
        Ok((setup, loaded.model))
    }

    /// A model of the architecture `name` ([`RANDOM_ARCHS`]) with random weights from `seed`
    /// on `device`, in `dtype` (default f32), fed 2 cameras (DESIGN.md §7's workload).
    ///
    /// # Errors
    /// An unknown name or a dtype the device lacks (bad input, 2).
    pub(crate) fn random(
        name: &str,
        seed: u64,
        device: &Device,
        dtype: Option<DtypeArg>,
    ) -> Result<(Self, AnyModel)> {
        let dtype = dtype.map_or(DType::F32, DtypeArg::burn);
        let weights = RandomWeights::new(seed);
        let pi = |c: PiConfig| PiModel::random(c, weights, device, dtype).map(AnyModel::Pi);
        let smol = |c: SmolVlaConfig| {
            SmolVlaModel::random(c, weights, device, dtype).map(AnyModel::SmolVla)
        };
        let model = match name {
            "pi0" => pi(PiConfig::pi0()),
            "pi05" => pi(PiConfig::pi05()),
            "smolvla" => smol(SmolVlaConfig::smolvla_base()),
            "tiny-pi0" => pi(PiConfig::tiny_pi0()),
            "tiny-pi05" => pi(PiConfig::tiny_pi05()),
            "tiny-smolvla" => smol(SmolVlaConfig::tiny()),
            other => {
                return Err(CliError::bad(
                    "--random",
                    format!(
                        "unknown architecture {other:?} (known: {})",
                        RANDOM_ARCHS.join(", ")
                    ),
                ));
            }
        }
        .map_err(|e| CliError::bad("--random / --dtype", e.to_string()))?;
        let geometry = model.geometry();
        let kind = model.kind();
        let setup = Setup {
            label: format!("random {name} (seed {seed})"),
            caveat: Some(RANDOM_CAVEAT.to_string()),
            action_dim: geometry.max_action_dim,
            padded_action_dim: geometry.max_action_dim,
            takes_state: kind.takes_state(),
            kind: kind.name(),
            cameras: 2,
            size: geometry.image_size,
            vocab: geometry.vocab_size,
        };
        Ok((setup, model))
    }

    /// The report head of a run of `model` on `device` with a window of `window` frames of
    /// `frame_tokens` tokens.
    pub(crate) fn workload<M: StreamingModel>(
        &self,
        model: &M,
        device: DeviceArg,
        window: usize,
        frame_tokens: usize,
    ) -> Workload {
        Workload {
            checkpoint: self.label.clone(),
            caveat: self.caveat.clone(),
            model: self.kind.to_string(),
            device: device.name().to_string(),
            dtype: dtype_name(model.dtype()).to_string(),
            window,
            frame_tokens,
            chunk_size: model.geometry().chunk,
            kernels: kernels_label(model.device()).to_string(),
        }
    }

    pub(crate) fn camera(&self) -> SyntheticCamera {
        SyntheticCamera {
            cameras: self.cameras,
            size: self.size,
        }
    }

    /// The state fed to `act` for chunk `k` (deterministic, small).
    pub(crate) fn state<M: StreamingModel>(&self, model: &M, k: usize) -> Option<Tensor<1>> {
        self.takes_state.then(|| {
            let v: Vec<f32> = (0..self.action_dim)
                .map(|j| 0.1 * ((k + j) as f32 * 0.7).sin())
                .collect();
            state_tensor(&v, model.device())
        })
    }
}

/// Strategies fed the same stream in lockstep: at every step each policy observes the same
/// frame and then acts on the same state and noise. Latencies are kept for measured steps;
/// every policy's actions are compared with the first policy's (the oracle) at every step.
pub(crate) struct Lockstep<M: StreamingModel> {
    /// The policies, in the order of the strategies given.
    pub policies: Vec<StreamingPolicy<M>>,
    act_ms: Vec<Vec<f64>>,
    act_stages: Vec<Vec<ActTiming>>,
    observe_ms: Vec<Vec<f64>>,
    chunk_ms: Vec<Vec<f64>>,
    sq_diff: Vec<f64>,
    max_abs_diff: Vec<f64>,
    bitwise_equal: Vec<bool>,
    /// Each policy's actions of the last step, on the host.
    last: Vec<Vec<f32>>,
    values: usize,
    steps: usize,
}

impl<M: StreamingModel + 'static> Lockstep<M> {
    /// One policy per strategy over `model`, all with `config`, stages timed on the device
    /// ([`StreamConfig::timed_stages`]: GPU work is waited for, so the latencies are real).
    pub(crate) fn new(
        model: &Arc<M>,
        config: StreamConfig,
        strategies: &[Strategy],
    ) -> Result<Self> {
        let policies = strategies
            .iter()
            .map(|&st| {
                let c = config.with_strategy(st).with_timed_stages(true);
                StreamingPolicy::new(Arc::clone(model), c)
            })
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let n = policies.len();
        Ok(Self {
            policies,
            act_ms: vec![Vec::new(); n],
            act_stages: vec![Vec::new(); n],
            observe_ms: vec![Vec::new(); n],
            chunk_ms: vec![Vec::new(); n],
            sq_diff: vec![0.0; n],
            max_abs_diff: vec![0.0; n],
            bitwise_equal: vec![true; n],
            last: vec![Vec::new(); n],
            values: 0,
            steps: 0,
        })
    }

    /// Every policy observes `inputs` (labelled `label`) and acts; `measured` keeps the
    /// latencies (false during warm-up).
    pub(crate) fn step(
        &mut self,
        inputs: &FrameInputs,
        label: u64,
        state: Option<&Tensor<1>>,
        noise: &Noise,
        measured: bool,
    ) -> Result<()> {
        let mut oracle: Option<Vec<f32>> = None;
        for (i, p) in self.policies.iter().enumerate() {
            let start = std::time::Instant::now();
            let observed = p.observe(Frame::new(inputs.clone(), label))?;
            let chunk = p.act(state, noise.clone())?;
            let timing = chunk.timing;
            let actions = host(chunk.actions)?;
            let chunk_ms = start.elapsed().as_secs_f64() * 1e3;
            self.last[i].clone_from(&actions);
            if measured {
                self.observe_ms[i].push(observed.time.as_secs_f64() * 1e3);
                self.act_ms[i].push(timing.total.as_secs_f64() * 1e3);
                self.act_stages[i].push(timing);
                self.chunk_ms[i].push(chunk_ms);
            }
            let Some(reference) = &oracle else {
                oracle = Some(actions);
                continue;
            };
            for (x, o) in actions.iter().zip(reference) {
                let d = f64::from(*x) - f64::from(*o);
                self.sq_diff[i] += d * d;
                self.max_abs_diff[i] = self.max_abs_diff[i].max(d.abs());
                self.bitwise_equal[i] &= x.to_bits() == o.to_bits();
            }
            self.bitwise_equal[i] &= actions.len() == reference.len();
        }
        self.values += oracle.map_or(0, |o| o.len());
        self.steps += 1;
        Ok(())
    }

    /// Policy `i` alone observes `inputs` and acts inside a CUDA profiler range (device 0, the
    /// one `--device cuda` runs on), the actions read back before it closes. Nothing is kept:
    /// neither latencies nor the comparison with the oracle.
    pub(crate) fn profiled_step(
        &self,
        i: usize,
        inputs: &FrameInputs,
        label: u64,
        state: Option<&Tensor<1>>,
        noise: &Noise,
    ) -> Result<()> {
        let p = &self.policies[i];
        let _range = reflex_kernels::profiler_range(0).map_err(CliError::Profiler)?;
        p.observe(Frame::new(inputs.clone(), label))?;
        let chunk = p.act(state, noise.clone())?;
        host(chunk.actions)?;
        Ok(())
    }

    /// Policy `i`'s actions of the last step (`None` before the first).
    pub(crate) fn last_actions(&self, i: usize) -> Option<Vec<f32>> {
        self.last.get(i).filter(|a| !a.is_empty()).cloned()
    }

    /// Policy `i`'s measured chunks, frame to actions on the host (`observe` + `act` + the
    /// read-back), ms.
    pub(crate) fn chunk_percentiles(&self, i: usize) -> Option<Percentiles> {
        Percentiles::from_samples(&self.chunk_ms[i])
    }

    /// The mean stage split of policy `i`'s measured `act` calls.
    pub(crate) fn act_stages(&self, i: usize) -> ActTiming {
        ActTiming::mean(&self.act_stages[i])
    }

    /// Measured `act` latencies of policy `i`, ms.
    pub(crate) fn act_ms(&self, i: usize) -> &[f64] {
        &self.act_ms[i]
    }

    /// `act` latency statistics of policy `i`.
    pub(crate) fn act_percentiles(&self, i: usize) -> Option<Percentiles> {
        Percentiles::from_samples(&self.act_ms[i])
    }

    /// `observe` latency statistics of policy `i`.
    pub(crate) fn observe_percentiles(&self, i: usize) -> Option<Percentiles> {
        Percentiles::from_samples(&self.observe_ms[i])
    }

    /// VLM frame encodes per step of policy `i`.
    pub(crate) fn encodes_per_chunk(&self, i: usize) -> f64 {
        self.policies[i].stats().frame_encodes as f64 / self.steps as f64
    }

    /// FNV-1a (64-bit, hex) of the bits of policy `i`'s last actions: equal across processes
    /// exactly when the last chunk's actions are, so two runs of one seed can be compared.
    pub(crate) fn last_actions_fnv(&self, i: usize) -> String {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in self.last[i].iter().flat_map(|v| v.to_bits().to_le_bytes()) {
            h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
        }
        format!("{h:016x}")
    }

    /// Mean squared difference of policy `i`'s actions from the oracle's.
    pub(crate) fn mse(&self, i: usize) -> f64 {
        self.sq_diff[i] / self.values.max(1) as f64
    }

    /// Largest |difference| of policy `i`'s actions from the oracle's.
    pub(crate) fn max_abs_diff(&self, i: usize) -> f64 {
        self.max_abs_diff[i]
    }

    /// Whether every action of policy `i` had the oracle's bits.
    pub(crate) fn bitwise_equal(&self, i: usize) -> bool {
        self.bitwise_equal[i]
    }
}

/// `p50 / p95` of a latency sample, ms (`–` when empty).
pub(crate) fn p50_p95(p: &Option<Percentiles>) -> String {
    p.as_ref()
        .map_or("–".into(), |p| format!("{:.2} / {:.2}", p.p50, p.p95))
}
