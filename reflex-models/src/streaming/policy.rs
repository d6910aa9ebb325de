//! [`StreamingPolicy`]: the ring window, the merged buffer and the denoising loop over it.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use burn::prelude::*;
use reflex_cache::positions::encode_positions;
use reflex_cache::{
    CacheLayout, DynamicRowsPlan, HistoryPolicy, KvCache, KvShape, Mask, MaskBuilder,
    MergedContext, Regions, mask_tensor,
};
use reflex_kernels::GatherPlan;

use super::captured::{CapturedLoop, LoopFn, LoopInputs, LoopKey};
use super::captured_encode::{CapturedEncode, EncodeFn, EncodeInputs, EncodeKey};
use super::encode::{Encoded, Older, Prefix, encode_frame, encode_prefix, encode_window};
use super::error::StreamError;
use super::gather::{dynamic_plan, write_dynamic_query};
use super::report::{ActTiming, Chunk, MemoryReport, Observed, PolicyStats};
use super::window::{Frame, StoredFrame, causal_drift};
use super::{ModelGeometry, Strategy, StreamConfig, StreamingModel};
use crate::pi0::forward::attend_rows;
use crate::pi0::{
    Context, FrameInputs, LayerKv, Noise, SegmentKv, StepConstants, SuffixAttention, euler_times,
};

/// Locks a mutex, recovering from poisoning: every critical section below only calls fallible
/// cache methods that validate before they write, so a panic elsewhere cannot leave the state
/// half-updated.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Everything the perception and policy threads share, behind one mutex held only for short
/// critical sections (a push, a merge, one layer's `D` write).
struct State {
    cache: KvCache,
    /// `None` until `reset` when `L > 0`.
    prefix: Option<Prefix>,
    /// Bumped by every `reset`: a recorded frame encode holds the prefix it was recorded over.
    prefix_generation: u64,
    /// The window, oldest first (at most `N`). With a strategy that encodes on observe it is in
    /// step with the cache's ring: frame `i` here is the ring's logical frame `i`.
    window: VecDeque<StoredFrame>,
    strategy: Strategy,
    next_index: u64,
    stats: PolicyStats,
    /// Tests: `D` writes that found a cache buffer shared (a view left alive), which would copy
    /// the buffer instead of writing in place. Counted on flex, whose `can_mut` is precise.
    #[cfg(test)]
    shared_writes: usize,
}

impl State {
    fn prefix(&self, layout: &CacheLayout) -> Result<Prefix, StreamError> {
        self.prefix
            .clone()
            .ok_or(StreamError::NotReset(layout.prefix_len()))
    }

    /// The older frames a `Causal` encode of a new frame attends: those still in the window
    /// after its push (the oldest is evicted when the window is full), with their cached K/V.
    fn causal_older(&self, layout: &CacheLayout) -> Result<Vec<Older>, StreamError> {
        let skip = usize::from(self.window.len() == layout.max_frames());
        self.window
            .iter()
            .enumerate()
            .skip(skip)
            .map(|(i, f)| {
                let layers = (0..layout.layers())
                    .map(|l| {
                        let (k, v) = self.cache.frame_kv(l, i)?;
                        Ok(LayerKv { k, v })
                    })
                    .collect::<Result<Vec<_>, StreamError>>()?;
                Ok(Older {
                    index: f.index,
                    valid: f.valid.clone(),
                    layers,
                })
            })
            .collect()
    }

    /// Writes a freshly encoded window into the ring (Standard's merge source, or a rebuild).
    fn refill_ring(
        &mut self,
        encoded: &[Encoded],
        frames: &[StoredFrame],
    ) -> Result<(), StreamError> {
        self.cache.clear_window();
        for (e, f) in encoded.iter().zip(frames) {
            self.cache.push_frame(&e.keys(), &e.values(), &f.valid)?;
        }
        Ok(())
    }
}

/// The streaming policy: a model, its ring window and merged buffer, and the execution
/// strategy (see the [module docs](super) for the design).
///
/// All methods take `&self`: `observe` (perception thread) and `act` (policy thread) may run
/// concurrently; calls of the same kind are serialised.
pub struct StreamingPolicy<M: StreamingModel> {
    model: Arc<M>,
    config: StreamConfig,
    layout: CacheLayout,
    geometry: ModelGeometry,
    steps: usize,
    /// Serialises `observe` (encode order = commit order). Lock order: observe, act, state.
    observe_lock: Mutex<()>,
    /// Serialises `act` (one merged buffer).
    act_lock: Mutex<()>,
    /// The captured loop (`capture_loop`); declared before `state` so that it drops first.
    captured: Mutex<LoopSlot>,
    /// The captured frame encode (`capture_observe`); used under `observe_lock`.
    captured_encode: Mutex<EncodeSlot>,
    /// Shared with a captured loop's closure, which reads and writes the merged buffers.
    state: Arc<Mutex<State>>,
}

