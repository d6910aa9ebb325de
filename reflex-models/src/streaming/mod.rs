//! The streaming policy (DESIGN.md §1-§4): incremental prefill of the newest frame into a ring
//! window, the merge into one preallocated buffer, and the denoising loop that rewrites only
//! the dynamic region `D` at every step. One generic [`StreamingPolicy`] drives PI0, PI0.5 and
//! SmolVLA through the [`StreamingModel`] trait.
//!
//! ## API
//! - [`StreamingPolicy::new`]`(model, `[`StreamConfig`]`)`: `N`, `L`, `F`
//!   ([`StreamConfig::frame_len_for`]), the [`Strategy`], the [`HistoryPolicy`], the Euler
//!   steps. Allocates the [`KvCache`](reflex_cache::KvCache) once.
//! - [`StreamingPolicy::reset`]`(tokens, masks)` pins the instruction `P`: encoded once as a
//!   segment with no context (nothing to do when `L = 0`).
//! - [`StreamingPolicy::observe`]`(`[`Frame`]`)`: encodes only this frame over `[P; frame]` at
//!   positions `valid(P) + cumsum(valid) − 1` (so its K/V does not depend on its slot) and pushes
//!   its keys (before rotation) and values into the ring; reports the eviction ([`Observed`]).
//! - [`StreamingPolicy::act`]`(state, noise)` → [`Chunk`]: merges (each cached key rotated at its
//!   position in `[P; window oldest first; D]`), runs the per-chunk work (SmolVLA: the state token
//!   as a one-token segment written at `D`'s head, and the cross layers' K/V), then Euler from
//!   t = 1 to 0: every step the expert's K/V of `D` go into the preallocated `D` rows
//!   ([`KvCache::write_dynamic_rows`](reflex_cache::KvCache::write_dynamic_rows)) and its
//!   queries attend the merged active rows (the model's `SuffixAttention` hook; no `cat` in the
//!   loop). The chunk lists the `seq_id`s its merge saw and the time spent in prefill / merge /
//!   prepare / denoise ([`ActTiming`]).
//! - [`StreamConfig::capture_loop`]: the work after the merge (`D`'s head rows included; the
//!   state's check, a device read, runs before) is recorded once per merged layout (the second
//!   chunk that sees it) with `burn::tensor::capture` and replayed for every later chunk: one
//!   CUDA graph launch instead of the loop's kernel launches, bitwise the plain loop (checked on
//!   CPU by the tests, on the GPU by `reflex selftest`). The noise and the state are copied into
//!   buffers the recording owns; the merge runs outside it.
//!   [`StreamingPolicy::loop_graph`] and [`PolicyStats::loop_replays`] tell what ran.
//! - [`StreamConfig::capture_observe`]: `observe`'s frame encode is recorded the same way, once
//!   per frame layout (`FrameLocal`), its pixels and token ids copied into buffers the recording
//!   owns, its mask and RoPE rows made before recording ([`crate::pi0::SegmentPlan`]);
//!   [`StreamingPolicy::encode_graph`] and [`PolicyStats::encode_replays`] tell what ran.
//! - [`StreamingPolicy::memory_report`], [`StreamingPolicy::stats`],
//!   [`StreamingPolicy::set_strategy`]; [`ablation`] runs the paper's cache ablation.
//!
//! ```no_run
//! use std::sync::Arc;
//!
//! use burn::prelude::*;
//! use reflex_models::streaming::{Frame, StreamConfig, StreamingPolicy, Strategy};
//! use reflex_models::{FrameInputs, LoadOptions, Noise, PiModel};
//!
//! # fn run(frames: Vec<FrameInputs>, state: Tensor<1>) -> Result<(), Box<dyn std::error::Error>> {
//! let device = Device::flex();
//! let dir = std::path::Path::new("checkpoint");
//! let model = Arc::new(PiModel::load_dir(dir, &device, &LoadOptions::default())?.model);
//! // N = 4 frames of 2 cameras and 48 text tokens, no pinned instruction.
//! let f = StreamConfig::frame_len_for(model.as_ref(), 2, 48);
//! let policy = StreamingPolicy::new(model, StreamConfig::new(4, 0, f))?;
//! for (i, frame) in frames.into_iter().enumerate() {
//!     let seen = policy.observe(Frame::new(frame, i as u64))?; // perception thread
//!     let chunk = policy.act(Some(&state), Noise::Seeded(i as u64))?; // policy thread
//!     println!("evicted {:?}, frames {:?}, {:?}", seen.evicted_seq_id, chunk.frames, chunk.timing);
//! }
//! policy.set_strategy(Strategy::Standard)?; // the oracle, for comparison
//! println!("{:?}", policy.memory_report());
//! # Ok(())
//! # }
//! ```
//!
//! ## Strategies
//! - [`Strategy::Standard`]: keeps the last `N` frames' raw inputs and re-encodes every one of
//!   them at every `act` (really re-running the VLM: [`PolicyStats::frame_encodes`] counts it),
//!   writes the fresh encodes into the ring and merges them. The oracle.
//! - [`Strategy::Reflex`]: each frame encoded once, in `observe`.
//! - [`Strategy::NaiveCache`]: Reflex, except that steps `k ≥ 1` keep `D`'s K/V of step 0 (only
//!   the queries follow `x_t`): measurably wrong, for the ablation (E4).
//!
//! ## Exactness (E2)
//! Under `FrameLocal` a frame's cached K/V depends only on `P` and its own inputs, and the
//! merge is bitwise the dense concatenation (E1), so Reflex's chunks equal Standard's **bit for
//! bit** on the CPU backends, for every window fill, wrap and eviction; with `N = 1, L = 0` they
//! equal the model's own `sample_actions` (the same ops in the same order: the model's RoPE
//! table, masks from `reflex-cache`'s rule table, the one attention function, the same Euler
//! times). Under `Causal` a frame also attends the older frames still in the window when it is
//! encoded: exact until the first eviction; after it, a cached frame keeps the influence of
//! frames no longer in the window, and [`Chunk::drift_possible`] says so (it is computed from
//! which frames each cached frame attended, not guessed).
//!
//! ## Cache ablation (E4)
//! NaiveCache (steps `k ≥ 1` keep `D`'s K/V of step 0) against the Standard oracle, on the tiny
//! fixture models, N = 3, L = 4, 7 chunks (a stream of 2N + 1 frames), 10 Euler steps, f32;
//! flex and ndarray agree to 6 digits (`tests/streaming/e4.rs`, which asserts each Naive MSE is
//! above a tenth of these and Reflex's is exactly 0, and that the Naive cells here match what
//! it measures, to the digits shown):
//!
//! | MSE vs oracle | PI0 | PI0.5 | SmolVLA |
//! |---|---|---|---|
//! | Standard (oracle) | 0 | 0 | 0 |
//! | NaiveCache | 3.91e-2 | 2.61e-4 | 1.07e-2 |
//! | Reflex | 0 | 0 | 0 |
//! | NaiveCache max \|Δ\| | 1.021e0 | 8.077e-2 | 5.838e-1 |
//!
//! PI0.5's Naive error is the smallest: its timestep reaches the action tokens' K/V only through
//! the adaptive norms.
//!
//! ## Memory per layout
//! [`StreamingPolicy::memory_report`] **measures** the cache: the ring, pinned and merged bytes
//! are summed from the tensors the [`KvCache`](reflex_cache::KvCache) holds
//! ([`KvCache::allocated_bytes`](reflex_cache::KvCache::allocated_bytes), shape × dtype size of
//! every layer's K and V buffer). All three are allocated once and never change: per layer K and
//! V of `N·F` ring rows, `L` pinned rows and `L + N·F + S` merged rows, each row
//! `kv_heads × head_dim` elements. Raw frames are the stored inputs of the window (constant once
//! N frames are in). `tests/streaming/memory.rs` prints this table and fails if a row here
//! differs from what it measures (tiny fixture models, f32, after N frames, over a stream of
//! 4N + 3 frames with acts, evictions and strategy switches) or computes
//! ([`MemoryReport::for_layout`], full-size PI0 per DESIGN.md §7: Gemma 2B's 18 layers, 1 K/V head
//! of 256, bf16, F = 2 cameras × 256 + 48 text tokens = 560, S = 1 + 50; raw frames 2 × 3 × 224 ×
//! 224 f32 pixels plus tokens and masks). Bytes:
//!
//! | model | layers × kv heads × head dim | bytes/elem | N | L | F | S | ring | pinned | merged | cache total | raw frames |
//! |---|---|---|---|---|---|---|---|---|---|---|---|
//! | PI0 tiny | 2 × 1 × 16 | 4 | 1 | 0 | 42 | 11 | 10752 | 0 | 13568 | 24320 | 75316 |
//! | PI0 tiny | 2 × 1 × 16 | 4 | 1 | 4 | 42 | 11 | 10752 | 1024 | 14592 | 26368 | 75316 |
//! | PI0 tiny | 2 × 1 × 16 | 4 | 3 | 0 | 42 | 11 | 32256 | 0 | 35072 | 67328 | 225948 |
//! | PI0 tiny | 2 × 1 × 16 | 4 | 3 | 4 | 42 | 11 | 32256 | 1024 | 36096 | 69376 | 225948 |
//! | PI0 tiny | 2 × 1 × 16 | 4 | 4 | 0 | 42 | 11 | 43008 | 0 | 45824 | 88832 | 301264 |
//! | PI0 tiny | 2 × 1 × 16 | 4 | 4 | 4 | 42 | 11 | 43008 | 1024 | 46848 | 90880 | 301264 |
//! | PI0.5 tiny | 2 × 1 × 16 | 4 | 1 | 0 | 42 | 10 | 10752 | 0 | 13312 | 24064 | 75316 |
//! | PI0.5 tiny | 2 × 1 × 16 | 4 | 1 | 4 | 42 | 10 | 10752 | 1024 | 14336 | 26112 | 75316 |
//! | PI0.5 tiny | 2 × 1 × 16 | 4 | 3 | 0 | 42 | 10 | 32256 | 0 | 34816 | 67072 | 225948 |
//! | PI0.5 tiny | 2 × 1 × 16 | 4 | 3 | 4 | 42 | 10 | 32256 | 1024 | 35840 | 69120 | 225948 |
//! | PI0.5 tiny | 2 × 1 × 16 | 4 | 4 | 0 | 42 | 10 | 43008 | 0 | 45568 | 88576 | 301264 |
//! | PI0.5 tiny | 2 × 1 × 16 | 4 | 4 | 4 | 42 | 10 | 43008 | 1024 | 46592 | 90624 | 301264 |
//! | SmolVLA tiny | 4 × 2 × 16 | 4 | 1 | 0 | 18 | 11 | 18432 | 0 | 29696 | 48128 | 98356 |
//! | SmolVLA tiny | 4 × 2 × 16 | 4 | 1 | 4 | 18 | 11 | 18432 | 4096 | 33792 | 56320 | 98356 |
//! | SmolVLA tiny | 4 × 2 × 16 | 4 | 3 | 0 | 18 | 11 | 55296 | 0 | 66560 | 121856 | 295068 |
//! | SmolVLA tiny | 4 × 2 × 16 | 4 | 3 | 4 | 18 | 11 | 55296 | 4096 | 70656 | 130048 | 295068 |
//! | SmolVLA tiny | 4 × 2 × 16 | 4 | 4 | 0 | 18 | 11 | 73728 | 0 | 84992 | 158720 | 393424 |
//! | SmolVLA tiny | 4 × 2 × 16 | 4 | 4 | 4 | 18 | 11 | 73728 | 4096 | 89088 | 166912 | 393424 |
//! | PI0 full size (computed) | 18 × 1 × 256 | 2 | 1 | 0 | 560 | 51 | 10321920 | 0 | 11261952 | 21583872 | 1204466 |
//! | PI0 full size (computed) | 18 × 1 × 256 | 2 | 1 | 32 | 560 | 51 | 10321920 | 589824 | 11851776 | 22763520 | 1204466 |
//! | PI0 full size (computed) | 18 × 1 × 256 | 2 | 4 | 0 | 560 | 51 | 41287680 | 0 | 42227712 | 83515392 | 4817864 |
//! | PI0 full size (computed) | 18 × 1 × 256 | 2 | 4 | 32 | 560 | 51 | 41287680 | 589824 | 42817536 | 84695040 | 4817864 |
//! | PI0 full size (computed) | 18 × 1 × 256 | 2 | 10 | 0 | 560 | 51 | 103219200 | 0 | 104159232 | 207378432 | 12044660 |
//! | PI0 full size (computed) | 18 × 1 × 256 | 2 | 10 | 32 | 560 | 51 | 103219200 | 589824 | 104749056 | 208558080 | 12044660 |
//!
//! Full-size PI0 with L = 0 in MiB: N = 1: ring 9.84, merged 10.74, cache 20.58; N = 4: ring
//! 39.38, merged 40.27, cache 79.65; N = 10: ring 98.44, merged 99.33, cache 197.77.
//!
//! ## Threads
//! `observe` (perception thread) and `act` (policy thread) may run concurrently on one
//! `&StreamingPolicy` (it is `Sync`; scoped threads or an `Arc` share it). Ownership:
//! - one mutex over the shared state (the cache, the window, the instruction), held only for
//!   short critical sections: a frame's commit, the merge, one layer's `D` write;
//! - `observe` encodes **outside** that lock and commits the complete frame in one
//!   `push_frame` under it, so a slot is never visible half-written;
//! - `act` merges under the lock: the merge copies the window into the merged buffer, so the
//!   window a chunk sees is fixed at its merge; later pushes write only the ring (a merge in
//!   progress keeps its buffer) and show up at the next merge. The denoising loop takes the lock
//!   per layer only to write `D` and take views of the merged rows; attention runs outside it;
//! - `observe` calls are serialised among themselves, as are `act` calls (one merged buffer);
//!   `reset` and `set_strategy` wait for both. Lock order: observe, act, state.
//!
//! The models are `Sync` (burn tensors and modules are `Send + Sync`; checked at compile time
//! below), so no lock is needed around an encode.
//!
//! ## Decisions
//! - Standard merges through the same ring and merged buffer as Reflex (fresh encodes written
//!   into the ring, then the same merge): its cost differs from Reflex's only by the
//!   re-encodes, and the tests compare both against the model's dense `cat` path too.
//! - The raw inputs of the window's frames are kept under every strategy (a strategy switch to
//!   Reflex rebuilds the ring from them); [`MemoryReport::raw_frame_bytes`] counts them.
//! - Frames must all have `F` tokens (fixed camera count, text padded to a fixed length; a masked
//!   camera keeps its tokens, invalid).
//! - Errors are typed ([`StreamError`]); inputs (frame shapes, token ids, NaN/Inf pixels, state
//!   and noise) are checked before anything changes.

mod ablation;
mod captured;
mod captured_encode;
mod config;
mod encode;
mod error;
mod gather;
mod model;
mod policy;
mod report;
pub mod synthetic;
mod window;

pub use ablation::{AblationRow, AblationTable, StreamStep, ablation, mse};
pub use config::{Strategy, StreamConfig};
pub use error::StreamError;
pub use model::{ModelGeometry, StreamingModel};
pub use policy::StreamingPolicy;
pub use reflex_cache::{CacheBytes, HistoryPolicy};
pub use report::{ActTiming, Chunk, MemoryReport, Observed, PolicyStats};
pub use window::Frame;

#[cfg(test)]
mod tests;

/// Compile-time check that the policy can be shared between the perception and policy threads.
const _: () = {
    const fn shared<T: Send + Sync>() {}
    shared::<StreamingPolicy<crate::PiModel>>();
    shared::<StreamingPolicy<crate::SmolVlaModel>>();
};
