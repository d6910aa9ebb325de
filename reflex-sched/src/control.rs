//! The control loop and the overlap scheduler (Algorithm 1), driven one tick at a time.
//!
//! [`ControlLoop::tick`] is a deterministic state machine: given the tick time, the sensor
//! state and a backend, it polls for a finished chunk, swaps it in when the queue runs out,
//! launches the next inference when the mode says so, and executes (or stalls). Nothing in it
//! reads a clock or sleeps, so on simulated time every run is exactly reproducible.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::backend::{ChunkReply, InferenceBackend, InferenceRequest};
use crate::blend::{ChunkBlender, NoBlend};
use crate::error::SchedError;
use crate::estimator::{EstimatorConfig, LatencyEstimator};
use crate::frame::FrameMeta;
use crate::latency::duration_ms;
use crate::metrics::{Metrics, MetricsCollector};
use crate::predictor::{LastCommanded, PredictContext, Stale, StatePredictor};
use crate::ring::ActionRing;

/// Scheduling mode (DESIGN.md §4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Mode {
    /// The robot waits: the next inference starts when the queue is empty, on the sensor state.
    Sync,
    /// The next inference starts early, at a fixed point of the chunk
    /// ([`ControlConfig::naive_launch_remaining`] actions left), on the stale sensor state.
    AsyncNaive,
    /// Adaptive overlap: launch when `K = ceil(τ̄_inf / τ_step)` actions are left, conditioned
    /// on the last commanded action.
    Reflex,
}

impl Mode {
    /// The three modes, in table order.
    pub const ALL: [Mode; 3] = [Mode::Sync, Mode::AsyncNaive, Mode::Reflex];

    /// The mode's own predictor: [`Stale`] for `Sync` and `AsyncNaive`, [`LastCommanded`]
    /// for `Reflex`.
    pub fn default_predictor(self) -> Box<dyn StatePredictor> {
        match self {
            Mode::Sync | Mode::AsyncNaive => Box::new(Stale),
            Mode::Reflex => Box::new(LastCommanded),
        }
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Mode::Sync => "Sync",
            Mode::AsyncNaive => "AsyncNaive",
            Mode::Reflex => "Reflex",
        })
    }
}

/// What the robot is commanded once a fault has stopped new chunks and the queue is empty.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HoldPolicy {
    /// Keep commanding the last executed action (the setpoint the robot was going to).
    LastCommand,
    /// Command the measured position at each hold tick (stop where it is).
    CurrentPosition,
}

/// Configuration of a [`ControlLoop`].
#[derive(Debug, Clone, PartialEq)]
pub struct ControlConfig {
    /// Scheduling mode.
    pub mode: Mode,
    /// C: actions executed per chunk (the policy may return more; the rest are dropped).
    pub chunk_len: usize,
    /// Action (and state) dimension.
    pub action_dim: usize,
    /// τ_step, the control period.
    pub control_period: Duration,
    /// How τ̄_inf is estimated (`Reflex`).
    pub estimator: EstimatorConfig,
    /// τ̄_inf before the first sample.
    pub latency_prior: Duration,
    /// `AsyncNaive` launches when this many actions are left; `None` = `C / 2`.
    pub naive_launch_remaining: Option<usize>,
    /// An inference not finished after this long is abandoned as hung (a fault).
    pub hang_timeout: Duration,
    /// Command once faulted and out of actions.
    pub hold: HoldPolicy,
    /// Consecutive failed inferences tolerated (each retried) before the loop faults.
    pub max_retries: u32,
}

impl ControlConfig {
    /// A configuration with defaults: quantile estimator (p95 of 32), zero prior,
    /// `AsyncNaive` at `C/2`, 1 s hang timeout, hold the last command, no retries.
    pub fn new(mode: Mode, chunk_len: usize, action_dim: usize, control_period: Duration) -> Self {
        Self {
            mode,
            chunk_len,
            action_dim,
            control_period,
            estimator: EstimatorConfig::default(),
            latency_prior: Duration::ZERO,
            naive_launch_remaining: None,
            hang_timeout: Duration::from_secs(1),
            hold: HoldPolicy::LastCommand,
            max_retries: 0,
        }
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), SchedError> {
        let bad = |field, reason| Err(SchedError::InvalidConfig { field, reason });
        if self.chunk_len == 0 {
            return bad("chunk_len", "must be >= 1");
        }
        if self.action_dim == 0 {
            return bad("action_dim", "must be >= 1");
        }
        if self.control_period.is_zero() {
            return bad("control_period", "must be > 0");
        }
        if self.hang_timeout.is_zero() {
            return bad("hang_timeout", "must be > 0");
        }
        if self
            .naive_launch_remaining
            .is_some_and(|r| r > self.chunk_len)
        {
            return bad("naive_launch_remaining", "must be <= chunk_len");
        }
        Ok(())
    }

