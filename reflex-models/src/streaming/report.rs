//! What the policy reports: per-act results and timings, counters, memory.

use std::time::Duration;

use burn::prelude::*;
use reflex_cache::{CacheBytes, CacheLayout, HistoryPolicy};
use serde::Serialize;

use super::Strategy;

/// Where one `act` spent its time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ActTiming {
    /// Frame encodes inside `act` (Standard re-encodes the window; zero for Reflex, whose
    /// prefill runs in `observe`).
    pub prefill: Duration,
    /// The merge (gather of `P` and the window into the merged buffer, keys rotated).
    pub merge: Duration,
    /// The state's check and the per-chunk, timestep-independent work (SmolVLA: the state token
    /// and the cross K/V); for a replayed loop ([`StreamConfig::capture_loop`]) the check only
    /// (and the head rows with [`StreamConfig::head_in_loop`] off), the rest is in `denoise`.
    ///
    /// [`StreamConfig::capture_loop`]: super::StreamConfig::capture_loop
    /// [`StreamConfig::head_in_loop`]: super::StreamConfig::head_in_loop
    pub prepare: Duration,
    /// The Euler loop.
    pub denoise: Duration,
    /// The whole call.
    pub total: Duration,
}

impl ActTiming {
    /// The component-wise mean of `timings` (zero for none).
    pub fn mean(timings: &[ActTiming]) -> ActTiming {
        let n = u32::try_from(timings.len().max(1)).unwrap_or(u32::MAX);
        let sum = |f: fn(&ActTiming) -> Duration| timings.iter().map(f).sum::<Duration>() / n;
        ActTiming {
            prefill: sum(|t| t.prefill),
            merge: sum(|t| t.merge),
            prepare: sum(|t| t.prepare),
            denoise: sum(|t| t.denoise),
            total: sum(|t| t.total),
        }
    }
}

/// One action chunk and how it was made.
#[derive(Debug, Clone)]
pub struct Chunk {
    /// `[H, max_action_dim]` f32, as the model's `sample_actions` returns them (a robot keeps
    /// the first `action_dim` columns).
    pub actions: Tensor<2>,
    /// `seq_id`s of the frames the merge saw, oldest first.
    pub frames: Vec<u64>,
    /// The strategy that produced it.
    pub strategy: Strategy,
    /// The history policy frames were encoded under.
    pub history: HistoryPolicy,
    /// `Causal` only: some cached frame attended frames that are no longer (or not in that order)
    /// before it in the window, so this chunk may differ from re-encoding the window. Never set
    /// under `FrameLocal` or `Standard`.
    pub drift_possible: bool,
    /// Where the time went.
    pub timing: ActTiming,
}

/// What `observe` did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Observed {
    /// The frame's label.
    pub seq_id: u64,
    /// Frames evicted by this push (0 or 1).
    pub evicted: usize,
    /// The evicted frame's label, if one was.
    pub evicted_seq_id: Option<u64>,
    /// Frames in the window after the push.
    pub window: usize,
    /// Whether the frame was encoded now (Reflex, NaiveCache) or only stored (Standard).
    pub encoded: bool,
    /// Time spent in the call (encode included).
    pub time: Duration,
}

/// Counters since construction.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct PolicyStats {
    /// Frames observed.
    pub frames_observed: u64,
    /// Frames evicted from the window.
    pub frames_evicted: u64,
    /// Frame encodes through the VLM (in `observe`, in `act` for Standard, and when a strategy
    /// switch rebuilds the ring).
    pub frame_encodes: u64,
    /// Chunks produced.
    pub acts: u64,
    /// Chunk loops recorded as a device graph ([`StreamConfig::capture_loop`](super::StreamConfig::capture_loop)).
    pub loop_captures: u64,
    /// Chunks whose loop ran as a replay of a recorded graph (the recording chunk included).
    pub loop_replays: u64,
    /// Frame encodes recorded as a device graph ([`StreamConfig::capture_observe`](super::StreamConfig::capture_observe)).
    pub encode_captures: u64,
    /// Frames whose encode ran as a replay of a recorded graph (the recording frame included).
    pub encode_replays: u64,
    /// Chunks whose head rows of `D` (SmolVLA's state token) were written before the loop,
    /// outside any recording ([`StreamConfig::head_in_loop`](super::StreamConfig::head_in_loop)
    /// off).
    pub head_writes_outside: u64,
}

