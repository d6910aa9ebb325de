//! # reflex-models
//!
//! SigLIP, Gemma, PI0 and PI0.5, and SmolVLA (SmolVLM2 + Llama expert) on burn, their
//! configs, the safetensors loader for LeRobot/openpi checkpoints, and the parity harness
//! against LeRobot 0.6.1's outputs.
//!
//! | module | holds |
//! |---|---|
//! | [`nn`] | reusable blocks: the one [`attention`](nn::attention::attention), activations, the generic decoder layer (Gemma/Llama, plain or adaptive norms), the SigLIP tower, the joint mixture layer |
//! | [`loader`] | lazily read safetensors, key normalisation, the recording [`VarBuilder`](loader::VarBuilder) |
//! | [`config`] | LeRobot `config.json`, real sizes, presets, [`ConfigOverride`] |
//! | [`pi0`] | PI0 / PI0.5: the model API below |
//! | [`smolvla`] | SmolVLA: the same API, with the state token as a per-chunk VLM segment and the cross-attending expert's [`smolvla::CrossKv`] |
//! | [`parity`] | [`parity::run_case`] / [`parity::run_all`]: fixture cases vs LeRobot (E3) |
//! | [`streaming`] | the streaming policy ([`streaming::StreamingPolicy`]: ring window, merged buffer, Standard / NaiveCache / Reflex) over any [`streaming::StreamingModel`] (PI0, PI0.5, SmolVLA); E2 exactness, E4 ablation |
//!
//! ## Model API (batch size 1: one robot stream)
//!
//! K/V tensors are per layer `[T, kv_heads, head_dim]` (the cache's layout). The core primitive
//! is a *segment encode*: [`PiModel::encode_segment`]`(embs, valid, positions, context)` runs the
//! VLM layers over a token segment whose queries attend bidirectionally to its own valid tokens
//! and to every valid context token, and returns the segment's per-layer keys **before
//! rotation** and values ([`SegmentKv`], what the ring cache stores); inside, keys and queries
//! are rotated at `positions` with `reflex_cache::rope`, the same code the cache merge uses, so
//! the two agree bitwise. A [`Context`] is per-layer (rotated K, V) `[Tc, kvh, hd]` plus key
//! validity `[Tc]`; [`PiModel::rotate_segment`] turns a segment into one,
//! [`Context::concat`] joins them.
//!
//! - The pinned prefix `P` is a segment with no context; a frame is a segment whose context is
//!   `P`, at positions as if it were the only frame (`valid(P) + cumsum(valid) − 1`); with
//!   N = 1, L = 0 the frame is the whole prefix (images, then language): exactly the reference.
//! - [`PiModel::embed_frame`]`(images, img_masks, tokens, token_masks)` → `[T, W]` + validity
//!   (cameras in order, then language); [`PiModel::embed_text`] for text-only segments.
//! - [`PiModel::denoise_step`]`(x_t, t, state, context, first_position)` → f32 velocity
//!   `[H, A]`: the expert's suffix attends every valid context token and itself by the model's
//!   rule (PI0: state token, then a bidirectional action block; PI0.5: a bidirectional action
//!   block), at positions `first_position + i` (reference: the number of valid context tokens).
//!   [`PiModel::denoise_step_with`] leaves the per-layer attention to a [`pi0::SuffixAttention`]
//!   (the streaming cache writes the suffix K/V into its merged buffer's `D` region); the
//!   default [`pi0::ConcatAttention`] concatenates.
//! - [`PiModel::sample_actions`]`(frame, state, noise)`: embed, encode as one segment, rotate
//!   into a context, then Euler `x ← x + dt·v` from t = 1 to 0 ([`PiModel::euler`] runs the loop
//!   on any context). [`Noise::Seeded`] draws host-side N(0, I), the same on every backend.
//! - PI0 takes a state of at most `max_state_dim` values (zero-padded); PI0.5 takes none (a state
//!   is a typed error: it belongs in the prompt tokens).
//! - [`SmolVlaModel`] has the same names and shapes (see [`smolvla`]): its state token is a
//!   one-token VLM segment over the frames ([`SmolVlaModel::encode_state`]) appended to the
//!   context, and its cross-attending expert layers read a per-chunk [`CrossKv`]
//!   ([`SmolVlaModel::cross_kv`]); `denoise_step(x_t, t, context, first_position)` takes no
//!   state, `sample_actions(frame, state, noise)` a required one.
//!
//! Masks come from `reflex-cache`'s rule table ([`pi0::masks`]) and reach the attention in
//! burn's convention through `reflex_cache::mask_tensor` (the one place it flips); positions from
//! `reflex_cache::positions` (`cumsum(valid) − 1`; a pad takes the previous position, clamped at
//! 0). Attention is one function ([`nn::attention::attention`], reached through
//! `reflex_kernels::dynamic_attention`, which runs it on CPU and fused kernels on CUDA):
//! `q·k·hd^-0.5` in the activation dtype, f32 softmax (masked scores filled with LeRobot's `-2.3819763e38`), K/V expanded to the
//! query heads (head `h` uses KV head `h / (H/KV)`). The compute dtype is read off the loaded
//! attention output projection (`reflex_norm::compute_dtype_of`); activations run in it, norm
//! statistics in f32 (`reflex-norm`), activation functions in f32.
//!
//! ## Decisions where the brief was silent (or had to yield to the fixtures)
//!
//! - **Euler times**: `t_k = f32(1 + k·(−1/steps))` with the product in f64 using the f64 step,
//!   and `dt = f32(−1/steps)` for the update. Using the f32 `dt` inside the f64 product (as the
//!   brief phrased it) gives 0.29999998 at k = 7, one ulp off LeRobot's exact 1.0, 0.9, …, 0.1.
//! - **Pad query rows** follow `reflex-cache` (a pad query sees what a valid query of its region
//!   sees), not LeRobot's fully masked rows: valid outputs are identical, no row is ever fully
//!   masked; parity compares masks, position ids and layer K/V at valid tokens only.
//! - **The last VLM layer** stops after its K/V projection: its attention output, MLP and the
//!   final norm are never read by the expert.
//! - **The lm_heads** are never loaded (unused for actions): accepted and ignored; when
//!   `embed_tokens` is absent, PaliGemma's tied `lm_head` supplies the embedding. No equality
//!   check (it would read another vocab × width matrix for nothing).
//! - **Dtypes**: every tensor is converted to the compute dtype on load, except the decoder norm
//!   parameters (`…layernorm.weight`, `…norm.weight`, adaptive `…dense`), kept in f32 as openpi /
//!   LeRobot keep them in half-precision models. A device that cannot compute in the file's
//!   dtype (ndarray + bf16) falls back to f32, with a note. [`LoadOptions::dtype`] forces one.
//! - **Linear weights** are loaded as the transposed (strided) view of torch's `[out, in]`, as
//!   burn's own column-layout `Linear` loading does; conversion and the finiteness scan run in
//!   burn (optimised), not in host loops.
//!
//! ## Loading
//!
//! [`PiModel::load_dir`] reads LeRobot's `config.json` + `model.safetensors`; keys with and
//! without the leading `model.`, openpi's PyTorch export names and the pre-4.52 transformers
//! PaliGemma layout are normalised ([`loader::keys`] has the mapping table). f32, bf16 and f16
//! files load. Every missing, unexpected, misshaped, non-finite or unconvertible tensor is listed
//! in one [`ModelError::Mismatch`]; never a silent partial load. A truncated or corrupt file is
//! [`ModelError::Safetensors`]. Sizes: the tensors win over the config ([`config`] gives the
//! precedence); the changes come back as [`ConfigOverride`]s in [`LoadedPi::overrides`], other
//! loader decisions in [`LoadedPi::notes`]. What the tensors cannot tell (SigLIP's head split
//! when its width differs from the preset's, epsilons, θ, chunk size, steps) comes from the
//! config's `arch` section or the variant presets; an undeterminable head split is
//! [`ModelError::AmbiguousArch`], never a guess.

pub mod config;
pub mod error;
pub mod loader;
pub mod nn;
pub mod noise;
pub mod parity;
pub mod pi0;
pub mod smolvla;
pub mod streaming;

#[cfg(test)]
mod random_tests;
#[cfg(test)]
pub(crate) mod testing;

pub use config::{ConfigOverride, LeRobotPiConfig, PiArch, PiConfig, PiVariant};
pub use error::{MismatchReport, Misshaped, ModelError, Result};
pub use loader::RandomWeights;
pub use nn::decoder::NormStatistics;
pub use pi0::{Context, FrameInputs, LayerKv, LoadOptions, LoadedPi, Noise, PiModel, SegmentKv};
pub use smolvla::{CrossKv, LoadedSmolVla, SmolVlaModel};