/// The last frame's encode key and the recorded encode, if any.
#[derive(Default)]
struct EncodeSlot {
    /// The key of the last frame that encoded unrecorded: a second frame with it records.
    seen: Option<EncodeKey>,
    recorded: Option<CapturedEncode>,
}

/// The last chunk's loop key and the recorded loop, if any.
#[derive(Default)]
struct LoopSlot {
    /// The key of the last chunk that ran unrecorded: a second chunk with it records.
    seen: Option<LoopKey>,
    recorded: Option<CapturedLoop>,
}

impl<M: StreamingModel> std::fmt::Debug for StreamingPolicy<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamingPolicy")
            .field("model", &self.model.name())
            .field("config", &self.config)
            .field("layout", &self.layout)
            .finish_non_exhaustive()
    }
}

impl<M: StreamingModel> StreamingPolicy<M> {
    /// A policy over `model` with `config`: allocates the cache once (ring, pinned prefix,
    /// merged buffer) in the model's dtype, on its device, with its RoPE table. With `L = 0`
    /// no `reset` is needed.
    ///
    /// # Errors
    /// [`StreamError::Config`] for zero steps; [`StreamError::Cache`] for a zero `N` or `F`, or
    /// a layout whose positions exceed the model's RoPE table.
    pub fn new(model: Arc<M>, config: StreamConfig) -> Result<Self, StreamError> {
        let geometry = model.geometry();
        let steps = config.steps.unwrap_or(geometry.steps);
        if steps == 0 {
            return Err(StreamError::Config("at least one Euler step".into()));
        }
        let layout = CacheLayout::new(
            Regions {
                prefix_len: config.prefix_len,
                frame_len: config.frame_len,
                max_frames: config.max_frames,
                dynamic_len: model.dynamic_len(),
            },
            KvShape {
                layers: geometry.layers,
                kv_heads: geometry.kv_heads,
                head_dim: geometry.head_dim,
            },
        )?;
        let cache =
            KvCache::with_rope(layout, model.rope().clone(), model.dtype(), model.device())?;
        let prefix = (config.prefix_len == 0).then(|| Prefix {
            context: None,
            valid: Vec::new(),
        });
        Ok(Self {
            model,
            config,
            layout,
            geometry,
            steps,
            observe_lock: Mutex::new(()),
            act_lock: Mutex::new(()),
            captured: Mutex::new(LoopSlot::default()),
            captured_encode: Mutex::new(EncodeSlot::default()),
            state: Arc::new(Mutex::new(State {
                cache,
                prefix,
                prefix_generation: 0,
                window: VecDeque::with_capacity(config.max_frames),
                strategy: config.strategy,
                next_index: 0,
                stats: PolicyStats::default(),
                #[cfg(test)]
                shared_writes: 0,
            })),
        })
    }

    /// [`Self::new`] taking the model by value.
    ///
    /// # Errors
    /// As [`Self::new`].
    pub fn from_model(model: M, config: StreamConfig) -> Result<Self, StreamError> {
        Self::new(Arc::new(model), config)
    }

    /// The model.
    pub fn model(&self) -> &M {
        &self.model
    }

    /// The model, shared.
    pub fn model_arc(&self) -> Arc<M> {
        Arc::clone(&self.model)
    }

    /// The configuration (its `strategy` is the initial one: see [`Self::strategy`]).
    pub fn config(&self) -> &StreamConfig {
        &self.config
    }

    /// The cache layout (`L`, `F`, `N`, `S`, K/V geometry).
    pub fn layout(&self) -> &CacheLayout {
        &self.layout
    }

    /// The model's sizes.
    pub fn geometry(&self) -> &ModelGeometry {
        &self.geometry
    }

    /// Euler steps per chunk.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The current strategy.
    pub fn strategy(&self) -> Strategy {
        lock(&self.state).strategy
    }

    /// Counters since construction.
    pub fn stats(&self) -> PolicyStats {
        lock(&self.state).stats
    }

    /// `seq_id`s of the frames in the window, oldest first.
    pub fn window(&self) -> Vec<u64> {
        lock(&self.state).window.iter().map(|f| f.seq_id).collect()
    }

    /// `Some(true)` while a recorded loop replays as one device graph, `Some(false)` while it
    /// replays by re-running its ops (a backend without graphs), `None` when none is recorded
    /// ([`StreamConfig::capture_loop`]).
    pub fn loop_graph(&self) -> Option<bool> {
        lock(&self.captured)
            .recorded
            .as_ref()
            .map(CapturedLoop::is_hardware)
    }

    /// `Some(true)` while a recorded frame encode replays as one device graph, `Some(false)`
    /// while it replays by re-running its ops, `None` when none is recorded
    /// ([`StreamConfig::capture_observe`]).
    pub fn encode_graph(&self) -> Option<bool> {
        lock(&self.captured_encode)
            .recorded
            .as_ref()
            .map(CapturedEncode::is_hardware)
    }

