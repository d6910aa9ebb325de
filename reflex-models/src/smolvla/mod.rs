//! SmolVLA (SmolVLM2 with a Llama action expert), batch size 1, with the same model API as
//! [`crate::pi0`] so the streaming policy can drive both.
//!
//! ## Architecture (LeRobot 0.6.1's `VLAFlowMatching`)
//! - **Vision**: the SigLIP-style encoder ([`crate::nn::siglip`]), then the connector: pixel
//!   shuffle with factor `s` ([`vision::pixel_shuffle`]) and a bias-free projection to the text
//!   width; image tokens are multiplied by `√text_width`. 64 tokens per 512 px image at full
//!   size.
//! - **VLM**: the Llama text model truncated to its first `num_vlm_layers` layers (Llama
//!   RMSNorm `w · x̂` with eps 1e-5, SwiGLU, no biases, RoPE θ = 10000 whatever the HF config
//!   says). Language tokens are `embed_tokens[id] · √text_width`.
//! - **Prefix**: every camera's image tokens, the language tokens, then **one state token**
//!   `state_proj(state)` (to the VLM width), processed by the VLM layers: it attends every
//!   valid prefix token, none of them attends it.
//! - **Expert**: width `int(text_width · expert_width_multiplier)`, MLP by LeRobot's formula,
//!   the VLM's head geometry, one layer per VLM layer. Layer `l` is a *self* layer when
//!   `l % self_attn_every_n_layers == 0`, else a *cross* layer
//!   ([`crate::config::ExpertLayerKind`]).
//! - **Suffix**: `chunk` action tokens, `action_time_mlp_out(silu(action_time_mlp_in([
//!   action_in_proj(x_t) ; time_emb])))`; velocity = `action_out_proj(norm(expert out))`.
//!
//! ## Model API (mirrors PI0's names and shapes)
//! K/V are per layer `[T, kv_heads, head_dim]`; [`Context`], [`SegmentKv`], [`LayerKv`],
//! [`Embedded`], [`FrameInputs`], [`Noise`] are PI0's types.
//! - [`SmolVlaModel::embed_frame`]`(images, img_masks, tokens, token_masks)` → per camera its
//!   image tokens (framed by the special image tokens with `add_image_special_tokens`), then
//!   the language tokens: the frame.
//! - [`SmolVlaModel::encode_segment`]`(embs, valid, positions, context)` → [`SegmentKv`] (keys
//!   before rotation, all VLM layers); [`SmolVlaModel::rotate_segment`] → [`Context`].
//! - [`SmolVlaModel::encode_state`]`(state, context, position)` → the state token as a
//!   **per-chunk segment**: one token encoded with `context` = the frame(s) (`P` and the
//!   window) at `position` = the number of valid context tokens; rotated and appended to the
//!   context the expert sees. With N = 1, L = 0 this is exactly the reference prefix.
//!   [`SmolVlaModel::state_plan`] + [`SmolVlaModel::encode_state_planned`]: the same, rotated,
//!   with no uploads or device reads (recordable).
//! - [`SmolVlaModel::cross_kv`]`(context)` → [`CrossKv`]: the cross layers' `k_proj`/`v_proj`
//!   of the context's cached (rotated) keys and values, head-major flattened. Timestep-
//!   independent: once per chunk, before the Euler loop.
//! - [`SmolVlaModel::denoise_step`]`(x_t, t, context, first_position)` → f32 velocity
//!   `[chunk, max_action_dim]`. Self layers attend `[context ; own]` with the causal
//!   [`reflex_cache::SuffixRule::smolvla`] rule at RoPE positions `first_position + i`; cross
//!   layers attend the [`CrossKv`] with queries at positions `0..chunk`, mask = context validity
//!   only. [`SmolVlaModel::denoise_step_with`]`(…, &CrossKv, &mut dyn SuffixAttention)` leaves
//!   the self layers' attention to a [`crate::pi0::SuffixAttention`] (called with the layer
//!   index, self layers only).
//! - [`SmolVlaModel::sample_actions`]`(frame, state, noise)`: embed, encode the frame, encode
//!   the state over it, rotate, precompute the cross K/V, Euler with PI0's schedule
//!   ([`crate::pi0::euler_times`]).
//!
//! ## Decisions
//! - **The config is authoritative** (no sizes read off the tensors, unlike PI0): LeRobot's
//!   `config.json` plus the VLM's HF config (a `vlm` section, or the SmolVLM2-500M preset for
//!   that backbone name). Every disagreeing tensor is a [`crate::ModelError::Mismatch`] entry.
//! - **Unused tensors**: `vlm.lm_head.weight` is accepted and ignored (with a note); the VLM's
//!   final norm is loaded (it is part of the text model) but never applied.
//! - **The last VLM layer** stops after its K/V projection, as in PI0.
//! - **Masked fill**: LeRobot's SmolVLA fills masked scores with `finfo(f32).min`, PI0 with
//!   `−2.3819763e38`; the shared attention uses the latter. No valid row is ever fully masked,
//!   so the two give identical probabilities (`exp` of either underflows to 0).
//! - **Precision**: LeRobot's SmolVLA upcasts q and k to f32 before `q·k`; the shared attention
//!   computes `q·k` in the activation dtype then the softmax in f32: identical in f32, and the
//!   bf16 difference is covered by the stated CUDA tolerances.

mod denoise;
mod forward;
pub mod masks;
mod model;
pub mod paths;
mod sample;
pub mod vision;

pub use denoise::CrossKv;
pub use forward::StatePlan;
pub use model::{LoadedSmolVla, SmolVlaModel, SmolVlm, SmolVlmWithExpert};
pub use sample::Prefix;
pub use vision::SmolVlmConnector;

pub use crate::pi0::{Context, Embedded, FrameInputs, LayerKv, Noise, SegmentKv};

#[cfg(test)]
mod api_tests;
#[cfg(test)]
mod load_tests;
#[cfg(test)]
pub(crate) mod test_util;
