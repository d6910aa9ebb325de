//! # reflex-sched
//!
//! The control side of Reflex (DESIGN.md §4), free of any tensor library: an injectable
//! clock, the async perception/policy pipeline, the adaptive overlap scheduler with
//! future-conditional state, a simulated robot on a moving-target task, and the 50 Hz
//! control-loop metrics. Any policy plugs in through the [`Policy`] trait; the real streaming
//! policy (`reflex-models`) through an adapter such as [`FnPolicy`] on the policy thread and
//! a [`Perception`] whose `encode` calls its `observe` on the perception thread.
//!
//! ## Modes
//!
//! The robot executes one action per control tick (period τ_step) from a queue holding one
//! chunk of C actions. The modes differ in when the next inference is launched and which
//! state it is conditioned on:
//!
//! | mode | launch when actions left ≤ | state passed to the policy |
//! |---|---|---|
//! | [`Mode::Sync`] | 0 (the robot waits for every chunk) | sensor state ([`Stale`], accurate: the robot is waiting) |
//! | [`Mode::AsyncNaive`] | a fixed point, [`ControlConfig::naive_launch_remaining`] (default C/2) | sensor state at launch ([`Stale`]) |
//! | [`Mode::Reflex`] | K = ceil(τ̄_inf / τ_step), clamped to [1, C] | ŝ(t+Δ) ≈ last commanded action ([`LastCommanded`]) |
//!
//! The predictor is pluggable ([`StatePredictor`], [`ControlLoop::with_predictor`]), e.g. to
//! ablate Reflex's timing from its state.
//!
//! ## Algorithm 1 (adaptive overlap), as [`ControlLoop::tick`] runs it
//!
//! Each tick at time `t`, in this order:
//! 1. **Poll.** If the in-flight inference finished (completion time ≤ t), its latency
//!    `finished − launch` feeds the estimate τ̄_inf ([`EstimatorConfig`]: an EWMA, or a
//!    nearest-rank quantile over a sliding window; the default is p95 of the last 32) and
//!    its first C actions are validated (shape, finite) and stored as the pending chunk.
//! 2. **Hang check.** An inference older than [`ControlConfig::hang_timeout`] is cancelled and
//!    counted as a fault.
//! 3. **Swap.** If the queue is empty and a chunk is pending, it is swapped in through the
//!    [`ChunkBlender`] hook (default [`NoBlend`]; [`LinearBlend`] cross-fades).
//! 4. **Launch.** If nothing is in flight or pending and the mode's rule holds (table above),
//!    the predictor computes the state for Δ = (actions left) × τ_step ahead and the request
//!    is launched. With K actions left the chunk is due K·τ_step later, so **a Reflex chunk
//!    whose latency is ≤ K·τ_step never stalls the robot**.
//! 5. **Execute** the next action; else hold (after a fault) or stall.
//!
//! One inference is in flight at a time. Before the first sample τ̄_inf is
//! [`ControlConfig::latency_prior`] (default 0, so K = 1 until the first chunk returns).
//!
//! ## Metrics ([`Metrics`]), exactly as counted
//!
//! - **Tick kinds.** *Start-up*: before the first action of the run (every mode waits for its
//!   first chunk; not counted). *Action*: an action was executed. *Stall*: no action was
//!   ready and no fault is active. *Hold*: a fault stopped new chunks and the queue is empty;
//!   a hold command is issued ([`HoldPolicy`]) and the tick is not a stall.
//! - **Stall rate** = stall ticks / (action ticks + stall ticks). **Stall events** count
//!   maximal runs of consecutive stall ticks (Sync has one per chunk boundary).
//! - **Inference latency** = completion time − launch time of each inference that returned a
//!   chunk, less any time it waited for the very first frame to be published (start-up)
//!   (p50/p95/p99 by nearest rank, in ms). On the threaded pipeline the completion is
//!   stamped on the policy thread; in simulation it is launch + the policy's latency.
//! - **Deadline miss**: an inference is due when the queue would run dry, `launch + (actions
//!   left at launch) × τ_step`; a completed inference that finished after its due time is a
//!   miss. Sync launches with an empty queue, so every Sync inference misses by design.
//!   Inferences launched during start-up (before the first action) are not counted.
//! - **Reaction latency**: for each chunk, execution time of its first action − capture time
//!   of the frame it was conditioned on (the newest frame published when the inference
//!   started). A chunk conditioned on a frame already reacted to (perception produced
//!   nothing newer) adds no sample.
//! - **Tracking error**: RMS over counted ticks and joints of `q − target`, measured at the
//!   end of each control period ([`SimRobot`] on the [`MovingTarget`] task).
//!
//! ## Threading and the handoff ([`Pipeline`])
//!
//! A perception thread captures and encodes the newest frame every frame period and only then
//! publishes it to a [`FrameHandoff`]: the writer fills a private buffer and swaps it in under
//! a short lock; readers copy the front buffer under the same lock, so the policy side never
//! sees a half-written slot (for a real VLA, the K/V slot is written by `encode` before the
//! frame is announced). The newest frame wins: unread frames are overwritten and counted. A
//! policy thread takes one request at a time from a single-slot mailbox, reads the newest
//! frame, runs the policy and replies through another single-slot mailbox; the control loop
//! (the caller's thread, [`run_control_loop`]) polls it each tick and never blocks. No queue
//! grows: every queue holds one item, the action queue is a fixed ring of C actions
//! ([`ActionRing`]), request/chunk buffers circulate and come back. The one thing that grows
//! is the metrics' sample record: one `f64` of inference latency and at most one of reaction
//! latency per completed chunk (not per tick), kept in full so that [`Metrics`]' percentiles
//! are exact over the whole run; both vectors are reserved for 1,024 chunks, so a tick
//! allocates nothing until a run passes 1,024 chunks, after which the tick that records a
//! chunk may reallocate them (amortised doubling: 8 bytes per chunk, ≈ 1.4 MB a day at one
//! chunk a second; the unit test `metric_samples_grow_per_chunk_within_their_reservation`
//! checks one sample per chunk and no reallocation over a 6,000-tick run). Stage calls run
//! under `catch_unwind`; errors and panics become [`SchedError`] values. Shutdown (explicit, on
//! drop, or via [`StopSignal`]) joins each thread within a timeout and reports a thread stuck in
//! a stage call as detached instead of hanging.
//!
//! ## Time
//!
//! Every timestamp (capture, launch, completion, tick), every latency and deadline, the hang
//! timeout and the pacing of ticks and frames read the injected [`Clock`]. The threaded
//! [`Pipeline`]'s blocking waits do not: the policy thread's wait for a request or a new frame
//! (`Condvar::wait_timeout_while`, bounded by the poll interval) and the shutdown timeout
//! (`recv_timeout`) run on the real clock. They only bound how long a thread sleeps before
//! re-checking its stop flag; no metric is derived from them (see [`Clock`]).
//!
//! ## Determinism
//!
//! [`ControlLoop`] never reads a clock: the driver passes the tick time. [`SimulatedBackend`]
//! completes an inference at `start + latency` of simulated time and [`SteppedPerception`]
//! publishes frames at their simulated times, so [`Scenario`] runs on a [`MockClock`] are
//! exactly reproducible and take milliseconds; [`run_responsiveness`] builds the paper's
//! responsiveness table from them.
//!
//! ## Measured: the responsiveness table
//!
//! `cargo run --release -p reflex-sched --example responsiveness` (simulated time on a
//! [`MockClock`], so the numbers are exact and the same on any machine; 50 Hz, C = 50, 120 s
//! simulated per row, seed 0; the whole table takes well under a second of wall time):
//!
//! | mode | latency | inference p50 / p99 (ms) | reaction p50 / p95 (ms) | stall % | deadline misses | tracking RMSE |
//! |---|---|---|---|---|---|---|
//! | Sync | fixed 52 ms | 52 / 52 | 60 / 60 | 5.65 | 113 / 114 | 0.3970 |
//! | AsyncNaive | fixed 52 ms | 52 / 52 | 500 / 500 | 0.00 | 0 / 121 | 0.5663 |
//! | Reflex | fixed 52 ms | 52 / 52 | 60 / 60 | 0.00 | 0 / 120 | 0.3714 |
//! | Sync | fixed 135 ms | 135 / 135 | 140 / 140 | 12.26 | 105 / 106 | 0.4752 |
//! | AsyncNaive | fixed 135 ms | 135 / 135 | 500 / 500 | 0.00 | 0 / 121 | 0.5637 |
//! | Reflex | fixed 135 ms | 135 / 135 | 140 / 140 | 0.00 | 0 / 120 | 0.4151 |
//! | Sync | 52±20 ms | 51 / 70 | 60 / 80 | 5.84 | 112 / 113 | 0.4012 |
//! | AsyncNaive | 52±20 ms | 52 / 71 | 500 / 500 | 0.00 | 0 / 121 | 0.5668 |
//! | Reflex | 52±20 ms | 52 / 71 | 80 / 80 | 0.00 | 0 / 120 | 0.3821 |
//! | Sync | heavy tail, p50 52 ms | 51 / 109 | 60 / 100 | 6.50 | 112 / 113 | 0.4073 |
//! | AsyncNaive | heavy tail, p50 52 ms | 52 / 128 | 500 / 500 | 0.00 | 0 / 121 | 0.5668 |
//! | Reflex | heavy tail, p50 52 ms | 52 / 128 | 100 / 140 | 0.15 | 6 / 120 | 0.4022 |
//! | Sync | step 52→135 ms | 135 / 135 | 140 / 140 | 10.56 | 107 / 108 | 0.4580 |
//! | AsyncNaive | step 52→135 ms | 135 / 135 | 500 / 500 | 0.00 | 0 / 121 | 0.5663 |
//! | Reflex | step 52→135 ms | 135 / 135 | 140 / 140 | 0.13 | 2 / 120 | 0.4057 |
//!
//! Reflex never stalls under fixed or bounded-jitter latency (52 ms and 135 ms, K = 3 and 7
//! ticks) and keeps Sync's reaction latency without Sync's stalls (5.7–12.3 %). AsyncNaive
//! never stalls either, but its early chunk waits until the queue runs dry (reaction ≈ C/2 ·
//! τ_step = 500 ms) and was conditioned on the sensor state at launch, so it tracks worst.
//! Reflex's residual stalls (0.13–0.15 %) need a latency above K·τ_step: the heavy tail's
//! outliers, and the step change before the estimate (and K) catches up.