    /// Tests: `D` writes so far that would have copied a shared buffer (flex only).
    #[cfg(test)]
    pub(crate) fn shared_writes(&self) -> usize {
        lock(&self.state).shared_writes
    }

    /// Bytes held per region, **measured**: the ring, pinned and merged bytes are summed from the
    /// tensors the cache holds right now ([`KvCache::allocated_bytes`]: each buffer's shape ×
    /// dtype size), the raw frames from the stored window. The cache buffers are allocated once,
    /// in [`Self::new`], so they equal [`MemoryReport::for_layout`]'s arithmetic and never change;
    /// the raw frames grow until the window is full and stay constant after.
    pub fn memory_report(&self) -> MemoryReport {
        let state = lock(&self.state);
        let raw = state.window.iter().map(StoredFrame::raw_bytes).sum();
        MemoryReport::measured(
            &self.layout,
            state.cache.dtype().size(),
            state.cache.allocated_bytes(),
            raw,
        )
    }

    /// Pins the instruction `P` (`L` tokens and their masks; empty when `L = 0`): encodes it
    /// once, as a segment with no context, and empties the window (frames are encoded over
    /// `P`).
    ///
    /// # Errors
    /// [`StreamError::Instruction`] for a length other than `L` or no valid token; the model's
    /// errors (a token outside the vocabulary). Nothing changes on error.
    pub fn reset(&self, tokens: &[u32], masks: &[bool]) -> Result<(), StreamError> {
        let _o = lock(&self.observe_lock);
        let _a = lock(&self.act_lock);
        let l = self.layout.prefix_len();
        if tokens.len() != l || masks.len() != l {
            return Err(StreamError::Instruction(format!(
                "{} tokens / {} masks, the layout pins L = {l}",
                tokens.len(),
                masks.len()
            )));
        }
        if l > 0 && !masks.iter().any(|m| *m) {
            return Err(StreamError::Instruction("no valid token".into()));
        }
        let encoded = if l > 0 {
            Some(encode_prefix(self.model.as_ref(), tokens, masks)?)
        } else {
            None
        };
        let mut st = lock(&self.state);
        let prefix = match encoded {
            Some((seg, prefix)) => {
                let k: Vec<_> = seg.layers.iter().map(|x| x.k.clone()).collect();
                let v: Vec<_> = seg.layers.iter().map(|x| x.v.clone()).collect();
                st.cache.set_prefix(&k, &v, masks)?;
                prefix
            }
            None => {
                st.cache.clear_window();
                Prefix {
                    context: None,
                    valid: Vec::new(),
                }
            }
        };
        st.prefix = Some(prefix);
        st.prefix_generation += 1;
        let dropped = st.window.len() as u64;
        st.window.clear();
        st.stats.frames_evicted += dropped;
        Ok(())
    }

    /// Takes in the newest frame. Reflex and NaiveCache encode it now ("incremental prefill":
    /// only this frame, over `P`, or over `P` and the older frames under `Causal`) outside any
    /// lock, then commit it to the ring under a short lock; Standard only stores it. When the
    /// window is full the oldest frame is evicted (reported).
    ///
    /// # Errors
    /// [`StreamError::NotReset`]; [`StreamError::FrameLength`]; the model's input errors (image
    /// shape, NaN/Inf pixels, token ids). Nothing changes on error.
    pub fn observe(&self, frame: Frame) -> Result<Observed, StreamError> {
        let start = Instant::now();
        let _o = lock(&self.observe_lock);
        let model = self.model.as_ref();
        let valid = model.frame_validity(&frame.inputs)?;
        let f = self.layout.frame_len();
        if valid.len() != f {
            return Err(StreamError::FrameLength {
                expected: f,
                got: valid.len(),
                cameras: frame.inputs.image_masks.len(),
                text: frame.inputs.tokens.len(),
            });
        }
        // What the encode needs, snapshotted (tensor handles, no copies). Only observe writes
        // the ring while a strategy encodes on observe, and observes are serialised, so the
        // snapshot is still the window when the frame is committed.
        let (prefix, strategy, older, generation) = {
            let st = lock(&self.state);
            let prefix = st.prefix(&self.layout)?;
            let older = if st.strategy.encodes_on_observe()
                && self.config.history == HistoryPolicy::Causal
            {
                st.causal_older(&self.layout)?
            } else {
                Vec::new()
            };
            (prefix, st.strategy, older, st.prefix_generation)
        };
        let encoded = if strategy.encodes_on_observe() {
            let e = if self.config.capture_observe
                && self.config.history == HistoryPolicy::FrameLocal
            {
                self.encode_recorded(&prefix, generation, &frame.inputs, &valid)?
            } else {
                encode_frame(
                    model,
                    &prefix,
                    self.config.history,
                    &older,
                    &frame.inputs,
                    &valid,
                )?
            };
            // Drop the views of older ring slots before the push writes the ring in place.
            drop(older);
            self.settle()?;
            Some(e)
        } else {
            None
        };
        let mut st = lock(&self.state);
        let full = st.window.len() == self.layout.max_frames();
        if let Some(e) = &encoded {
            let evicted = st.cache.push_frame(&e.keys(), &e.values(), &valid)?;
            debug_assert_eq!(evicted == 1, full, "ring and window agree");
        }
        let evicted = full.then(|| st.window.pop_front()).flatten();
        let index = st.next_index;
        st.next_index += 1;
        st.window.push_back(StoredFrame {
            seq_id: frame.seq_id,
            index,
            inputs: frame.inputs,
            valid,
            encoded_over: encoded.map(|e| e.encoded_over).unwrap_or_default(),
        });
        st.stats.frames_observed += 1;
        st.stats.frames_evicted += u64::from(evicted.is_some());
        st.stats.frame_encodes += u64::from(strategy.encodes_on_observe());
        Ok(Observed {
            seq_id: frame.seq_id,
            evicted: usize::from(evicted.is_some()),
            evicted_seq_id: evicted.map(|e| e.seq_id),
            window: st.window.len(),
            encoded: strategy.encodes_on_observe(),
            time: start.elapsed(),
        })
    }

