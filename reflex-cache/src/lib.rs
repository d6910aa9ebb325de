//! # reflex-cache
//!
//! The partitioned ring KV cache of streaming VLA inference (DESIGN.md §1-§3): a pinned
//! prefix `P`, a sliding FIFO window `W` of frames held in a ring, and a dynamic suffix `D`
//! rewritten at every denoising step.
//!
//! ## Bookkeeping (pure Rust, no tensors)
//! - [`CacheLayout`]: `L`, `F`, `N`, `S`, layers, kv heads, head dim, and the row arithmetic.
//!
//! Each piece is tested by unit tests and by proptests against a deliberately naive reference
//! (`CacheLayout`: buffers enumerated row by row, region by region; [`Ring`]: a `VecDeque`;
//! positions and masks: per-token enumerations).
//! - [`Ring`]: write pointer, logical (oldest-first) order, eviction count.
//! - [`positions`]: RoPE position ids of every region (`cumsum(valid) − 1`; a pad token takes
//!   the previous valid token's position, 0 if none: it is masked anyway).
//! - [`MaskBuilder`]: the one attention-mask builder, DESIGN.md's rule table in
//!   [`may_attend`], with the [`HistoryPolicy`] (`FrameLocal`, `Causal`) and the models'
//!   [`SuffixRule`]s (`pi0`, `pi05`, `smolvla`, or any block-start vector).
//!
//! **Mask convention: a [`Mask`] says `true` = MAY ATTEND** (DESIGN.md's convention). burn's
//! attention says `true` = masked out; [`mask_tensor`] is the one function that converts, into
//! a `[1, 1, queries, keys]` bool tensor.
//!
//! ## Tensors, on burn: [`KvCache`]
//! Batch size is 1 (one robot stream). Per layer, all `[rows, kv_heads, head_dim]`:
//! - a K ring and a V ring of `N·F` rows, holding frames' keys **before** rotation;
//! - the pinned prefix, `L` rows, keys rotated once at `P`'s positions;
//! - one merged K and V buffer of `L + N·F + S` rows.
//!
//! Operations, named as in the paper: [`KvCache::push_frame`] (`add_new_prefix`, returns the
//! number of frames evicted, 0 or 1), [`KvCache::evict_oldest`] (`evict_source_prefix`),
//! [`KvCache::merge`] (`merge_caches`), [`KvCache::write_dynamic`] /
//! [`KvCache::reset_dynamic`], [`KvCache::split`] (`split_caches`).
//! [`KvCache::write_dynamic_rows`] writes part of `D` (added for the streaming policy: SmolVLA
//! writes its state token, `D`'s row 0, once per chunk, and its action rows at every step).
//!
//! ### Compact merge
//! With `n ≤ N` frames in the window, the merge writes `P` (rows `[0, L)`), then the `n` frames
//! oldest first (rows `[L, L + n·F)`, each key rotated at its position in `[P; window; D]`), and
//! `D` goes immediately after them at `L + n·F`; attention runs over the *active* rows
//! `[0, L + n·F + S)` ([`KvCache::merged_kv`]). Once the window is full (`n = N`), `D` is at the
//! very end of the buffer and its address never changes, which is what capturing the denoising
//! loop as a CUDA graph needs; during warm-up (`n < N`) the layout differs per `n` (one capture
//! per layout). No gaps are left: a masked gap would change how reductions (softmax sums, matmul
//! blocking) group their elements, and E1 could then only hold approximately. With the compact
//! layout the active slice holds the same values, in the same order and the same length, as the
//! naive `cat(P, frames oldest first, D)`, so attention over it is **bitwise** the dense
//! attention (E1, `tests/e1.rs`).
//!
//! ### Positions and validity
//! Every frame carries a pad mask of `F` bools, `P` one of `L` bools; `D` is all valid. A frame
//! is encoded over `[P; frame]` (`FrameLocal`), at positions `valid(P) + cumsum(frame) − 1`
//! ([`positions::encode_positions`]); in the merged sequence `[P; frames oldest first; D]` each
//! cached key is rotated at its logical position there; `D`'s positions follow the last valid
//! window token ([`MergedContext::first_dynamic_position`] = valid tokens in `P` and the window).
//! Positions therefore never grow with the stream: they stay below `L + N·F + S`.
//!
//! ### Masks of the suffix rules
//! `D` attends every valid `P` and `W` token, and `D` by the model's block-start vector
//! (query `i` may attend key `j` iff `cumsum[j] ≤ cumsum[i]`): Pi0 `[1,1,0,…,0]` (state token,
//! then a bidirectional action block), Pi0.5 `[1,0,…,0]`, SmolVLA `[1,1,…,1]` (causal).
//! `P` and `W` never attend `D`. Frame `i` attends valid `P` and its own valid tokens
//! (`FrameLocal`), or also the older frames still in the window (`Causal`, exact only until the
//! first eviction; the streaming policy reports that drift). A query row does not depend on its
//! own validity (see [`mask`]).
//!
//! ### No `cat`, no reallocation after construction
//! Every buffer is allocated once, in [`KvCache::new`], with `Tensor::zeros`. Afterwards each
//! buffer has exactly one owner (a private field), and every write is
//! `buffer.inplace(|b| b.slice_assign(rows, values))`: `inplace` moves the tensor out of the
//! field, so the backend sees a uniquely owned buffer, writes into it and hands the same buffer
//! back. The merge gathers the window as at most two runs of consecutive ring slots (before and
//! after the wrap) and writes each run's two rotated halves straight into the merged rows with
//! `slice_assign`; RoPE itself uses no `cat` ([`apply_rotate_half`] assembles its halves the
//! same way, into one fresh output). Per backend:
//! - **flex**: `slice_assign` writes into the existing storage when the tensor is unique
//!   (`Arc::strong_count == 1`), contiguous and at offset 0, which our buffers always are; it
//!   copies otherwise. [`KvCache::buffers_exclusive`] reports that uniqueness (`can_mut`).
//! - **ndarray**: storage is an `ArcArray`; `slice_assign` takes it by value and `slice_mut`
//!   only clones when the `Arc` is shared, so a unique buffer is written in place (burn-ndarray
//!   does not expose `can_mut`: it reports `false`). Tensors made by `zeros` are owned heap
//!   storage, never the borrowed kind that copies on first write.
//! - **cuda / cubecl (later)**: burn-cubecl's `slice_assign` launches its kernel on the
//!   destination handle itself when `can_mut()` (the handle's reference count) and the layout
//!   is non-overlapping, and copies first otherwise; `can_mut` is precise there, so
//!   [`KvCache::buffers_exclusive`] is the check to assert before capturing a denoising loop.
//!   Not yet exercised here (CI never builds `cuda`); with burn-fusion in between, the same
//!   must be re-checked when the CUDA path lands.
//!
//! [`KvCache::allocated_bytes`] measures the buffers ([`CacheBytes`]: ring, pinned, merged),
//! from each tensor's own shape and dtype; the unit test `allocated_bytes_are_measured_and_constant`
//! checks it equals the layout's row arithmetic and never changes over a stream.
//!
//! Views handed out ([`KvCache::merged_kv`], [`KvCache::prefix_kv`], [`KvCache::frame_kv`])
//! share their buffer: drop them before the next write (attention consumes them), or that write
//! must copy. The unit test `buffers_are_written_in_place` checks, on flex and ndarray, that
//! every buffer's data address is unchanged after a stream of pushes (wrapping and evicting),
//! merges, dynamic writes and resets. Host-side bookkeeping (positions, masks, the cos/sin rows
//! of a merge) and the transient outputs of the rotation are ordinary small allocations; the
//! buffers never move.
//!
//! ### Measured (`benches/cache.rs`)
//! `cargo bench -p reflex-cache --bench cache` (criterion), flex, f32, L = 16, F = 64, S = 17
//! (Pi0: state + 16 actions), 2 layers, 1 kv head, head dim 64, window full (every push evicts),
//! on the 2-core x86_64 dev box while other builds were running (so the absolute numbers are
//! inflated and noisy; the shapes are the point):
//!
//! | N | 1 | 2 | 4 | 8 | 16 |
//! |---|---|---|---|---|---|
//! | `push_frame` | ≈ 8–10 µs | ≈ 8–10 µs | ≈ 8–10 µs | ≈ 8–10 µs | ≈ 8–10 µs |
//! | `merge` | 40 µs | 60 µs | 105 µs | 210 µs | 426 µs |
//!
//! `push_frame` is constant in N (it writes one slot's F rows per layer in place); `merge` is
//! linear in N, ≈ 25 µs per frame of 64 rows (it gathers and rotates all N·F window rows of every
//! layer), as the paper's cost model says.
//!
//! ### Errors
//! Wrong layer counts, shapes, dtypes, devices, validity lengths and out-of-order calls return a
//! [`CacheError`]; nothing changes on error. Values are not inspected (no NaN check: that would
//! read every tensor back to the host).

pub mod demo;
mod error;
mod kv;
mod layout;
pub mod mask;
mod mask_tensor;
mod merged;
pub mod positions;
mod ring;
pub mod rope;

pub use error::{CacheError, GatherError};
pub use kv::{CacheBytes, DynamicRowsPlan, KvCache, WindowGather};
pub use layout::{CacheLayout, KvShape, Regions};
pub use mask::{HistoryPolicy, Mask, MaskBuilder, Region, SuffixRule, Token, may_attend};
pub use mask_tensor::mask_tensor;
pub use merged::MergedContext;
pub use positions::SequencePositions;
pub use ring::{Push, Ring};
pub use rope::{RopeTable, apply_rotate_half};
