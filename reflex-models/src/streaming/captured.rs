//! The captured chunk loop ([`StreamConfig::capture_loop`](super::StreamConfig::capture_loop)):
//! the work of `act` after the merge and the state's check (`D`'s head rows, the per-chunk work,
//! the Euler loop), recorded once per merged layout as a device graph and replayed per chunk.
//!
//! A replay re-runs the recorded kernels against the device buffers they were given while
//! recording, so everything the loop reads per chunk lives in buffers that stay put:
//! - the merged K/V buffers of the cache (written in place; [`KvCache::merged_relocations`]
//!   says when one moved, and the key then differs);
//! - the noise `x₁` and the robot state: [`LoopInputs`], owned here and refreshed in place
//!   before each replay;
//! - the weights (the model `Arc` the recorded closure holds);
//! - what depends only on the layout and the fixed Euler schedule (the expert's mask, every
//!   step's time embedding and RoPE cos/sin of `D`'s positions, the model's chunk constants
//!   such as SmolVLA's cross-layer mask, its head plan such as the state token's mask, RoPE
//!   rows and padding): the policy's `LoopPlan`, made on the device before
//!   recording and moved into the closure, so the graph reads them and uploads nothing of ours
//!   (cubecl's own per-launch metadata aside).
//!
//! The actions come out in the graph's own output buffer, which the next replay overwrites:
//! `act` hands back a copy.
//!
//! [`KvCache::merged_relocations`]: reflex_cache::KvCache::merged_relocations

use std::sync::{Arc, Mutex};
use std::thread::ThreadId;

use burn::prelude::*;
use burn::tensor::{Graph, capture};
use reflex_cache::MergedContext;

use super::Strategy;

/// What a recorded graph is valid for: the same merged layout (validity and positions), the
/// same strategy and step count, a state of the same length and dtype, the same thread (a replay runs on
/// the stream it was recorded on, and the input refreshes must too) and the same merged buffers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) struct LoopKey {
    pub strategy: Strategy,
    pub merged: MergedContext,
    pub state_len: Option<usize>,
    /// The state's dtype: the recorded input buffer has the first state's, and a refresh
    /// writes in place.
    pub state_dtype: Option<burn::tensor::DType>,
    pub steps: usize,
    pub relocations: u64,
    pub thread: ThreadId,
}

/// The per-chunk inputs of a recorded loop, in buffers owned here (never shared while no
/// replay or recording runs, so a refresh writes them in place).
pub(super) struct LoopInputs {
    /// `x₁`, `[H, max_action_dim]` f32.
    pub x: Tensor<2>,
    /// The robot state, as given (PI0, SmolVLA).
    pub state: Option<Tensor<1>>,
}

impl LoopInputs {
    /// Own copies of `x` and `state` (a multiply by one: a new buffer with the same bits).
    pub fn copy_of(x: &Tensor<2>, state: Option<&Tensor<1>>) -> Self {
        Self {
            x: x.clone().mul_scalar(1.0),
            state: state.map(|s| s.clone().mul_scalar(1.0)),
        }
    }

    /// Writes this chunk's `x` and `state` into the buffers; `false` (nothing written) when a
    /// buffer is shared, so a write would move it.
    fn refresh(&mut self, x: Tensor<2>, state: Option<&Tensor<1>>) -> bool {
        let exclusive = self.x.can_mut() && self.state.as_ref().is_none_or(|s| s.can_mut());
        if !exclusive {
            return false;
        }
        let [h, w] = self.x.dims();
        self.x.inplace(|b| b.slice_assign([0..h, 0..w], x));
        if let (Some(buf), Some(s)) = (self.state.as_mut(), state) {
            let all = 0..buf.dims()[0];
            buf.inplace(|b| b.slice_assign([all], s.clone()));
        }
        true
    }
}

/// The recorded closure: runs the loop over the current [`LoopInputs`], `None` on an error
/// (the key's first chunk ran the same work unrecorded, so errors surface there).
pub(super) type LoopFn = Box<dyn FnMut() -> Option<Tensor<2>> + Send>;

/// One recorded loop and the inputs it reads.
pub(super) struct CapturedLoop {
    pub key: LoopKey,
    inputs: Arc<Mutex<LoopInputs>>,
    graph: Graph<Option<Tensor<2>>, LoopFn>,
}

impl CapturedLoop {
    /// Records `run` (which reads `inputs`) on `device`. `run` executes a few times unrecorded
    /// first, so that every buffer the recording needs is in the allocator's pools. On a
    /// backend without graphs nothing is recorded and a replay re-runs `run`.
    pub fn record(
        key: LoopKey,
        inputs: Arc<Mutex<LoopInputs>>,
        run: LoopFn,
        device: &Device,
    ) -> Option<Self> {
        let graph = capture(device, run);
        graph.output().as_ref()?;
        Some(Self { key, inputs, graph })
    }

    /// Whether the loop replays as one device graph (CUDA) rather than by re-running it.
    pub fn is_hardware(&self) -> bool {
        self.graph.is_hardware()
    }

    /// Refreshes the inputs with this chunk's `x` and `state`, replays, and returns a copy of
    /// the final `x` (`None`: an input buffer was shared, or the re-run failed; record again).
    pub fn replay(&mut self, x: Tensor<2>, state: Option<&Tensor<1>>) -> Option<Tensor<2>> {
        {
            let mut inputs = self.inputs.lock().ok()?;
            if !inputs.refresh(x, state) {
                return None;
            }
        }
        // SAFETY (`Graph::replay`'s contract):
        // - Liveness: the recorded closure owns every buffer it reads besides its intermediates
        //   (pinned by cubecl for the graph's life): the model `Arc` (weights), the state
        //   `Arc<Mutex<State>>` (the cache's merged buffers, which `LoopKey::relocations`
        //   guarantees are the recorded ones), the loop plan (mask, time embeddings, RoPE
        //   tables, chunk constants, head plan) and `inputs`; `self.graph` owns the output.
        // - No concurrent use: replays run under the policy's act lock; the only other writer,
        //   `observe`, writes the ring, which the loop does not touch (the merge, outside the
        //   graph, reads it).
        // - Same stream: recording, refreshes, replays and the output copy all run on the thread
        //   in `LoopKey::thread`, i.e. on one stream.
        #[allow(unsafe_code)]
        let out = unsafe { self.graph.replay() };
        out.as_ref().map(|x| x.clone().mul_scalar(1.0))
    }
}