    fn naive_k(&self) -> usize {
        self.naive_launch_remaining.unwrap_or(self.chunk_len / 2)
    }
}

/// What happened on a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum TickKind {
    /// Before the first action of the run: the robot waits for the first chunk.
    Startup,
    /// An action was executed.
    Action,
    /// No action was ready (a stall).
    Stall,
    /// Faulted and out of actions: a hold command was issued.
    Hold,
}

/// The result of one tick.
#[derive(Debug, Clone, Copy)]
pub struct TickOutput<'a> {
    /// What happened.
    pub kind: TickKind,
    /// The command to send (`None` on start-up and stall ticks: the robot keeps its setpoint).
    pub command: Option<&'a [f32]>,
    /// Id of the request whose chunk the action came from.
    pub chunk: Option<u64>,
    /// Index of the action within its chunk.
    pub index: usize,
}

#[derive(Debug, Clone, Copy)]
struct ChunkInfo {
    id: u64,
    frame: FrameMeta,
}

/// The in-flight inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InFlight {
    /// Request id.
    pub id: u64,
    /// Launch time.
    pub launch: Duration,
    /// When its chunk is due: the instant the queue runs dry (launch + actions left × τ_step).
    pub due: Duration,
    /// Launched before the first action of the run (start-up: not a deadline miss if late).
    pub during_startup: bool,
}

/// The control loop: action queue, overlap scheduler, predictor and metrics.
pub struct ControlLoop {
    cfg: ControlConfig,
    queue: ActionRing,
    queue_chunk: Option<ChunkInfo>,
    queue_index: usize,
    pending: Vec<f32>,
    pending_chunk: Option<ChunkInfo>,
    in_flight: Option<InFlight>,
    next_id: u64,
    estimator: LatencyEstimator,
    predictor: Box<dyn StatePredictor>,
    blender: Box<dyn ChunkBlender>,
    command: Vec<f32>,
    has_command: bool,
    predicted: Vec<f32>,
    spare_state: Vec<f32>,
    spare_chunk: Vec<f32>,
    fault: Option<SchedError>,
    retries_used: u32,
    started: bool,
    /// The latest tick's kind (inside `execute`, the previous tick's): which ticks count for
    /// tracking error, where a stall event starts.
    last_kind: TickKind,
    last_reacted_seq: Option<u64>,
    metrics: MetricsCollector,
}

impl ControlLoop {
    /// A loop with the mode's default predictor and no blending. All buffers are allocated
    /// here, once.
    pub fn new(cfg: ControlConfig) -> Result<Self, SchedError> {
        cfg.validate()?;
        let estimator = LatencyEstimator::new(cfg.estimator, cfg.latency_prior)?;
        let (c, d) = (cfg.chunk_len, cfg.action_dim);
        Ok(Self {
            predictor: cfg.mode.default_predictor(),
            blender: Box::new(NoBlend),
            queue: ActionRing::new(c, d),
            queue_chunk: None,
            queue_index: 0,
            pending: vec![0.0; c * d],
            pending_chunk: None,
            in_flight: None,
            next_id: 0,
            estimator,
            command: vec![0.0; d],
            has_command: false,
            predicted: vec![0.0; d],
            spare_state: Vec::with_capacity(d),
            spare_chunk: Vec::with_capacity(c * d),
            fault: None,
            retries_used: 0,
            started: false,
            last_kind: TickKind::Startup,
            last_reacted_seq: None,
            metrics: MetricsCollector::new(cfg.mode, duration_ms(cfg.control_period), c),
            cfg,
        })
    }

    /// Replaces the state predictor (e.g. `Reflex` timing with [`Stale`] state, an ablation).
    pub fn with_predictor(mut self, predictor: Box<dyn StatePredictor>) -> Self {
        self.predictor = predictor;
        self
    }

    /// Installs a chunk-boundary blender.
    pub fn with_blender(mut self, blender: Box<dyn ChunkBlender>) -> Self {
        self.blender = blender;
        self
    }

    /// The configuration.
    pub fn config(&self) -> &ControlConfig {
        &self.cfg
    }

    /// The running latency estimate τ̄_inf.
    pub fn latency_estimate(&self) -> Duration {
        self.estimator.estimate()
    }

    /// The launch point the mode would use now: launch when this many actions are left.
    /// `Reflex`: `K = ceil(τ̄_inf / τ_step)` clamped to `[1, C]`; `AsyncNaive`: fixed; `Sync`: 0.
    pub fn overlap_k(&self) -> usize {
        match self.cfg.mode {
            Mode::Sync => 0,
            Mode::AsyncNaive => self.cfg.naive_k(),
            Mode::Reflex => {
                let est = self.estimator.estimate().as_nanos();
                let step = self.cfg.control_period.as_nanos();
                let k = est.div_ceil(step);
                (k.min(self.cfg.chunk_len as u128) as usize).max(1)
            }
        }
    }

