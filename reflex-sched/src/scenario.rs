//! One simulated episode on the mock clock: moving target, simulated camera, synthetic oracle
//! policy, simulated robot. Deterministic for a given configuration and seed.

use std::sync::Arc;
use std::time::Duration;

use crate::backend::SimulatedBackend;
use crate::clock::MockClock;
use crate::control::{ControlConfig, ControlLoop};
use crate::error::SchedError;
use crate::handoff::FrameHandoff;
use crate::latency::LatencyDist;
use crate::perception::SteppedPerception;
use crate::policy::Policy;
use crate::robot::SimRobot;
use crate::runner::{RunOptions, RunOutcome, run_control_loop};
use crate::synthetic::{FaultKind, SyntheticPolicy};
use crate::task::{MovingTarget, OraclePlanner, SimCamera, TaskConfig};

/// A simulated episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// The control loop.
    pub control: ControlConfig,
    /// Latency of the synthetic policy.
    pub latency: LatencyDist,
    /// Seed of the latency draws and the target path.
    pub seed: u64,
    /// Simulated length.
    pub duration: Duration,
    /// Target, robot and planner.
    pub task: TaskConfig,
    /// Camera period.
    pub frame_period: Duration,
    /// Capture → frame published.
    pub encode_latency: Duration,
    /// Refuse to infer on frames older than this.
    pub max_frame_age: Option<Duration>,
    /// Scripted policy faults (call index, kind).
    pub faults: Vec<(u64, FaultKind)>,
    /// The camera fails from this time on.
    pub camera_fail_at: Option<Duration>,
    /// The camera produces no new frames from this time on.
    pub camera_freeze_at: Option<Duration>,
    /// Hold commands issued after a fault before stopping.
    pub hold_ticks_after_fault: u64,
    /// Keep a per-tick trace.
    pub record_trace: bool,
}

impl Scenario {
    /// A 20 s episode with the default task, a frame per control tick, no encode latency,
    /// no faults.
    pub fn new(control: ControlConfig, latency: LatencyDist) -> Self {
        let frame_period = control.control_period;
        Self {
            control,
            latency,
            seed: 0,
            duration: Duration::from_secs(20),
            task: TaskConfig::default(),
            frame_period,
            encode_latency: Duration::ZERO,
            max_frame_age: None,
            faults: Vec::new(),
            camera_fail_at: None,
            camera_freeze_at: None,
            hold_ticks_after_fault: 1,
            record_trace: false,
        }
    }

    /// Number of control ticks in `duration`.
    pub fn ticks(&self) -> u64 {
        (self.duration.as_nanos() / self.control.control_period.as_nanos().max(1)) as u64
    }

    fn target(&self) -> Result<MovingTarget, SchedError> {
        MovingTarget::new(
            &self.task,
            self.control.action_dim,
            self.duration + Duration::from_secs(1),
            self.seed,
        )
    }

    /// The synthetic oracle policy of this scenario (horizon C).
    pub fn oracle_policy(&self) -> Result<SyntheticPolicy, SchedError> {
        let planner = OraclePlanner {
            max_speed: self.task.max_speed,
            control_period: self.control.control_period,
        };
        let mut p = SyntheticPolicy::new(
            self.control.action_dim,
            self.control.chunk_len,
            self.latency.clone(),
            self.seed,
            Box::new(planner),
        )?;
        for (call, kind) in &self.faults {
            p = p.with_fault(*call, *kind);
        }
        Ok(p)
    }

    /// Runs the episode with the synthetic oracle policy.
    pub fn run(&self) -> Result<RunOutcome, SchedError> {
        self.run_with_policy(Box::new(self.oracle_policy()?))
    }

    /// Runs the episode with `policy` (its latency is modelled, or measured and replayed in
    /// simulated time).
    pub fn run_with_policy(&self, policy: Box<dyn Policy>) -> Result<RunOutcome, SchedError> {
        let mut control = ControlLoop::new(self.control.clone())?;
        self.run_on(policy, &mut control)
    }

    /// Runs the episode on a given control loop (left as the run ends it).
    fn run_on(
        &self,
        policy: Box<dyn Policy>,
        control: &mut ControlLoop,
    ) -> Result<RunOutcome, SchedError> {
        let clock = MockClock::new();
        let target = self.target()?;
        let mut camera = SimCamera::new(target.clone());
        camera.fail_at = self.camera_fail_at;
        camera.freeze_at = self.camera_freeze_at;
        let handoff = Arc::new(FrameHandoff::new());
        let mut perception = SteppedPerception::new(
            Box::new(camera),
            handoff.clone(),
            self.frame_period,
            self.encode_latency,
        )?;
        let mut backend = SimulatedBackend::new(policy, handoff, self.max_frame_age);
        let time_constant = Duration::try_from_secs_f64(self.task.time_constant_ms / 1000.0)
            .map_err(|_| SchedError::InvalidConfig {
                field: "task.time_constant_ms",
                reason: "must be finite, >= 0 and fit a Duration",
            })?;
        let mut robot = SimRobot::tracking(target, self.control.control_period, time_constant);
        let opts = RunOptions {
            ticks: self.ticks(),
            hold_ticks_after_fault: self.hold_ticks_after_fault,
            record_trace: self.record_trace,
        };
        run_control_loop(
            &clock,
            control,
            &mut backend,
            &mut robot,
            Some(&mut perception),
            &opts,
            None,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::Mode;
    use crate::metrics::SAMPLE_RESERVE;

    /// The crate docs' claim: the metrics' sample vectors grow by at most one entry per
    /// completed chunk (never per tick) and stay within their reservation for 1,024 chunks, so
    /// no tick of such a run reallocates them.
    #[test]
    fn metric_samples_grow_per_chunk_within_their_reservation() {
        for mode in [Mode::Sync, Mode::AsyncNaive, Mode::Reflex] {
            let cfg = ControlConfig::new(mode, 10, 2, Duration::from_millis(20));
            let mut sc = Scenario::new(cfg.clone(), LatencyDist::jittered_ms(52.0, 20.0));
            sc.duration = Duration::from_secs(120);
            let mut control = ControlLoop::new(cfg).unwrap();
            let [lat0, react0] = control.sample_buffers();
            assert_eq!((lat0, react0), ((0, SAMPLE_RESERVE), (0, SAMPLE_RESERVE)));
            let out = sc
                .run_on(Box::new(sc.oracle_policy().unwrap()), &mut control)
                .unwrap();
            let m = &out.metrics;
            let [lat, react] = control.sample_buffers();
            assert!(m.ticks > 5_000, "{mode:?}: {} ticks", m.ticks);
            assert!(
                m.chunks_completed > 400,
                "{mode:?}: {} chunks",
                m.chunks_completed
            );
            assert_eq!(lat.0 as u64, m.chunks_completed, "{mode:?}");
            assert!(react.0 as u64 <= m.chunks_executed, "{mode:?}");
            assert_eq!(
                (lat.1, react.1),
                (SAMPLE_RESERVE, SAMPLE_RESERVE),
                "{mode:?}"
            );
        }
    }
}