    /// A `FrameLocal` frame encode through the recorded graph of its layout
    /// ([`StreamConfig::capture_observe`]): replayed when recorded, recorded on the layout's
    /// second frame, otherwise (and whenever recording fails) the plain [`encode_frame`].
    /// Called under the observe lock.
    fn encode_recorded(
        &self,
        prefix: &Prefix,
        generation: u64,
        inputs: &FrameInputs,
        valid: &[bool],
    ) -> Result<Encoded, StreamError> {
        let model = self.model.as_ref();
        let plain = || encode_frame(model, prefix, HistoryPolicy::FrameLocal, &[], inputs, valid);
        let ids = model.frame_ids(inputs)?;
        let key = EncodeKey {
            image_dims: inputs.images.dims(),
            image_masks: inputs.image_masks.clone(),
            token_masks: inputs.token_masks.clone(),
            prefix_generation: generation,
            thread: std::thread::current().id(),
        };
        let positions =
            encode_positions::<&[bool]>(HistoryPolicy::FrameLocal, &prefix.valid, &[], valid);
        let encoded = |layers| Encoded {
            seg: SegmentKv {
                layers,
                positions: positions.clone(),
                valid: valid.to_vec(),
            },
            encoded_over: Vec::new(),
        };
        let mut slot = lock(&self.captured_encode);
        if let Some(rec) = slot.recorded.as_mut().filter(|r| r.key == key) {
            if let Some(layers) = rec.replay(inputs.images.clone(), ids.clone()) {
                lock(&self.state).stats.encode_replays += 1;
                return Ok(encoded(layers));
            }
            // An input buffer was shared (or the re-run failed): start over, unrecorded.
            *slot = EncodeSlot::default();
            return plain();
        }
        slot.recorded = None;
        if slot.seen.as_ref() != Some(&key) {
            slot.seen = Some(key);
            return plain();
        }
        // Second frame of this layout: record, then replay for this frame's K/V.
        let buffers = Arc::new(Mutex::new(EncodeInputs::copy_of(
            &inputs.images,
            ids.as_ref(),
        )));
        // Made here, outside the recording: the graph reads these buffers, it uploads nothing.
        let plan = model.segment_plan(valid, &positions, prefix.context.as_ref())?;
        let run: EncodeFn = {
            let (model, buffers) = (Arc::clone(&self.model), Arc::clone(&buffers));
            let context = prefix.context.clone();
            let (image_masks, token_masks) =
                (inputs.image_masks.clone(), inputs.token_masks.clone());
            Box::new(move || {
                let (images, ids) = {
                    let b = lock(&buffers);
                    (b.images.clone(), b.ids.clone())
                };
                let emb = model
                    .embed_frame_ids(&images, &image_masks, ids.as_ref(), &token_masks)
                    .ok()?;
                model
                    .encode_segment_planned(emb.embs, &plan, context.as_ref())
                    .ok()
                    .map(|seg| seg.layers)
            })
        };
        let recorded = CapturedEncode::record(key, buffers, run, model.device())
            .and_then(|mut rec| rec.replay(inputs.images.clone(), ids).map(|l| (rec, l)));
        match recorded {
            Some((rec, layers)) => {
                {
                    let mut st = lock(&self.state);
                    st.stats.encode_captures += 1;
                    st.stats.encode_replays += 1;
                }
                slot.recorded = Some(rec);
                Ok(encoded(layers))
            }
            // The recording's run failed: the plain path reports why.
            None => {
                slot.seen = None;
                plain()
            }
        }
    }