/// Bytes held per region of the policy's state (persistent buffers only; the transient
/// per-chunk tensors are not counted). From a policy the cache regions are measured from the
/// tensors its cache holds; from [`for_layout`](Self::for_layout) they are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct MemoryReport {
    /// `L`.
    pub prefix_len: usize,
    /// `F`.
    pub frame_len: usize,
    /// `N`.
    pub max_frames: usize,
    /// `S`.
    pub dynamic_len: usize,
    /// Layers.
    pub layers: usize,
    /// K/V heads.
    pub kv_heads: usize,
    /// Head dimension.
    pub head_dim: usize,
    /// Bytes per cached element.
    pub dtype_bytes: usize,
    /// The ring: K and V of `N·F` rows per layer.
    pub ring_bytes: usize,
    /// The pinned prefix: K and V of `L` rows per layer.
    pub pinned_bytes: usize,
    /// The merged buffer: K and V of `L + N·F + S` rows per layer.
    pub merged_bytes: usize,
    /// The stored raw frames of the window (Standard re-encodes them; a strategy switch
    /// rebuilds the ring from them).
    pub raw_frame_bytes: usize,
    /// The sum.
    pub total_bytes: usize,
}

impl MemoryReport {
    /// The report of `layout` with `dtype_bytes` per cached element and `raw_frame_bytes` of
    /// stored frames, **computed** from the layout's row arithmetic (usable for a layout without
    /// allocating it, e.g. a full-size model's).
    /// [`StreamingPolicy::memory_report`](super::StreamingPolicy::memory_report) instead
    /// measures its cache ([`measured`](Self::measured)); the memory tests check the two agree.
    pub fn for_layout(layout: &CacheLayout, dtype_bytes: usize, raw_frame_bytes: usize) -> Self {
        let row = 2 * layout.layers() * layout.kv_heads() * layout.head_dim() * dtype_bytes;
        let bytes = CacheBytes {
            ring: layout.ring_rows() * row,
            pinned: layout.prefix_len() * row,
            merged: layout.merged_rows() * row,
        };
        Self::measured(layout, dtype_bytes, bytes, raw_frame_bytes)
    }

    /// The report of a cache of `layout` whose buffers hold `bytes`, as
    /// [`KvCache::allocated_bytes`](reflex_cache::KvCache::allocated_bytes) measures them from
    /// the tensors, plus `raw_frame_bytes` of stored frames.
    pub fn measured(
        layout: &CacheLayout,
        dtype_bytes: usize,
        bytes: CacheBytes,
        raw_frame_bytes: usize,
    ) -> Self {
        Self {
            prefix_len: layout.prefix_len(),
            frame_len: layout.frame_len(),
            max_frames: layout.max_frames(),
            dynamic_len: layout.dynamic_len(),
            layers: layout.layers(),
            kv_heads: layout.kv_heads(),
            head_dim: layout.head_dim(),
            dtype_bytes,
            ring_bytes: bytes.ring,
            pinned_bytes: bytes.pinned,
            merged_bytes: bytes.merged,
            raw_frame_bytes,
            total_bytes: bytes.total() + raw_frame_bytes,
        }
    }

    /// The cache regions' bytes (ring, pinned, merged).
    pub fn cache_bytes(&self) -> CacheBytes {
        CacheBytes {
            ring: self.ring_bytes,
            pinned: self.pinned_bytes,
            merged: self.merged_bytes,
        }
    }
}
