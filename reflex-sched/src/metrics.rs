//! Control-loop metrics (definitions in the crate docs) and their JSON form.

use serde::{Deserialize, Serialize};

use crate::control::Mode;
use crate::error::SchedError;
use crate::estimator::nearest_rank;

/// Summary statistics of a sample, in milliseconds. Quantiles are nearest-rank.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Percentiles {
    /// Number of samples.
    pub count: usize,
    /// Mean.
    pub mean: f64,
    /// Median.
    pub p50: f64,
    /// 95th percentile.
    pub p95: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Maximum.
    pub max: f64,
}

impl Percentiles {
    /// Statistics of `samples`; `None` when empty.
    pub fn from_samples(samples: &[f64]) -> Option<Self> {
        if samples.is_empty() {
            return None;
        }
        let mut s = samples.to_vec();
        s.sort_by(f64::total_cmp);
        let q = |q: f64| s[nearest_rank(q, s.len())];
        Some(Self {
            count: s.len(),
            mean: s.iter().sum::<f64>() / s.len() as f64,
            p50: q(0.50),
            p95: q(0.95),
            p99: q(0.99),
            max: s[s.len() - 1],
        })
    }
}

/// The range of the overlap K over a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct OverlapStats {
    /// K at the last launch.
    pub last: usize,
    /// Smallest K used.
    pub min: usize,
    /// Largest K used.
    pub max: usize,
}

/// What a control-loop run measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Scheduling mode.
    pub mode: Mode,
    /// τ_step in milliseconds.
    pub control_period_ms: f64,
    /// C, actions executed per chunk.
    pub chunk_len: usize,
    /// Counted ticks: action ticks + stall ticks (start-up and hold ticks excluded).
    pub ticks: u64,
    /// Ticks before the first action was executed.
    pub startup_ticks: u64,
    /// Ticks that executed an action.
    pub action_ticks: u64,
    /// Ticks with no action ready (after start-up, before any fault).
    pub stall_ticks: u64,
    /// Maximal runs of consecutive stall ticks.
    pub stall_events: u64,
    /// Ticks holding position after a fault.
    pub hold_ticks: u64,
    /// `stall_ticks / ticks` (0 when no tick was counted).
    pub stall_rate: f64,
    /// Inferences launched.
    pub chunks_launched: u64,
    /// Inferences that returned a valid chunk.
    pub chunks_completed: u64,
    /// Chunks swapped into the action queue.
    pub chunks_executed: u64,
    /// Completed inferences whose chunk was ready only after the queue had run dry.
    pub deadline_misses: u64,
    /// Inferences that failed (error, invalid chunk, hang, stale frame, ...).
    pub policy_errors: u64,
    /// Inferences abandoned at the hang timeout.
    pub hangs: u64,
    /// Inference latency (launch → chunk ready, less any wait for the first frame), ms.
    pub inference_latency_ms: Option<Percentiles>,
    /// Reaction latency (capture → first executed action conditioned on it), ms.
    pub reaction_latency_ms: Option<Percentiles>,
    /// Root mean square tracking error over counted ticks and joints, if the robot reports it.
    pub tracking_rmse: Option<f64>,
    /// The overlap K used at launches (`None` before the first launch).
    pub overlap_k: Option<OverlapStats>,
    /// The fault that stopped the loop, if any.
    pub fault: Option<String>,
}

impl Metrics {
    /// Pretty JSON.
    pub fn to_json_pretty(&self) -> Result<String, SchedError> {
        Ok(serde_json::to_string_pretty(self)?)
    }
}

/// Chunks whose latency samples fit before the sample vectors first reallocate.
pub(crate) const SAMPLE_RESERVE: usize = 1024;