    /// Switches the strategy. Moving from Standard to a strategy that encodes on observe
    /// re-encodes the stored window into the ring (oldest first).
    ///
    /// # Errors
    /// The model's errors during that re-encode (nothing changes then).
    pub fn set_strategy(&self, strategy: Strategy) -> Result<(), StreamError> {
        let _o = lock(&self.observe_lock);
        let _a = lock(&self.act_lock);
        let (current, prefix, frames) = {
            let st = lock(&self.state);
            (
                st.strategy,
                st.prefix.clone(),
                st.window.iter().cloned().collect::<Vec<_>>(),
            )
        };
        let rebuild = strategy.encodes_on_observe() && !current.encodes_on_observe();
        let encoded = match (&prefix, rebuild) {
            (Some(p), true) => Some(encode_window(
                self.model.as_ref(),
                p,
                self.config.history,
                &frames,
            )?),
            _ => None,
        };
        let mut st = lock(&self.state);
        if let Some(encoded) = encoded {
            st.refill_ring(&encoded, &frames)?;
            for (f, e) in st.window.iter_mut().zip(encoded) {
                f.encoded_over = e.encoded_over;
            }
            st.stats.frame_encodes += frames.len() as u64;
        }
        st.strategy = strategy;
        Ok(())
    }

    /// Produces one action chunk: merges `P` and the window into the merged buffer (the window
    /// fixed at that moment), runs the model's per-chunk work, then the Euler loop from `noise`
    /// (t = 1) to t = 0, each step writing only the dynamic region `D` and attending the merged
    /// active rows. Standard first re-encodes every window frame.
    ///
    /// `state`: PI0 and SmolVLA need one, PI0.5 none (its state is in the frames' prompts).
    ///
    /// # Errors
    /// [`StreamError::EmptyWindow`], [`StreamError::NotReset`], the model's state and noise
    /// errors (shape, NaN/Inf). Nothing changes on error.
    pub fn act(&self, state: Option<&Tensor<1>>, noise: Noise) -> Result<Chunk, StreamError> {
        let start = Instant::now();
        let _a = lock(&self.act_lock);
        let model = self.model.as_ref();
        let t = Instant::now();
        // The state's check (a device read) before any loop work: a recorded loop reads the
        // state unchecked.
        model.check_state(state)?;
        let checked = t.elapsed();
        let x = model.resolve_noise(noise)?;
        let history = self.config.history;

        // Standard: snapshot the stored window and re-encode all of it, outside the lock.
        let (strategy, fresh) = {
            let st = lock(&self.state);
            let prefix = st.prefix(&self.layout)?;
            if st.window.is_empty() {
                return Err(StreamError::EmptyWindow);
            }
            let fresh = (st.strategy == Strategy::Standard)
                .then(|| (prefix, st.window.iter().cloned().collect::<Vec<_>>()));
            (st.strategy, fresh)
        };
        let t = Instant::now();
        let fresh = match fresh {
            Some((prefix, frames)) => {
                let encoded = encode_window(model, &prefix, history, &frames)?;
                self.settle()?;
                Some((encoded, frames))
            }
            None => None,
        };
        let prefill = if fresh.is_some() {
            t.elapsed()
        } else {
            Duration::ZERO
        };

        // The merge: the window this chunk sees is fixed here.
        let t = Instant::now();
        let (merged, frames, drift) = {
            let mut st = lock(&self.state);
            let (frames, drift) = match &fresh {
                Some((encoded, frames)) => {
                    st.refill_ring(encoded, frames)?;
                    st.stats.frame_encodes += frames.len() as u64;
                    (frames.iter().map(|f| f.seq_id).collect::<Vec<_>>(), false)
                }
                None => {
                    debug_assert_eq!(st.cache.frames(), st.window.len());
                    let drift = history == HistoryPolicy::Causal && causal_drift(st.window.iter());
                    (st.window.iter().map(|f| f.seq_id).collect(), drift)
                }
            };
            // `D` starts the chunk at zero: the merge zeroes it.
            let merged = super::gather::merge(&mut st.cache)?;
            (merged, frames, drift)
        };
        let settled = self.settle();
        let merge = t.elapsed();

        let result = settled.and_then(|()| self.denoise(state, x, strategy, &merged, checked));
        // split_caches: the merged buffer is free again, the ring stays the source of truth.
        let mut st = lock(&self.state);
        st.cache.split();
        let (actions, prepare, denoise) = result?;
        st.stats.acts += 1;
        Ok(Chunk {
            actions,
            frames,
            strategy,
            history,
            drift_possible: drift,
            timing: ActTiming {
                prefill,
                merge,
                prepare,
                denoise,
                total: start.elapsed(),
            },
        })
    }