    /// Actions left in the queue.
    pub fn queue_len(&self) -> usize {
        self.queue.len()
    }

    /// The in-flight inference, if any.
    pub fn in_flight(&self) -> Option<InFlight> {
        self.in_flight
    }

    /// Whether a completed chunk waits to be swapped in.
    pub fn has_pending_chunk(&self) -> bool {
        self.pending_chunk.is_some()
    }

    /// The fault that stopped new inferences, if any.
    pub fn fault(&self) -> Option<&SchedError> {
        self.fault.as_ref()
    }

    /// The last command issued (`None` before the first).
    pub fn last_command(&self) -> Option<&[f32]> {
        self.has_command.then_some(&self.command[..])
    }

    /// Snapshot of the metrics so far.
    pub fn metrics(&self) -> Metrics {
        self.metrics.snapshot(self.fault.as_ref())
    }

    /// `(len, capacity)` of the latency and reaction sample vectors (tests of what grows).
    #[cfg(test)]
    pub(crate) fn sample_buffers(&self) -> [(usize, usize); 2] {
        let m = &self.metrics;
        [
            (m.latency_ms.len(), m.latency_ms.capacity()),
            (m.reaction_ms.len(), m.reaction_ms.capacity()),
        ]
    }

    /// Adds a tracking-error sample (mean squared error over joints) for the most recent
    /// tick; counted only if that tick was an action or stall tick.
    pub fn record_tracking_error(&mut self, mean_sq_error: f64) {
        if matches!(self.last_kind, TickKind::Action | TickKind::Stall) && mean_sq_error.is_finite()
        {
            self.metrics.tracking_sq_sum += mean_sq_error;
            self.metrics.tracking_n += 1;
        }
    }