/// Accumulates a run's metrics. The counters (and the overlap range) are kept in `counts`, a
/// [`Metrics`] whose derived fields (ticks, stall rate, percentiles, RMSE, fault) are filled
/// in only by [`MetricsCollector::snapshot`]. The two sample vectors keep every sample (exact
/// percentiles): they are reserved for [`SAMPLE_RESERVE`] chunks and grow by at most one entry
/// per completed chunk, never per tick.
#[derive(Debug, Clone)]
pub(crate) struct MetricsCollector {
    pub counts: Metrics,
    pub latency_ms: Vec<f64>,
    pub reaction_ms: Vec<f64>,
    pub tracking_sq_sum: f64,
    pub tracking_n: u64,
}

impl MetricsCollector {
    pub(crate) fn new(mode: Mode, control_period_ms: f64, chunk_len: usize) -> Self {
        Self {
            counts: Metrics {
                mode,
                control_period_ms,
                chunk_len,
                ticks: 0,
                startup_ticks: 0,
                action_ticks: 0,
                stall_ticks: 0,
                stall_events: 0,
                hold_ticks: 0,
                stall_rate: 0.0,
                chunks_launched: 0,
                chunks_completed: 0,
                chunks_executed: 0,
                deadline_misses: 0,
                policy_errors: 0,
                hangs: 0,
                inference_latency_ms: None,
                reaction_latency_ms: None,
                tracking_rmse: None,
                overlap_k: None,
                fault: None,
            },
            latency_ms: Vec::with_capacity(SAMPLE_RESERVE),
            reaction_ms: Vec::with_capacity(SAMPLE_RESERVE),
            tracking_sq_sum: 0.0,
            tracking_n: 0,
        }
    }

    pub(crate) fn record_k(&mut self, k: usize) {
        self.counts.overlap_k = Some(match self.counts.overlap_k {
            None => OverlapStats {
                last: k,
                min: k,
                max: k,
            },
            Some(o) => OverlapStats {
                last: k,
                min: o.min.min(k),
                max: o.max.max(k),
            },
        });
    }

    pub(crate) fn snapshot(&self, fault: Option<&SchedError>) -> Metrics {
        let c = &self.counts;
        let ticks = c.action_ticks + c.stall_ticks;
        Metrics {
            ticks,
            stall_rate: if ticks == 0 {
                0.0
            } else {
                c.stall_ticks as f64 / ticks as f64
            },
            inference_latency_ms: Percentiles::from_samples(&self.latency_ms),
            reaction_latency_ms: Percentiles::from_samples(&self.reaction_ms),
            tracking_rmse: (self.tracking_n > 0)
                .then(|| (self.tracking_sq_sum / self.tracking_n as f64).sqrt()),
            fault: fault.map(|e| e.to_string()),
            ..c.clone()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_nearest_rank() {
        let s: Vec<f64> = (1..=100).map(f64::from).collect();
        let p = Percentiles::from_samples(&s).unwrap();
        assert_eq!((p.p50, p.p95, p.p99, p.max), (50.0, 95.0, 99.0, 100.0));
        assert!((p.mean - 50.5).abs() < 1e-12);
        assert_eq!(Percentiles::from_samples(&[]), None);
        let one = Percentiles::from_samples(&[7.0]).unwrap();
        assert_eq!((one.p50, one.p99), (7.0, 7.0));
    }

    #[test]
    fn metrics_json_round_trip() {
        let mut c = MetricsCollector::new(Mode::Reflex, 20.0, 50);
        c.counts.action_ticks = 9;
        c.counts.stall_ticks = 1;
        c.latency_ms.push(52.0);
        c.record_k(3);
        c.record_k(2);
        c.tracking_sq_sum = 4.0;
        c.tracking_n = 1;
        let m = c.snapshot(Some(&SchedError::PerceptionStopped));
        assert_eq!(m.ticks, 10);
        assert!((m.stall_rate - 0.1).abs() < 1e-12);
        assert_eq!(m.tracking_rmse, Some(2.0));
        assert_eq!(
            m.overlap_k,
            Some(OverlapStats {
                last: 2,
                min: 2,
                max: 3
            })
        );
        assert_eq!(m.fault.as_deref(), Some("perception stopped"));
        let j = m.to_json_pretty().unwrap();
        assert_eq!(serde_json::from_str::<Metrics>(&j).unwrap(), m);
    }
}