    /// The per-chunk work (`D`'s head rows included, unless [`StreamConfig::head_in_loop`] is
    /// off: then they are written first, directly) and the Euler loop over the merged buffer, as
    /// recorded graph replays when [`StreamConfig::capture_loop`] is on and the key was seen
    /// before, else directly. `state` was checked by `act` (in `checked`). Returns the actions
    /// and the prepare / loop times: a replay's prepare is `checked` (and the direct head rows)
    /// only, the rest is in the replay.
    fn denoise(
        &self,
        state: Option<&Tensor<1>>,
        x: Tensor<2>,
        strategy: Strategy,
        merged: &MergedContext,
        checked: Duration,
    ) -> Result<(Tensor<2>, Duration, Duration), StreamError> {
        let model = self.model.as_ref();
        // The A/B's earlier form: the head rows first, outside any recording.
        let in_loop = self.config.head_in_loop;
        let t = Instant::now();
        if !in_loop && model.head_rows() > 0 {
            write_head_direct(model, &self.state, merged, state)?;
            lock(&self.state).stats.head_writes_outside += 1;
            self.settle()?;
        }
        let checked = checked + t.elapsed();
        let new_plan = || {
            LoopPlan::new(
                model,
                &self.state,
                &self.layout,
                merged,
                self.steps,
                state,
                in_loop,
            )
        };
        let plain = |x| {
            let t = Instant::now();
            let plan = new_plan()?;
            let plan_time = t.elapsed();
            chunk_loop(
                model,
                &self.state,
                &plan,
                strategy,
                merged,
                x,
                state,
                &|| self.settle(),
            )
            .map(|(x, prepare, loop_time)| (x, checked + plan_time + prepare, loop_time))
        };
        if !self.config.capture_loop {
            return plain(x);
        }
        let key = LoopKey {
            strategy,
            merged: merged.clone(),
            state_len: state.map(|s| s.dims()[0]),
            state_dtype: state.map(|s| s.dtype()),
            steps: self.steps,
            relocations: lock(&self.state).cache.merged_relocations(),
            thread: std::thread::current().id(),
        };
        let mut slot = lock(&self.captured);
        let t = Instant::now();
        if let Some(rec) = slot.recorded.as_mut().filter(|r| r.key == key)
            && let Some(actions) = rec.replay(x.clone(), state)
        {
            lock(&self.state).stats.loop_replays += 1;
            self.settle()?;
            return Ok((actions, checked, t.elapsed()));
        }
        slot.recorded = None;
        if slot.seen.as_ref() != Some(&key) {
            slot.seen = Some(key);
            return plain(x);
        }
        // Second chunk of this key: record, then replay for this chunk's actions.
        let inputs = Arc::new(Mutex::new(LoopInputs::copy_of(&x, state)));
        // Made here, outside the recording: the graph reads these buffers, it does not upload them.
        let plan = new_plan()?;
        let run: LoopFn = {
            let (model, shared, inputs) = (
                Arc::clone(&self.model),
                Arc::clone(&self.state),
                Arc::clone(&inputs),
            );
            let merged = merged.clone();
            Box::new(move || {
                let (x, s) = {
                    let i = lock(&inputs);
                    (i.x.clone(), i.state.clone())
                };
                // No device waits inside a recording (a sync aborts it).
                let quiet = || Ok(());
                chunk_loop(
                    model.as_ref(),
                    &shared,
                    &plan,
                    strategy,
                    &merged,
                    x,
                    s.as_ref(),
                    &quiet,
                )
                .ok()
                .map(|(x, _, _)| x)
            })
        };
        let recorded = CapturedLoop::record(key, inputs, run, model.device())
            .and_then(|mut rec| rec.replay(x.clone(), state).map(|a| (rec, a)));
        match recorded {
            Some((rec, actions)) => {
                {
                    let mut st = lock(&self.state);
                    st.stats.loop_captures += 1;
                    st.stats.loop_replays += 1;
                }
                slot.recorded = Some(rec);
                self.settle()?;
                Ok((actions, checked, t.elapsed()))
            }
            // The recording's run failed: the plain path reports why.
            None => {
                slot.seen = None;
                plain(x)
            }
        }
    }

    /// Waits for the device when stages are timed ([`StreamConfig::timed_stages`]).
    fn settle(&self) -> Result<(), StreamError> {
        if self.config.timed_stages {
            self.model.device().sync()?;
        }
        Ok(())
    }
}

/// Writes the model's head rows of `D` for this chunk (SmolVLA: the state token over `[P; W]`),
/// computed over the merged context from `plan` (no uploads, no device reads: recordable).
fn write_head<M: StreamingModel>(
    model: &M,
    shared: &Mutex<State>,
    plan: Option<&M::HeadPlan>,
    merged: &MergedContext,
    state: Option<&Tensor<1>>,
) -> Result<(), StreamError> {
    let Some(plan) = plan else {
        return Ok(());
    };
    let context = merged_rows(&lock(shared).cache, merged, 0)?;
    let head_kv = model.chunk_head_planned(state, &context, plan)?;
    // Drop the views before the write, or it copies the buffer.
    drop(context);
    write_head_rows(shared, head_kv)
}