mod backend;
mod blend;
mod clock;
mod control;
mod error;
mod estimator;
mod frame;
mod handoff;
mod latency;
mod mailbox;
mod metrics;
mod perception;
mod pipeline;
mod policy;
mod predictor;
mod responsiveness;
mod ring;
mod rng;
mod robot;
mod runner;
mod scenario;
mod synthetic;
mod task;

pub use backend::{ChunkReply, Completion, InferenceBackend, InferenceRequest, SimulatedBackend};
pub use blend::{ChunkBlender, LinearBlend, NoBlend};
pub use clock::{Clock, MockClock, MonotonicClock};
pub use control::{ControlConfig, ControlLoop, HoldPolicy, InFlight, Mode, TickKind, TickOutput};
pub use error::{SchedError, Stage};
pub use estimator::{EstimatorConfig, LatencyEstimator};
pub use frame::{FrameMeta, Observation};
pub use handoff::{FrameHandoff, HandoffRead, HandoffStats};
pub use latency::{LatencyDist, duration_ms, ms_to_duration};
pub use metrics::{Metrics, OverlapStats, Percentiles};
pub use perception::{Perception, SteppedPerception};
pub use pipeline::{Pipeline, PipelineConfig, ShutdownReport, StageExit};
pub use policy::{ChunkTiming, FnPolicy, Policy, PolicyInput};
pub use predictor::{LastCommanded, PredictContext, PredictorKind, Stale, StatePredictor};
pub use responsiveness::{
    LatencyCase, ResponsivenessConfig, ResponsivenessReport, ResponsivenessRow, run_responsiveness,
};
pub use ring::ActionRing;
pub use rng::SplitMix64;
pub use robot::SimRobot;
pub use runner::{
    Robot, RunOptions, RunOutcome, StopReason, StopSignal, TickRecord, run_control_loop,
};
pub use scenario::Scenario;
pub use synthetic::{ChunkPlanner, FaultKind, HoldState, SyntheticPolicy};
pub use task::{MovingTarget, OraclePlanner, SimCamera, TaskConfig};
