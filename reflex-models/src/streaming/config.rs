//! The policy's configuration: layout sizes, execution strategy, history policy.

use reflex_cache::HistoryPolicy;
use serde::{Deserialize, Serialize};

use super::StreamingModel;

/// How `act` produces a chunk (DESIGN.md §4, inference strategies).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
pub enum Strategy {
    /// Re-encodes every frame of the window at every `act` (from the stored raw frames), then
    /// denoises over the merged buffer built from those fresh encodings: the oracle.
    Standard,
    /// Reflex's cache, but the dynamic region's K/V written at the first denoising step is
    /// reused by every later step (queries still come from the current `x_t`). Deliberately
    /// wrong (those K/V depend on the timestep): the ablation's baseline.
    NaiveCache,
    /// Incremental prefill (each frame encoded once, when it arrives), ring window, merge, and
    /// the dynamic region rewritten at every denoising step.
    #[default]
    Reflex,
}

impl Strategy {
    /// Every strategy, in the ablation's order.
    pub const ALL: [Strategy; 3] = [Strategy::Standard, Strategy::NaiveCache, Strategy::Reflex];

    /// Whether `observe` encodes frames into the ring (Reflex and NaiveCache) rather than only
    /// storing them (Standard encodes at `act`).
    pub fn encodes_on_observe(self) -> bool {
        self != Strategy::Standard
    }
}

/// The policy's configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamConfig {
    /// `N`: frames in the sliding window.
    pub max_frames: usize,
    /// `L`: tokens of the pinned instruction `P` (0: none).
    pub prefix_len: usize,
    /// `F`: tokens per frame ([`StreamConfig::frame_len_for`] computes it).
    pub frame_len: usize,
    /// How `act` runs.
    pub strategy: Strategy,
    /// Whether frames attend older frames when encoded (`Causal`: exact only until the first
    /// eviction; reported per chunk).
    pub history: HistoryPolicy,
    /// Euler steps per chunk; `None`: the model's configured number.
    pub steps: Option<usize>,
    /// Wait for the device at the end of every timed stage (`observe`'s encode; `act`'s
    /// prefill, merge, per-chunk work and Euler loop), so [`crate::streaming::ActTiming`] and
    /// `Observed::time` hold device time, not only the time to launch the work: GPU backends
    /// run asynchronously. Off by default (the CPU backends finish each op before returning).
    pub timed_stages: bool,
    /// Record the chunk's work after the merge and the head rows of `D` (`begin_chunk`, the
    /// masks, every Euler step) once as a device graph ([`burn::tensor::capture`]) and replay it for
    /// every later chunk of the same merged layout: on CUDA one graph launch replaces the loop's
    /// thousands of kernel launches. The first chunk of a layout runs as usual, the second
    /// records; a new layout, strategy, state length, thread or moved cache buffer records
    /// again. Off by default; on flex a replay re-runs the same ops (same bits); burn-ndarray
    /// never reports a buffer unique, so there every merge counts as a moved buffer and the loop
    /// always runs unrecorded.
    pub capture_loop: bool,
    /// Record `observe`'s encode of a new frame (vision tower, projector, token lookup, the VLM
    /// layers over `[P; frame]`) once as a device graph and replay it for every later frame of
    /// the same layout (image shape, camera and token masks, pinned prefix): on CUDA one graph
    /// launch replaces the encode's ~1,000 kernel launches. The first frame of a layout
    /// encodes as usual, the second records. `FrameLocal` only (a `Causal` frame's context
    /// changes with the window); Standard never encodes on observe. Off by default; on flex a
    /// replay re-runs the same ops (same bits).
    pub capture_observe: bool,
    /// Write the head rows of `D` (SmolVLA's state token) inside the chunk's loop work, so that
    /// a recorded loop holds them too (on by default). Off: they are written before the loop and
    /// outside any recording, as before 2026-12-22 (an A/B knob: on CUDA that head is ~0.5k
    /// launches per chunk). The bits are the same either way.
    pub head_in_loop: bool,
}

impl StreamConfig {
    /// A Reflex, `FrameLocal` configuration with the model's steps.
    pub fn new(max_frames: usize, prefix_len: usize, frame_len: usize) -> Self {
        Self {
            max_frames,
            prefix_len,
            frame_len,
            strategy: Strategy::Reflex,
            history: HistoryPolicy::FrameLocal,
            steps: None,
            timed_stages: false,
            capture_loop: false,
            capture_observe: false,
            head_in_loop: true,
        }
    }

    /// `F` for frames of `cameras` images and `text` prompt tokens on `model`.
    pub fn frame_len_for<M: StreamingModel + ?Sized>(
        model: &M,
        cameras: usize,
        text: usize,
    ) -> usize {
        model.frame_len(cameras, text)
    }

    /// With another strategy.
    pub fn with_strategy(mut self, strategy: Strategy) -> Self {
        self.strategy = strategy;
        self
    }

    /// With another history policy.
    pub fn with_history(mut self, history: HistoryPolicy) -> Self {
        self.history = history;
        self
    }

    /// With [`StreamConfig::timed_stages`] set.
    pub fn with_timed_stages(mut self, timed: bool) -> Self {
        self.timed_stages = timed;
        self
    }

    /// With [`StreamConfig::capture_loop`] set.
    pub fn with_capture_loop(mut self, capture: bool) -> Self {
        self.capture_loop = capture;
        self
    }

    /// With [`StreamConfig::head_in_loop`] set.
    pub fn with_head_in_loop(mut self, in_loop: bool) -> Self {
        self.head_in_loop = in_loop;
        self
    }

    /// With [`StreamConfig::capture_observe`] set.
    pub fn with_capture_observe(mut self, capture: bool) -> Self {
        self.capture_observe = capture;
        self
    }

    /// With a fixed number of Euler steps.
    pub fn with_steps(mut self, steps: usize) -> Self {
        self.steps = Some(steps);
        self
    }
}