/// [`write_head`] without a plan ([`StreamConfig::head_in_loop`] off): the head's uploads
/// happen here, so never inside a recording.
fn write_head_direct<M: StreamingModel>(
    model: &M,
    shared: &Mutex<State>,
    merged: &MergedContext,
    state: Option<&Tensor<1>>,
) -> Result<(), StreamError> {
    let context = merged_rows(&lock(shared).cache, merged, 0)?;
    let head_kv = model.chunk_head(state, &context, merged.first_dynamic_position())?;
    drop(context);
    write_head_rows(shared, head_kv)
}

/// Writes the head rows' K/V, one entry per layer, at `D`'s first rows.
fn write_head_rows(
    shared: &Mutex<State>,
    head_kv: Option<Vec<LayerKv>>,
) -> Result<(), StreamError> {
    if let Some(rows) = head_kv {
        let mut st = lock(shared);
        #[cfg(test)]
        if st.cache.device() == &Device::flex() && !st.cache.buffers_exclusive() {
            st.shared_writes += 1;
        }
        for (l, kv) in rows.into_iter().enumerate() {
            st.cache.write_dynamic_rows(l, 0, kv.k, kv.v)?;
        }
    }
    Ok(())
}

/// The per-chunk work over the merged buffer (the head rows, `begin_chunk`, the expert mask)
/// and the Euler loop from `x` (t = 1) to t = 0, every step writing `D` and attending the
/// merged active rows; `settle` after each timed stage. Returns the actions and the prepare /
/// loop times. Reads and writes the cache only through `shared`, so a captured loop runs
/// exactly this.
#[allow(clippy::too_many_arguments)]
fn chunk_loop<M: StreamingModel>(
    model: &M,
    shared: &Mutex<State>,
    plan: &LoopPlan<M>,
    strategy: Strategy,
    merged: &MergedContext,
    x: Tensor<2>,
    state: Option<&Tensor<1>>,
    settle: &dyn Fn() -> Result<(), StreamError>,
) -> Result<(Tensor<2>, Duration, Duration), StreamError> {
    let t = Instant::now();
    write_head(model, shared, plan.head.as_ref(), merged, state)?;
    let head = model.head_rows();
    let context = merged_rows(&lock(shared).cache, merged, head)?;
    let chunk = model.begin_chunk(state, &context, &plan.chunk)?;
    drop(context);
    settle()?;
    let prepare = t.elapsed();

    let t = Instant::now();
    let mut attend = MergedAttention {
        state: shared,
        mask: plan.mask.clone(),
        head_rows: head,
        write: true,
        dynamic: plan.dynamic.as_ref(),
    };
    let mut x = x;
    for (k, constants) in plan.steps.iter().enumerate() {
        // NaiveCache: D's K/V from the first step stay for every later step.
        attend.write = k == 0 || strategy != Strategy::NaiveCache;
        let v = model.step(&x, constants, &chunk, &mut attend)?;
        x = x + v.mul_scalar(plan.dt);
    }
    settle()?;
    Ok((x, prepare, t.elapsed()))
}

/// What every chunk with one merged layout and step count reads besides the cache, `x` and the
/// state: the expert's mask, the Euler step, every step's constants (time embedding, RoPE
/// cos/sin) and the model's per-chunk constants (SmolVLA's cross mask), the head rows' plan
/// (SmolVLA's state-token mask, RoPE rows and padding; `None` without head rows), and the plan
/// of the fused `D` writes on kernel devices (every step writes the same rows at the same
/// positions). Made before the loop, so a recorded loop reads device buffers made outside it.
struct LoopPlan<M: StreamingModel> {
    mask: Tensor<4, Bool>,
    dt: f32,
    steps: Vec<StepConstants>,
    chunk: M::ChunkConstants,
    head: Option<M::HeadPlan>,
    dynamic: Option<DynamicRowsPlan<GatherPlan>>,
}

impl<M: StreamingModel> LoopPlan<M> {
    fn new(
        model: &M,
        shared: &Mutex<State>,
        layout: &CacheLayout,
        merged: &MergedContext,
        steps: usize,
        state: Option<&Tensor<1>>,
        head_in_loop: bool,
    ) -> Result<Self, StreamError> {
        let head = model.head_rows();
        let head_plan = if head > 0 && head_in_loop {
            let context = merged_rows(&lock(shared).cache, merged, 0)?;
            Some(model.head_plan(state, &context, merged.first_dynamic_position())?)
        } else {
            None
        };
        // Laid out once for the loop's 18 × steps attention calls (no per-call copy).
        let mask = reflex_kernels::attention_mask(mask_tensor(
            &expert_mask(layout, merged, model, head)?,
            model.device(),
        ));
        let first = merged.first_dynamic_position() + head;
        let (dt, times) = euler_times(steps);
        let steps = times
            .into_iter()
            .map(|t| model.step_constants(t, first))
            .collect::<crate::Result<Vec<_>>>()?;
        let rows = merged.context_len() + head;
        let chunk = model.chunk_constants(&merged.key_valid()[..rows])?;
        let dynamic = steps
            .first()
            .and_then(|c| dynamic_plan(&lock(shared).cache, head, &c.cos, &c.sin));
        Ok(Self {
            mask,
            dt,
            steps,
            chunk,
            head: head_plan,
            dynamic,
        })
    }
}