    /// One control tick at time `now` with the robot's measured `sensor` state.
    ///
    /// Order: (1) poll the backend for the in-flight chunk; (2) abandon it if past the hang
    /// timeout; (3) swap the pending chunk in if the queue is empty; (4) launch the next
    /// inference if the mode's launch rule holds; (5) execute the next action, or stall, or
    /// hold after a fault. Faults are recorded, not returned: the error result is only for
    /// misuse (a sensor vector of the wrong length or with NaN/Inf).
    pub fn tick(
        &mut self,
        now: Duration,
        sensor: &[f32],
        backend: &mut dyn InferenceBackend,
    ) -> Result<TickOutput<'_>, SchedError> {
        if sensor.len() != self.cfg.action_dim {
            return Err(SchedError::DimMismatch {
                what: "sensor state",
                expected: self.cfg.action_dim,
                got: sensor.len(),
            });
        }
        if !sensor.iter().all(|x| x.is_finite()) {
            return Err(SchedError::NonFinite {
                what: "sensor state",
            });
        }
        self.poll(now, backend);
        self.check_hang(now, backend);
        if self.queue.is_empty() && self.pending_chunk.is_some() {
            self.swap_in();
        }
        if self.should_launch() {
            self.launch(now, sensor, backend);
        }
        Ok(self.execute(now, sensor))
    }

    fn poll(&mut self, now: Duration, backend: &mut dyn InferenceBackend) {
        let Some(fl) = self.in_flight else { return };
        while let Some(c) = backend.poll(now) {
            if c.id != fl.id {
                continue; // a completion of an abandoned request
            }
            self.in_flight = None;
            match c.result {
                Ok(reply) => {
                    let latency = c
                        .finished
                        .saturating_sub(fl.launch)
                        .saturating_sub(reply.frame_wait);
                    let late = c.finished > fl.due && !fl.during_startup;
                    self.accept(fl.id, reply, latency, late);
                }
                Err(e) => self.fail(e),
            }
            return;
        }
    }

    fn accept(&mut self, id: u64, reply: ChunkReply, latency: Duration, late: bool) {
        self.metrics.latency_ms.push(duration_ms(latency));
        self.estimator.observe(latency);
        let (c, d) = (self.cfg.chunk_len, self.cfg.action_dim);
        let n = reply.chunk.len();
        let valid = if !n.is_multiple_of(d) || n / d < c {
            Err(SchedError::ChunkShape {
                got: n,
                action_dim: d,
                min_actions: c,
            })
        } else if !reply.chunk[..c * d].iter().all(|x| x.is_finite()) {
            Err(SchedError::NonFinite {
                what: "policy chunk",
            })
        } else {
            Ok(())
        };
        if let Err(e) = valid {
            self.fail(e);
        } else {
            self.pending.copy_from_slice(&reply.chunk[..c * d]);
            self.pending_chunk = Some(ChunkInfo {
                id,
                frame: reply.frame,
            });
            self.metrics.counts.chunks_completed += 1;
            if late {
                self.metrics.counts.deadline_misses += 1;
            }
            self.retries_used = 0;
        }
        self.spare_chunk = reply.chunk;
        self.spare_state = reply.state;
    }

    fn fail(&mut self, e: SchedError) {
        self.metrics.counts.policy_errors += 1;
        if self.retries_used < self.cfg.max_retries {
            self.retries_used += 1;
        } else if self.fault.is_none() {
            self.fault = Some(e);
        }
    }

    fn check_hang(&mut self, now: Duration, backend: &mut dyn InferenceBackend) {
        let Some(fl) = self.in_flight else { return };
        let waited = now.saturating_sub(fl.launch);
        if waited >= self.cfg.hang_timeout {
            backend.cancel(fl.id);
            self.in_flight = None;
            self.metrics.counts.hangs += 1;
            self.fail(SchedError::PolicyHang { waited });
        }
    }

    fn swap_in(&mut self) {
        let previous = self.has_command.then_some(&self.command[..]);
        self.blender
            .blend(previous, &mut self.pending, self.cfg.action_dim);
        // C actions into a ring of capacity C: cannot fail.
        let loaded = self.queue.load(&self.pending);
        debug_assert!(loaded.is_ok());
        self.queue_chunk = self.pending_chunk.take();
        self.queue_index = 0;
        self.metrics.counts.chunks_executed += 1;
    }

    fn should_launch(&self) -> bool {
        if self.fault.is_some() || self.in_flight.is_some() || self.pending_chunk.is_some() {
            return false;
        }
        let left = self.queue.len();
        match self.cfg.mode {
            Mode::Sync => left == 0,
            Mode::AsyncNaive | Mode::Reflex => left <= self.overlap_k(),
        }
    }

    fn launch(&mut self, now: Duration, sensor: &[f32], backend: &mut dyn InferenceBackend) {
        let k = self.overlap_k();
        self.metrics.record_k(k);
        let left = self.queue.len() as u32;
        let horizon = self.cfg.control_period * left;
        let last_commanded = self
            .queue
            .back()
            .or(self.has_command.then_some(&self.command[..]));
        let ctx = PredictContext {
            now,
            horizon,
            sensor_state: sensor,
            last_commanded,
        };
        self.predictor.predict(&ctx, &mut self.predicted);
        let mut state = std::mem::take(&mut self.spare_state);
        state.clear();
        state.extend_from_slice(&self.predicted);
        let id = self.next_id;
        self.next_id += 1;
        let request = InferenceRequest {
            id,
            launch_time: now,
            state,
            chunk_buf: std::mem::take(&mut self.spare_chunk),
        };
        self.metrics.counts.chunks_launched += 1;
        match backend.launch(request) {
            Ok(()) => {
                self.in_flight = Some(InFlight {
                    id,
                    launch: now,
                    due: now + horizon,
                    during_startup: !self.started,
                })
            }
            Err(e) => self.fail(e),
        }
    }

    fn execute(&mut self, now: Duration, sensor: &[f32]) -> TickOutput<'_> {
        let kind = if self.queue.pop_front_into(&mut self.command) {
            self.has_command = true;
            self.started = true;
            if self.queue_index == 0
                && let Some(info) = self.queue_chunk
                && self.last_reacted_seq.is_none_or(|s| info.frame.seq > s)
            {
                let reaction = now.saturating_sub(info.frame.capture_time);
                self.metrics.reaction_ms.push(duration_ms(reaction));
                self.last_reacted_seq = Some(info.frame.seq);
            }
            self.queue_index += 1;
            self.metrics.counts.action_ticks += 1;
            TickKind::Action
        } else if self.fault.is_some() {
            if self.cfg.hold == HoldPolicy::CurrentPosition || !self.has_command {
                self.command.copy_from_slice(sensor);
            }
            self.has_command = true;
            self.metrics.counts.hold_ticks += 1;
            TickKind::Hold
        } else if !self.started {
            self.metrics.counts.startup_ticks += 1;
            TickKind::Startup
        } else {
            self.metrics.counts.stall_ticks += 1;
            // A stall after a non-stall tick starts a new stall event.
            if self.last_kind != TickKind::Stall {
                self.metrics.counts.stall_events += 1;
            }
            TickKind::Stall
        };
        self.last_kind = kind;
        let acting = matches!(kind, TickKind::Action | TickKind::Hold);
        TickOutput {
            kind,
            command: acting.then_some(&self.command[..]),
            chunk: (kind == TickKind::Action)
                .then(|| self.queue_chunk.map(|c| c.id))
                .flatten(),
            index: self.queue_index.saturating_sub(1),
        }
    }
}
