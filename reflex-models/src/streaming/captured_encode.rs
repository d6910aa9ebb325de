//! The captured frame encode ([`StreamConfig::capture_observe`](super::StreamConfig::capture_observe)):
//! `observe`'s encode of a new frame (vision tower, projector, token lookup, every VLM layer),
//! recorded once per frame layout as a device graph and replayed for every later frame.
//!
//! As with the captured loop, a replay re-runs the recorded kernels against the buffers they
//! were given while recording, so everything the encode reads per frame lives in buffers that
//! stay put:
//! - the frame's pixels and token ids: [`EncodeInputs`], owned here and refreshed in place;
//! - the weights (the model `Arc` the recorded closure holds);
//! - what depends only on the frame's layout: the attention mask over `[P; frame]` and RoPE's
//!   rows at the frame's positions (a [`SegmentPlan`](crate::pi0::SegmentPlan) made before
//!   recording), and the pinned prefix's context (held by the closure; a `reset` changes the
//!   key's prefix generation).
//!
//! The per-layer K/V come out in the graph's own output buffers, which the next replay
//! overwrites. `observe` copies them into the ring (`push_frame`) on the same thread, under the
//! observe lock, so that copy is queued before any later replay: replays and the work queued
//! before them run in stream order (what the loop's in-place input refreshes rely on too).

use std::sync::{Arc, Mutex};
use std::thread::ThreadId;

use burn::prelude::*;
use burn::tensor::{Graph, Int, capture};

use crate::pi0::LayerKv;

/// What a recorded encode is valid for: the same frame layout (image shape, camera and token
/// masks, hence validity and positions), the same pinned prefix and the same thread (a replay
/// runs on the stream it was recorded on, and the input refreshes must too).
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) struct EncodeKey {
    pub image_dims: [usize; 4],
    pub image_masks: Vec<bool>,
    pub token_masks: Vec<bool>,
    pub prefix_generation: u64,
    pub thread: ThreadId,
}

/// The per-frame inputs of a recorded encode, in buffers owned here.
pub(super) struct EncodeInputs {
    /// `[Ncam, C, S, S]`, as given.
    pub images: Tensor<4>,
    /// The model's frame ids ([`StreamingModel::frame_ids`](super::StreamingModel::frame_ids)).
    pub ids: Option<Tensor<1, Int>>,
}

impl EncodeInputs {
    /// Own copies of `images` and `ids` (new buffers with the same values).
    pub fn copy_of(images: &Tensor<4>, ids: Option<&Tensor<1, Int>>) -> Self {
        Self {
            images: images.clone().mul_scalar(1.0),
            ids: ids.map(|i| i.clone().add_scalar(0)),
        }
    }

    /// Writes this frame's pixels and ids into the buffers; `false` (nothing written) when a
    /// buffer is shared, so a write would move it.
    fn refresh(&mut self, images: Tensor<4>, ids: Option<Tensor<1, Int>>) -> bool {
        let exclusive = self.images.can_mut() && self.ids.as_ref().is_none_or(|i| i.can_mut());
        if !exclusive {
            return false;
        }
        let [n, c, h, w] = self.images.dims();
        self.images
            .inplace(|b| b.slice_assign([0..n, 0..c, 0..h, 0..w], images));
        if let (Some(buf), Some(ids)) = (self.ids.as_mut(), ids) {
            let all = 0..buf.dims()[0];
            buf.inplace(|b| b.slice_assign([all], ids));
        }
        true
    }
}

/// The recorded closure: the frame's per-layer K (before rotation) and V from the current
/// [`EncodeInputs`], `None` on an error (the key's first frame ran the same work unrecorded,
/// so errors surface there).
pub(super) type EncodeFn = Box<dyn FnMut() -> Option<Vec<LayerKv>> + Send>;

/// One recorded frame encode and the inputs it reads.
pub(super) struct CapturedEncode {
    pub key: EncodeKey,
    inputs: Arc<Mutex<EncodeInputs>>,
    graph: Graph<Option<Vec<LayerKv>>, EncodeFn>,
}

impl CapturedEncode {
    /// Records `run` (which reads `inputs`) on `device`; it runs a few times unrecorded first
    /// (burn's `capture` warms the allocator's pools). On a backend without graphs nothing is
    /// recorded and a replay re-runs `run`.
    pub fn record(
        key: EncodeKey,
        inputs: Arc<Mutex<EncodeInputs>>,
        run: EncodeFn,
        device: &Device,
    ) -> Option<Self> {
        let graph = capture(device, run);
        graph.output().as_ref()?;
        Some(Self { key, inputs, graph })
    }

    /// Whether the encode replays as one device graph (CUDA) rather than by re-running it.
    pub fn is_hardware(&self) -> bool {
        self.graph.is_hardware()
    }

    /// Refreshes the inputs with this frame's pixels and ids, replays, and returns the
    /// per-layer K/V: the graph's output buffers, valid until the next replay (`None`: an input
    /// buffer was shared, or the re-run failed; encode unrecorded).
    pub fn replay(
        &mut self,
        images: Tensor<4>,
        ids: Option<Tensor<1, Int>>,
    ) -> Option<Vec<LayerKv>> {
        {
            let mut inputs = self.inputs.lock().ok()?;
            if !inputs.refresh(images, ids) {
                return None;
            }
        }
        // SAFETY (`Graph::replay`'s contract):
        // - Liveness: the recorded closure owns every buffer it reads besides its intermediates:
        //   the model `Arc` (weights), the segment plan (mask, RoPE rows), the prefix context
        //   and `inputs`; `self.graph` owns the outputs.
        // - No concurrent use: replays run under the policy's observe lock, and `observe` copies
        //   the outputs into the ring before it releases the lock.
        // - Same stream: recording, refreshes, replays and the ring copies run on the thread in
        //   `EncodeKey::thread`.
        #[allow(unsafe_code)]
        let out = unsafe { self.graph.replay() };
        out.clone()
    }
}