/// Views of the merged buffer's first `context_len + extra` rows of every layer (the `P` and
/// window rows, plus `extra` head rows of `D`) as a [`Context`].
fn merged_rows(
    cache: &KvCache,
    merged: &MergedContext,
    extra: usize,
) -> Result<Context, StreamError> {
    let rows = merged.context_len() + extra;
    let layers = (0..cache.layout().layers())
        .map(|l| {
            let (k, v) = cache.merged_kv(l)?;
            Ok(LayerKv {
                k: k.narrow(0, 0, rows),
                v: v.narrow(0, 0, rows),
            })
        })
        .collect::<Result<Vec<_>, StreamError>>()?;
    Ok(Context::new(layers, merged.key_valid()[..rows].to_vec())?)
}

/// The mask of the expert's dynamic queries (`D`'s rows after the head rows) over the merged
/// active rows, from the cache's rule table.
fn expert_mask<M: StreamingModel>(
    layout: &CacheLayout,
    merged: &MergedContext,
    model: &M,
    head: usize,
) -> Result<Mask, StreamError> {
    let keys = MaskBuilder::new(*layout, HistoryPolicy::FrameLocal).sequence_tokens(
        merged.prefix_valid(),
        merged.window_valid(),
        Some(&model.dynamic_rule()),
    )?;
    let queries = &keys[keys.len() - (layout.dynamic_len() - head)..];
    Ok(Mask::build(HistoryPolicy::FrameLocal, queries, &keys))
}

/// Warms L2 with the merged keys and values of the layer after `layer` (the first layer after
/// the last: the next step's), which its attention reads next ([`reflex_kernels::prefetch_l2`];
/// a hint). Their `D` rows are stale until that layer writes them, which the hint cannot change.
fn prefetch_next_kv(cache: &KvCache, layer: usize) -> Result<(), reflex_cache::CacheError> {
    let next = (layer + 1) % cache.layout().layers();
    let (k, v) = cache.merged_kv(next)?;
    let flat = |t: Tensor<3>| {
        let [rows, heads, hd] = t.dims();
        t.reshape([rows, heads * hd])
    };
    reflex_kernels::prefetch_l2(&[flat(k), flat(v)]);
    Ok(())
}

/// The [`SuffixAttention`] of the streaming cache: writes the expert's rotated K/V into `D`'s
/// rows after the head rows (unless `write` is off: NaiveCache's later steps), then attends the
/// merged active rows. The state lock is held only for the write and for taking the views. With
/// a `dynamic` plan, queries and keys given unrotated are rotated in the write's launch (one
/// kernel for RoPE of Q and K and the write).
struct MergedAttention<'a> {
    state: &'a Mutex<State>,
    mask: Tensor<4, Bool>,
    head_rows: usize,
    write: bool,
    dynamic: Option<&'a DynamicRowsPlan<GatherPlan>>,
}

impl SuffixAttention for MergedAttention<'_> {
    fn attend_unrotated(
        &mut self,
        layer: usize,
        q: Tensor<3>,
        k: Tensor<3>,
        v: Tensor<3>,
        cos: &Tensor<2>,
        sin: &Tensor<2>,
    ) -> crate::Result<Tensor<3>> {
        let Some(plan) = self.dynamic.filter(|p| p.rows() == k.dims()[0]) else {
            let q = reflex_kernels::rope(q, cos, sin)?;
            let k = reflex_kernels::rope(k, cos, sin)?;
            return self.attend(layer, q, k, v);
        };
        let (q, mk, mv) = {
            let mut st = lock(self.state);
            let q = if self.write {
                write_dynamic_query(&mut st.cache, plan, layer, q, k, v)?
            } else {
                reflex_kernels::rope(q, cos, sin)?
            };
            let (mk, mv) = st.cache.merged_kv(layer)?;
            if reflex_kernels::l2_prefetch().kv() {
                prefetch_next_kv(&st.cache, layer)?;
            }
            (q, mk, mv)
        };
        attend_rows(q, mk, mv, &self.mask)
    }

    fn attend(
        &mut self,
        layer: usize,
        q: Tensor<3>,
        k: Tensor<3>,
        v: Tensor<3>,
    ) -> crate::Result<Tensor<3>> {
        let (mk, mv) = {
            let mut st = lock(self.state);
            if self.write {
                #[cfg(test)]
                if st.cache.device() == &Device::flex() && !st.cache.buffers_exclusive() {
                    st.shared_writes += 1;
                }
                st.cache.write_dynamic_rows(layer, self.head_rows, k, v)?;
            }
            st.cache.merged_kv(layer)?
        };
        attend_rows(q, mk, mv, &self.mask)
    }
}

#[cfg(test)]
#[path = "policy_tests.rs"]
mod tests;
